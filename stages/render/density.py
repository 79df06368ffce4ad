"""View-space gradient statistics for adaptive density control.

3DGS densifies Gaussians whose average view-space positional gradient exceeds a threshold
(Kerbl et al. 2023, sec. 5.2; graphdeco-inria/gaussian-splatting ``add_densification_stats``)
and prunes the ones that grew too large on screen. :class:`GradStats` accumulates what
those rules need over the renders of a densification interval, in gsplat's convention
(nerfstudio-project/gsplat, ``strategy/default.py`` ``DefaultStrategy._update_state``):

- ``grad2d``: sum over renders of ``|| dL/d means2d * (W/2, H/2) ||``, the gradient in
  normalised device coordinates, so thresholds (3DGS: 0.0002) do not depend on image size;
- ``count``: renders in which the Gaussian was visible (radius > 0);
- ``max_radius``: largest screen radius seen, as a fraction of ``max(W, H)``.

Rows follow the Gaussians: after pruning / cloning call :meth:`GradStats.select` /
:meth:`GradStats.extend` with the same index or mask as the parameters.
"""
from __future__ import annotations

import torch

from storage.errors import RenderError

from .types import Camera, Render

__all__ = ["GradStats"]


class GradStats:
    """Per-Gaussian densification statistics over a number of renders."""

    def __init__(self, n: int, device: torch.device | str = "cpu"):
        self.grad2d = torch.zeros(n, device=device)  # [N] sum of NDC gradient norms
        self.count = torch.zeros(n, device=device)  # [N] renders where visible
        self.max_radius = torch.zeros(n, device=device)  # [N] fraction of max(W, H)

    @property
    def num(self) -> int:
        return int(self.grad2d.shape[0])

    @torch.no_grad()
    def update(self, out: Render, camera: Camera, index: torch.Tensor | None = None) -> None:
        """Adds one render (after ``loss.backward()``). ``index`` [M]: the rows of the Gaussians
        the render was given, when it was given a subset of them (a culled view)."""
        g = out.grad2d().to(self.grad2d.device)  # [M, 2] px
        expected = self.num if index is None else int(index.numel())
        if g.shape[0] != expected:
            raise RenderError(f"render has {g.shape[0]} Gaussians, GradStats tracks {expected}"
                              + ("" if index is not None else ": select()/extend() it with the parameters"))
        scale = torch.tensor([camera.width / 2.0, camera.height / 2.0], device=g.device,
                             dtype=g.dtype)
        radii = out.radii.to(self.grad2d.device)
        vis = radii > 0
        rows = vis if index is None else index.to(self.grad2d.device)[vis]   # the rows those renders land on
        self.grad2d[rows] += (g[vis] * scale).norm(dim=-1).to(self.grad2d.dtype)
        self.count[rows] += 1
        frac = radii[vis].to(self.max_radius.dtype) / float(max(camera.width, camera.height))
        self.max_radius[rows] = torch.maximum(self.max_radius[rows], frac)

    def mean_grad2d(self) -> torch.Tensor:
        """[N] average NDC gradient norm over the renders that saw each Gaussian (0 if none)."""
        return self.grad2d / self.count.clamp_min(1)

    def select(self, index: torch.Tensor) -> None:
        """Keeps the rows ``index`` (bool mask or int indices), as done to the parameters."""
        for name in ("grad2d", "count", "max_radius"):
            setattr(self, name, getattr(self, name)[index])

    def extend(self, n_new: int) -> None:
        """Appends ``n_new`` zero rows for newly added Gaussians."""
        for name in ("grad2d", "count", "max_radius"):
            t = getattr(self, name)
            setattr(self, name, torch.cat([t, t.new_zeros(n_new)]))

    def reset(self) -> None:
        for t in (self.grad2d, self.count, self.max_radius):
            t.zero_()
