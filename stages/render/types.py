"""Named inputs and outputs of the renderer, and the constants of the 3DGS model."""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, Optional

import torch

from storage.errors import RenderError

# --- constants of the rasterisation model (Kerbl et al. 2023, 3DGS reference CUDA code,
# diff-gaussian-rasterization/cuda_rasterizer/{forward,auxiliary.h}) ------------------
TILE = 16  # [px] tile edge (BLOCK_X = BLOCK_Y = 16)
LOWPASS = 0.3  # [px^2] added to the 2D covariance diagonal (forward.cu computeCov2D)
ALPHA_MAX = 0.99  # alpha clamp (forward.cu renderCUDA: min(0.99f, con_o.w * exp(power)))
ALPHA_MIN = 1.0 / 255.0  # Gaussians with alpha below this are skipped at a pixel
T_MIN = 1e-4  # compositing stops before the Gaussian that would push T below this
SIGMA_EXTENT = 3.0  # radius = ceil(3 sqrt(lambda_max)) (forward.cu preprocessCUDA)
EIG_FLOOR = 0.1  # lambda = mid +- sqrt(max(0.1, mid^2 - det)) (forward.cu preprocessCUDA)
FOV_CLAMP = 0.3  # gsplat persp_proj: |x/z| clamped to the FOV plus 0.3 tan(fov/2)


class Gaussians(NamedTuple):
    """Isotropic Gaussians, SH degree 0 (docs/ARCHITECTURE.md "Conventions").

    ``colors`` are used as they are (linear RGB, no activation; keep them in [0, 1]
    or apply a sigmoid before calling). Opacity = sigmoid(opacity_logits).
    """

    means: torch.Tensor  # [N, 3] world frame, m
    log_scales: torch.Tensor  # [N, 1] log of the standard deviation, log m
    opacity_logits: torch.Tensor  # [N, 1]
    colors: torch.Tensor  # [N, 3]

    @property
    def num(self) -> int:
        return int(self.means.shape[0])


@dataclass(frozen=True)
class Camera:
    """Pinhole camera; pixel (i, j) has its centre at (i + 0.5, j + 0.5) (gsplat's
    convention), so u = fx x / z + cx with the image corner at 0."""

    fx: float  # [px]
    fy: float  # [px]
    cx: float  # [px]
    cy: float  # [px]
    width: int  # [px]
    height: int  # [px]
    near: float = 0.05  # [m] Gaussians with z < near are culled
    far: float = 1000.0  # [m] Gaussians with z > far are culled

    def validate(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise RenderError(f"camera size must be positive, got {self.width}x{self.height} px")
        if not (self.fx > 0 and self.fy > 0):
            raise RenderError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if not (0 < self.near < self.far):
            raise RenderError(f"need 0 < near < far, got near={self.near} m, far={self.far} m")


class Projected(NamedTuple):
    """Per-Gaussian screen-space quantities (EWA splatting, Zwicker et al. 2002)."""

    means2d: torch.Tensor  # [N, 2] px
    conics: torch.Tensor  # [N, 3] inverse 2D covariance (A, B, C) of [[A, B], [B, C]], 1/px^2
    depths: torch.Tensor  # [N] camera z, m
    radii: torch.Tensor  # [N] int32 px, 0 = culled


class Render(NamedTuple):
    """Output of :func:`stages.render.render`.

    ``depth`` is the *expected* depth sum_i w_i z_i, not divided by ``alpha``
    (divide by ``alpha.clamp_min(eps)`` for a normalised depth); ``alpha`` = sum_i w_i.
    ``means2d`` is the projected mean of each Gaussian; when it requires grad, it has
    ``retain_grad()`` set, so after ``backward()`` ``means2d.grad`` holds the view-space
    positional gradient used by adaptive density control (Kerbl et al. 2023, sec. 5.2).
    """

    color: torch.Tensor  # [H, W, 3]
    depth: torch.Tensor  # [H, W] m
    alpha: torch.Tensor  # [H, W]
    means2d: torch.Tensor  # [N, 2] px
    radii: torch.Tensor  # [N] int32 px, 0 = culled / off screen
    backend: str

    @property
    def visible(self) -> torch.Tensor:
        """[N] bool: the Gaussian was projected onto at least one tile."""
        return self.radii > 0

    def grad2d(self) -> torch.Tensor:
        """[N, 2] dL/d means2d in px after ``backward()`` (every backend; gsplat keeps its
        own [1, N, 2] graph node in ``means2d``). Raises RenderError before a backward."""
        g = self.means2d.grad
        if g is None:
            raise RenderError("no view-space gradient yet: call loss.backward() on this "
                              "render's outputs first (and render with parameters that "
                              "require grad)")
        return g.reshape(-1, 2)
