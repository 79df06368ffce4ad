"""The per-frame anchor of a depth prediction to measured points (stages/monodepth/anchor.py)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from stages.monodepth import anchor

K = np.array([[200.0, 0, 159.5], [0, 200.0, 89.5], [0, 0, 1]])
W, H = 320, 180


def _plane_depth(n):
    """Depth of the plane n·X = 1 (camera frame) at every pixel: 1/z = n·(x̄, ȳ, 1)."""
    xb, yb = anchor.normalised(K, np.arange(W)[None, :], np.arange(H)[:, None])
    return 1.0 / (n[0] * xb + n[1] * yb + n[2])


def _relief():
    v, u = np.mgrid[0:H, 0:W]
    return 0.04 * np.sin(u / 17.0) * np.cos(v / 13.0)


def _points(depth, n, rng, lo=(0, 0), hi=(W - 1, H - 1)):
    uv = np.column_stack([rng.uniform(lo[0], hi[0], n), rng.uniform(lo[1], hi[1], n)])
    return uv, anchor.sample(depth, uv)


def test_plane_anchor_recovers_a_tilted_plane_under_the_networks_relief():
    """The prediction has the true relief on a wrong (level, too far) plane; 60 measured points on
    the true tilted plane + relief, 20 % of them gross outliers: the anchored map has the truth's
    plane, to well under the relief's size."""
    rng = np.random.default_rng(0)
    truth = _plane_depth((0.08, -0.12, 0.55)) + _relief()
    pred = 1.15 * (_plane_depth((0.0, 0.0, 0.55)) + _relief())
    uv, z = _points(truth, 60, rng)
    bad = rng.random(60) < 0.2
    z[bad] *= rng.uniform(1.3, 2.0, bad.sum())
    a = anchor.fit(pred, K, uv, z)
    assert a.kind == "plane" and a.why == ""
    out = anchor.apply(pred, a.coef, K)
    err = np.abs(out - truth) / truth
    before = np.abs(pred - truth) / truth
    assert float(err.mean()) < 0.01 < 0.1 < float(before.mean())
    assert a.points <= 60 - bad.sum() + 2       # the outliers got no vote


def test_unapply_undoes_apply():
    pred = _plane_depth((0.0, 0.0, 0.6)) + _relief()
    pred[10:20, 30:40] = 0.0
    coef = (0.9, 0.05, 0.1, -0.07)
    out = anchor.apply(pred, coef, K)
    back = anchor.unapply(out, coef, K)
    assert np.all(back[pred == 0] == 0)
    np.testing.assert_allclose(back[pred > 0], pred[pred > 0], rtol=1e-5)
    assert np.abs(out[pred > 0] - pred[pred > 0]).max() > 0.01   # the anchor did change the map


def test_scale_is_the_fallback_for_few_or_clustered_points_and_none_below_that():
    rng = np.random.default_rng(2)
    truth = 1.2 * (_plane_depth((0.0, 0.0, 0.55)) + _relief())
    pred = _plane_depth((0.0, 0.0, 0.55)) + _relief()
    uv, z = _points(truth, 12, rng)
    a = anchor.fit(pred, K, uv, z, min_points=30)
    assert a.kind == "scale" and "12 points" in a.why
    assert 1.0 / a.coef[0] == pytest.approx(1.2, rel=1e-6)
    # 80 points, all in one corner: a plane would be extrapolated over the image
    uv, z = _points(truth, 80, rng, lo=(0, 0), hi=(30, 20))
    a = anchor.fit(pred, K, uv, z)
    assert a.kind == "scale" and "clustered" in a.why
    uv, z = _points(truth, 3, rng)
    a = anchor.fit(pred, K, uv, z, min_scale_points=5)
    assert a.kind == "none" and a.coef == anchor.IDENTITY


def test_an_extrapolated_tilt_past_max_ratio_is_refused():
    """Points on a steep slope in the middle of the view: the plane they call for changes the depth
    at a corner by more than max_ratio, so only a scale is taken."""
    rng = np.random.default_rng(3)
    truth = _plane_depth((0.4, 0.0, 0.55))       # d'/d = 0.55 / (0.55 + 0.4 x̄): 2.4 at the left edge
    pred = _plane_depth((0.0, 0.0, 0.55))
    uv, z = _points(truth, 60, rng, lo=(120, 40), hi=(200, 140))
    a = anchor.fit(pred, K, uv, z, min_spread=0.05, max_ratio=1.5)
    assert a.kind == "scale" and "out of bounds" in a.why
    a = anchor.fit(pred, K, uv, z, min_spread=0.05, max_ratio=10.0)
    assert a.kind == "plane"


def test_points_off_the_prediction_are_ignored():
    rng = np.random.default_rng(4)
    pred = _plane_depth((0.0, 0.0, 0.5))
    pred[:, : W // 2] = 0.0                      # the left half invalid
    uv, z = _points(2.0 * pred, 40, rng)
    uv = np.vstack([uv, [[-5.0, 10.0], [W + 3.0, 20.0]]])
    z = np.concatenate([z, [1.0, 1.0]])
    a = anchor.fit(pred, K, uv, z, kind="scale")
    assert a.kind == "scale" and a.points == int((anchor.sample(pred, uv) > 0).sum())
    assert 1.0 / a.coef[0] == pytest.approx(2.0, rel=1e-6)


def test_the_monodepth_stage_anchors_to_the_reference_and_keeps_the_raw_output_recoverable(tmp_path):
    """End to end on a small synthetic survey: frames with pseudo-GT points get a reference anchor,
    turning it off reuses the trained model (inference-only knob) and gives the DVL anchor, and
    the raw network output undone from either written map is the same."""
    from test_monodepth import run_upstream

    from flows.nodes.evaluate import evaluation_depth
    from flows.nodes.monodepth import monodepth_stages
    from stages.monodepth.config import MonodepthSection
    from storage import formats

    ctx, ing, rect = run_upstream(tmp_path, 8)
    cfg = MonodepthSection(max_epochs=2, random_init_hidden=48, input_width=56, split_block_frames=2,
                           reference_anchor_min_points=8)
    on = monodepth_stages(ctx, cfg, ing, rect)
    off = monodepth_stages(ctx, cfg.model_copy(update={"reference_anchor": "off"}), ing, rect)
    assert off["monodepth.train"].digest == on["monodepth.train"].digest     # the model is reused
    # this survey's 56x28 model input is under the default AlexNet encoder's 31 px: random init, said so
    assert on["monodepth.train"].figures["trained"] is True
    assert "encoder unavailable" in on["monodepth.train"].figures["model_source"]
    assert off["monodepth"].digest != on["monodepth"].digest
    pg = formats.read_table(on["monodepth.pseudo_gt"].path("frames.parquet")).set_index("name")
    a = formats.read_table(on["monodepth"].path("frames.parquet")).set_index("name")
    b = formats.read_table(off["monodepth"].path("frames.parquet")).set_index("name")
    with_points = pg.index[pg["ok"]]
    assert len(with_points) >= 4
    assert set(a.loc[with_points, "anchor"]) <= {"plane", "scale"} and set(b["anchor"]) <= {"dvl", "none"}
    f = on["monodepth"].figures
    assert f["reference_plane_frames"] + f["reference_scale_frames"] == len(with_points)
    assert "reference points" in f["depth_source"]
    rect_df = formats.read_table(rect.path("frames.parquet")).set_index("name")
    for n in with_points[:3]:
        K = np.asarray(formats.read_json(Path(rect_df.loc[n, "artifact"]) / "intrinsics.json")["crop"]["K"])
        da = formats.read_exr(on["monodepth"].path(a.loc[n, "depth"]))
        db = formats.read_exr(off["monodepth"].path(b.loc[n, "depth"]))
        raw_a = anchor.unapply(da, a.loc[n, "anchor_coef"], K)
        raw_b = anchor.unapply(db, b.loc[n, "anchor_coef"], K) if b.loc[n, "anchor"] != "none" else db
        both = (raw_a > 0) & (raw_b > 0)
        assert both.mean() > 0.9
        np.testing.assert_allclose(raw_a[both], raw_b[both], rtol=1e-4)
    ev_on = evaluation_depth(ctx, ing, rect, on)["evaluate_depth"].figures
    ev_off = evaluation_depth(ctx, ing, rect, off)["evaluate_depth"].figures
    assert ev_on["absrel_model_raw"] == pytest.approx(ev_off["absrel_model_raw"], abs=2e-4)
    assert ev_on["absrel_model_dvl_anchor"] == pytest.approx(ev_off["absrel_model"], abs=2e-4)


def test_the_anchored_training_loss_ignores_scale_and_plane_but_not_relief():
    """train_loss(anchored): a prediction off by a scale and a plane in inverse depth costs next
    to nothing (the anchor removes both, as at inference: the scale from the geometric-mean ratio,
    so not exactly when both are off), a wrong relief still costs, and the loss is differentiable
    through the closed-form fit."""
    import torch

    from stages.monodepth.train import silog_loss, train_loss

    H2, W2 = 30, 40
    v, u = torch.meshgrid(torch.linspace(-0.5, 0.5, H2, dtype=torch.float64),
                          torch.linspace(-0.5, 0.5, W2, dtype=torch.float64), indexing="ij")
    relief = 0.05 * torch.sin(u * 20) * torch.cos(v * 15)
    target = (1.8 + relief)[None].repeat(2, 1, 1)
    mask = torch.ones_like(target, dtype=torch.bool)
    mask[1, :5] = False
    off = 1.0 / (0.7 / target + 0.02 + 0.05 * u - 0.03 * v)      # scale + plane in inverse depth
    raw = float(silog_loss(off, target, mask, 0.5))
    assert raw > 0.01 and float(train_loss(off, target, mask, 0.5, anchored=True)) < 0.1 * raw
    scaled = 1.3 * target                                         # a scale alone: removed exactly
    assert float(train_loss(scaled, target, mask, 0.5, anchored=True)) < 1e-5
    flat = torch.full_like(target, 1.8).requires_grad_()          # no relief at all
    loss = train_loss(flat, target, mask, 0.5, anchored=True)
    assert float(loss.detach()) > 0.005
    loss.backward()
    assert torch.isfinite(flat.grad).all() and float(flat.grad.abs().max()) > 0
