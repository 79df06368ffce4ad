"""Uncertainty-aware mapping (issue 15): features (DINOv2 from a local folder, the
patch-statistics fallback), the β MLP and its losses, and β in the mapping loop."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from stages.splat import features as feat_alg
from stages.splat.uncertainty import BetaModel, BetaParams, auc, modified_ssim, similarity_variance
from storage.errors import StageError


def _tiny_dinov2(tmp_path, hidden=24):
    from transformers import Dinov2Config, Dinov2Model

    torch.manual_seed(0)
    cfg = Dinov2Config(hidden_size=hidden, num_hidden_layers=1, num_attention_heads=2, intermediate_size=32,
                       patch_size=14, image_size=56)
    Dinov2Model(cfg).save_pretrained(tmp_path / "dinov2")
    return tmp_path / "dinov2"


def test_dinov2_loads_from_a_local_folder_and_gives_the_patch_grid(tmp_path):
    folder = _tiny_dinov2(tmp_path)
    model = feat_alg.load_dinov2(folder)
    rgb = np.random.default_rng(0).random((90, 160, 3)).astype(np.float32)
    f = feat_alg.dinov2_features(model, rgb, input_width=140)
    # 140 / 14 = 10 patches wide; 140 · 90 / 160 = 78.75 px -> 5.6 -> 6 patches high
    assert f.shape == (6, 10, 24)
    assert np.isfinite(f).all() and f.std() > 0
    # deterministic
    np.testing.assert_array_equal(f, feat_alg.dinov2_features(model, rgb, input_width=140))


def test_dinov2_folder_errors_name_the_field(tmp_path):
    with pytest.raises(StageError, match="uncertainty.dinov2_weights.*config.json"):
        feat_alg.load_dinov2(tmp_path)
    (tmp_path / "config.json").write_text("{}")
    with pytest.raises(StageError, match="uncertainty.dinov2_weights"):
        feat_alg.load_dinov2(tmp_path)


def test_patch_stats_grid_and_normalisation():
    rgb = np.random.default_rng(1).random((60, 80, 3)).astype(np.float32)
    f = feat_alg.patch_stats(rgb, 8)
    assert f.shape == (7, 10, feat_alg.PATCH_STATS_CHANNELS)
    np.testing.assert_allclose(f.reshape(-1, f.shape[-1]).mean(0), 0, atol=1e-5)
    with pytest.raises(StageError, match="patch_px"):
        feat_alg.patch_stats(rgb, 100)


def test_auc_matches_the_pairwise_definition():
    rng = np.random.default_rng(2)
    s = rng.normal(size=200)
    y = rng.random(200) < 0.3
    s[y] += 1.0
    pos, neg = s[y], s[~y]
    pairwise = ((pos[:, None] > neg[None, :]).sum() + 0.5 * (pos[:, None] == neg[None, :]).sum()) / (pos.size * neg.size)
    assert auc(s, y) == pytest.approx(pairwise, abs=1e-12)
    assert auc(np.ones(4), np.array([1, 1, 0, 0], bool)) == pytest.approx(0.5)
    assert np.isnan(auc(s, np.zeros(200, bool)))


def test_modified_ssim_is_zero_on_identical_images_and_high_on_a_changed_patch():
    img = torch.rand(40, 50, 3, generator=torch.Generator().manual_seed(0))
    assert float(modified_ssim(img, img).abs().max()) < 1e-4
    other = img.clone()
    other[10:20, 10:20] = torch.tensor([1.0, 0.0, 0.0])
    d = modified_ssim(img, other)
    assert float(d[12:18, 12:18].mean()) > 20 * float(d[30:, 35:].mean() + 1e-6)


def test_similarity_variance_is_zero_when_alike_patches_agree():
    feats = torch.zeros(2, 2, 3)
    feats[0, :, 0] = 1
    feats[1, :, 1] = 1          # two groups of alike patches
    beta = torch.tensor([[1.0, 1.0], [3.0, 3.0]])
    assert float(similarity_variance(beta, feats, 0.75)) == pytest.approx(0.0)
    beta2 = torch.tensor([[1.0, 2.0], [3.0, 3.0]])
    assert float(similarity_variance(beta2, feats, 0.75)) == pytest.approx(0.125)


def _scene_with_fish(n_frames=6, seed=0):
    """Floor frames (tests/splat_synth) with a red disk (a 'fish') painted at a new place in each."""
    from tests.splat_synth import T_world_cam, floor, make_frame

    arrays = floor(seed)
    rng = np.random.default_rng(seed)
    frames, clean, masks = [], [], []
    for i in range(n_frames):
        f = make_frame(arrays, T_world_cam(0.1 * i, 0.05 * i), index=i, backend="cpu")
        clean.append(f.rgb.clone())
        vv, uu = np.mgrid[0:f.rgb.shape[0], 0:f.rgb.shape[1]]
        cy, cx = rng.uniform(15, 45), rng.uniform(15, 65)
        m = (vv - cy) ** 2 + (uu - cx) ** 2 < 9 ** 2
        rgb = f.rgb.clone()
        rgb[torch.as_tensor(m)] = torch.tensor([0.9, 0.15, 0.1])
        f.rgb = rgb
        f.feats = torch.as_tensor(feat_alg.patch_stats(rgb.numpy(), 8))
        frames.append(f)
        masks.append(m)
    return arrays, frames, clean, masks


def train_beta_on_fish(frames, clean, masks, p: BetaParams, steps: int = 150):
    """The β MLP trained ``steps`` steps (paper Eq. 4) against the clean frames of
    :func:`_scene_with_fish`: (model, β per pixel of every frame, the fish mask per pixel)."""
    model = BetaModel(frames[0].feats.shape[-1], p)
    alpha = torch.ones(frames[0].rgb.shape[:2])
    for step in range(steps):
        f = frames[step % len(frames)]
        model.step(f.feats, clean[step % len(frames)], f.rgb, alpha, step)
    scores = np.concatenate([model.beta_image(f.feats, tuple(f.rgb.shape[:2])).numpy().ravel() for f in frames])
    return model, scores, np.concatenate([m.ravel() for m in masks])


def test_beta_learns_to_be_high_on_a_transient_and_round_trips(tmp_path):
    """The MLP trained by paper Eq. 4 against renders of the static map (here: the clean
    frames themselves) puts β higher on the painted fish than elsewhere."""
    _, frames, clean, masks = _scene_with_fish()
    p = BetaParams(lr=3e-3)
    model, scores, labels = train_beta_on_fish(frames, clean, masks, p)
    assert auc(scores, labels) > 0.85
    assert scores[labels].mean() > 2 * scores[~labels].mean()
    # state round trip: the same bytes, and training continues exactly as without the save
    (tmp_path / "b.npz").write_bytes(model.to_npz_bytes())
    again = BetaModel.from_npz(tmp_path / "b.npz", p)
    assert again.to_npz_bytes() == model.to_npz_bytes()
    for m in (model, again):
        m.step(frames[0].feats, clean[0], frames[0].rgb, torch.ones(frames[0].rgb.shape[:2]), 999)
    assert again.to_npz_bytes() == model.to_npz_bytes()


@pytest.mark.slow
def test_beta_weighting_keeps_a_transient_out_of_the_map():
    """Mapping with β (BetaWeighting) on frames with a moving fish: the map's render is
    closer to the clean frames on the static pixels than mapping without β."""
    from stages.splat.gaussians import GaussianMap, LearningRates, init_arrays
    from stages.splat.mapping import BetaWeighting, MapParams, optimise
    from stages.splat.loop import inv
    from stages.splat.losses import psnr

    arrays, frames, clean, masks = _scene_with_fish(n_frames=6, seed=3)
    poses = {}
    for f in frames:
        from tests.splat_synth import T_world_cam

        poses[f.name] = inv(T_world_cam(0.1 * f.index, 0.05 * f.index))
    results = {}
    for mode in ("off", "beta"):
        P, C = [], []
        for f in frames:
            pts, col = f.backproject(inv(poses[f.name]), 2)
            P.append(pts)
            C.append(np.full_like(col, 0.5))    # grey start: colours are learned
        gmap = GaussianMap(init_arrays(np.concatenate(P)[::3], np.concatenate(C)[::3], 0.5, 3),
                           LearningRates(1.6e-4 * 2, 5e-3, 5e-2, 1e-2))
        w = BetaWeighting(BetaModel(frames[0].feats.shape[-1], BetaParams(lr=3e-3))) if mode == "beta" else None
        optimise(gmap, frames, poses, 400, MapParams(lambda_depth_tv=0.0, densify_every=10**6, backend="cpu"),
                 np.random.default_rng(0), 0, torch.zeros(3), weights=w)
        from stages.render import render

        vals = []
        with torch.no_grad():
            for f, c, m in zip(frames, clean, masks):
                out = render(gmap.detached(), f.camera, torch.as_tensor(poses[f.name], dtype=torch.float32),
                             torch.zeros(3), backend="cpu")
                keep = torch.as_tensor(~m)
                vals.append(psnr(out.color.clamp(0, 1)[keep], c[keep]))
        results[mode] = float(np.mean(vals))
    print("static PSNR", results)
    assert results["beta"] > results["off"] + 0.5, results


def test_tracking_with_pixel_weights_ignores_a_transient():
    """A large fish covering part of the frame biases tracking; zero weights on it (what 1/β²
    tends to there) recover the pose better than the Huber weights alone."""
    from stages.splat.track import TrackParams, _pose, track_frame
    from tests import splat_synth as S

    arr = S.floor(5)
    T = S.T_world_cam(0.1, -0.05)
    f = S.make_frame(arr, T, backend="cpu")
    rgb = f.rgb.clone()
    rgb[5:40, 10:45] = torch.tensor([0.9, 0.2, 0.1])      # a fish filling a quarter of the view
    fish = torch.zeros(rgb.shape[:2], dtype=torch.bool)
    fish[5:40, 10:45] = True
    T0 = _pose(np.linalg.inv(T), np.array([0.04, -0.03, 0.02]), "xy_yaw")
    p = TrackParams(min_pixels=100, backend="cpu", dof="xy_yaw")
    errs = {}
    for name, w in (("none", None), ("weighted", (~fish).float() + 1e-3)):
        r = track_frame(S.gaussians_of(arr), f.camera, T0, rgb, torch.zeros(3), p, weight=w)
        errs[name] = float(np.linalg.norm(np.linalg.inv(r.T_cam_world)[:3, 3] - T[:3, 3]))
    assert errs["weighted"] < 2e-3 and errs["weighted"] < 0.5 * errs["none"], errs


def test_beta_at_its_floor_still_learns():
    """β that starts at its floor (the MLP's output far negative) still rises on a transient:
    the floor is soft (β_min + Softplus); a hard clip has no gradient there and stays put."""
    _, frames, clean, masks = _scene_with_fish(seed=1)
    model = BetaModel(frames[0].feats.shape[-1], BetaParams(lr=3e-3))
    with torch.no_grad():
        model.net.fc2.bias.fill_(-6.0)
    f = frames[0]
    b0 = model.beta_image(f.feats, tuple(f.rgb.shape[:2])).numpy()
    assert b0.max() < 0.105
    alpha = torch.ones(f.rgb.shape[:2])
    for step in range(300):
        k = step % len(frames)
        model.step(frames[k].feats, clean[k], frames[k].rgb, alpha, step)
    scores = np.concatenate([model.beta_image(g.feats, tuple(g.rgb.shape[:2])).numpy().ravel() for g in frames])
    labels = np.concatenate([m.ravel() for m in masks])
    assert scores[labels].mean() > 0.15 and auc(scores, labels) > 0.8


def test_beta_with_the_l1_residual_also_finds_the_transient():
    """uncertainty.residual=l1 (NeRF-W's squared colour error instead of L'_SSIM)."""
    _, frames, clean, masks = _scene_with_fish(seed=2)
    model = BetaModel(frames[0].feats.shape[-1], BetaParams(lr=3e-3, residual="l1"))
    alpha = torch.ones(frames[0].rgb.shape[:2])
    for step in range(150):
        k = step % len(frames)
        model.step(frames[k].feats, clean[k], frames[k].rgb, alpha, step)
    scores = np.concatenate([model.beta_image(f.feats, tuple(f.rgb.shape[:2])).numpy().ravel() for f in frames])
    labels = np.concatenate([m.ravel() for m in masks])
    assert auc(scores, labels) > 0.85 and scores[labels].mean() > 2 * scores[~labels].mean()


def test_static_pixel_psnr_and_the_per_kind_beta_auc():
    """evaluate_render's distractor figures: PSNR over the static pixels only, β's AUC over
    all distractor pixels and per kind (each kind against the static pixels alone)."""
    import pandas as pd

    from stages.splat.evaluate import distractor_figures, psnr_where
    from stages.splat.losses import psnr

    g = torch.Generator().manual_seed(0)
    target = torch.rand(8, 10, 3, generator=g)
    pred = target.clone()
    pred[:2] = 1.0 - pred[:2]                    # rows 0-1 are a "fish": badly rendered
    static = np.ones((8, 10), bool)
    static[:2] = False
    assert psnr_where(pred, target, static) == float("inf")
    assert psnr_where(pred, target, ~static) == pytest.approx(psnr(pred[:2], target[:2]))
    assert np.isnan(psnr_where(pred, target, np.zeros((8, 10), bool)))

    fish, shadow = ~static, np.zeros((8, 10), bool)
    shadow[2:4] = True
    beta = np.where(fish, 0.9, 0.1)   # β finds the fish, not the shadow
    st = static & ~shadow
    labels = [{"any": (fish | shadow).ravel(), "transient": fish.ravel(), "shadow": shadow.ravel(), "static": st.ravel()}]
    df = pd.DataFrame({"heldout": [False], "psnr_static_db": [30.0], "distractor_frac": [0.4]})
    f = distractor_figures(df, {"x": {}}, object(), [beta.ravel()], labels)
    assert f["beta_auc_transient"] == pytest.approx(1.0) and f["beta_auc_shadow"] == pytest.approx(0.5)
    assert f["psnr_static_db"] == 30.0 and f["psnr_static_heldout_db"] is None
    assert f["beta_mean_distractor"] == pytest.approx((0.9 * 20 + 0.1 * 20) / 40)
    none = distractor_figures(df, {}, None, [], [])
    assert none["beta_auc"].startswith("n/a (the survey has no truth/distractors")
