"""reefmap export (issue 16): TUM files evo_ape reads with evaluate_trajectory's ATE, a COLMAP
model pycolmap reads back with the same poses, nerfstudio's OpenGL transforms, the 3DGS PLY,
Parquet tables, and what a run without a splat stage exports.

The workdir is a real run of the navigation stages (attitude, ekf, graph, evaluate_trajectory)
on tests/nav_synth.py's rosette; ingest, rectify and splat artifacts are hand-made with the
store API and journalled as that run's (the pipeline on a simulated survey is too slow here).
"""
from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from nav_synth import SynthConfig, make_nav_data, survey_json
from stages.attitude import AttitudeSection
from stages.ekf import EkfSection
from stages.evaluate_trajectory import EvaluateTrajectorySection
from stages.geometry import T_from_xyz_quat, invert_T, matrix_to_quat_wxyz, se3_exp
from stages.graph import GraphSection
from storage import formats
from artifact_factory import publish_artifact
from storage.store import ArtifactStore

CAMERA_OFFSET_S = 0.12     # survey.yaml clock_offsets_s.camera: reference stamps are camera clock
CROP_K = np.array([[310.0, 0.0, 160.5], [0.0, 311.0, 90.25], [0.0, 0.0, 1.0]])
CROP_W, CROP_H = 320, 180
EVO_APE = Path(sys.executable).with_name("evo_ape")


def _publish(work: Path, ctx, stage: str, files: dict[str, object], item: str | None = None, journal=True):
    return publish_artifact(work, stage, files, f"test-{stage}-{item or 'all'}", {"ok": True} if item else {}, item,
                            ctx=ctx if journal else None)


def _perturb(T: np.ndarray, sigma_t_m: float, sigma_rot_rad: float, rng) -> np.ndarray:
    """T [N, 4, 4] · Exp(ξ), ξ = (φ, ρ) ~ N(0, σ²) (stages.geometry.se3_exp order: rotation first)."""
    xi = rng.normal(0, [sigma_rot_rad] * 3 + [sigma_t_m] * 3, (len(T), 6))
    return np.stack([t @ se3_exp(x) for t, x in zip(T, xi)])


def _rows(T: np.ndarray) -> dict:
    q = matrix_to_quat_wxyz(T[:, :3, :3])
    return {"x": T[:, 0, 3], "y": T[:, 1, 3], "z": T[:, 2, 3], "qw": q[:, 0], "qx": q[:, 1], "qy": q[:, 2],
            "qz": q[:, 3]}


def build_workdir(tmp: Path, with_splat: bool = True) -> dict:
    """A workdir whose latest run has ingest .. evaluate_trajectory, rectify and (optionally) splat."""
    from flows.nodes.navigation import navigation
    from flows.runs import new_run
    from stages.splat.ply import to_ply_fields

    d = make_nav_data(SynthConfig(petals=1.5, seed=3))
    frames = d.frames
    F = len(frames)
    root = tmp / "survey"
    (root / "reference").mkdir(parents=True)
    (root / "truth").mkdir()
    rng = np.random.default_rng(1)
    # reference: camera clock, stamps off by up to 30 ms (> evo's 10 ms), matched by its image column
    ref = d.truth_table()
    ref["stamp_s"] = ref["stamp_s"] - CAMERA_OFFSET_S + rng.uniform(-0.03, 0.03, F)
    ref["image"] = frames["name"].to_numpy()
    ref.to_csv(root / "reference" / "trajectory.csv", index=False)
    # truth: the common clock, its own small error (so that truth != reference)
    Tt = _perturb(d.truth_T_world_cam, 0.002, 0.01, rng)
    pd.DataFrame({"stamp_s": frames["stamp_s"], **_rows(Tt)}).to_csv(root / "truth" / "trajectory.csv", index=False)
    sj = survey_json()
    sj["clock_offsets_s"]["camera"] = CAMERA_OFFSET_S
    sj.update(root=str(root), reference_trajectory=str(root / "reference" / "trajectory.csv"))
    work = tmp / "work"
    ctx = new_run(work, "{}", ["ingest", "rectify", "attitude", "ekf", "graph", "evaluate_trajectory", "splat"],
                  ["test"])
    ingest = _publish(work, ctx, "ingest", {"sensors/imu.parquet": d.imu, "sensors/dvl.parquet": d.dvl,
                                            "sensors/pressure.parquet": d.pressure, "frames.parquet": frames,
                                            "survey.json": sj})
    landmark = _publish(work, ctx, "landmark", {"detections.parquet": d.detections}, journal=False)
    nav = navigation(ctx, AttitudeSection(), EkfSection(), GraphSection(), EvaluateTrajectorySection(),
                     ingest, landmark)
    # rectify: per-frame crops (every 4th frame failed: no crop) + the aggregate table
    arts, oks = [], []
    for i, name in enumerate(frames["name"]):
        ok = i % 4 != 3
        files = {"intrinsics.json": {"crop": {"K": CROP_K.tolist(), "width": CROP_W, "height": CROP_H},
                                     "full": {"K": CROP_K.tolist(), "width": CROP_W, "height": CROP_H}},
                 "crop.png": np.full((CROP_H // 20, CROP_W // 20, 3), i % 255, np.uint8)} if ok else {"x.json": {}}
        arts.append(str(_publish(work, ctx, "rectify", files, item=str(name)).path()))
        oks.append(ok)
    _publish(work, ctx, "rectify", {"frames.parquet": pd.DataFrame({
        "stamp_s": frames["stamp_s"], "name": frames["name"].astype(str), "ok": oks, "reason": "",
        "artifact": arts})})
    out = {"data": d, "work": work, "ctx": ctx, "nav": nav, "survey": root}
    if with_splat:
        graph = formats.read_table(nav["graph"].path("trajectory.parquet"))
        Tg = T_from_xyz_quat(graph[["x", "y", "z"]].to_numpy(), graph[["qw", "qx", "qy", "qz"]].to_numpy())
        Ts = _perturb(Tg, 0.003, 0.005, rng)   # "refined" poses
        N = 40
        ply_fields = to_ply_fields({"means": rng.normal(0, 1.0, (N, 3)), "log_scales": np.full((N, 1), -3.0),
                                    "opacity_logits": np.zeros((N, 1)), "sh_dc": rng.normal(0, 1.0, (N, 3))})
        traj = pd.DataFrame({"stamp_s": graph["stamp_s"], "name": graph["name"], "status": "refined", "ring": 0,
                             "heldout": False, **_rows(Ts)})
        res = pd.DataFrame({"stamp_s": graph["stamp_s"], "name": graph["name"], **_rows(Tg), "sigma_pos_m": 0.01})
        store = ArtifactStore(work)
        with store.staging("splat", "test-splat") as tmpd:
            formats.write_ply(tmpd / "map.ply", ply_fields)
            formats.write_table(tmpd / "trajectory.parquet", res)       # the loop's (re-solved graph)
            formats.write_table(tmpd / "trajectory_map.parquet", traj)  # the map's poses
            store.publish(tmpd, stage="splat", key="test-splat", inputs={}, config={}, code_version="test",
                          figures={"gaussians": N}, wall_s=0.0)
        ctx.log_event(stage="splat", event="done", key="test-splat", wall_s=0.0, figures={"gaussians": N})
        out.update(T_splat=Ts, ply=ply_fields)
    return out


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    from flows.present.export import export_run

    tmp = tmp_path_factory.mktemp("export")
    w = build_workdir(tmp)
    rep = export_run(w["work"], "ply,colmap,nerfstudio,tum,parquet", tmp / "out")
    return {**w, "rep": rep, "out": tmp / "out"}


def _evo_ape(ref: Path, est: Path, tmp: Path) -> float:
    env = {**os.environ, "HOME": str(tmp), "MPLBACKEND": "Agg"}
    r = subprocess.run([str(EVO_APE), "tum", str(ref), str(est), "-a"], capture_output=True, text=True, env=env,
                       timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    m = re.search(r"^\s*rmse\s+([0-9.eE+-]+)", r.stdout, re.M)
    assert m, r.stdout
    return float(m.group(1))


@pytest.mark.skipif(not EVO_APE.is_file(), reason=f"evo's CLI is not installed ({EVO_APE})")
def test_evo_ape_on_tum_files_gives_evaluate_trajectory_ate(exported, tmp_path):
    out, ev = exported["out"], exported["nav"]["evaluate_trajectory"]
    for name in ("reference", "truth", "ekf", "graph", "splat", "splat_map"):
        assert (out / f"{name}.tum").is_file(), name
    ate = formats.read_table(ev.path("ate.parquet")).set_index(["method", "against"])["ate_m"]
    for method, against, figure in (("graph", "reference", "graph.ate_m"), ("ekf", "reference", "ekf.ate_m"),
                                    ("graph", "truth", "graph.ate_truth_m")):
        got = _evo_ape(out / f"{against}.tum", out / f"{method}.tum", tmp_path)
        assert abs(got - ev.figures[figure]) < 1e-3, (method, against, got, ev.figures[figure])
        assert abs(got - ate[(method, against)]) < 2e-6   # evo prints 6 decimals, (method, against, got, ate[(method, against)])


def test_tum_files_share_the_frames_clock(exported):
    from flows.present.export import read_tum

    d, out = exported["data"], exported["out"]
    fst = d.frames["stamp_s"].to_numpy()
    st_ref, xyz_ref, q_ref = read_tum(out / "reference.tum")
    st_g, _, _ = read_tum(out / "graph.tum")
    # the reference's own stamps are camera clock +- 30 ms; the file carries each row's frame stamp
    np.testing.assert_allclose(st_g, fst, atol=1e-9)                      # %.9f in the file
    np.testing.assert_allclose(st_ref, fst, atol=1e-9)                    # every row matched, at its frame's stamp
    ref = pd.read_csv(exported["survey"] / "reference" / "trajectory.csv")
    np.testing.assert_allclose(xyz_ref, ref[["x", "y", "z"]].to_numpy(), atol=1e-8)
    # TUM's quaternion order is x y z w; read_tum gives w x y z back
    np.testing.assert_allclose(np.abs(np.sum(q_ref * ref[["qw", "qx", "qy", "qz"]].to_numpy(), 1)), 1.0, atol=1e-8)


def test_colmap_model_reads_back_with_the_same_poses(exported):
    import pycolmap

    out, d = exported["out"], exported["data"]
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    cam = rec.cameras[1]
    assert cam.model.name == "PINHOLE" and (cam.width, cam.height) == (CROP_W, CROP_H)
    np.testing.assert_allclose(cam.params, [CROP_K[0, 0], CROP_K[1, 1], CROP_K[0, 2], CROP_K[1, 2]])
    names = d.frames["name"].astype(str).tolist()
    with_crop = [n for i, n in enumerate(names) if i % 4 != 3]
    assert rec.num_images() == len(with_crop)
    T_splat = exported["T_splat"]
    for img in rec.images.values():
        i = [Path(n).stem + ".png" for n in names].index(img.name)
        assert i % 4 != 3
        T_cam_world = np.vstack([img.cam_from_world().matrix(), [0, 0, 0, 1]])
        np.testing.assert_allclose(invert_T(T_cam_world), T_splat[i], atol=1e-9)
        assert (out / "images" / img.name).is_file()
    # points: the map's means, colours from f_dc (0.5 + C0 f_dc)
    ply = exported["ply"]
    assert rec.num_points3D() == len(ply["x"])
    xyz = np.array(sorted(p.xyz.tolist() for p in rec.points3D.values()))
    want = np.array(sorted(np.stack([ply["x"], ply["y"], ply["z"]], 1).astype(np.float64).tolist()))
    np.testing.assert_allclose(xyz, want, atol=1e-6)
    p0 = next(iter(rec.points3D.values()))
    j = int(np.argmin(np.linalg.norm(np.stack([ply["x"], ply["y"], ply["z"]], 1) - p0.xyz, axis=1)))
    rgb = np.clip(np.round((0.5 + 0.28209479177387814 * np.array([ply[f"f_dc_{c}"][j] for c in range(3)])) * 255), 0, 255)
    np.testing.assert_array_equal(p0.color, rgb.astype(np.uint8))


def test_nerfstudio_transforms_are_opengl_camera_to_world(exported):
    import json

    out, d = exported["out"], exported["data"]
    tj = json.loads((out / "transforms.json").read_text())
    assert (tj["fl_x"], tj["fl_y"], tj["cx"], tj["cy"], tj["w"], tj["h"]) == (
        CROP_K[0, 0], CROP_K[1, 1], CROP_K[0, 2], CROP_K[1, 2], CROP_W, CROP_H)
    assert tj["ply_file_path"] == "sparse_pc.ply" and (out / "sparse_pc.ply").is_file()
    names = [Path(n).stem + ".png" for n in d.frames["name"].astype(str)]
    T_splat = exported["T_splat"]
    for fr in tj["frames"]:
        i = names.index(Path(fr["file_path"]).name)
        M = np.asarray(fr["transform_matrix"])
        assert (out / fr["file_path"]).is_file()
        np.testing.assert_allclose(M[:3, 3], T_splat[i][:3, 3], atol=1e-12)
        # OpenGL looks down -z, OpenCV down +z; OpenGL y is up, OpenCV y is down
        np.testing.assert_allclose(-M[:3, 2], T_splat[i][:3, 2], atol=1e-12)
        np.testing.assert_allclose(-M[:3, 1], T_splat[i][:3, 1], atol=1e-12)
        np.testing.assert_allclose(M[:3, 0], T_splat[i][:3, 0], atol=1e-12)


def test_ply_is_a_standard_3dgs_ply(exported):
    from plyfile import PlyData

    from stages.splat.ply import PLY_PROPERTIES

    v = PlyData.read(str(exported["out"] / "map.ply"))["vertex"]
    assert tuple(v.data.dtype.names) == PLY_PROPERTIES
    np.testing.assert_array_equal(v["opacity"], exported["ply"]["opacity"])


def test_parquet_tables(exported):
    out, d = exported["out"], exported["data"]
    for name in ("reference", "truth", "ekf", "graph", "splat", "splat_map"):
        t = formats.read_table(out / "parquet" / f"trajectory_{name}.parquet")
        assert {"stamp_s", "name", "x", "y", "z", "qw", "qx", "qy", "qz"} <= set(t.columns), name
    ref = formats.read_table(out / "parquet" / "trajectory_reference.parquet")
    raw = pd.read_csv(exported["survey"] / "reference" / "trajectory.csv")
    np.testing.assert_allclose(ref["stamp_s"], raw["stamp_s"] + CAMERA_OFFSET_S)   # camera clock -> common
    g = formats.read_table(out / "parquet" / "trajectory_graph.parquet")
    assert "sigma_pos_m" in g.columns and len(g) == len(d.frames)
    figs = formats.read_table(out / "parquet" / "figures.parquet")
    ev = exported["nav"]["evaluate_trajectory"].figures
    row = figs[(figs["stage"] == "evaluate_trajectory") & (figs["figure"] == "graph.ate_m")]
    assert row["value"].iloc[0] == ev["graph.ate_m"]
    per = formats.read_table(out / "parquet" / "frames_rectify.parquet")
    assert len(per) == len(d.frames) and set(per["state"]) == {"done"}
    assert (out / "parquet" / "evaluate_trajectory_ate.parquet").is_file()


def test_without_splat_exports_what_exists_and_says_what_is_missing(tmp_path):
    import pycolmap

    from flows.present.cli import main

    w = build_workdir(tmp_path, with_splat=False)
    out = tmp_path / "out"
    rc = main(["export", "--workdir", str(w["work"]), "--format", "ply,tum,colmap", "--out", str(out)])
    assert rc == 1                                   # ply wrote nothing
    assert not (out / "map.ply").exists() and not (out / "splat.tum").exists()
    assert (out / "graph.tum").is_file() and (out / "reference.tum").is_file()
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))   # the graph's poses, no points
    assert rec.num_images() > 0 and rec.num_points3D() == 0
    from flows.present.export import export_run

    rep = export_run(w["work"], "ply,colmap", tmp_path / "out2")
    text = "\n".join(rep.missing)
    assert "map.ply" in text and "splat" in text and "points3D" in text, text
    assert rep.failed_formats(["ply", "colmap"]) == ["ply"]
    assert any("graph poses" in n for n in rep.notes), rep.notes


def test_unknown_format_and_empty_workdir(tmp_path):
    from flows.present.export import ExportError, export_run, parse_formats

    assert parse_formats("TUM, colmap,tum") == ["tum", "colmap"]
    with pytest.raises(ExportError, match="obj.*ply, colmap, nerfstudio, tum, parquet"):
        parse_formats("tum,obj")
    with pytest.raises(ExportError, match="no run in workdir"):
        export_run(tmp_path, "tum", tmp_path / "out")


def test_a_run_of_one_group_takes_the_others_from_earlier_runs_when_they_are_what_it_read(tmp_path):
    """A later run that ran only the splat stage: ingest .. graph come from the earlier run,
    unless the splat artifact records another graph digest among its inputs."""
    from flows.present.export import export_run
    from flows.runs import new_run

    w = build_workdir(tmp_path, with_splat=True)
    work, graph = w["work"], w["nav"]["graph"]
    store = ArtifactStore(work)
    splat = store.lookup("splat", "test-splat")
    for label, graph_digest in (("same", graph.digest), ("other", "art:0123456789abcdef0123456789abcdef")):
        key = f"test-splat-{label}"
        with store.staging("splat", key) as tmpd:
            for f in ("map.ply", "trajectory.parquet", "trajectory_map.parquet"):
                (tmpd / f).write_bytes(splat.path(f).read_bytes())
            store.publish(tmpd, stage="splat", key=key, inputs={"graph": graph_digest}, config={},
                          code_version="test", figures={}, wall_s=0.0)
        ctx = new_run(work, "{}", ["splat"], ["test"])
        ctx.log_event(stage="splat", event="done", key=key, wall_s=0.0, figures={})
        rep = export_run(work, "tum", tmp_path / f"out-{label}")
        assert (tmp_path / f"out-{label}" / "splat.tum").is_file()
        if label == "same":
            assert (tmp_path / f"out-{label}" / "graph.tum").is_file()
            assert any(n.startswith("graph: from run ") for n in rep.notes), rep.notes
        else:   # the earlier run's graph is not the one this splat read: not exported as if it were
            assert not (tmp_path / f"out-{label}" / "graph.tum").exists()
            assert any(m.startswith("graph.tum: run ") for m in rep.missing), rep.missing
            assert (tmp_path / f"out-{label}" / "ekf.tum").is_file()    # nothing says ekf differs


def test_per_frame_figures_of_mixed_types_still_make_a_table(tmp_path):
    from flows.present.export import figure_tables
    from flows.runs import new_run

    ctx = new_run(tmp_path, "{}", ["develop"], ["test"])
    ctx.log_event(stage="develop", item="a.dng", event="done", key="k1", wall_s=0.0,
                  figures={"ok": True, "matrix": "dng", "gain": 1})
    ctx.log_event(stage="develop", item="b.dng", event="done", key="k2", wall_s=0.0,
                  figures={"ok": False, "matrix": 3, "gain": 1.5, "failed": [{"name": "b"}]})
    t = figure_tables(tmp_path, ctx.run_id)["frames_develop"]
    formats.write_table(tmp_path / "t.parquet", t)          # pyarrow refuses a str/int column
    back = formats.read_table(tmp_path / "t.parquet")
    assert list(back["matrix"]) == ['"dng"', "3"] and list(back["gain"]) == [1.0, 1.5]
    assert back["failed"].iloc[1] == '[{"name": "b"}]'
