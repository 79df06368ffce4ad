"""Camera tracking against the map: refine one frame's pose by photometric alignment.

MonoGS-style (Matsuki et al. 2024, "Gaussian Splatting SLAM", Sec. 3.3 and
``utils/slam_frontend.py`` ``tracking``): Adam on the se(3) increment of the pose with
separate rotation / translation learning rates, L1 on the pixels the map covers
(rendered alpha above a threshold), early stop when a step moves the pose by less than a
tolerance. The increment is the renderer's left twist ``pose_delta = [rho, phi]``
(``T_cam_world' = Exp(delta) T_cam_world``, :mod:`stages.render.se3`).

A refinement is rejected — the graph pose stands — when its final loss is not below the
initial one, when it moved the pose implausibly far, or when too few pixels are covered.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from stages.render import Camera, Gaussians, render, se3_exp

from .frames import downscale_camera, downscale_image
from .losses import l1


@dataclass(frozen=True)
class TrackParams:
    iterations: int = 100
    lr_rot: float = 3e-3
    lr_trans: float = 1e-3
    min_alpha: float = 0.95
    min_pixels: int = 500
    downscale: int = 2
    converged: float = 1e-4
    max_step_m: float = 0.5
    max_step_deg: float = 10.0
    backend: str = "auto"


@dataclass(frozen=True)
class TrackResult:
    T_cam_world: np.ndarray    # [4, 4] refined (== the initial pose when rejected)
    delta: np.ndarray          # [6] the left twist [rho, phi] found (camera frame)
    accepted: bool
    reason: str                # "" when accepted, else why not
    loss_initial: float
    loss_final: float
    iterations: int
    pixels: int                # covered pixels at the initial pose (tracking resolution)
    correction_m: float        # |translation| of the correction of the camera centre [m]
    correction_deg: float      # rotation angle of the correction [deg]


def _masked_l1(g: Gaussians, cam: Camera, T: torch.Tensor, target: torch.Tensor, bg: torch.Tensor,
               min_alpha: float, backend: str, delta: torch.Tensor | None = None):
    out = render(g, cam, T, bg, backend=backend, pose_delta=delta)
    mask = (out.alpha.detach() > min_alpha)
    w = mask.to(target.dtype)
    return l1(out.color, target, w), int(mask.sum())


def track_frame(g: Gaussians, camera: Camera, T_cam_world0: np.ndarray, target: torch.Tensor,
                background: torch.Tensor, p: TrackParams) -> TrackResult:
    """Refine ``T_cam_world0`` [4, 4] of the frame ``target`` [H, W, 3] against the map ``g``
    (detached Gaussians)."""
    cam = downscale_camera(camera, p.downscale)
    tgt = downscale_image(target, p.downscale)
    T0 = torch.as_tensor(np.asarray(T_cam_world0, np.float32))
    rho = torch.zeros(3, requires_grad=True)
    phi = torch.zeros(3, requires_grad=True)
    opt = torch.optim.Adam([{"params": [rho], "lr": p.lr_trans}, {"params": [phi], "lr": p.lr_rot}])
    with torch.no_grad():
        loss0, pix0 = _masked_l1(g, cam, T0, tgt, background, p.min_alpha, p.backend)
    loss0 = float(loss0)
    if pix0 < p.min_pixels:
        return TrackResult(np.asarray(T_cam_world0, np.float64), np.zeros(6), False,
                           f"map covers {pix0} px < track_min_pixels {p.min_pixels}", loss0, loss0, 0, pix0, 0.0, 0.0)
    prev = torch.zeros(6)
    it = 0
    for it in range(1, p.iterations + 1):
        opt.zero_grad(set_to_none=True)
        loss, pix = _masked_l1(g, cam, T0, tgt, background, p.min_alpha, p.backend, torch.cat([rho, phi]))
        if pix == 0:
            break
        loss.backward()
        opt.step()
        cur = torch.cat([rho, phi]).detach()
        step = float((cur - prev).norm())
        prev = cur
        if step < p.converged:
            break
    delta = torch.cat([rho, phi]).detach()
    with torch.no_grad():
        loss1, _ = _masked_l1(g, cam, T0, tgt, background, p.min_alpha, p.backend, delta)
    loss1 = float(loss1)
    E = se3_exp(delta.double()).numpy()
    T1 = E @ np.asarray(T_cam_world0, np.float64)
    # correction of the camera centre in the world: c = -R^T t for both poses
    c0 = -np.asarray(T_cam_world0)[:3, :3].T @ np.asarray(T_cam_world0)[:3, 3]
    c1 = -T1[:3, :3].T @ T1[:3, 3]
    dm = float(np.linalg.norm(c1 - c0))
    cos = np.clip((np.trace(E[:3, :3]) - 1) / 2, -1.0, 1.0)
    ddeg = float(math.degrees(math.acos(cos)))
    reason = ""
    if not math.isfinite(loss1) or loss1 >= loss0:
        reason = f"final loss {loss1:.5f} not below initial {loss0:.5f}"
    elif dm > p.max_step_m or ddeg > p.max_step_deg:
        reason = (f"correction {dm:.3f} m / {ddeg:.2f} deg beyond track_max_step_m {p.max_step_m} / "
                  f"track_max_step_deg {p.max_step_deg}")
    ok = reason == ""
    return TrackResult(T1 if ok else np.asarray(T_cam_world0, np.float64), delta.double().numpy(), ok, reason,
                       loss0, loss1, it, pix0, dm, ddeg)
