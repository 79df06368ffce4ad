"""baseline.colmap: COLMAP SfM on rectified crops, Sim(3)-aligned to the reference.

Fast: a handful of crops of a textured plane seen by a pinhole camera at known poses (ground
truth by construction), run through the stage function with fake ingest / rectify artifacts.
Slow: the demo survey (149 frames at 320x180) through ingest, imaging and the stage.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from flows.config import STAGE_GROUPS, load_config, planned_stages
from flows.nodes.baseline import baseline_colmap, evaluation_trajectories
from stages.baseline_colmap import BaselineSection, resolve_matching, retrieval_pairs, sequential_pairs
from stages.geometry import matrix_to_quat_wxyz
from storage import formats
from storage.store import Manifest
from storage.survey import IngestedSurvey, SurveyMeta
from survey_factory import SURVEY_YAML

W, H = 320, 180
K = np.array([[160.0, 0, 160.0], [0, 160.0, 90.0], [0, 0, 1]])


def _texture(seed: int = 0, n: int = 1024) -> np.ndarray:
    """[n, n, 3] uint8 multi-scale random texture (blobs at several scales: SIFT finds corners)."""
    import cv2

    rng = np.random.default_rng(seed)
    img = np.zeros((n, n, 3), np.float32)
    for s in (4, 16, 64):
        small = rng.random((n // s, n // s, 3)).astype(np.float32)
        img += cv2.resize(small, (n, n), interpolation=cv2.INTER_CUBIC) / 3
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


def _pose(x: float, y: float, yaw: float, alt: float = 2.0) -> np.ndarray:
    """T_world_cam of a downward camera (OpenCV axes: z down to the plane z = 0) at (x, y, alt)."""
    c, s = np.cos(yaw), np.sin(yaw)
    Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    R_down = np.array([[1, 0, 0], [0, -1, 0], [0, 0, -1]])   # cam z = -world z
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = Rz @ R_down, (x, y, alt)
    return T


def _render(tex: np.ndarray, T_world_cam: np.ndarray, texel_m: float = 0.008) -> np.ndarray:
    """The plane z = 0 textured with ``tex`` (centred on the origin) seen at ``T_world_cam``."""
    import cv2

    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1) @ T_world_cam[:3, :3].T
    o = T_world_cam[:3, 3]
    t = -o[2] / rays[..., 2]
    p = o + rays * t[..., None]
    n = tex.shape[0]
    mx, my = (p[..., 0] / texel_m + n / 2).astype(np.float32), (p[..., 1] / texel_m + n / 2).astype(np.float32)
    return cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def fake_survey(root: Path, n: int = 8) -> tuple[Manifest, Manifest, np.ndarray]:
    """Fake ingest and rectify artifacts of ``n`` frames along a gentle arc; the reference is truth."""
    tex = _texture()
    Ts = np.stack([_pose(-1.2 + 0.3 * i, 0.25 * np.sin(i / 2), 0.05 * i) for i in range(n)])
    names = [f"{1000 + i}.png" for i in range(n)]
    stamps = 10.0 + np.arange(n) / 3.0
    rect_dir = root / "rectify"
    rows = []
    for i, (name, T) in enumerate(zip(names, Ts)):
        d = rect_dir / f"frame{i}"
        d.mkdir(parents=True)
        formats.write_png(d / "crop.png", _render(tex, T))
        formats.write_json(d / "intrinsics.json", {"crop": {"K": K.tolist(), "width": W, "height": H},
                                                    "full": {"K": K.tolist(), "width": W, "height": H}})
        rows.append({"stamp_s": stamps[i], "name": name, "ok": True, "reason": "", "artifact": str(d)})
    formats.write_table(rect_dir / "frames.parquet", pd.DataFrame(rows))
    q = matrix_to_quat_wxyz(Ts[:, :3, :3])
    ref = pd.DataFrame({"stamp_s": stamps, "x": Ts[:, 0, 3], "y": Ts[:, 1, 3], "z": Ts[:, 2, 3],
                        "qw": q[:, 0], "qx": q[:, 1], "qy": q[:, 2], "qz": q[:, 3], "image": names})
    (root / "survey" / "reference").mkdir(parents=True)
    ref.to_csv(root / "survey" / "reference" / "trajectory.csv", index=False)
    ing_dir = root / "ingest"
    ing_dir.mkdir()
    meta = SurveyMeta.model_validate({**SURVEY_YAML, "clock_offsets_s": {}})
    formats.write_json(ing_dir / "survey.json", IngestedSurvey(meta, root / "survey",
                                                               root / "survey" / "reference" / "trajectory.csv").to_json())

    def man(stage, d):
        return Manifest(stage, "k", str(d), {}, {}, "v", (), {}, 0.0, 0.0)

    return man("ingest", ing_dir), man("rectify", rect_dir), Ts


def run_stage(out: Path, ingest: Manifest, rectify: Manifest) -> dict:
    """The stage function as the wiring calls it (trajectories read from the ingest artifact)."""
    trajectories, offset = evaluation_trajectories(ingest)
    return baseline_colmap.fn(out, BaselineSection(threads=2), rectify=rectify, trajectories=trajectories,
                              camera_offset_s=offset, max_time_diff_s=0.02)


def test_colmap_on_a_handful_of_frames_recovers_the_trajectory(tmp_path):
    ingest, rectify, Ts = fake_survey(tmp_path / "in", n=8)
    out = tmp_path / "out"
    out.mkdir()
    figs = run_stage(out, ingest, rectify)
    timings = figs.pop("timings")
    assert set(timings) == {"extract_s", "match_s", "map_s", "total_s"} and timings["total_s"] > 0
    assert figs["frames"] == 8 and figs["matching"] == "exhaustive" and figs["pairs"] == 28
    assert figs["frames_registered"] >= 6, figs
    # a metric path of 0.3 m steps, recovered up to scale: Sim(3) alignment gives it back in metres
    assert figs["ate_m"] < 0.02, figs
    true_len = float(np.linalg.norm(np.diff(Ts[:, :3, 3], axis=0), axis=1).sum())
    assert abs(figs["path_length_m"] - true_len) < 0.1 * true_len, (figs, true_len)
    assert "ate_truth_m" not in figs            # this survey has no truth/
    traj = formats.read_table(out / "trajectory.parquet")
    assert len(traj) == figs["frames_registered"] and set(traj["name"]) <= {f"{1000 + i}.png" for i in range(8)}
    ate = formats.read_table(out / "ate.parquet")
    assert list(ate["against"]) == ["reference"] and list(ate["align"]) == ["sim3"]
    assert (out / "sparse" / "images.txt").is_file() and (out / "aligned_reference.parquet").is_file()
    json.dumps(figs)                             # figures are plain JSON


def test_no_reference_makes_ate_na_with_reason(tmp_path):
    ingest, rectify, _ = fake_survey(tmp_path / "in", n=6)
    formats.write_json(ingest.path("survey.json"),
                       IngestedSurvey(SurveyMeta.model_validate(SURVEY_YAML), tmp_path / "nowhere").to_json())
    out = tmp_path / "out"
    out.mkdir()
    figs = run_stage(out, ingest, rectify)
    assert figs["ate_m"].startswith("n/a (") and "reference" in figs["ate_m"]
    assert figs["path_length_m"].startswith("n/a (no metric scale")


def test_pairing():
    p = sequential_pairs(6, 2)
    assert (0, 1) in p and (0, 2) in p and (0, 3) not in p and all(i < j for i, j in p)
    assert resolve_matching(BaselineSection(exhaustive_max_frames=10), 10) == "exhaustive"
    assert resolve_matching(BaselineSection(exhaustive_max_frames=10), 11) == "sequential"
    # retrieval: frame 5 revisits frame 0 (same descriptors), everything else differs
    rng = np.random.default_rng(1)
    d = [rng.integers(0, 255, (60, 128)).astype(np.uint8) for _ in range(6)]
    d[5] = d[0].copy()
    pairs = retrieval_pairs(d, words=32, per_frame=1, min_gap=3, seed=0)
    assert (0, 5) in pairs and all(j - i >= 3 for i, j in pairs)


def test_the_baseline_is_off_by_default_and_planned_when_on():
    assert "baseline.colmap" in [s for g in STAGE_GROUPS for s in g]
    assert "baseline.colmap" not in planned_stages(None, load_config(None))
    assert "baseline.colmap" in planned_stages(None, load_config(None, ["baseline.colmap=true"]))
    from conftest import ROOT

    assert load_config(ROOT / "configs" / "paper-tables.yaml").baseline.colmap is True


def test_only_the_crops_and_the_trajectory_files_key_the_sfm(tmp_path):
    """A change elsewhere in the survey (a sensor file: a new ingest digest) keeps the SfM cached:
    the stage reads no ingest artifact, only the crops and the trajectory files (by their bytes)."""
    import inspect

    assert "ingest" not in inspect.signature(baseline_colmap.fn).parameters
    ingest, rectify, _ = fake_survey(tmp_path / "in", n=3)
    trajectories, offset = evaluation_trajectories(ingest)
    key = lambda: baseline_colmap.key(BaselineSection(), {"rectify": rectify, "trajectories": evaluation_trajectories(ingest)[0],
                                                        "camera_offset_s": offset, "max_time_diff_s": 0.02})  # noqa: E731
    k0 = key()
    formats.write_json(ingest.path("sensors.json"), {"imu": "changed"})
    assert key() == k0
    ref = Path(trajectories["reference"])
    ref.write_text(ref.read_text().replace("10.0", "10.001", 1))
    assert key() != k0


def test_colmap_switch_and_threads_do_not_key_the_stage():
    from stages.baseline_colmap import BaselineSection as B

    k = baseline_colmap.keyed_config
    assert k(B()) == k(B(colmap=True, threads=3)) != k(B(max_num_features=1000))


@pytest.mark.slow
def test_colmap_on_the_demo_survey(tmp_path):
    """The demo (149 frames, 320x180 crops) through ingest + imaging + baseline.colmap."""
    from flows.nodes.baseline import baseline
    from flows.nodes.imaging import imaging
    from flows.nodes.ingest import ingest as ingest_stage
    from flows.runs import new_run
    from stages.simulate import load_preset, simulate

    survey = tmp_path / "survey"
    simulate(load_preset("demo"), survey, seed=0)
    cfg = load_config(None, ["baseline.colmap=true"])
    ctx = new_run(tmp_path / "work", "{}", ["ingest", "develop", "rectify", "landmark", "baseline.colmap"], ["test"])
    ing = ingest_stage.run(ctx, cfg.ingest, survey=survey)
    im = imaging(ctx, cfg.develop, cfg.rectify, cfg.landmark, ing)
    m = baseline(ctx, cfg.baseline, 0.02, ingest=ing, rectify=im["rectify"])["baseline.colmap"]
    f = m.figures
    assert f["frames"] == 149 and f["frames_registered"] >= 120, f
    assert isinstance(f["ate_m"], float) and f["ate_m"] < 0.5 and isinstance(f["ate_truth_m"], float), f
    assert m.timings["total_s"] > 0
