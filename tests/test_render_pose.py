"""Camera tracking through the renderer: recover a perturbed pose from the render."""
from __future__ import annotations

import math

import pytest
import torch

from stages.render import Camera, Gaussians, render, se3_exp
from stages.render.cpu import load_extension
from storage.errors import RenderError


def textured_plane(n_side: int = 60, depth_m: float = 2.0, seed: int = 0):
    """A ~2.4 m x 1.6 m seafloor patch 2 m in front of the camera: n_side^2 Gaussians on a
    jittered grid with mild relief and a multi-frequency colour texture."""
    g = torch.Generator().manual_seed(seed)
    u = torch.linspace(-1.2, 1.2, n_side)
    v = torch.linspace(-0.8, 0.8, int(n_side * 2 / 3))
    yy, xx = torch.meshgrid(v, u, indexing="ij")
    x = xx.flatten() + 0.01 * torch.randn(xx.numel(), generator=g)
    y = yy.flatten() + 0.01 * torch.randn(xx.numel(), generator=g)
    z = depth_m + 0.1 * torch.sin(3 * x) * torch.cos(4 * y)
    col = 0.5 + 0.45 * torch.stack([torch.sin(9 * x) * torch.cos(7 * y), torch.sin(13 * y + 1),
                                    torch.cos(11 * x + 5 * y)], -1)
    n = x.numel()
    spacing = 2.4 / n_side
    return Gaussians(torch.stack([x, y, z], -1), torch.full((n, 1), math.log(0.7 * spacing)),
                     torch.full((n, 1), 2.0), col.clamp(0, 1))


def test_pose_recovery_5cm_2deg():
    try:
        load_extension()
        backend = "cpu"
    except RenderError:  # pragma: no cover - no compiler: slower, same maths
        backend = "reference"
    cam = Camera(fx=100.0, fy=100.0, cx=64.0, cy=48.0, width=128, height=96)
    gs = textured_plane()
    bg = torch.zeros(3)
    T_true = torch.eye(4)
    target = render(gs, cam, T_true, bg, backend=backend).color.detach()
    # Perturb by 5 cm and 2 degrees about oblique axes (camera frame, left-multiplied).
    rho = 0.05 * torch.nn.functional.normalize(torch.tensor([1.0, -0.6, 0.4]), dim=0)
    phi = math.radians(2.0) * torch.nn.functional.normalize(torch.tensor([-0.3, 1.0, 0.5]), dim=0)
    T0 = se3_exp(torch.cat([rho, phi])) @ T_true
    delta = torch.zeros(6, requires_grad=True)
    opt = torch.optim.Adam([delta], lr=2e-3)
    steps = 300
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda k: 0.02 ** (k / steps))
    for _ in range(steps):
        opt.zero_grad()
        out = render(gs, cam, T0, bg, backend=backend, pose_delta=delta)
        loss = (out.color - target).abs().mean()
        loss.backward()
        opt.step()
        sched.step()
    T_est = se3_exp(delta.detach()) @ T0
    T_err = T_est @ torch.linalg.inv(T_true)
    trans_err_mm = 1e3 * float(T_err[:3, 3].norm())
    cos = ((torch.trace(T_err[:3, :3]) - 1) / 2).clamp(-1, 1)
    rot_err_deg = math.degrees(float(torch.arccos(cos)))
    assert trans_err_mm < 5.0, f"translation error {trans_err_mm:.2f} mm"
    assert rot_err_deg < 0.1, f"rotation error {rot_err_deg:.4f} deg"
