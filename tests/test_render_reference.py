"""Reference rasteriser against a brute-force per-pixel evaluation; float64 gradchecks."""
from __future__ import annotations

import math

import pytest
import torch

from stages.render import Camera, Gaussians, render, se3_exp
from stages.render.reference import pixel_centres, project_reference, tile_rects
from stages.render.types import ALPHA_MAX, ALPHA_MIN, T_MIN, TILE


def random_scene(n, camera, seed, dtype=torch.float32, depth=(1.0, 4.0), log_scale=(-4.0, -2.0),
                 behind=0.0, huge=0.0):
    """Gaussians in front of an identity camera, spread over (and a bit past) the image."""
    g = torch.Generator().manual_seed(seed)
    z = torch.empty(n, dtype=torch.float64).uniform_(*depth, generator=g)
    u = torch.empty(n, dtype=torch.float64).uniform_(-0.2, 1.2, generator=g) * camera.width
    v = torch.empty(n, dtype=torch.float64).uniform_(-0.2, 1.2, generator=g) * camera.height
    x = (u - camera.cx) / camera.fx * z
    y = (v - camera.cy) / camera.fy * z
    means = torch.stack([x, y, z], -1)
    ls = torch.empty(n, 1, dtype=torch.float64).uniform_(*log_scale, generator=g)
    if behind > 0:
        k = int(n * behind)
        means[:k, 2] = -means[:k, 2]  # behind the camera
    if huge > 0:
        k = int(n * huge)
        ls[-k:] = math.log(0.5)  # hundreds of px wide
    op = torch.empty(n, 1, dtype=torch.float64).uniform_(-2.0, 4.0, generator=g)
    col = torch.rand(n, 3, dtype=torch.float64, generator=g)
    return Gaussians(*(t.to(dtype) for t in (means, ls, op, col)))


def brute_force(gs: Gaussians, camera: Camera, T: torch.Tensor, bg: torch.Tensor):
    """Every pixel against every Gaussian in depth order, no tiles in the loop: the tile
    rule enters only as "pixel's tile inside the Gaussian's 3-sigma tile rectangle"."""
    rot, t = T[:3, :3], T[:3, 3]
    proj = project_reference(gs.means, gs.log_scales, rot, t, camera)
    opac = torch.sigmoid(gs.opacity_logits[:, 0])
    pu, pv = pixel_centres(camera, gs.means.dtype)
    ti, tj = (pu // TILE).long(), (pv // TILE).long()
    x0, x1, y0, y1 = tile_rects(proj.means2d, proj.radii, camera)
    T_ = torch.ones_like(pu)
    done = torch.zeros_like(pu, dtype=torch.bool)
    color = torch.zeros(*pu.shape, 3, dtype=pu.dtype)
    depth = torch.zeros_like(pu)
    alpha_sum = torch.zeros_like(pu)
    order = torch.sort(proj.depths, stable=True).indices
    for i in order.tolist():
        if proj.radii[i] <= 0:
            continue
        A, B, C = proj.conics[i]
        dx, dy = pu - proj.means2d[i, 0], pv - proj.means2d[i, 1]
        q = A * dx * dx + 2 * B * dx * dy + C * dy * dy
        a = torch.clamp(opac[i] * torch.exp(-0.5 * q), max=ALPHA_MAX)
        inside = (ti >= x0[i]) & (ti < x1[i]) & (tj >= y0[i]) & (tj < y1[i])
        ok = inside & (a >= ALPHA_MIN) & (q >= 0) & ~done
        t_next = T_ * (1 - a)
        stop = ok & (t_next < T_MIN)
        done = done | stop
        ok = ok & ~stop
        a = torch.where(ok, a, torch.zeros_like(a))
        w = a * T_
        color = color + w[..., None] * gs.colors[i]
        depth = depth + w * proj.depths[i]
        alpha_sum = alpha_sum + w
        T_ = T_ * (1 - a)
    color = color + T_[..., None] * bg
    return color, depth, alpha_sum


def small_camera(w=40, h=28):
    return Camera(fx=30.0, fy=30.0, cx=w / 2, cy=h / 2, width=w, height=h)


@pytest.mark.parametrize("seed,n", [(0, 1), (1, 7), (2, 40), (3, 120)])
def test_reference_matches_brute_force(seed, n):
    cam = small_camera()
    gs = random_scene(n, cam, seed, dtype=torch.float64, log_scale=(-3.5, -1.5), behind=0.1,
                      huge=0.05)
    T = torch.eye(4, dtype=torch.float64)
    bg = torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64)
    out = render(gs, cam, T, bg, backend="reference")
    c, d, a = brute_force(gs, cam, T, bg)
    torch.testing.assert_close(out.color, c, rtol=0, atol=1e-12)
    torch.testing.assert_close(out.depth, d, rtol=0, atol=1e-12)
    torch.testing.assert_close(out.alpha, a, rtol=0, atol=1e-12)
    assert (out.radii[gs.means[:, 2] < 0] == 0).all()


def test_reference_opaque_gaussian_clamps_and_stops_early():
    cam = small_camera(16, 16)
    # Three big Gaussians on the optical axis: the front one clamps at alpha 0.99 (T 0.01),
    # the middle one (opacity 0.5) leaves T = 0.005, the back one would push T to 5e-5 <
    # 1e-4 and is skipped.
    means = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 2.0], [0.0, 0.0, 3.0]])
    logits = torch.tensor([[10.0], [0.0], [10.0]])
    gs = Gaussians(means, torch.full((3, 1), math.log(0.5)), logits, torch.eye(3))
    out = render(gs, cam, torch.eye(4), torch.zeros(3), backend="reference")
    r, g, b = out.color[8, 8].tolist()
    assert r == pytest.approx(0.99, rel=1e-6)
    assert g == pytest.approx(0.01 * 0.5, rel=1e-2)
    assert b == 0.0
    assert out.alpha[8, 8].item() == pytest.approx(r + g, rel=1e-6)
    assert out.depth[8, 8].item() == pytest.approx(r * 1.0 + g * 2.0, rel=1e-6)


def test_gradcheck_reference_float64():
    cam = small_camera(20, 18)
    gs = random_scene(6, cam, 5, dtype=torch.float64, log_scale=(-2.5, -1.8))
    bg = torch.tensor([0.3, 0.1, 0.7], dtype=torch.float64)
    T = torch.eye(4, dtype=torch.float64)
    wc, wd, wa = (torch.rand(18, 20, 3, dtype=torch.float64), torch.rand(18, 20, dtype=torch.float64),
                  torch.rand(18, 20, dtype=torch.float64))

    def f(means, ls, op, col, delta):
        out = render(Gaussians(means, ls, op, col), cam, T, bg, backend="reference",
                     pose_delta=delta)
        return (out.color * wc).sum() + (out.depth * wd).sum() + (out.alpha * wa).sum()

    delta = torch.tensor([0.01, -0.02, 0.015, 0.01, 0.02, -0.01], dtype=torch.float64)
    args = [t.clone().requires_grad_(True) for t in (*gs, delta)]
    assert torch.autograd.gradcheck(f, args, eps=1e-6, atol=1e-6, rtol=1e-4)


@pytest.mark.parametrize("phi_scale", [0.0, 1e-4, 0.3])
def test_se3_exp_is_a_rigid_transform_and_matches_first_order(phi_scale):
    xi = torch.tensor([0.1, -0.2, 0.3, 1.0, -2.0, 0.5], dtype=torch.float64)
    xi[3:] *= phi_scale
    T = se3_exp(xi)
    R = T[:3, :3]
    torch.testing.assert_close(R @ R.T, torch.eye(3, dtype=torch.float64), atol=1e-12, rtol=0)
    assert torch.linalg.det(R) > 0
    assert torch.autograd.gradcheck(se3_exp, (xi.clone().requires_grad_(True),))
    # Rotation vector equals the axis-angle of R (Rodrigues).
    if phi_scale > 0:
        ang = torch.arccos(((torch.trace(R) - 1) / 2).clamp(-1, 1))
        torch.testing.assert_close(ang, xi[3:].norm(), atol=1e-9, rtol=0)


@pytest.mark.parametrize("scale", [0.0, 1e-6, 1e-2, 0.5, 2.0])
def test_se3_exp_matches_the_closed_form_of_the_navigation_stages(scale):
    """The renderer's matrix-exponential Exp equals stages.geometry's Rodrigues form
    (itself checked against gtsam.Pose3.Expmap, GTSAM's order [phi, rho]), from tiny to
    large rotations."""
    import numpy as np

    from stages.geometry import se3_exp as se3_exp_np

    rng = np.random.default_rng(7)
    for _ in range(20):
        xi = rng.normal(size=6) * scale
        got = se3_exp(torch.from_numpy(xi)).numpy()
        np.testing.assert_allclose(got, se3_exp_np(np.r_[xi[3:], xi[:3]]), atol=1e-11, rtol=0)
