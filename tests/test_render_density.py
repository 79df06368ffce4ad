"""GradStats: the densification statistics accumulated from renders (gsplat convention)."""
from __future__ import annotations

import pytest
import torch

from storage.errors import RenderError
from stages.render import Camera, Gaussians, GradStats, render
from test_render_reference import random_scene

CAM = Camera(fx=40.0, fy=40.0, cx=24.0, cy=16.0, width=48, height=32)


def _render_backward(gs, T=None):
    params = [t.clone().requires_grad_(True) for t in gs]
    out = render(Gaussians(*params), CAM, torch.eye(4) if T is None else T, torch.zeros(3),
                 backend="reference")
    (out.color - 0.3).abs().mean().backward()
    return out


def test_update_accumulates_ndc_gradient_norms_counts_and_radii():
    gs = random_scene(40, CAM, 3)
    stats = GradStats(40)
    out1 = _render_backward(gs)
    T2 = torch.eye(4)
    T2[0, 3] = 0.05
    out2 = _render_backward(gs, T2)
    stats.update(out1, CAM)
    stats.update(out2, CAM)
    scale = torch.tensor([CAM.width / 2, CAM.height / 2])
    expect_sum = torch.zeros(40)
    expect_cnt = torch.zeros(40)
    expect_rad = torch.zeros(40)
    for out in (out1, out2):
        vis = out.radii > 0
        expect_sum[vis] += (out.means2d.grad[vis] * scale).norm(dim=-1)
        expect_cnt[vis] += 1
        expect_rad = torch.maximum(expect_rad, torch.where(vis, out.radii / 48.0, 0.0))
    assert expect_cnt.max() == 2 and (expect_cnt < 2).any()  # the scene tests both cases
    torch.testing.assert_close(stats.grad2d, expect_sum)
    torch.testing.assert_close(stats.count, expect_cnt)
    torch.testing.assert_close(stats.max_radius, expect_rad)
    mean = stats.mean_grad2d()
    torch.testing.assert_close(mean, expect_sum / expect_cnt.clamp_min(1))
    assert (mean[expect_cnt == 0] == 0).all()


def test_rows_follow_pruning_and_cloning_and_reset():
    gs = random_scene(40, CAM, 3)
    stats = GradStats(40)
    stats.update(_render_backward(gs), CAM)
    keep = torch.arange(40) % 3 != 0
    before = stats.grad2d.clone()
    stats.select(keep)
    torch.testing.assert_close(stats.grad2d, before[keep])
    stats.extend(5)
    assert stats.num == int(keep.sum()) + 5 and (stats.count[-5:] == 0).all()
    stats.reset()
    assert stats.grad2d.abs().sum() == 0 and stats.count.sum() == 0


def test_update_errors_name_the_fix():
    gs = random_scene(40, CAM, 3)
    stats = GradStats(40)
    with torch.no_grad():
        out = render(gs, CAM, torch.eye(4), torch.zeros(3), backend="reference")
    with pytest.raises(RenderError, match="call loss.backward"):
        stats.update(out, CAM)
    with pytest.raises(RenderError, match=r"select\(\)/extend\(\)"):
        GradStats(39).update(_render_backward(gs), CAM)
