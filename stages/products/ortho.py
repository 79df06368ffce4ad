"""The Gaussian map rendered orthographically straight down: colour, coverage, height.

The view is the tag frame's (the graph's world frame: origin at the tag, z up along gravity)
seen from above along -z, on a north-up grid (:class:`Grid`): row 0 at the largest y, pixel
(col, row) centred at x = x0 + (col + 0.5) gsd, y = y1 - (row + 0.5) gsd.

**Exact orthographic marginals.** Each Gaussian is isotropic, N(mu, s^2 I). Under an orthographic
projection along z its footprint on the xy plane is the marginal of its first two coordinates,
N(mu_xy, s^2 I_2), exactly: no Jacobian (the perspective renderer's EWA linearisation, Zwicker et
al. 2002) is involved. In grid pixels that is a circle of variance (s / gsd)^2, to which the 3DGS
model adds its 0.3 px^2 low-pass (Kerbl et al. 2023, diff-gaussian-rasterization forward.cu
computeCov2D; ``stages.render.types.LOWPASS``) so that, at the survey's ground pixel size, the map
is filtered as it was when it was trained. The conics, radii (``ceil(3 sqrt(lambda_max))`` with the
3DGS eigenvalue floor) and the depth key (the distance below a plane above the whole map, so the
front-to-back order is top-down) then go into the project's own rasteriser
(:func:`stages.render.cpu.rasterize_cpu`, or its pure-PyTorch oracle
:func:`stages.render.reference.rasterize_reference`): 16 px tiles, alpha = min(0.99, o G), skipped
below 1/255, compositing stopped before T drops under 1e-4 (Kerbl et al. 2023 eq. 3 and Sec. 6).

Per pixel this gives, with blending weights w_i = alpha_i prod_{j<i} (1 - alpha_j) of the
Gaussians in top-down order:

- coverage A = sum_i w_i (the accumulated opacity of the vertical ray);
- colour sum_i w_i c_i / A (straight, not premultiplied: the orthomosaic's alpha band carries A);
- height sum_i w_i z_i / A: the expected height of the first surface along the vertical (the
  normalised expected depth of 3DGS depth rendering, here measured up from the plane).

The grid is rendered in chunks of ``chunk_px`` square (a multiple of the 16 px tile), each with only
the Gaussians whose footprint reaches it, so memory stays bounded by the chunk, not the site.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Callable, NamedTuple, Optional

import numpy as np
import torch

from stages.render.types import ALPHA_MIN, EIG_FLOOR, LOWPASS, SIGMA_EXTENT, TILE, Camera, Projected
from storage.errors import StageError

logger = logging.getLogger(__name__)

BYTES_PER_PIXEL = 4 * 3 + 4 + 4 + 4 + 4 + 4   # [B] colour (3 float32), coverage, height, DEM, slope, RGBA (4 uint8)
DEFAULT_CHUNK_PX = 1024                       # [px] edge of a render chunk (a multiple of TILE)


@dataclass(frozen=True)
class Grid:
    """A north-up raster grid in the tag frame."""

    x0: float      # [m] x of the grid's left edge
    y1: float      # [m] y of the grid's top edge (row 0)
    gsd_m: float   # [m] cell edge
    width: int     # [px] columns
    height: int    # [px] rows

    @classmethod
    def from_transform(cls, transform, width: int, height: int) -> "Grid":
        """The grid of a north-up GDAL geotransform (x0, gsd, 0, y1, 0, -gsd) and a shape."""
        t = tuple(float(v) for v in transform)
        return cls(t[0], t[3], t[1], int(width), int(height))

    @property
    def transform(self) -> tuple[float, float, float, float, float, float]:
        """GDAL geotransform (x0, gsd, 0, y1, 0, -gsd)."""
        return (self.x0, self.gsd_m, 0.0, self.y1, 0.0, -self.gsd_m)

    @property
    def pixels(self) -> int:
        return self.width * self.height

    def col_row(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Continuous (col, row) of tag-frame points (pixel centres at integer + 0.5)."""
        return (np.asarray(x, np.float64) - self.x0) / self.gsd_m, (self.y1 - np.asarray(y, np.float64)) / self.gsd_m


class Ortho(NamedTuple):
    rgb: np.ndarray        # [H, W, 3] float32 straight colour in [0, 1] (0 where coverage is 0)
    coverage: np.ndarray   # [H, W] float32 accumulated opacity in [0, 1)
    height: np.ndarray     # [H, W] float64 expected height z [m] of the first surface, NaN where coverage is 0


def cutoff_radius_m(log_scales: np.ndarray,  # [N] log m
                    opacity: np.ndarray,  # [N] in (0, 1)
                    gsd_m: float) -> np.ndarray:
    """[N] m: the distance from the mean beyond which o exp(-d^2 / 2 s_eff^2) < 1/255 (s_eff^2 = s^2 +
    the low-pass 0.3 gsd^2), i.e. where the rasteriser skips the Gaussian (0 for o < 1/255: it never shows)."""
    s2 = np.exp(2.0 * np.asarray(log_scales, np.float64)) + LOWPASS * gsd_m**2
    arg = np.log(np.maximum(np.asarray(opacity, np.float64), 1e-12) / ALPHA_MIN)
    return np.sqrt(s2 * 2.0 * np.maximum(arg, 0.0))


def grid_for(means: np.ndarray,  # [N, 3] tag frame, m
             log_scales: np.ndarray,  # [N] log m
             opacity: np.ndarray,  # [N] in (0, 1)
             gsd_m: float) -> Grid:
    """The smallest grid of cells ``gsd_m`` (edges on multiples of it) holding every visible
    Gaussian's footprint out to :func:`cutoff_radius_m` (+ half a cell: the edge cells are empty).
    A map none of whose Gaussians shows (opacity < 1/255: a degenerate reconstruction) gets the grid
    of its means, which renders empty (coverage 0, every DEM cell nodata); a map with no Gaussian
    at all (a run whose loop had no usable frame) gets one empty cell at the tag."""
    if len(means) == 0:
        logger.warning("products: the map has no Gaussian: the products are one empty cell at the tag")
        return Grid(-0.5 * gsd_m, 0.5 * gsd_m, float(gsd_m), 1, 1)
    r = cutoff_radius_m(log_scales, opacity, gsd_m)
    vis = r > 0
    if not vis.any():
        logger.warning("products: none of the map's %d Gaussians has opacity >= 1/255: the products are empty "
                       "(coverage 0, DEM nodata)", len(means))
        vis = np.ones(len(means), bool)
    m = np.asarray(means, np.float64)[vis]
    pad = r[vis, None] + 0.5 * gsd_m   # so that no edge pixel's centre is inside a footprint
    lo, hi = m[:, :2] - pad, m[:, :2] + pad
    x0 = math.floor(lo[:, 0].min() / gsd_m) * gsd_m
    y0 = math.floor(lo[:, 1].min() / gsd_m) * gsd_m
    x1 = math.ceil(hi[:, 0].max() / gsd_m) * gsd_m
    y1 = math.ceil(hi[:, 1].max() / gsd_m) * gsd_m
    return Grid(float(x0), float(y1), float(gsd_m), max(1, int(round((x1 - x0) / gsd_m))),
                max(1, int(round((y1 - y0) / gsd_m))))


def check_size(grid: Grid, max_pixels: int, what: str = "products") -> None:
    """StageError before any work when the grid has more than ``max_pixels`` cells, naming the
    bytes it would take (:data:`BYTES_PER_PIXEL` per cell) and the two settings that fix it."""
    if grid.pixels > max_pixels:
        gib = grid.pixels * BYTES_PER_PIXEL / 2**30
        raise StageError(
            f"{what}: a {grid.width:,} x {grid.height:,} px grid ({grid.pixels:,} cells of {grid.gsd_m * 1000:.2f} mm "
            f"over {grid.width * grid.gsd_m:.1f} m x {grid.height * grid.gsd_m:.1f} m) would take about "
            f"{gib:.1f} GiB, past products.max_pixels = {max_pixels:,}: set a coarser products.gsd_m "
            f"(e.g. --set products.gsd_m={grid.gsd_m * math.sqrt(grid.pixels / max_pixels) * 1.05:.4f}) or raise "
            f"products.max_pixels if the machine has the memory")


def _rasterizer(backend: str) -> Callable:
    if backend == "cpu":
        from stages.render.cpu import rasterize_cpu

        return rasterize_cpu
    if backend == "reference":
        from stages.render.reference import rasterize_reference

        return rasterize_reference
    raise StageError(f"products: unknown render backend {backend!r}; choose cpu or reference")


@torch.no_grad()
def render_ortho(means: np.ndarray,  # [N, 3] tag frame, m
                 log_scales: np.ndarray,  # [N] log m
                 opacity: np.ndarray,  # [N] in (0, 1)
                 colors: np.ndarray,  # [N, 3] in [0, 1]
                 grid: Grid,
                 backend: str = "cpu",
                 chunk_px: int = DEFAULT_CHUNK_PX,
                 progress: Optional[Callable[[int], None]] = None) -> Ortho:
    """Render the Gaussians straight down onto ``grid`` (module docstring). ``backend``: ``cpu``
    (the C++ kernels) or ``reference`` (pure PyTorch, the oracle). ``progress(1)`` per chunk."""
    if chunk_px <= 0 or chunk_px % TILE:
        raise StageError(f"products: chunk_px must be a positive multiple of {TILE}, got {chunk_px}")
    raster = _rasterizer(backend)
    means = np.asarray(means, np.float64)
    u, v = grid.col_row(means[:, 0], means[:, 1])   # [N] px, global
    var_px = np.exp(2.0 * np.asarray(log_scales, np.float64)) / grid.gsd_m**2 + LOWPASS   # [N] px^2
    # 3DGS radius from the largest eigenvalue, with its floor (forward.cu preprocessCUDA; as project_reference)
    radius = np.ceil(SIGMA_EXTENT * np.sqrt(var_px + math.sqrt(EIG_FLOOR)))   # [N] px
    opacity = np.asarray(opacity, np.float64)
    alive = opacity >= ALPHA_MIN
    z = means[:, 2]
    z_ref = float(z.max()) + 1.0 if len(z) else 1.0   # [m] a plane above the map: depth key = z_ref - z > 0
    depth_key = (z_ref - z).astype(np.float32)
    conic = (1.0 / var_px).astype(np.float32)
    cols = np.asarray(colors, np.float32)
    H, W = grid.height, grid.width
    rgb = np.zeros((H, W, 3), np.float32)
    cov = np.zeros((H, W), np.float32)
    hgt = np.full((H, W), np.nan, np.float64)
    bg = torch.zeros(3)
    for r0 in range(0, H, chunk_px):
        for c0 in range(0, W, chunk_px):
            h, w = min(chunk_px, H - r0), min(chunk_px, W - c0)
            sel = np.flatnonzero(alive & (u + radius > c0) & (u - radius < c0 + w)
                                 & (v + radius > r0) & (v - radius < r0 + h))
            if len(sel):
                cam = Camera(1.0, 1.0, 0.0, 0.0, w, h)   # only its size is read by the rasteriser
                m2 = np.stack([u[sel] - c0, v[sel] - r0], -1).astype(np.float32)
                c = conic[sel]
                proj = Projected(torch.from_numpy(m2),
                                 torch.from_numpy(np.stack([c, np.zeros_like(c), c], -1)),
                                 torch.from_numpy(depth_key[sel]),
                                 torch.from_numpy(radius[sel].astype(np.int32)))
                color, depth, alpha = raster(proj, torch.from_numpy(opacity[sel].astype(np.float32)),
                                             torch.from_numpy(np.ascontiguousarray(cols[sel])), bg, cam)
                a = alpha.numpy()
                on = a > 0
                cov[r0:r0 + h, c0:c0 + w] = a
                with np.errstate(invalid="ignore", divide="ignore"):
                    rgb[r0:r0 + h, c0:c0 + w] = np.where(on[..., None], color.numpy() / a[..., None], 0.0)
                    hgt[r0:r0 + h, c0:c0 + w] = np.where(on, z_ref - depth.numpy().astype(np.float64) / a, np.nan)
            if progress is not None:
                progress(1)
    np.clip(rgb, 0.0, 1.0, out=rgb)
    logger.info("products: rendered %d Gaussians orthographically onto %d x %d px at %.2f mm (%s backend)",
                int(alive.sum()), W, H, grid.gsd_m * 1000, backend)
    return Ortho(rgb, cov, hgt)


def chunks(grid: Grid, chunk_px: int = DEFAULT_CHUNK_PX) -> int:
    """How many chunks :func:`render_ortho` renders (for a progress bar)."""
    return math.ceil(grid.height / chunk_px) * math.ceil(grid.width / chunk_px)


class GroundPixel(NamedTuple):
    gsd_m: float          # [m] mean ground pixel size over the frames that see the map below them
    frames: int           # frames used
    mean_height_m: float  # [m] mean camera height above the map's first surface


def mean_ground_pixel(cam_xyz: np.ndarray,  # [F, 3] camera centres, tag frame, m
                      fx_px: np.ndarray,  # [F] px focal length of the images the map was trained on
                      means: np.ndarray,  # [N, 3] m
                      log_scales: np.ndarray,  # [N] log m
                      opacity: np.ndarray,  # [N]
                      colors: np.ndarray,  # [N, 3]
                      min_coverage: float,
                      backend: str = "cpu",
                      coarse_m: float = 0.05) -> GroundPixel:
    """The survey's mean ground pixel size: per frame h / fx, h the camera's height above the map's
    first surface straight below it (from an orthographic render of the map at ``coarse_m``), fx its
    focal length in pixels (the nadir ground sampling distance of a pinhole camera, e.g. Pix4D /
    Agisoft's GSD = sensor pixel x height / focal length); the mean over the frames with map below.
    StageError when no frame has: then products.gsd_m must be given."""
    grid = grid_for(means, log_scales, opacity, coarse_m)
    if grid.pixels > 4_000_000:   # a large site: a coarser first look (at most ~4 M cells)
        grid = grid_for(means, log_scales, opacity, coarse_m * math.sqrt(grid.pixels / 4_000_000))
    o = render_ortho(means, log_scales, opacity, colors, grid, backend)
    cam = np.asarray(cam_xyz, np.float64)
    c, r = grid.col_row(cam[:, 0], cam[:, 1])
    ci, ri = np.floor(c).astype(np.int64), np.floor(r).astype(np.int64)
    inside = (ci >= 0) & (ci < grid.width) & (ri >= 0) & (ri < grid.height)
    ground = np.full(len(cam), np.nan)
    ok = np.flatnonzero(inside)
    ground[ok] = np.where(o.coverage[ri[ok], ci[ok]] >= min_coverage, o.height[ri[ok], ci[ok]], np.nan)
    h = cam[:, 2] - ground
    use = np.isfinite(h) & (h > 0)
    if not use.any():
        # no frame sees the map's first surface below it (a degenerate or a very sparse map): the
        # camera's height above the median height of the map's Gaussians instead
        z_map = float(np.median(np.asarray(means, np.float64)[:, 2])) if len(means) else 0.0   # else the tag's plane
        h = cam[:, 2] - z_map
        use = np.isfinite(h) & (h > 0)
        if not use.any():
            raise StageError(f"products: none of the {len(cam)} frames is above the map, so the survey's ground "
                             "pixel size cannot be found: set products.gsd_m [m]")
        logger.warning("products: no frame has the map (coverage >= %s) below it: ground pixel from the height "
                       "above the map's median Gaussian height", min_coverage)
    gsd = float(np.mean(h[use] / np.asarray(fx_px, np.float64)[use]))
    logger.info("products: mean ground pixel %.2f mm from %d of %d frames (mean height %.2f m above the map)",
                gsd * 1000, int(use.sum()), len(cam), float(h[use].mean()))
    return GroundPixel(gsd, int(use.sum()), float(h[use].mean()))
