"""Tag-visibility and pose-error evaluation against truth."""
from __future__ import annotations

import numpy as np
import pytest

from stages.evaluate_landmark import pose_errors, tag_visibility
from stages.geometry import make_T, so3_exp
from storage.survey import IngestedSurvey, SurveyMeta
from survey_factory import SURVEY_YAML

CORNERS = np.array([[-0.15, 0.15, 0], [0.15, 0.15, 0], [0.15, -0.15, 0], [-0.15, -0.15, 0]])
K = np.array([[200.0, 0, 160], [0, 200.0, 90], [0, 0, 1]])
R_DOWN = np.diag([1.0, -1.0, -1.0])          # camera z looks down at the tag (world z up)


def _cam(x, y, alt):
    return make_T(R_DOWN, np.array([x, y, alt]))


def test_visibility_and_size():
    T = np.stack([_cam(0, 0, 2.0), _cam(0, 0, 1.0), _cam(3.0, 0, 2.0), make_T(np.eye(3), np.array([0, 0, 2.0]))])  # looks up: tag behind
    v = tag_visibility(T, K, 320, 180, CORNERS)
    assert v.fully_visible.tolist() == [True, True, False, False]
    assert np.isclose(v.size_px[0], 200 * 0.3 / 2.0) and np.isclose(v.size_px[1], 200 * 0.3 / 1.0)
    # partly outside the frame: corner x = 160 + 200 * (0.75 + 0.15) / 1 > 319
    assert not tag_visibility(_cam(-0.75, 0, 1.0)[None], K, 320, 180, CORNERS).fully_visible[0]


def test_pose_errors_exact():
    T_true = make_T(np.eye(3), np.array([0.1, 0.2, 2.0]))[None]
    T_est = make_T(so3_exp(np.array([0, 0, np.radians(2.0)])), np.array([0.1, 0.23, 2.04]))[None]
    dp, ang = pose_errors(T_est, T_true)
    assert np.isclose(dp[0], 0.05) and np.isclose(ang[0], 2.0)


# -- association with truth and the stage (truth/trajectory.csv on the common clock, image column) --
import json  # noqa: E402
from pathlib import Path  # noqa: E402

import pandas as pd  # noqa: E402

from stages.evaluate_landmark import evaluate_detections, tag_truth  # noqa: E402
from stages.geometry import invert_T, matrix_to_quat_wxyz  # noqa: E402

NAMES = [f"{1000 + k}.dng" for k in range(5)]
FRAME_STAMP = 10.0 + np.arange(5) / 3.0          # common clock = camera stamp + nominal offset
CAMS = np.stack([_cam(0.1 * k, 0.0, 1.0) for k in range(4)] + [_cam(3.0, 0.0, 1.0)])  # last: tag out of view


def _truth(residual_s=0.05, image=True):
    """truth/trajectory.csv rows: true time = frame stamp + a residual clock error (docs/ARCHITECTURE.md "Survey folder")."""
    q = matrix_to_quat_wxyz(CAMS[:, :3, :3])
    df = pd.DataFrame({"stamp_s": FRAME_STAMP + residual_s, "x": CAMS[:, 0, 3], "y": CAMS[:, 1, 3], "z": CAMS[:, 2, 3],
                       "qw": q[:, 0], "qx": q[:, 1], "qy": q[:, 2], "qz": q[:, 3]})
    return df.assign(image=NAMES) if image else df


def _detections(dz=(0.01, 0.02, 0.03)):
    """Detections in frames 0..2, each 1/2/3 cm too far along the camera z."""
    rows = []
    for k, d in enumerate(dz):
        T_ct = invert_T(CAMS[k])               # T_world_tag = I
        rows.append({"stamp_s": FRAME_STAMP[k], "name": NAMES[k], "t_cam_tag": T_ct[:3, 3] + [0, 0, d],
                     "q_cam_tag_wxyz": matrix_to_quat_wxyz(T_ct[:3, :3])})
    return pd.DataFrame(rows)


def _frames():
    return pd.DataFrame({"stamp_s": FRAME_STAMP, "name": NAMES, "ok": True})


def test_tag_truth_without_tag_pose_is_the_tag_frame():
    t = tag_truth(None, 0.30)
    np.testing.assert_array_equal(t.T_world_tag, np.eye(4))
    np.testing.assert_allclose(t.corners_world, CORNERS)
    T = np.eye(4)
    T[0, 3] = 0.5
    t2 = tag_truth({"T_world_tag": T.tolist(), "corners_world_m": (CORNERS + [0.5, 0, 0]).tolist()}, 0.30)
    assert t2.T_world_tag[0, 3] == 0.5 and t2.source == "truth/tag_pose.json"


def test_image_column_matches_despite_a_residual_clock_error():
    """50 ms of residual camera clock error: the image column still pairs every frame exactly."""
    ev = evaluate_detections(_frames(), _detections(), _truth(0.05), tag_truth(None, 0.3), K, 320, 180, 0.02, 40.0)
    f = ev.figures
    assert (f["frames_with_truth"], f["truth_matched_by_image"], f["truth_matched_by_stamp"]) == (5, 5, 0)
    assert (f["tag_visible_frames"], f["detected_visible"], f["recall"]) == (4, 3, 0.75)
    assert f["detections_with_truth"] == 3
    assert f["median_position_error_m"] == pytest.approx(0.02) and f["max_position_error_m"] == pytest.approx(0.03)
    assert f["median_rotation_error_deg"] == pytest.approx(0.0, abs=1e-6)
    assert ev.errors["name"].tolist() == NAMES[:3]
    # errors 1, 2, 3 cm along z in frames 0, 1, 2: two consecutive pairs, each 1 cm apart
    assert f["tag_jitter_pairs"] == 2 and f["tag_jitter_median_m"] == pytest.approx(0.01)
    assert f["tag_range_median_m"] == pytest.approx(np.hypot(1.0, 0.1), abs=1e-3)   # true range, frames 0..2


def test_tag_jitter_only_over_consecutive_frames():
    from stages.evaluate_landmark import tag_jitter

    e = np.array([[0, 0, 0.0], [0, 0, 0.03], [0, 0.01, 0.0], [0, 0, 0.5]])
    np.testing.assert_allclose(tag_jitter(np.array([4, 1, 5, 9]), e), [0.01])  # 4 -> 5 only; shuffled input


def test_stamps_on_the_common_clock_without_image_column():
    ev = evaluate_detections(_frames(), _detections(), _truth(0.004, image=False), tag_truth(None, 0.3),
                             K, 320, 180, 0.02, 40.0)
    assert (ev.figures["truth_matched_by_stamp"], ev.figures["detections_with_truth"]) == (5, 3)


def test_nothing_matches_gives_na_not_a_crash():
    """No image column and a 50 ms clock error beyond the 20 ms tolerance: n/a figures, no dp.max() of nothing."""
    ev = evaluate_detections(_frames(), _detections(), _truth(0.05, image=False), tag_truth(None, 0.3),
                             K, 320, 180, 0.02, 40.0)
    f = ev.figures
    assert f["frames_with_truth"] == 0 and f["recall"] is None and f["detections_with_truth"] == 0
    assert f["why"].startswith("n/a (") and f["pose_error"].startswith("n/a (") and len(ev.errors) == 0
    none = evaluate_detections(_frames(), _detections()[:0], _truth(), tag_truth(None, 0.3), K, 320, 180, 0.02, 40.0)
    assert none.figures["pose_error"] == "n/a (no detections)" and none.figures["recall"] == 0.0


class _Art:
    """Stand-in for a Manifest: only ``path`` is read."""

    def __init__(self, root: Path):
        self.root = root

    def path(self, rel: str = "") -> Path:
        return self.root / rel


def test_stage_with_truth_trajectory_only(tmp_path):
    """truth/ with trajectory.csv alone (no tag_pose.json): the tag figures are still computed."""
    from flows.nodes.evaluate import evaluate_landmark
    from storage import formats

    root, ing, rect, lm, out = (tmp_path / d for d in ("survey", "ingest", "rectify", "landmark", "out"))
    for d in (root / "truth", ing, rect / "f0", lm, out):
        d.mkdir(parents=True)
    _truth(0.05).to_csv(root / "truth" / "trajectory.csv", index=False)
    formats.write_json(ing / "survey.json", IngestedSurvey(SurveyMeta.model_validate(SURVEY_YAML), root).to_json())
    formats.write_json(rect / "f0" / "intrinsics.json", {"full": {"K": K.tolist(), "width": 320, "height": 180}})
    formats.write_table(rect / "frames.parquet", _frames().assign(artifact=str(rect / "f0")))
    formats.write_table(lm / "detections.parquet", _detections())
    f = evaluate_landmark.fn(out, None, ingest=_Art(ing), landmark=_Art(lm), rectify=_Art(rect))
    assert f["recall"] == 0.75 and f["median_position_error_m"] == pytest.approx(0.02)
    assert f["tag_truth"].startswith("world = tag frame")
    assert len(formats.read_table(out / "errors.parquet")) == 3
    json.dumps(f)  # figures are plain JSON
