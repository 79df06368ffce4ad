"""The imaging nodes end to end: survey of synthetic DNGs -> ingest -> develop -> rectify -> landmark.

Per-frame caching, bad frames, the Prefect wiring, and (when it exists) the simulator."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from flows.config import IngestSection
from flows.nodes.imaging import imaging
from flows.nodes.ingest import ingest
from flows.runs import new_run, read_events
from flows.stage import resolve
from stages.develop import DevelopSection
from stages.landmark import LandmarkSection, rotation_angle_deg
from stages.rectify import RectifySection
from storage import formats
from storage.errors import StageError
from test_imaging_synth import make_dng_survey

CFGS = (DevelopSection(), RectifySection(), LandmarkSection())


def _run(work: Path, survey: Path, on_bad_frame="skip"):
    ctx = new_run(work, "{}", ["ingest", "develop", "rectify", "landmark"], ["test"])
    ing = ingest.run(ctx, IngestSection(), survey=survey)
    return ctx, ing, imaging(ctx, *CFGS, ingest=ing, on_bad_frame=on_bad_frame)


def _counts(ctx, stage):
    ev = [e for e in read_events(ctx.run_dir) if e["stage"] == stage and e.get("item") is not None]
    return {k: sum(e["event"] == k for e in ev) for k in ("done", "cached")}


@pytest.fixture(scope="module")
def survey(tmp_path_factory):
    root = tmp_path_factory.mktemp("survey")
    truth = make_dng_survey(root, "opencv", frames=3, seed=5)
    return root, truth


def test_survey_end_to_end_and_per_frame_caching(survey, tmp_path):
    root, truth = survey
    work = tmp_path / "work"
    ctx1, _, arts = _run(work, root)
    assert _counts(ctx1, "develop") == {"done": 3, "cached": 0}
    assert arts["develop"].figures["frames_ok"] == 3 and arts["develop"].figures["frames_failed"] == 0
    assert arts["rectify"].figures["crop_width"] == 320 and arts["rectify"].figures["crop_height"] == 180
    det = formats.read_table(arts["landmark"].path("detections.parquet"))
    assert list(det.columns) == ["stamp_s", "name", "t_cam_tag", "q_cam_tag_wxyz", "reproj_error_px",
                                 "tag_size_px", "range_m", "cov_6x6"]
    assert len(det) == 3
    for row in det.itertuples():
        t_true = truth[row.name]["t"]
        assert np.linalg.norm(np.asarray(row.t_cam_tag) - t_true) < 0.02
        assert len(row.cov_6x6) == 36 and len(row.q_cam_tag_wxyz) == 4
    intr = json.loads(Path(formats.read_table(arts["rectify"].path("frames.parquet"))["artifact"][0],
                           "intrinsics.json").read_text())
    assert set(intr) == {"full", "crop"} and intr["crop"]["width"] == 320

    # same survey again: everything cached
    ctx2, _, _ = _run(work, root)
    for s in ("develop", "rectify", "landmark"):
        assert _counts(ctx2, s) == {"done": 0, "cached": 3}, s

    # two frames added: only those two are computed, per stage
    more = make_dng_survey(root, "opencv", frames=2, seed=5, start=3)
    truth.update(more)
    ctx3, _, arts3 = _run(work, root)
    for s in ("develop", "rectify", "landmark"):
        assert _counts(ctx3, s) == {"done": 2, "cached": 3}, s
    assert arts3["landmark"].figures["detections"] == 5
    for p in (root / "images").iterdir():   # leave the module fixture as it was
        if p.name in more:
            p.unlink()
            truth.pop(p.name)


def test_bad_frames_are_reported_and_the_rest_processed(survey, tmp_path):
    root, truth = survey
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(root, bad)
    good = sorted((bad / "images").iterdir())
    data = good[0].read_bytes()
    (bad / "images" / "5000000000.dng").write_bytes(data[: len(data) // 3])   # truncated
    (bad / "images" / "6000000000.dng").write_bytes(b"")                      # zero bytes
    ctx, _, arts = _run(tmp_path / "work", bad)
    f = arts["develop"].figures
    assert f["frames_ok"] == 3 and f["frames_failed"] == 2
    reasons = {x["name"]: x["reason"] for x in f["failed"]}
    assert set(reasons) == {"5000000000.dng", "6000000000.dng"}
    assert "LibRaw cannot decode" in reasons["5000000000.dng"]
    assert "empty file" in reasons["6000000000.dng"]
    assert arts["rectify"].figures["frames"] == 3 and arts["rectify"].figures["frames_failed"] == 2
    lf = arts["landmark"].figures
    assert lf["detections"] == 3 and lf["frames_failed"] == 2 and len(lf["failed"]) == 2
    table = formats.read_table(arts["develop"].path("frames.parquet"))
    assert table["ok"].sum() == 3 and set(table.loc[~table["ok"], "name"]) == set(reasons)
    with pytest.raises(StageError, match="5000000000.dng.*6000000000.dng|6000000000.dng.*5000000000.dng"):
        _run(tmp_path / "work", bad, on_bad_frame="fail")


def test_non_dng_raw_survey_end_to_end(tmp_path):
    """A survey of real non-DNG camera RAW frames (the Kodak DC50 .KDC of ../shared/data/raw,
    under an upper- and a lower-case extension) runs ingest -> develop -> rectify -> landmark.
    (It replaced a scan of site-packages for a RAW file that no installed package ships, so it
    always skipped.)"""
    import shutil

    import yaml

    from conftest import ROOT
    from survey_factory import make_survey

    kdc = ROOT.parent / "shared" / "data" / "raw" / "RAW_KODAK_DC50.KDC"
    if not kdc.is_file():
        pytest.skip(f"{kdc} absent (a checkout without ../shared)")
    root = make_survey(tmp_path / "kdc", frames=0)
    meta = yaml.safe_load((root / "survey.yaml").read_text())
    meta["camera"].update(width=768, height=512, fx=600.0, fy=600.0, cx=384.0, cy=256.0)
    (root / "survey.yaml").write_text(yaml.safe_dump(meta, sort_keys=False))
    shutil.copy(kdc, root / "images" / "1000000000.KDC")
    shutil.copy(kdc, root / "images" / "2000000000.kdc")
    _, ing, arts = _run(tmp_path / "work", root, on_bad_frame="fail")
    assert ing.figures["frames"] == 2
    dev = arts["develop"].figures
    assert dev["frames_ok"] == 2 and dev["frames_failed"] == 0, dev
    assert arts["rectify"].figures["frames"] == 2 and arts["rectify"].figures["frames_failed"] == 0
    assert arts["landmark"].figures["detections"] == 0 and arts["landmark"].figures["frames_failed"] == 0
    table = formats.read_table(arts["develop"].path("frames.parquet"))
    assert table["ok"].all() and sorted(table["name"]) == ["1000000000.KDC", "2000000000.kdc"]


def test_prefect_wiring(survey, tmp_path):
    """imaging() inside a Prefect flow (threads): same artifacts as the synchronous path."""
    from prefect import flow
    from prefect.task_runners import ThreadPoolTaskRunner

    from flows.nodes.imaging import imaging

    root, _ = survey
    work = tmp_path / "work"
    ctx = new_run(work, "{}", ["ingest", "develop", "rectify", "landmark"], ["test"])

    @flow(task_runner=ThreadPoolTaskRunner(max_workers=2))
    def f():
        ing = ingest.task(ctx, IngestSection(), survey=root)
        return {k: resolve(v) for k, v in imaging(ctx, *CFGS, ingest=ing).items()}  # futures in a flow

    arts = f()
    _, _, sync = _run(work, root)
    for s in ("develop", "rectify", "landmark"):
        assert arts[s].key == sync[s].key
    assert arts["landmark"].figures["detections"] == 3


def test_prefect_resume_looks_cached_frames_up_without_tasks(survey, tmp_path, monkeypatch):
    """A resumed run finds finished frames in the store without creating Prefect tasks
    (~9 ms each); only a missing artifact, and what depends on it, becomes a task."""
    import shutil

    from prefect import flow
    from prefect.task_runners import ThreadPoolTaskRunner

    from flows.nodes.imaging import imaging, rectify_frame

    root, _ = survey
    work = tmp_path / "work"

    def run_once():
        ctx = new_run(work, "{}", ["ingest", "develop", "rectify", "landmark"], ["test"])

        @flow(task_runner=ThreadPoolTaskRunner(max_workers=2))
        def f():
            ing = ingest.task(ctx, IngestSection(), survey=root)
            return {k: resolve(v) for k, v in imaging(ctx, *CFGS, ingest=ing).items()}  # futures in a flow

        return ctx, f()

    _, first = run_once()
    mapped: list[tuple[str, int]] = []
    task_cls = type(rectify_frame.task)
    original = task_cls.map

    def spy(self, *args, **kwargs):
        mapped.append((self.name, len(kwargs["item"])))
        return original(self, *args, **kwargs)

    monkeypatch.setattr(task_cls, "map", spy)
    ctx2, second = run_once()
    assert mapped == []  # every frame of every stage came from the store
    for s in ("develop", "rectify", "landmark"):
        assert _counts(ctx2, s) == {"done": 0, "cached": 3}, s
        assert second[s].key == first[s].key
    # one rectified frame lost: one rectify task, and the landmark of that frame follows it
    rect_dirs = sorted(p for p in (work / "artifacts" / "rectify").iterdir()
                       if (p / "manifest.json").is_file()
                       and json.loads((p / "manifest.json").read_text()).get("item"))
    shutil.rmtree(rect_dirs[0])
    ctx3, third = run_once()
    assert mapped == [("rectify", 1), ("landmark", 1)]
    assert _counts(ctx3, "rectify") == {"done": 1, "cached": 2}
    assert _counts(ctx3, "landmark") == {"done": 0, "cached": 3}  # same input bytes: same key
    assert third["landmark"].key == first["landmark"].key


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    import stages.simulate as sim  # part of the package: a broken simulator fails, never skips

    root = tmp_path_factory.mktemp("sim") / "survey"
    cfg = sim.load_preset("demo", {"trajectory.radius_m": 1.5, "trajectory.lines": 1, "camera.rate_hz": 0.4,
                                   "reference.points": 300})
    sim.simulate(cfg, root, seed=0)
    return root


def _sim_truth(root: Path):
    import pandas as pd
    from scipy.spatial.transform import Rotation

    tr = pd.read_csv(root / "truth" / "trajectory.csv")
    fr = pd.read_csv(root / "truth" / "frames.csv")
    out = {}
    for i, row in enumerate(fr.itertuples(index=False)):
        T = tr.iloc[i]
        assert abs(T.stamp_s - row.stamp_s) < 1e-6
        R_wc = Rotation.from_quat([T.qx, T.qy, T.qz, T.qw]).as_matrix()
        out[f"{row.stamp_ns}.dng"] = (R_wc.T, -R_wc.T @ np.array([T.x, T.y, T.z]), bool(row.tag_visible))
    return out


def _sim_psnr(root: Path, arts, ing, cam_xyz=None):
    import cv2

    from stages import develop as dev
    from stages import rectify as rect
    from test_imaging_synth import gain_aligned, psnr

    cam = formats.read_json(ing.path("survey.json"))["camera"]
    r = rect.make_rectifier(cam, RectifySection())
    mask = cv2.erode(rect.valid_mask(r).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    out = []
    for p in sorted((root / "images").iterdir()):
        ref = formats.read_png(root / "truth" / "clean" / f"{p.stem}.png")
        c = dev.decode_raw(p.read_bytes(), p.name)
        if cam_xyz is not None:
            import dataclasses

            c = dataclasses.replace(c, cam_xyz=cam_xyz)
        full = rect.rectify(dev.develop_camera_rgb(c, DevelopSection()).srgb8, r).full
        out.append(psnr(gain_aligned(full, ref, mask), ref, mask))
    return np.array(out)


def test_simulated_survey(simulated, tmp_path):
    """Simulator survey: develop + rectify vs truth/clean (PSNR after a per-channel gain fit,
    gray world), and tag poses vs the true trajectory (frames where the whole tag is in view
    and >= 40 px across)."""
    from scipy.spatial.transform import Rotation

    from stages.landmark import object_points, project

    root = simulated
    ctx, ing, arts = _run(tmp_path / "work", root)
    assert arts["develop"].figures["frames_failed"] == 0
    truth = _sim_truth(root)
    cam = formats.read_json(ing.path("survey.json"))["camera"]
    K = np.array([[cam["fx"], 0, cam["cx"]], [0, cam["fy"], cam["cy"]], [0, 0, 1.0]])
    det = formats.read_table(arts["landmark"].path("detections.parquet")).set_index("name")
    eligible, pos, rot = [], [], []
    for name, (R, t, visible) in truth.items():
        c = project(R, t, K, object_points(0.30))
        size = np.mean(np.linalg.norm(c - np.roll(c, -1, 0), axis=1))
        if visible and size >= 40:
            eligible.append(name)
        if name in det.index:
            q = det.loc[name, "q_cam_tag_wxyz"]
            Re = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()
            pos.append(np.linalg.norm(np.asarray(det.loc[name, "t_cam_tag"]) - t))
            rot.append(rotation_angle_deg(Re, R))
    recall = np.mean([n in det.index for n in eligible]) if eligible else float("nan")
    ps = _sim_psnr(root, arts, ing)
    print(f"simulator: {len(truth)} frames, {len(eligible)} with the tag in view >= 40 px, recall {recall:.2f}, "
          f"median pose error {100 * np.median(pos):.2f} cm / {np.median(rot):.2f} deg; PSNR min {ps.min():.2f} dB")
    assert len(eligible) >= 3
    # The simulator ray-casts one sample per pixel (no anti-aliasing): its own tag corners sit up
    # to ~0.5 px off the truth projection, so some views are genuinely ambiguous for IPPE and
    # the 95 % recall / 2 cm / 1 deg bounds are checked on exact renders (test_imaging_landmark).
    assert ps.min() >= 30.0
    assert recall >= 0.6
    assert np.median(pos) < 0.03 and np.median(rot) < 5.0
