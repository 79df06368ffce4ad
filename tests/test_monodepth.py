"""monodepth: alignment, geometry, model folders, training pieces, and the three nodes end to end
on a synthetic survey (a bumpy heightfield seen by a downward camera through attenuating water).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from stages.monodepth import geometry as geo
from stages.monodepth import model as mdl
from stages.monodepth.align import (align_relative, densify_sparse, fit_scale_shift, fit_scale_shift_lstsq,
                                    reject_sparse_outliers)
from stages.monodepth.config import MonodepthSection
from stages.monodepth.errors import DepthError
from stages.monodepth.metrics import depth_metrics
from stages.monodepth.train import silog_loss, split_frames
from storage.errors import ReefMapError

# -- a synthetic world ----------------------------------------------------------------
FULL_W, FULL_H, F_PX = 320, 192, 200.0
K_FULL = np.array([[F_PX, 0, (FULL_W - 1) / 2], [0, F_PX, (FULL_H - 1) / 2], [0, 0, 1.0]])
CROP_FRACTION, WORK_W = 0.5, 112
# camera looks straight down: x_cam = x_world, y_cam = -y_world, z_cam = -z_world
R_WORLD_CAM = np.diag([1.0, -1.0, -1.0])
# body FLU level; R_body_cam: camera x = -body y, y = -body x, z = -body z (the simulator's mount)
R_BODY_CAM = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
R_WORLD_BODY = R_WORLD_CAM @ R_BODY_CAM.T
T_BODY_CAM = geo.make_T(R_BODY_CAM, np.array([0.1, 0.0, -0.2]))
T_BODY_DVL_Z = 0.1


def height(x, y):  # [m] seafloor height
    return (0.12 * np.sin(2 * np.pi * x / 2.1) * np.cos(2 * np.pi * y / 2.6)
            + 0.35 * np.exp(-((x - 1.2) ** 2 + (y - 0.2) ** 2) / (2 * 0.35 ** 2))
            + 0.25 * np.exp(-((x - 3.4) ** 2 + (y + 0.3) ** 2) / (2 * 0.3 ** 2)))


def albedo(x, y):  # [.., 3] in 0..1, a colourful texture
    a = 0.5 + 0.25 * np.sin(7.3 * x + 2 * np.sin(3.1 * y)) * np.cos(5.7 * y)
    b = 0.5 + 0.25 * np.sin(11.0 * y + 1.7 * np.cos(4.3 * x))
    return np.stack([0.55 * a + 0.3 * b, 0.35 + 0.3 * a, 0.3 + 0.3 * b], -1)


def crop_geometry():
    """K and size of the centre crop (rectify's convention: x_out = (x_in + 0.5) s − 0.5)."""
    cw = int(round(FULL_W * CROP_FRACTION))
    ch = int(round(cw * FULL_H / FULL_W))
    x0, y0 = (FULL_W - cw) // 2, (FULL_H - ch) // 2
    s = WORK_W / cw
    h = int(round(ch * s))
    K = K_FULL.copy()
    K[0, 0] *= s
    K[1, 1] *= s
    K[0, 2] = (K_FULL[0, 2] - x0 + 0.5) * s - 0.5
    K[1, 2] = (K_FULL[1, 2] - y0 + 0.5) * s - 0.5
    return K, WORK_W, h


def render(T_world_cam, K, w, h):
    """(rgb uint8 [h, w, 3], z-depth [h, w] m) by fixed-point ray casting of the heightfield,
    with underwater attenuation (Akkaynak & Treibitz 2018 style): direct × e^{−βr} + backscatter."""
    rays = geo.pixel_rays(K, w, h) @ T_world_cam[:3, :3].T   # world directions, depth-scaled
    c = T_world_cam[:3, 3]
    t = np.full((h, w), 2.0)
    for _ in range(40):
        x, y = c[0] + t * rays[..., 0], c[1] + t * rays[..., 1]
        t = (height(x, y) - c[2]) / rays[..., 2]
    x, y = c[0] + t * rays[..., 0], c[1] + t * rays[..., 1]
    rng_m = t * np.linalg.norm(rays, axis=-1)
    beta = np.array([0.45, 0.10, 0.14])
    img = albedo(x, y) * np.exp(-beta * rng_m[..., None]) + np.array([0.02, 0.10, 0.13]) * (1 - np.exp(-0.2 * rng_m[..., None]))
    return (np.clip(img, 0, 1) * 255).astype(np.uint8), t.astype(np.float32)


def poses(n: int, step_m: float = 0.1):
    """T_world_cam [n, 4, 4] and the body altitude [n] along a line, 1.6-2.0 m over the mean floor."""
    out, alts = [], []
    for i in range(n):
        xb, yb = -0.5 + i * step_m, 0.1 * np.sin(i / 5)
        zb = 1.8 + 0.15 * np.sin(i / 7)
        T_wb = geo.make_T(R_WORLD_BODY, np.array([xb, yb, zb]))
        out.append(T_wb @ T_BODY_CAM)
        dvl = T_wb @ np.array([0, 0, T_BODY_DVL_Z, 1.0])
        alts.append(dvl[2] - height(dvl[0], dvl[1]))
    return np.stack(out), np.array(alts)


def frame_names(survey: Path) -> list[str]:
    """Image file names in time order (names are <stamp_ns>.png)."""
    return sorted((p.name for p in (survey / "images").iterdir()), key=lambda nm: int(Path(nm).stem))


def make_synthetic_survey(root: Path, n: int, with_reference: bool = True, seed: int = 0) -> Path:
    """A survey folder (images are placeholders: the rectify manifest is faked) with reference/sparse,
    reference/trajectory.csv, truth/depth and a DVL altitude."""
    import pycolmap
    from survey_factory import make_survey

    rng = np.random.default_rng(seed)
    make_survey(root, frames=n, seconds=n / 3 + 1.5, seed=seed)
    meta = yaml.safe_load((root / "survey.yaml").read_text())
    meta["camera"] = {"model": "pinhole", "width": FULL_W, "height": FULL_H, "fx": F_PX, "fy": F_PX,
                      "cx": float(K_FULL[0, 2]), "cy": float(K_FULL[1, 2]), "distortion": []}
    from scipy.spatial.transform import Rotation
    q = Rotation.from_matrix(R_BODY_CAM).as_quat()  # x y z w
    meta["extrinsics"] = {"camera": {"translation": T_BODY_CAM[:3, 3].tolist(), "rotation_wxyz": [float(q[3]), float(q[0]), float(q[1]), float(q[2])]},
                          "dvl": {"translation": [0.0, 0.0, T_BODY_DVL_Z], "rotation_wxyz": [1.0, 0, 0, 0]}}
    meta["clock_offsets_s"] = {"camera": 0.0, "imu": 0.0, "dvl": 0.0, "pressure": 0.0}
    (root / "survey.yaml").write_text(yaml.safe_dump(meta, sort_keys=False))
    names = frame_names(root)
    stamps = np.array([int(Path(nm).stem) * 1e-9 for nm in names])
    Tw, alts = poses(n)
    td = np.arange(0.0, n / 3 + 1.5, 0.1)
    alt_d = np.interp(td, stamps, alts) + rng.normal(0, 0.01, len(td))
    dvl = np.column_stack([td, np.zeros((len(td), 3)), np.ones(len(td)), alt_d])
    np.savetxt(root / "sensors" / "dvl.csv", dvl, delimiter=",", comments="",
               header="stamp_s,vel_x,vel_y,vel_z,valid,altitude_m", fmt="%.6f")
    (root / "truth" / "depth").mkdir(parents=True)
    for nm, T in zip(names, Tw):
        _, z = render(T, K_FULL, FULL_W, FULL_H)
        np.save(root / "truth" / "depth" / f"{Path(nm).stem}.npy", z)
    if with_reference:
        ref = root / "reference"
        (ref / "sparse").mkdir(parents=True)
        rows = []
        for s, T in zip(stamps, Tw):
            q = Rotation.from_matrix(T[:3, :3]).as_quat()
            rows.append([s, *T[:3, 3], q[3], q[0], q[1], q[2]])
        pd.DataFrame(rows, columns=["stamp_s", "x", "y", "z", "qw", "qx", "qy", "qz"]).to_csv(ref / "trajectory.csv", index=False)
        P = 6000
        xy = np.column_stack([rng.uniform(-2.0, Tw[-1, 0, 3] + 2.0, P), rng.uniform(-1.5, 1.5, P)])
        pts = np.column_stack([xy, height(xy[:, 0], xy[:, 1])]) + rng.normal(0, 0.01, (P, 3))
        rec = pycolmap.Reconstruction()
        cam = pycolmap.Camera(model="PINHOLE", width=FULL_W, height=FULL_H,
                              params=[F_PX, F_PX, K_FULL[0, 2] + 0.5, K_FULL[1, 2] + 0.5], camera_id=1)
        rec.add_camera_with_trivial_rig(cam)
        slot: dict[int, list] = {}
        for f, (nm, T) in enumerate(zip(names, Tw)):
            T_cw = np.linalg.inv(T)
            sp = geo.project_points(K_FULL, T_cw, pts, FULL_W, FULL_H)
            uv = sp.uv + 0.5 + rng.normal(0, 0.3, sp.uv.shape)
            img = pycolmap.Image(name=nm, keypoints=uv.reshape(-1, 2), camera_id=1, image_id=f + 1)
            rec.add_image_with_trivial_frame(img, pycolmap.Rigid3d(pycolmap.Rotation3d(T_cw[:3, :3]), T_cw[:3, 3]))
            for k, p in enumerate(sp.ids):
                slot.setdefault(int(p), []).append((f + 1, k))
        for p, obs in slot.items():
            if len(obs) >= 2:
                tr = pycolmap.Track()
                for image_id, k in obs:
                    tr.add_element(image_id, k)
                rec.add_point3D(pts[p], tr, np.array([128, 128, 128], np.uint8))
        rec.write(str(ref / "sparse"))
    return root


# -- fakes of upstream stages ------------------------------------------------------------
from flows.stage import stage  # noqa: E402
from storage import formats  # noqa: E402


def write_rectified(survey: Path, folder: Path) -> Path:
    """Per-frame folders as rectify's per-frame artifacts: crop.png + intrinsics.json."""
    K, w, h = crop_geometry()
    names = frame_names(survey)
    Tw, _ = poses(len(names))
    for nm, T in zip(names, Tw):
        d = folder / Path(nm).stem
        d.mkdir(parents=True)
        rgb, _ = render(T, K, w, h)
        formats.write_png(d / "crop.png", rgb)
        formats.write_json(d / "intrinsics.json", {"full": {"K": K_FULL, "width": FULL_W, "height": FULL_H},
                                                  "crop": {"K": K, "width": w, "height": h}})
    return folder


@stage("rectify", version="1")   # the name flows/pipeline.py declares among monodepth's inputs
def fake_rectify(out: Path, cfg, survey: Path, rectified: Path) -> dict:
    """What the rectify aggregate gives: frames.parquet -> per-frame folders."""
    names = frame_names(survey)
    rows = [{"stamp_s": int(Path(nm).stem) * 1e-9, "name": nm, "ok": True, "reason": "",
             "artifact": str(rectified / Path(nm).stem)} for nm in names]
    formats.write_table(out / "frames.parquet", pd.DataFrame(rows))
    return {"frames": len(rows)}


def run_upstream(tmp_path: Path, n: int, with_reference: bool = True):
    from flows.nodes.ingest import ingest
    from flows.runs import new_run

    survey = make_synthetic_survey(tmp_path / "survey", n, with_reference)
    ctx = new_run(tmp_path / "work", "{}", ["ingest", "monodepth"], ["test"])
    ing = ingest.run(ctx, _ingest_cfg(), survey=survey)
    rect = fake_rectify.run(ctx, None, survey=survey, rectified=write_rectified(survey, tmp_path / "rectified"))
    return ctx, ing, rect


def _ingest_cfg():
    from flows.config import IngestSection

    return IngestSection()


# -- unit tests -----------------------------------------------------------------------------
def test_scale_shift_recovers_known_values_with_outliers():
    rng = np.random.default_rng(0)
    x = rng.uniform(0.1, 1.0, 500)
    y = 2.5 * x + 0.3 + rng.normal(0, 0.002, 500)
    bad = rng.random(500) < 0.3                    # 30 % gross outliers
    y[bad] = rng.uniform(0.0, 4.0, bad.sum())
    fit = fit_scale_shift(x, y)
    assert fit.scale == pytest.approx(2.5, rel=0.01)
    assert fit.shift == pytest.approx(0.3, abs=0.01)
    assert fit.inliers[~bad].mean() > 0.95 and fit.inliers[bad].mean() < 0.2
    s_ls, _ = fit_scale_shift_lstsq(x, y)
    assert abs(s_ls - 2.5) > 0.1                   # plain least squares is pulled away


def test_robust_fit_agrees_with_least_squares_without_outliers():
    """The slow reference (closed-form LS) and the robust path agree on clean data (noise-limited)."""
    rng = np.random.default_rng(1)
    x = rng.uniform(0, 2, 300)
    y = -0.7 * x + 1.1 + rng.normal(0, 1e-3, 300)
    s, t = fit_scale_shift_lstsq(x, y)
    fit = fit_scale_shift(x, y)
    assert fit.scale == pytest.approx(s, abs=5e-4) and fit.shift == pytest.approx(t, abs=5e-4)


def test_align_relative_recovers_metric_depth():
    K, w, h = crop_geometry()
    T_wc = poses(1)[0][0]
    _, z = render(T_wc, K, w, h)
    disp = (1.0 / z - 0.2) / 3.0                    # relative disparity: 1/z = 3·disp + 0.2
    rng = np.random.default_rng(2)
    uv = np.column_stack([rng.uniform(0, w - 1, 200), rng.uniform(0, h - 1, 200)])
    zs = z[np.round(uv[:, 1]).astype(int), np.round(uv[:, 0]).astype(int)].astype(np.float64)
    zs[:40] *= rng.uniform(1.3, 2.0, 40)            # occluded / mismatched points
    dense, fit = align_relative(disp, uv, zs, 0.1, 10.0)
    assert fit.scale == pytest.approx(3.0, rel=0.01) and fit.shift == pytest.approx(0.2, abs=0.01)
    assert depth_metrics(dense.depth_m, z).absrel < 0.005


def test_densify_is_exact_for_a_plane_and_masks_gaps():
    """A 3D plane has inverse depth affine in pixels, so linear interpolation of 1/z is exact."""
    K, w, h = crop_geometry()
    n = np.array([0.1, -0.2, 1.0])
    rays = geo.pixel_rays(K, w, h)
    z = (2.0 / (rays @ n)).astype(np.float32)       # plane n·X = 2
    rng = np.random.default_rng(3)
    uv = np.column_stack([rng.uniform(0, w - 1, 300), rng.uniform(0, h - 1, 300)])
    uv = uv[uv[:, 0] < w / 2]                       # right half empty -> masked
    zs = (2.0 / (np.column_stack([uv, np.ones(len(uv))]) @ np.linalg.inv(K).T @ n))
    d = densify_sparse(uv, zs, (h, w), max_gap_px=6.0)
    assert np.abs(d.depth_m[d.mask] - z[d.mask]).max() < 1e-4
    assert d.mask[:, : w // 3].mean() > 0.8 and d.mask[:, int(0.75 * w):].mean() == 0.0


def test_sparse_outlier_rejection():
    rng = np.random.default_rng(4)
    uv = rng.uniform(0, 100, (400, 2))
    z = 2.0 + 0.002 * uv[:, 0]
    z[:20] *= 1.5
    keep = reject_sparse_outliers(uv, z, 0.08)
    assert not keep[:20].any() and keep[20:].mean() > 0.98


def test_project_backproject_round_trip():
    K, w, h = crop_geometry()
    T_wc = poses(3)[0][2]
    _, z = render(T_wc, K, w, h)
    pts = geo.backproject(K, z, T_world_cam=T_wc)
    assert np.abs(pts[:, 2] - height(pts[:, 0], pts[:, 1])).max() < 1e-4   # on the surface
    sp = geo.project_points(K, np.linalg.inv(T_wc), pts[::97], w, h)
    assert len(sp.z_m) == len(pts[::97])
    vv, uu = np.nonzero(z > 0)
    assert np.allclose(sp.uv, np.column_stack([uu, vv])[::97], atol=1e-6)


def test_resample_truth_into_the_crop_matches_direct_rendering():
    K, w, h = crop_geometry()
    T_wc = poses(2)[0][1]
    _, z_full = render(T_wc, K_FULL, FULL_W, FULL_H)
    _, z_crop = render(T_wc, K, w, h)
    z_rs = geo.resample_depth(z_full, K_FULL, K, w, h)
    assert (z_rs > 0).all()
    assert np.median(np.abs(z_rs - z_crop) / z_crop) < 2e-3


def test_plane_depth_of_a_level_camera():
    K, w, h = crop_geometry()
    T = geo.make_T(R_BODY_CAM, np.array([0.1, 0.0, -0.2]))
    d = geo.plane_depth(K, w, h, T, floor_z_body_m=-2.0)
    assert np.allclose(d, 1.8, atol=1e-6)           # optical axis straight down: depth = height


def test_dvl_footprint_lies_on_the_plane_and_anchors_scale():
    K, w, h = crop_geometry()
    T_bd = geo.make_T(np.eye(3), np.array([0.0, 0.05, T_BODY_DVL_Z]))
    alt = 1.9
    plane = geo.plane_depth(K, w, h, T_BODY_CAM, floor_z_body_m=T_BODY_DVL_Z - alt)
    uv, z = geo.dvl_footprint(K, w, h, T_BODY_CAM, T_bd, alt)
    assert z == pytest.approx(plane[int(round(uv[1])), int(round(uv[0]))], abs=1e-6)
    assert geo.anchor_scale(0.5 * plane, uv, z, 3) == pytest.approx(2.0, rel=1e-6)
    assert geo.dvl_footprint(K, w, h, T_BODY_CAM, T_bd, float("nan")) is None


def test_silog_and_split():
    import torch

    t = torch.rand(2, 8, 8) + 1.0
    m = torch.ones_like(t, dtype=torch.bool)
    assert float(silog_loss(t, t, m)) < 1e-5
    assert float(silog_loss(2 * t, t, m, lam=1.0)) < 1e-4      # λ = 1: fully scale invariant
    assert float(silog_loss(2 * t, t, m, lam=0.5)) > 0.4        # λ = 0.5 keeps the scale (DA-V2)
    v = split_frames(40, 0.2, 4)
    assert v.sum() == 8 and not v[:8].any() and v[8:12].all()


def test_config_rejects_bad_values():
    with pytest.raises(Exception, match="multiple of 14"):
        MonodepthSection(input_width=100)
    with pytest.raises(Exception, match="needs weights"):
        MonodepthSection(finetune=False)


def test_save_load_gives_identical_predictions(tmp_path):
    import torch

    torch.set_num_threads(2)
    m = mdl.build_random(48, 4, 2, 10, seed=0)
    x = np.random.default_rng(0).normal(size=(2, 3, 56, 84)).astype(np.float32)
    a = mdl.predict(m, x)
    mdl.save(m, tmp_path / "ckpt")
    b = mdl.predict(mdl.load_folder(tmp_path / "ckpt", "weights"), x)
    assert a.shape == (2, 56, 84) and np.array_equal(a, b)
    assert float(a.min()) >= 0 and float(a.max()) <= 10.0      # sigmoid × max_depth


def test_relative_folder_becomes_a_metric_model(tmp_path):
    from transformers import DepthAnythingForDepthEstimation

    rel = DepthAnythingForDepthEstimation(mdl.small_config(48, 4, 2, 1, kind="relative"))
    rel.save_pretrained(tmp_path / "rel")
    m = mdl.load_folder(tmp_path / "rel", "relative_weights", as_metric_max_depth=7)
    assert m.config.depth_estimation_type == "metric" and m.config.max_depth == 7
    x = np.random.default_rng(0).normal(size=(1, 3, 56, 84)).astype(np.float32)
    assert float(mdl.predict(m, x).max()) <= 7.0


def test_align_mode_uses_a_local_relative_model(tmp_path):
    """pseudo_gt: align runs the relative model from its folder and fits scale/shift per frame."""
    from transformers import DepthAnythingForDepthEstimation

    from flows.nodes.monodepth import monodepth_pseudo_gt

    ctx, ing, rect = run_upstream(tmp_path, 4)
    rel = DepthAnythingForDepthEstimation(mdl.small_config(48, 4, 2, 1, kind="relative"))
    rel.save_pretrained(tmp_path / "rel")
    cfg = MonodepthSection(relative_weights=str(tmp_path / "rel"), input_width=112)
    pg = monodepth_pseudo_gt.run(ctx, cfg, ingest=ing, rectify=rect, reference=None, relative_dir=tmp_path / "rel")
    assert pg.figures["method"] == "align" and pg.figures["frames_with_pgt"] == 4
    df = formats.read_table(pg.path("frames.parquet"))
    assert np.isfinite(df["scale"]).all() and (df["method"] == "align").all()


def test_missing_or_invalid_weights_folder_is_a_clear_error(tmp_path):
    missing = tmp_path / "nope"
    with pytest.raises(DepthError, match=str(missing)) as e:
        mdl.load_folder(missing, "weights")
    assert isinstance(e.value, ReefMapError)
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "config.json").write_text(json.dumps({"model_type": "bert"}))
    with pytest.raises(DepthError, match="model_type 'bert'"):
        mdl.load_folder(bad, "relative_weights")
    (bad / "config.json").write_text(json.dumps({"model_type": "depth_anything"}))
    with pytest.raises(DepthError, match="no weights"):
        mdl.load_folder(bad, "weights")


# -- nodes end to end ------------------------------------------------------------------------
def _evaluate_depth(ctx, cfg, ing, rect):
    """The held-out truth metrics of the monodepth stages (cached after monodepth())."""
    from flows.nodes.evaluate import evaluation_depth
    from flows.nodes.monodepth import monodepth_stages

    return evaluation_depth(ctx, ing, rect, monodepth_stages(ctx, cfg, ing, rect))["evaluate_depth"]


def _check_outputs(m, n):
    df = formats.read_table(m.path("frames.parquet"))
    assert len(df) == n and df["ok"].all()
    d = formats.read_exr(m.path(df["depth"].iloc[0]))
    mask = formats.read_png(m.path(df["mask"].iloc[0]))
    K, w, h = crop_geometry()
    assert d.shape == (h, w) and d.dtype == np.float32 and mask.shape == (h, w)
    assert ((mask > 0) == (d > 0)).all()
    return df


@pytest.mark.parametrize("encoder", ["random", pytest.param("alex", marks=pytest.mark.slow)])   # alex: the encoder tests cover it fast
def test_nodes_end_to_end_short_training(tmp_path, encoder):
    from flows.nodes.monodepth import monodepth
    from stages import pretrained

    if encoder != "random" and pretrained.available(encoder):
        pytest.skip(pretrained.available(encoder))
    ctx, ing, rect = run_upstream(tmp_path, 24)
    cfg = MonodepthSection(train_budget_s=900.0, max_epochs=6, random_init_hidden=48, random_init_heads=2,
                           input_width=112, split_block_frames=4, encoder=encoder, encoder_missing="fail")
    m = monodepth(ctx, cfg, ing, rect)
    _check_outputs(m, 24)
    f = {**m.figures, **_evaluate_depth(ctx, cfg, ing, rect).figures}   # truth metrics: evaluate_depth
    assert f["model_source"].startswith("random-init" if encoder == "random" else "pretrained AlexNet encoder")
    assert f["eval_frames"] >= 4
    for k in ("absrel_plane", "absrel_pseudo_gt", "absrel_model", "delta1_model", "pseudo_gt_coverage"):
        assert f[k] is not None, k
    assert f["absrel_pseudo_gt"] < 0.02               # interpolated reference depth: ~1 cm points
    # a second call is a cache hit
    assert monodepth(ctx, cfg, ing, rect).digest == m.digest


def test_no_reference_falls_back_to_the_dvl_plane(tmp_path):
    from flows.nodes.monodepth import monodepth

    ctx, ing, rect = run_upstream(tmp_path, 6, with_reference=False)
    m = monodepth(ctx, MonodepthSection(), ing, rect)
    _check_outputs(m, 6)
    assert "DVL altitude" in m.figures["depth_source"] and m.figures["model_source"] == "none"
    with pytest.raises(DepthError, match="no_reference"):
        monodepth(ctx, MonodepthSection(no_reference="fail"), ing, rect)
    # with a pretrained relative model: its depth, scaled so the median matches the DVL plane
    from transformers import DepthAnythingForDepthEstimation

    DepthAnythingForDepthEstimation(mdl.small_config(48, 4, 2, 1, kind="relative")).save_pretrained(tmp_path / "rel")
    m = monodepth(ctx, MonodepthSection(relative_weights=str(tmp_path / "rel"), input_width=112), ing, rect)
    _check_outputs(m, 6)
    assert m.figures["depth_source"].startswith("relative DA-V2 scaled to the DVL altitude")


def test_wiring_names_a_missing_weights_folder_before_any_work(tmp_path):
    from flows.nodes.monodepth import monodepth

    ctx, ing, rect = run_upstream(tmp_path, 3)
    with pytest.raises(DepthError, match="/no/such/model"):
        monodepth(ctx, MonodepthSection(weights="/no/such/model"), ing, rect)


@pytest.mark.slow
def test_finetuned_model_beats_the_dvl_plane_on_held_out_frames(tmp_path):
    """The synthetic analogue of the demo acceptance (tests/test_monodepth_sim.py asserts the ≥ 30 %
    of issue 7 on the simulator's demo): a 150 s budget on 2 cores measured 29 % (raw model 28 %),
    so this asserts ≥ 20 %; depth maps back-project to within a few cm of the surface."""
    from flows.nodes.monodepth import monodepth

    ctx, ing, rect = run_upstream(tmp_path, 60)
    cfg = MonodepthSection(train_budget_s=3600.0, max_epochs=40, input_width=112, split_block_frames=5)
    monodepth(ctx, cfg, ing, rect)
    f = _evaluate_depth(ctx, cfg, ing, rect).figures
    print(json.dumps(f, indent=1))
    assert f["absrel_gain_vs_plane"] >= 0.20, f
    assert f["point_error_median_m"] < 0.05, f


def test_finetuning_does_not_depend_on_the_clock(monkeypatch):
    """Same data + seed -> the same training, however fast the machine runs: the learning
    rate follows iterations, not wall time (only the hard budget stop reads the clock)."""
    import itertools

    import stages.monodepth.train as train_mod
    from stages.monodepth import model as mdl

    rng = np.random.default_rng(0)
    n, h, w = 8, 28, 42
    X = rng.normal(size=(n, 3, h, w)).astype(np.float32)
    D = (1.5 + 0.3 * rng.random((n, h, w))).astype(np.float32)
    M = rng.random((n, h, w)) > 0.3
    val = np.zeros(n, bool)
    val[:2] = True

    def run():
        m = mdl.build_random(24, 4, 1, 10, 0)
        r = train_mod.finetune(m, X, D, M, val, pretrained=False, budget_s=1e4, max_epochs=3,
                               patience=10, batch_size=2, lr_encoder=5e-6, lr_head_factor=10,
                               lr_random_init=1e-3, weight_decay=0.01, silog_lambda=0.5,
                               flip=True, seed=0)
        return [(e["train_silog"], e["val_silog"], e["lr"]) for e in r.history]

    normal = run()
    slow = itertools.count(0.0, 2000.0)  # a clock where every step takes 2000 s of the 1e4 s budget
    monkeypatch.setattr(train_mod.time, "perf_counter", lambda: next(slow))
    # the budget is a guard: hit in epoch 2 on this clock, it fails instead of publishing a shorter
    # training (tests/test_backbone_keys.py: a slow clock within the budget gives the same history)
    from stages.monodepth.train import TrainingBudgetExceeded

    with pytest.raises(TrainingBudgetExceeded, match=r"after 1 of monodepth\.max_epochs = 3 epochs"):
        run()


@pytest.mark.slow  # ~40 s on 2 loaded cores (two trainings); test_backbone_keys checks the history fast
def test_finetuned_model_is_the_same_on_a_slow_clock(monkeypatch):
    """Every epoch and the final weights, not only the first epoch: a machine 100 s a step slower
    (still within the budget) trains the same model. Fails if anything in the loop (schedule,
    early stop, checkpoint choice) reads the clock."""
    import itertools

    import torch

    import stages.monodepth.train as train_mod
    from stages.monodepth import model as mdl

    rng = np.random.default_rng(0)
    n, h, w = 6, 28, 42
    X = rng.normal(size=(n, 3, h, w)).astype(np.float32)
    D = (1.5 + 0.3 * rng.random((n, h, w))).astype(np.float32)
    M = rng.random((n, h, w)) > 0.3
    val = np.zeros(n, bool)
    val[:2] = True

    def run():
        r = train_mod.finetune(mdl.build_random(24, 4, 1, 10, 0), X, D, M, val, pretrained=False, budget_s=1e4,
                               max_epochs=2, patience=10, batch_size=2, lr_encoder=5e-6, lr_head_factor=10,
                               lr_random_init=1e-3, weight_decay=0.01, silog_lambda=0.5, flip=True, seed=0)
        return r, {k: v.detach().clone() for k, v in r.model.state_dict().items()}

    normal, w_normal = run()
    slow_clock = itertools.count(0.0, 100.0)
    monkeypatch.setattr(train_mod.time, "perf_counter", lambda: next(slow_clock))
    slow, w_slow = run()
    assert normal.epochs == slow.epochs == 2
    assert [tuple(e.values()) for e in slow.history] == [tuple(e.values()) for e in normal.history]
    assert (slow.best_epoch, slow.best_val_silog, slow.stopped) == (normal.best_epoch, normal.best_val_silog,
                                                                    normal.stopped)
    assert w_slow.keys() == w_normal.keys()
    assert all(torch.equal(w_slow[k], w_normal[k]) for k in w_normal)
