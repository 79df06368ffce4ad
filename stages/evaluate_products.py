"""evaluate (reef products): the DEM, the orthomosaic and the rugosity against the truth rasters
(pure function).

The products and the truth are rasters in the same tag frame (x east, y north [m], z up); the
truth (truth/heightfield.tif, truth/albedo.tif: the simulator's scene, stages/simulate/truth_rasters.py)
is resampled onto the product grid (bilinear, a truth cell next to nodata gives nodata) and every
figure is taken over the product cells with coverage >= ``min_coverage`` and a valid truth value:

- DEM: bias = mean(dem - truth) and RMSE = sqrt(mean((dem - truth)^2)) [m], plus the 95th
  percentile of |dem - truth|.
- Rugosity (chain-and-tape, Risk 1972; :mod:`stages.products.terrain`): the truth's ratio is
  computed on the SAME grid (the truth resampled at the product's GSD, on the product's valid cells
  only, the same ``rugosity_cell_m`` cells), because the ratio depends on the scale a profile is
  sampled at and on the footprint; site error (estimate - truth) / truth, per-cell RMSE and mean
  absolute error over the cells both have.
- Orthomosaic PSNR against the truth albedo (module note below).
An unavailable figure is the string "n/a (why)".
"""
from __future__ import annotations

import math

import numpy as np
from scipy.ndimage import map_coordinates

from stages.products.ortho import Grid   # the products' north-up grid
from stages.products.terrain import rugosity as chain_tape_rugosity


RESAMPLE_ROWS = 512   # product rows resampled at a time


def _check_transform(t, what: str) -> tuple[float, float, float]:
    t = tuple(float(v) for v in t)
    if len(t) != 6 or t[2] != 0.0 or t[4] != 0.0 or not (t[1] > 0 and math.isclose(-t[5], t[1], rel_tol=1e-6)):
        raise ValueError(f"evaluate_products: {what}: the transform must be a north-up square-pixel GDAL "
                         f"6-tuple (x0, gsd, 0, y1, 0, -gsd), got {t}")
    return t[0], t[3], t[1]


def resample_to(grid: Grid, src: np.ndarray, src_transform, what: str) -> np.ndarray:
    """``src`` ([h, w] or [h, w, C], NaN = nodata) sampled bilinearly at the cell centres of ``grid``;
    NaN off ``src`` or where a bilinear neighbour is NaN."""
    x0, y1, g = _check_transform(grid.transform, "product grid")
    sx0, sy1, sg = _check_transform(src_transform, what)
    xc = x0 + (np.arange(grid.width) + 0.5) * g
    yc = y1 - (np.arange(grid.height) + 0.5) * g
    h, w = np.shape(src)[:2]

    def index(c: np.ndarray, n: int) -> np.ndarray:
        # a src pixel covers [i - 0.5, i + 0.5] around its centre i: the outer half pixel takes
        # the edge value, anything beyond is off the raster (NaN)
        c = np.where((c >= -0.5 - 1e-9) & (c <= n - 0.5 + 1e-9), np.clip(c, 0.0, n - 1.0), -10.0)
        return np.where(np.abs(c - np.round(c)) < 1e-9, np.round(c), c)

    cols = index((xc - sx0) / sg - 0.5, w)        # src pixel (col, row) centre at (col + 0.5)·gsd
    rows = index((sy1 - yc) / sg - 0.5, h)
    a = np.asarray(src, np.float64)
    planes = [a] if a.ndim == 2 else [a[..., k] for k in range(a.shape[-1])]
    out = np.empty((grid.height, grid.width, len(planes)), np.float32)
    for r0 in range(0, grid.height, RESAMPLE_ROWS):      # in row blocks: bounded memory on a large grid
        R, C = np.meshgrid(rows[r0:r0 + RESAMPLE_ROWS], cols, indexing="ij")
        for k, p in enumerate(planes):
            out[r0:r0 + RESAMPLE_ROWS, :, k] = map_coordinates(p, [R, C], order=1, mode="constant", cval=np.nan,
                                                               prefilter=False)
    return out[..., 0] if a.ndim == 2 else out


def dem_error(dem: np.ndarray, coverage: np.ndarray, grid: Grid, min_coverage: float,
              truth_height: np.ndarray, truth_transform) -> np.ndarray:
    """DEM - truth [m] per product cell ([H, W] float32), NaN where the figures leave a cell out."""
    t = resample_to(grid, truth_height, truth_transform, "truth heightfield")
    ok = (np.asarray(coverage) >= min_coverage) & np.isfinite(dem) & np.isfinite(t)
    return np.where(ok, np.asarray(dem, np.float64) - t, np.nan).astype(np.float32)


# sRGB transfer functions (IEC 61966-2-1)
def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    c = np.clip(c, 0.0, 1.0)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(c: np.ndarray) -> np.ndarray:
    c = np.clip(c, 0.0, 1.0)
    return np.where(c <= 0.0031308, 12.92 * c, 1.055 * c ** (1 / 2.4) - 0.055)


def _r(v: float, nd: int) -> float:
    return round(float(v), nd)


def ortho_psnr(ortho_srgb: np.ndarray, albedo_linear: np.ndarray, mask: np.ndarray) -> dict:
    """PSNR [dB] of the orthomosaic against the truth albedo on ``mask``.

    What it compares: the map's colours are developed, water-corrected sRGB (8-bit, display
    encoded); the albedo is linear reflectance with the scene's baked shading, never lit. Both go
    to linear sRGB, one gain per channel is fitted by least squares through the origin (the
    exposure, the illuminant's colour and the white balance scale the map's colours against
    reflectance, and nothing in the survey fixes them), the scaled map and the albedo are encoded
    with the sRGB OETF, and PSNR = 10 log10(1 / MSE) over the three channels in [0, 1].
    So it measures how well the map reproduces the reef's pattern (texture, registration, blur,
    the residual water cast beyond one gain per channel) in a perceptual encoding; it is not a
    measure of absolute colour: a map wrong by a global exposure or white balance scores the same.
    ``psnr_nogain_db`` is the same without the gains (the map's colours taken as reflectance)."""
    o = srgb_to_linear(ortho_srgb[mask].astype(np.float64))     # [n, 3]
    a = np.clip(albedo_linear[mask].astype(np.float64), 0.0, 1.0)
    gains = (o * a).sum(0) / np.maximum((o * o).sum(0), 1e-12)

    def psnr(lin: np.ndarray) -> float:
        mse = float(np.mean((linear_to_srgb(lin) - linear_to_srgb(a)) ** 2))
        return float("inf") if mse == 0 else 10.0 * math.log10(1.0 / mse)

    return {"ortho_psnr_db": _r(psnr(o * gains), 3), "ortho_psnr_nogain_db": _r(psnr(o), 3),
            "ortho_gains": [_r(g, 4) for g in gains], "ortho_pixels": int(mask.sum())}


def evaluate_products(dem: np.ndarray, coverage: np.ndarray, ortho: np.ndarray, grid: Grid,
                      min_coverage: float, rugosity_cell_m: float,
                      rugosity_grid: np.ndarray, site_rugosity: float,
                      truth_height: np.ndarray | None, truth_transform=None,
                      truth_albedo: np.ndarray | None = None, truth_albedo_transform=None,
                      no_truth: str = "no truth/heightfield.tif",
                      no_albedo: str = "no truth/albedo.tif") -> dict:
    """The products' figures (module doc). ``dem`` [H, W] z [m] (NaN = nodata); ``coverage``
    [H, W] in [0, 1]; ``ortho`` [H, W, 3 or 4] uint8 sRGB (a 4th band, alpha, is ignored: the
    coverage decides); ``rugosity_grid`` / ``site_rugosity``: the product's (rugosity.tif,
    products.json); ``truth_height`` [h, w] (NaN = nodata) on ``truth_transform`` or None;
    ``truth_albedo`` [h', w', 3] linear on ``truth_albedo_transform`` or None."""
    H, W = grid.height, grid.width
    for name, a in (("dem", dem), ("coverage", coverage)):
        if np.shape(a) != (H, W):
            raise ValueError(f"evaluate_products: {name} has shape {np.shape(a)}, the grid is {H} x {W}")
    if np.shape(ortho)[:2] != (H, W) or np.ndim(ortho) != 3 or np.shape(ortho)[2] not in (3, 4):
        raise ValueError(f"evaluate_products: the orthomosaic has shape {np.shape(ortho)}, want ({H}, {W}, 3 or 4)")
    dem = np.where(np.isfinite(dem), dem, np.nan).astype(np.float64)
    covered = (np.asarray(coverage) >= min_coverage) & np.isfinite(dem)
    figs: dict = {"valid_fraction": _r(covered.mean(), 4), "valid_cells": int(covered.sum()),
                  "min_coverage": float(min_coverage),
                  "site_rugosity": _r(site_rugosity, 4) if math.isfinite(site_rugosity) else
                  "n/a (no valid DEM pair)"}
    keys_dem = ("dem_rmse_m", "dem_bias_m", "dem_abs_p95_m", "dem_cells")
    keys_rug = ("site_rugosity_truth", "site_rugosity_rel_error", "rugosity_cell_rmse", "rugosity_cell_mae",
                "rugosity_cells")
    keys_ortho = ("ortho_psnr_db", "ortho_psnr_nogain_db")
    if truth_height is None:
        why = f"n/a ({no_truth})"
        figs.update({k: why for k in keys_dem + keys_rug})
    else:
        t = resample_to(grid, truth_height, truth_transform, "truth heightfield")
        m = covered & np.isfinite(t)
        if not m.any():
            why = (f"n/a (no DEM cell with coverage >= {min_coverage:g} lies on the truth heightfield)")
            figs.update({k: why for k in keys_dem + keys_rug})
        else:
            e = dem[m] - t[m]
            figs.update({"dem_rmse_m": _r(np.sqrt(np.mean(e ** 2)), 5), "dem_bias_m": _r(np.mean(e), 5),
                         "dem_abs_p95_m": _r(np.percentile(np.abs(e), 95), 5), "dem_cells": int(m.sum())})
            # the truth's rugosity on the product's footprint and scale (module doc)
            tg, tsite = chain_tape_rugosity(np.where(m, t, np.nan), grid.gsd_m, rugosity_cell_m)
            rg = np.asarray(rugosity_grid, np.float64)
            if rg.shape != tg.shape:
                raise ValueError(f"evaluate_products: the rugosity grid has shape {rg.shape}; "
                                 f"{rugosity_cell_m:g} m cells on the {H} x {W} grid make {tg.shape}")
            figs["site_rugosity_truth"] = _r(tsite, 4) if math.isfinite(tsite) else "n/a (no valid truth pair)"
            figs["site_rugosity_rel_error"] = (_r((site_rugosity - tsite) / tsite, 5)
                                               if math.isfinite(tsite) and math.isfinite(site_rugosity)
                                               else "n/a (no site rugosity)")
            both = np.isfinite(rg) & np.isfinite(tg)
            if both.any():
                d = rg[both] - tg[both]
                figs.update({"rugosity_cell_rmse": _r(np.sqrt(np.mean(d ** 2)), 5),
                             "rugosity_cell_mae": _r(np.mean(np.abs(d)), 5), "rugosity_cells": int(both.sum())})
            else:
                figs.update({k: "n/a (no rugosity cell both the product and the truth have)"
                             for k in ("rugosity_cell_rmse", "rugosity_cell_mae", "rugosity_cells")})
    if truth_albedo is None:
        figs.update({k: f"n/a ({no_albedo})" for k in keys_ortho})
    else:
        alb = resample_to(grid, truth_albedo, truth_albedo_transform, "truth albedo")
        m = covered & np.isfinite(alb).all(-1)
        if not m.any():
            figs.update({k: f"n/a (no map cell with coverage >= {min_coverage:g} lies on the truth albedo)"
                         for k in keys_ortho})
        else:
            figs.update(ortho_psnr(np.asarray(ortho)[..., :3] / 255.0, alb, m))
    return figs
