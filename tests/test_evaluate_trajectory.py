"""evaluate_trajectory follows the survey contract (docs/ARCHITECTURE.md "Survey folder"): reference
stamps are on the camera clock and clock_offsets_s.camera applies to them as to the frames; an
``image`` column is matched first; truth/trajectory.csv is on the common clock and may be the
only file of truth/. A survey made by another tool (camera offset +0.12 s, reference keyed on
the images' own stamps, as a Metashape export is) must run unchanged."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from nav_synth import SynthConfig, make_nav_data, survey_json
from stages.attitude import AttitudeSection
from stages.ekf import EkfSection
from stages.evaluate_trajectory import EvaluateTrajectorySection, associate_frames
from stages.graph import GraphSection
from storage import formats
from storage.errors import StageError, StoreError
from storage.store import ArtifactStore
from storage.survey import IngestedSurvey
from test_navigation_nodes import publish

CAMERA_OFFSET_S = 0.12   # [s] camera clock + 0.12 s = common clock


def _write_traj(path: Path, df: pd.DataFrame, metashape_header: bool = False) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if metashape_header:  # "stamp_s, x, y, …" with spaces, as some exporters write it
        path.write_text(", ".join(df.columns) + "\n" + df.to_csv(index=False, header=False))
    else:
        df.to_csv(path, index=False)


@pytest.fixture(scope="module")
def offset_run(tmp_path_factory):
    """Navigation on a survey whose camera clock is 0.12 s behind the common clock: frames are
    named after (and stamped with) the camera clock, the sensors are on the common clock."""
    from flows.nodes import navigation as nav
    from flows.runs import new_run

    tmp = tmp_path_factory.mktemp("evaltraj")
    d = make_nav_data(SynthConfig(petals=3, seed=4))
    frames = d.frames.copy()
    frames["stamp_raw_s"] = frames["stamp_s"] - CAMERA_OFFSET_S          # the image names' stamps
    frames["name"] = [f"{int(round(s * 1e9))}.dng" for s in frames["stamp_raw_s"]]
    truth = d.truth_table()                                             # common clock
    work = tmp / "work"
    ctx = new_run(work, "{}", ["attitude", "ekf", "graph", "evaluate_trajectory"], ["test"])

    def ingest(name: str, reference: pd.DataFrame | None, with_truth: bool, offset_s: float = CAMERA_OFFSET_S,
               metashape_header: bool = False):
        root = tmp / name
        root.mkdir()
        sj = survey_json()
        sj.update(root=str(root), clock_offsets_s={"camera": offset_s, "imu": 0.0, "dvl": 0.0, "pressure": 0.0})
        if reference is not None:
            _write_traj(root / "reference" / "trajectory.csv", reference, metashape_header)
            sj["reference_trajectory"] = str(root / "reference" / "trajectory.csv")
        if with_truth:  # the only file of truth/
            _write_traj(root / "truth" / "trajectory.csv", truth)
        store = ArtifactStore(work)
        files = {"sensors/imu.parquet": d.imu, "sensors/dvl.parquet": d.dvl, "sensors/pressure.parquet": d.pressure,
                 "frames.parquet": frames}
        with store.staging("ingest", name) as t:
            (t / "sensors").mkdir()
            for rel, df in files.items():
                formats.write_table(t / rel, df)
            formats.write_json(t / "survey.json", sj)
            return store.publish(t, stage="ingest", key=f"test-{name}", inputs={}, config={}, code_version="test",
                                 figures={}, wall_s=0.0)

    reference = truth.assign(stamp_s=frames["stamp_raw_s"].to_numpy())   # keyed on the images' own stamps
    ing = ingest("offset", reference, with_truth=True, metashape_header=True)
    landmark = publish(work, "landmark", {"detections.parquet": d.detections})
    m = {"attitude": nav.attitude.run(ctx, AttitudeSection(), ingest=ing)}   # the stages, not the wiring
    m["ekf"] = nav.ekf.run(ctx, EkfSection(), ingest=ing, attitude=m["attitude"])
    m["graph"] = nav.graph.run(ctx, GraphSection(), ingest=ing, ekf=m["ekf"], landmark=landmark, attitude=m["attitude"])
    m["evaluate_trajectory"] = nav.evaluate_trajectory.run(ctx, EvaluateTrajectorySection(plot=False), ingest=ing,
                                                           ekf=m["ekf"], graph=m["graph"])

    def evaluate(ingest_m):
        return nav.evaluate_trajectory.run(ctx, EvaluateTrajectorySection(plot=False), ingest=ingest_m,
                                       ekf=m["ekf"], graph=m["graph"]).figures

    return {"d": d, "frames": frames, "truth": truth, "reference": reference, "m": m, "ingest": ingest,
            "evaluate": evaluate}


def test_reference_on_the_camera_clock_with_a_nonzero_offset(offset_run):
    """Fails on the old evaluation: it compared the reference's camera-clock stamps with the
    estimates' common-clock stamps (0.12 s apart, tolerance 0.02 s): 'cannot associate'."""
    fig = offset_run["m"]["evaluate_trajectory"].figures
    n = len(offset_run["frames"])
    assert fig["reference.matched"] == n and fig["truth.matched"] == n
    # the reference holds the true poses: the same ATE as against truth/ (common clock)
    assert fig["graph.ate_m"] == pytest.approx(fig["graph.ate_truth_m"], abs=1e-6)
    assert fig["ekf.ate_m"] == pytest.approx(fig["ekf.ate_truth_m"], abs=1e-6)
    assert fig["graph.ate_m"] < fig["ekf.ate_m"] and fig["graph.ate_m"] < 0.1
    rows = formats.read_table(offset_run["m"]["evaluate_trajectory"].path("ate.parquet"))
    assert sorted(zip(rows["method"], rows["against"])) == [("ekf", "reference"), ("ekf", "truth"),
                                                            ("graph", "reference"), ("graph", "truth"),
                                                            ("graph", "truth_tag_frame")]
    assert (rows["matched"] == n).all()


def test_a_wrong_camera_offset_is_reported_with_the_fix(offset_run):
    """The same survey with clock_offsets_s.camera left at 0: the reference (camera clock) then
    matches no frame; the error names the file, the offset and what to change."""
    ing = offset_run["ingest"]("no_offset", offset_run["reference"].assign(
        stamp_s=offset_run["reference"]["stamp_s"] + CAMERA_OFFSET_S), with_truth=False, offset_s=0.0)
    # ^ reference stamps on the common clock while the survey says the camera clock is common
    fig = offset_run["evaluate"](ing)  # consistent: camera offset 0, reference and frames agree
    assert fig["reference.matched"] == len(offset_run["frames"])
    bad = offset_run["ingest"]("bad_offset", offset_run["reference"], with_truth=False, offset_s=0.5)
    with pytest.raises(StageError, match=r"reference/trajectory\.csv.*clock_offsets_s\.camera"):
        offset_run["evaluate"](bad)


def test_image_column_is_matched_before_stamps(offset_run):
    """An ``image`` column names the frame: stamps that match nothing (a Metashape export on
    another clock) still associate, and a row with an empty image falls back to its stamp."""
    ref = offset_run["reference"].copy()
    ref.insert(1, "image", offset_run["frames"]["name"].to_numpy())
    ref["stamp_s"] = ref["stamp_s"] + 1000.0                       # no stamp matches
    ref.loc[::2, "image"] = ref.loc[::2, "image"].str.replace(".dng", ".png")   # by stem
    fig = offset_run["evaluate"](offset_run["ingest"]("image", ref, with_truth=True))
    base = offset_run["m"]["evaluate_trajectory"].figures
    assert fig["reference.matched"] == len(ref)
    assert fig["graph.ate_m"] == pytest.approx(base["graph.ate_m"], abs=1e-9)
    # rows without an image: matched by stamp (here on the camera clock, as the contract says)
    ref2 = offset_run["reference"].copy()
    ref2.insert(1, "image", "")
    ref2.loc[:10, "image"] = offset_run["frames"]["name"].to_numpy()[:11]
    fig2 = offset_run["evaluate"](offset_run["ingest"]("image_partial", ref2, with_truth=False))
    assert fig2["reference.matched"] == len(ref2)
    assert fig2["graph.ate_m"] == pytest.approx(base["graph.ate_m"], abs=1e-9)


def test_truth_trajectory_alone(offset_run):
    """A survey whose truth/ holds only trajectory.csv, and no reference/: every trajectory
    figure is computed against truth, under the main names."""
    fig = offset_run["evaluate"](offset_run["ingest"]("truth_only", None, with_truth=True))
    base = offset_run["m"]["evaluate_trajectory"].figures
    for k in ("graph.ate_m", "ekf.ate_m", "truth.path_length_m", "graph.path_length_error_pct", "truth.matched"):
        assert k in fig, k
    assert "reference.matched" not in fig
    assert fig["graph.ate_m"] == pytest.approx(base["graph.ate_truth_m"], abs=1e-9)
    assert fig["truth.matched"] == len(offset_run["frames"])


def test_associate_frames_unit():
    names = np.array(["100.dng", "200.dng", "300.dng"])
    st = np.array([1.0, 2.0, 3.0])
    # image first (even against a nearer stamp), stem match, stamp fallback, unmatched rows
    a = associate_frames(names, st, np.array([3.0, 2.004, 9.0, 1.0]), np.array(["100.png", "", "", "nope.dng"]), 0.01)
    assert dict(zip(a.ref_index.tolist(), a.frame_index.tolist())) == {0: 0, 1: 1}
    assert (a.by_image, a.by_stamp) == (1, 1) and a.unmatched == 2   # row 3 ("nope", t=1.0) loses frame 0 to row 0
    # a frame gets one row: the nearest stamp wins
    b = associate_frames(names, st, np.array([1.004, 1.001, 2.0]), None, 0.01)
    assert b.ref_index.tolist() == [1, 2] and b.frame_index.tolist() == [0, 1] and b.unmatched == 1


def test_read_trajectory_csv(tmp_path):
    p = tmp_path / "t.csv"
    p.write_text("stamp_s, image, x, y, z, qw, qx, qy, qz\n1.5, 15.dng, 1, 2, 3, 1, 0, 0, 0\n2.5, , 1, 2, 3, 1, 0, 0, 0\n")
    df = formats.read_trajectory_csv(p)
    assert df["stamp_s"].tolist() == [1.5, 2.5] and df["image"].tolist() == ["15.dng", ""]
    assert df[["x", "y", "z", "qw"]].dtypes.eq(np.float64).all()
    p.write_text("stamp_s,x,y,z,qw,qx,qy\n1,0,0,0,1,0,0\n")
    with pytest.raises(StoreError, match=r"t\.csv: missing column\(s\) \['qz'\]"):
        formats.read_trajectory_csv(p)
    p.write_text("stamp_s,x,y,z,qw,qx,qy,qz\n1,0,0,0,1,0,0,0\n2,0,zero,0,1,0,0,0\n")
    with pytest.raises(StoreError, match=r"line\(s\) 3"):
        formats.read_trajectory_csv(p)


def test_monodepth_reference_pose_by_image_then_camera_clock(tmp_path):
    """The monodepth stage reads the same reference: image column first, then the frame's own
    (camera-clock) stamp; never the common-clock stamp."""
    from stages.geometry import T_from_xyz_quat
    from stages.monodepth.reference import load_trajectory, pose_for_frame

    p = tmp_path / "trajectory.csv"
    p.write_text("stamp_s,image,x,y,z,qw,qx,qy,qz\n10.0,a.dng,1,0,0,1,0,0,0\n10.5,,2,0,0,1,0,0,0\n11.0,,3,0,0,1,0,0,0\n")
    traj = load_trajectory(p)
    T, src = pose_for_frame(None, traj, "a.dng", 99.0, 0.1)
    assert src == "trajectory" and np.allclose(np.linalg.inv(T), T_from_xyz_quat(np.array([1.0, 0, 0]), np.array([1.0, 0, 0, 0])))
    T, _ = pose_for_frame(None, traj, "b.dng", 10.52, 0.1)
    assert np.allclose(np.linalg.inv(T)[:3, 3], [2, 0, 0])
    assert pose_for_frame(None, traj, "c.dng", 10.75, 0.1) == (None, "none")


def _yaw_T(deg: float, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    a = np.radians(deg)
    T = np.eye(4)
    T[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    T[:3, 3] = t
    return T


def test_the_tag_frame_error_sees_the_turn_that_the_se3_alignment_hides():
    """A trajectory turned by 2 deg about the tag is a perfect fit after SE(3) Umeyama, but sits
    2·r·sin(1 deg) from the truth at distance r from the tag. The truth is given in a world frame
    whose tag sits turned by 30 deg and shifted (truth/tag_pose.json); the estimate in the tag's."""
    from flows.nodes.navigation import tag_frame_error
    from stages.evaluate_trajectory import Traj, ate, in_frame
    from stages.geometry import T_from_xyz_quat, invert_T, matrix_to_quat_wxyz

    rng = np.random.default_rng(0)
    n = 60
    xyz_tag = np.c_[rng.uniform(-8, 8, (n, 2)), rng.uniform(-3, -1, n)]     # cameras in the tag frame
    q = matrix_to_quat_wxyz(np.repeat(_yaw_T(10.0)[None, :3, :3], n, 0))
    stamps = np.arange(n) * 0.5
    truth_tag = Traj(stamps, xyz_tag, q)
    T_world_tag = _yaw_T(30.0, (4.0, -2.0, 0.5))
    truth_world = in_frame(truth_tag, T_world_tag)
    est = in_frame(truth_tag, _yaw_T(2.0))                                  # turned about the tag
    assert ate(est, truth_world, "se3").ate_rmse_m < 1e-9                   # the alignment hides the turn
    r = np.linalg.norm(xyz_tag[:, :2], axis=1)
    want = np.sqrt(np.mean((2 * r * np.sin(np.radians(1.0))) ** 2))
    got = tag_frame_error(est, truth_world, invert_T(T_world_tag), 0.02)
    assert got.ate_rmse_m == pytest.approx(want, rel=1e-9) and got.matched == n and got.scale == 1.0
    # in_frame composes the poses: round trip, and the orientations follow
    back = in_frame(truth_world, invert_T(T_world_tag))
    np.testing.assert_allclose(T_from_xyz_quat(back.xyz, back.q_wxyz), T_from_xyz_quat(xyz_tag, q), atol=1e-12)


def test_the_tag_frame_error_in_the_flow(offset_run, tmp_path):
    """graph.ate_tag_frame_truth_m: world = tag frame without truth/tag_pose.json; with one, the
    truth is moved into the tag's frame; it is never below the SE(3)-aligned ATE (the identity is
    one of the alignments Umeyama minimises over); a broken tag_pose.json names the file and the fix."""
    import json

    from stages.evaluate_trajectory import Traj, in_frame

    fig = offset_run["m"]["evaluate_trajectory"].figures
    assert fig["graph.ate_tag_frame_truth_m"] >= fig["graph.ate_truth_m"] - 1e-9
    assert fig["tag_frame.source"].startswith("world = tag frame")
    assert "ekf.ate_tag_frame_truth_m" not in fig       # the EKF's frame is the odometry's
    # the same truth in another world frame, with its tag pose: the same figure
    T_world_tag = _yaw_T(-40.0, (1.5, 3.0, -0.2))
    t = offset_run["truth"]
    moved = in_frame(Traj(t["stamp_s"].to_numpy(), t[["x", "y", "z"]].to_numpy(), t[["qw", "qx", "qy", "qz"]].to_numpy()),
                     T_world_tag)
    truth2 = t.copy()
    truth2[["x", "y", "z"]], truth2[["qw", "qx", "qy", "qz"]] = moved.xyz, moved.q_wxyz
    ing = offset_run["ingest"]("tag_pose", None, with_truth=False)
    root = Path(formats.read_json(ing.path("survey.json"))["root"])
    _write_traj(root / "truth" / "trajectory.csv", truth2)
    (root / "truth" / "tag_pose.json").write_text(json.dumps({"T_world_tag": T_world_tag.tolist(),
                                                              "corners_world_m": np.zeros((4, 3)).tolist()}))
    fig2 = offset_run["evaluate"](ing)
    assert fig2["tag_frame.source"] == "truth/tag_pose.json"
    assert fig2["graph.ate_tag_frame_truth_m"] == pytest.approx(fig["graph.ate_tag_frame_truth_m"], abs=1e-6)
    assert fig2["graph.ate_m"] == pytest.approx(fig["graph.ate_truth_m"], abs=1e-6)   # aligned: any world frame
    bad = offset_run["ingest"]("tag_pose_bad", None, with_truth=True)   # (the real ingest digests truth/)
    broken = Path(formats.read_json(bad.path("survey.json"))["root"]) / "truth" / "tag_pose.json"
    broken.write_text(json.dumps({"T_world_tag": [[1, 0], [0, 1]], "corners_world_m": []}))
    with pytest.raises(StageError, match=r"tag_pose\.json.*T_world_tag"):
        offset_run["evaluate"](bad)


def test_the_loop_reports_the_tag_frame_error(tmp_path):
    """flows.nodes.splat_io.trajectory_ate (the splat stage's ATE rows): against truth, each
    estimate also gets its unaligned error in the tag frame (against ``truth_tag_frame``); a
    trajectory turned 3 deg about the tag has an SE(3) ATE of ~0 and a tag-frame error of
    2·r·sin(1.5 deg) RMS. No reference/: no reference rows."""
    from flows.nodes.splat_io import trajectory_ate
    from stages.evaluate_trajectory import Traj, in_frame
    from stages.geometry import T_from_xyz_quat

    rng = np.random.default_rng(1)
    n = 40
    xyz = np.c_[rng.uniform(-6, 6, (n, 2)), np.full(n, -2.0)]
    q = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    stamps = 100.0 + np.arange(n) * 0.5
    names = np.array([f"{int(s * 1e9)}.dng" for s in stamps])
    _write_traj(tmp_path / "truth" / "trajectory.csv",
                pd.DataFrame({"stamp_s": stamps, "x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2],
                              "qw": 1.0, "qx": 0.0, "qy": 0.0, "qz": 0.0, "image": names}))
    turned = in_frame(Traj(stamps, xyz, q), _yaw_T(3.0))
    T = T_from_xyz_quat(turned.xyz, turned.q_wxyz)
    survey = IngestedSurvey.from_json({**survey_json(), "root": str(tmp_path)})
    rows = pd.DataFrame(trajectory_ate(survey, names, stamps, {"splat": T, "splat_map": T_from_xyz_quat(xyz, q)}, 0.02))
    got = rows.set_index(["method", "against"])["ate_m"]
    assert sorted(got.index) == [("splat", "truth"), ("splat", "truth_tag_frame"),
                                 ("splat_map", "truth"), ("splat_map", "truth_tag_frame")]
    r = np.linalg.norm(xyz[:, :2], axis=1)
    assert got["splat", "truth"] < 1e-9
    assert got["splat", "truth_tag_frame"] == pytest.approx(np.sqrt(np.mean((2 * r * np.sin(np.radians(1.5))) ** 2)))
    assert got["splat_map", "truth_tag_frame"] < 1e-9
