"""gsplat backend (CUDA): gsplat.rasterization with isotropic scales and identity quats.

gsplat (nerfstudio-project/gsplat, gsplat/rendering.py ``rasterization``) implements the
same 3DGS model; differences from the reference, stated for the agreement test: alpha is
clamped at 0.999 (ours 0.99), and its radius / culling details differ slightly
(opacity-aware in recent versions). Depth uses render_mode "RGB+D" = sum_i w_i z_i.
"""
from __future__ import annotations

import torch

from storage.errors import RenderError

from .types import LOWPASS, Camera, Gaussians, Render


def render_gsplat(gaussians: Gaussians, camera: Camera, T_cam_world: torch.Tensor,
                  background: torch.Tensor) -> Render:
    if not torch.cuda.is_available():
        raise RenderError("gsplat backend needs CUDA; torch.cuda.is_available() is False")
    try:
        from gsplat import rasterization
    except ImportError as exc:
        raise RenderError(f"gsplat backend needs the gsplat package: {exc}") from exc
    dev = torch.device("cuda")
    means = gaussians.means.to(dev)
    n = means.shape[0]
    scales = torch.exp(gaussians.log_scales.to(dev)).expand(n, 3)  # [N, 3] isotropic
    quats = torch.zeros(n, 4, device=dev, dtype=means.dtype)
    quats[:, 0] = 1.0  # identity rotation, wxyz
    opac = torch.sigmoid(gaussians.opacity_logits.to(dev)[:, 0])  # [N]
    K = torch.tensor([[camera.fx, 0.0, camera.cx], [0.0, camera.fy, camera.cy],
                      [0.0, 0.0, 1.0]], device=dev, dtype=means.dtype)
    bg = torch.cat([background.to(dev), background.new_zeros(1).to(dev)])  # depth bg = 0
    colors, alphas, meta = rasterization(
        means, quats, scales, opac, gaussians.colors.to(dev), T_cam_world.to(dev)[None],
        K[None], camera.width, camera.height, near_plane=camera.near, far_plane=camera.far,
        eps2d=LOWPASS, packed=False, tile_size=16, backgrounds=bg[None],
        render_mode="RGB+D",
    )
    means2d = meta["means2d"][0] if meta["means2d"].dim() == 3 else meta["means2d"]
    if means2d.requires_grad:
        meta["means2d"].retain_grad()
        means2d = meta["means2d"]  # keep the graph node itself so .grad is filled
    radii = meta["radii"][0]
    if radii.dim() == 2:  # newer gsplat: per-axis radii [N, 2]
        radii = radii.max(dim=-1).values
    return Render(colors[0, ..., :3], colors[0, ..., 3], alphas[0, ..., 0], means2d,
                  radii.to(torch.int32), "gsplat")
