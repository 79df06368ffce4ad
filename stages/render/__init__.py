"""Differentiable rasteriser for isotropic 3D Gaussians (docs/ARCHITECTURE.md
"Rendering without a GPU").

Backends behind one function, :func:`render`:

- ``"reference"``: pure PyTorch, tiled, autograd (the oracle; float32 or float64).
- ``"cpu"``: C++ / OpenMP kernels with hand-written backward, built at first use and
  cached (float32 only). Runtime dispatch between AVX-512, AVX2 and generic code.
- ``"gsplat"``: gsplat's ``rasterization`` on CUDA.
- ``"auto"``: gsplat when CUDA and gsplat are present and the inputs live on CUDA, else
  cpu, else (loud WARNING) reference.

Conventions: camera frame OpenCV (x right, y down, z forward); ``T_cam_world`` maps world
points into the camera. The pose increment ``pose_delta = [rho, phi]`` (translation
first, rotation second, both in the camera frame) is applied on the left:
``T_cam_world_used = Exp(pose_delta) @ T_cam_world`` (see :mod:`stages.render.se3`).
Opacity = sigmoid(opacity_logits); colours are used without activation. Depth is the
expected depth sum_i w_i z_i (not divided by alpha); alpha = sum_i w_i = 1 - T_final.
Pixel (i, j) has its centre at (i + 0.5, j + 0.5). At the alpha clamp
alpha = min(0.99, o G) the gradient is zero where o G > 0.99 (autograd's convention, kept
by the cpu kernels; 3DGS's CUDA code passes it through): see :mod:`.reference`.
"""
from __future__ import annotations

import logging
from typing import Optional

import torch

from storage.errors import RenderError

from .reference import project_reference, rasterize_reference
from .se3 import se3_exp
from .density import GradStats
from .types import Camera, Gaussians, Projected, Render

__all__ = ["Camera", "Gaussians", "GradStats", "Projected", "Render", "render", "se3_exp",
           "BACKENDS"]

logger = logging.getLogger(__name__)

BACKENDS = ("auto", "reference", "cpu", "gsplat")


def render(
    gaussians: Gaussians,
    camera: Camera,
    T_cam_world: torch.Tensor,  # [4, 4]
    background: torch.Tensor,  # [3]
    backend: str = "auto",
    pose_delta: Optional[torch.Tensor] = None,  # [6] se(3) [rho, phi], camera frame
) -> Render:
    """Render ``gaussians`` seen from ``camera`` at ``Exp(pose_delta) @ T_cam_world``.

    Returns a :class:`Render` with color [H, W, 3], expected depth [H, W], alpha [H, W],
    the projected means [N, 2] (``retain_grad`` set when they require grad) and the
    integer radii [N] (0 = culled). Gradients reach every Gaussian parameter,
    ``T_cam_world`` and ``pose_delta``.
    """
    if backend not in BACKENDS:
        raise RenderError(f"unknown render backend {backend!r}; choose one of {BACKENDS}")
    camera.validate()
    _check_inputs(gaussians, T_cam_world, background, pose_delta)
    T = T_cam_world
    if pose_delta is not None:
        T = se3_exp(pose_delta) @ T_cam_world  # [4, 4] left-multiplied increment
    rot, trans = T[:3, :3], T[:3, 3]  # [3, 3], [3]
    chosen = _choose(backend, gaussians)
    if chosen == "gsplat":
        from .gsplat_backend import render_gsplat

        return render_gsplat(gaussians, camera, T, background)
    if chosen == "cpu":
        from .cpu import project_cpu, rasterize_cpu

        proj = project_cpu(gaussians.means, gaussians.log_scales, rot, trans, camera)
        raster = rasterize_cpu
    else:
        proj = project_reference(gaussians.means, gaussians.log_scales, rot, trans, camera)
        raster = rasterize_reference
    if proj.means2d.requires_grad:
        proj.means2d.retain_grad()
    opac = torch.sigmoid(gaussians.opacity_logits[:, 0])  # [N]
    color, depth, alpha = raster(proj, opac, gaussians.colors, background, camera)
    return Render(color, depth, alpha, proj.means2d, proj.radii, chosen)


def _choose(backend: str, gaussians: Gaussians) -> str:
    if backend == "gsplat":
        if not torch.cuda.is_available():
            raise RenderError("gsplat backend needs CUDA; torch.cuda.is_available() is False")
        return "gsplat"
    if backend == "cpu":
        from .cpu import load_extension

        load_extension()  # raises RenderError when the build fails
        return "cpu"
    if backend == "reference":
        return "reference"
    # auto
    if gaussians.means.is_cuda and _gsplat_importable():
        return "gsplat"
    if gaussians.means.dtype != torch.float32:
        logger.info("auto backend: dtype %s -> reference (cpu is float32 only)",
                    gaussians.means.dtype)
        return "reference"
    try:
        from .cpu import load_extension

        load_extension()
        return "cpu"
    except RenderError as exc:
        logger.warning("cpu render backend unavailable, falling back to the slow "
                       "reference backend: %s", exc)
        return "reference"


def _gsplat_importable() -> bool:
    try:
        import gsplat  # noqa: F401
    except Exception:  # pragma: no cover - depends on the machine
        return False
    return True


def _check_inputs(g: Gaussians, T: torch.Tensor, bg: torch.Tensor, delta) -> None:
    n = g.means.shape[0] if g.means.dim() == 2 else -1
    expect = {"means": (n, 3), "log_scales": (n, 1), "opacity_logits": (n, 1), "colors": (n, 3)}
    for name, shape in expect.items():
        t = getattr(g, name)
        if tuple(t.shape) != shape or n < 0:
            raise RenderError(f"Gaussians.{name} must have shape [N, {shape[1]}] with "
                              f"N = means.shape[0]; got {tuple(t.shape)} (means "
                              f"{tuple(g.means.shape)})")
        if not t.is_floating_point():
            raise RenderError(f"Gaussians.{name} must be floating point, got {t.dtype}")
    if tuple(T.shape) != (4, 4):
        raise RenderError(f"T_cam_world must be [4, 4], got {tuple(T.shape)}")
    if tuple(bg.shape) != (3,):
        raise RenderError(f"background must be [3], got {tuple(bg.shape)}")
    if delta is not None and tuple(delta.shape) != (6,):
        raise RenderError(f"pose_delta must be [6] = [rho, phi], got {tuple(delta.shape)}")
