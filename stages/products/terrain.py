"""Terrain figures of a DEM: slope, chain-and-tape rugosity, surface-area ratio (pure functions).

A DEM here is a 2-D float array of heights z [m] on a square grid of spacing ``gsd_m``, north-up
(row 0 at the largest y), NaN where there is no height (the products' nodata, -9999.0 on disk,
is NaN in memory). Nothing here reads or writes files.

- :func:`slope_deg`: the angle of the surface to the horizontal, from central differences of z
  (Horn 1981 uses a 3x3 weighted kernel; plain central differences as numpy.gradient, falling
  back to a one-sided difference next to a hole or the edge).
- :func:`rugosity`: the chain-and-tape rugosity of Risk (1972, "Fish diversity on a coral reef
  in the Virgin Islands", Atoll Research Bulletin 153): the length of a fine chain draped over
  the reef divided by the horizontal distance it spans. Computed on the DEM's x profiles (rows)
  and y profiles (columns): each profile is a polyline through the valid samples, its draped
  length the sum of sqrt(gsd^2 + dz^2) over consecutive valid pairs, its planar length gsd per
  pair; the ratio of the sums per direction, and the mean of the x and y ratios.
- :func:`surface_area_ratio`: the areal rugosity of Jenness (2004, "Calculating landscape
  surface area from digital elevation models", Wildlife Society Bulletin 32(3)): per cell, the
  eight triangles from the cell's centre to pairs of adjacent neighbours, clipped to the cell
  (edges halved: a quarter of each triangle), summed, over the cell's planar area.
"""
from __future__ import annotations

import math

import numpy as np


def _check_dem(dem: np.ndarray, gsd_m: float) -> np.ndarray:
    z = np.asarray(dem, dtype=np.float64)
    if z.ndim != 2:
        raise ValueError(f"terrain: the DEM must be a 2-D array of heights, got shape {z.shape}")
    if not (math.isfinite(gsd_m) and gsd_m > 0):
        raise ValueError(f"terrain: gsd_m must be a positive cell size in metres, got {gsd_m!r}")
    z = z.copy()
    z[~np.isfinite(z)] = np.nan
    return z


def _derivative(z: np.ndarray, axis: int, h: float) -> np.ndarray:
    """dz/d(index along ``axis``) / h: central where both neighbours are valid, else one-sided."""
    zz = np.moveaxis(z, axis, -1)
    nan_col = np.full(zz.shape[:-1] + (1,), np.nan)
    prev = np.concatenate([nan_col, zz[..., :-1]], axis=-1)   # z[i-1]
    nxt = np.concatenate([zz[..., 1:], nan_col], axis=-1)     # z[i+1]
    central = (nxt - prev) / (2.0 * h)
    forward = (nxt - zz) / h
    backward = (zz - prev) / h
    d = np.where(np.isfinite(central), central, np.where(np.isfinite(forward), forward, backward))
    return np.moveaxis(d, -1, axis)


def slope_deg(dem: np.ndarray, gsd_m: float) -> np.ndarray:
    """Slope [degrees] per cell, arctan of the gradient's norm; NaN where ``dem`` is NaN or a
    cell has no valid neighbour along an axis."""
    z = _check_dem(dem, gsd_m)
    dzdx = _derivative(z, 1, gsd_m)
    dzdy = _derivative(z, 0, gsd_m)   # per row; the sign (north-up rows) does not enter the norm
    s = np.degrees(np.arctan(np.hypot(dzdx, dzdy)))
    s[~np.isfinite(z)] = np.nan
    return s.astype(np.float32)


def _cell_index(n: int, gsd_m: float, cell_m: float) -> np.ndarray:
    """Cell of each of n pixels along an axis: the cell holding the pixel's centre."""
    return np.floor((np.arange(n) + 0.5) * gsd_m / cell_m).astype(np.int64)


def rugosity(dem: np.ndarray, gsd_m: float, cell_m: float,
             min_valid: float = 0.5) -> tuple[np.ndarray, float]:
    """Chain-and-tape rugosity (Risk 1972) per ``cell_m`` cell and over the whole DEM.

    Returns ``(grid, site)``: grid [ceil(H*gsd/cell), ceil(W*gsd/cell)] of ratios (>= 1), NaN in a
    cell with fewer than ``min_valid`` of its pixels valid or without a valid pair; site the ratio
    over every valid pair of the DEM (NaN when there is none). A pair (two adjacent pixels along a
    row or a column) belongs to the cell of its first pixel.
    """
    z = _check_dem(dem, gsd_m)
    if not (math.isfinite(cell_m) and cell_m > 0):
        raise ValueError(f"terrain: cell_m must be a positive cell size in metres, got {cell_m!r}")
    if not 0.0 <= min_valid <= 1.0:
        raise ValueError(f"terrain: min_valid must be a fraction in [0, 1], got {min_valid!r}")
    H, W = z.shape
    gh, gw = math.ceil(H * gsd_m / cell_m - 1e-9), math.ceil(W * gsd_m / cell_m - 1e-9)
    gh, gw = max(gh, 1), max(gw, 1)
    ri = np.minimum(_cell_index(H, gsd_m, cell_m), gh - 1)
    ci = np.minimum(_cell_index(W, gsd_m, cell_m), gw - 1)
    cell = ri[:, None] * gw + ci[None, :]                      # [H, W] flat cell id
    n = gh * gw
    valid = np.isfinite(z)

    def sums(dz: np.ndarray, owner: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ok = np.isfinite(dz)
        chain = np.bincount(owner[ok], weights=np.sqrt(gsd_m ** 2 + dz[ok] ** 2), minlength=n)
        tape = np.bincount(owner[ok], minlength=n).astype(np.float64) * gsd_m
        return chain, tape

    cx, tx = sums(np.diff(z, axis=1), cell[:, :-1])            # x profiles (along rows)
    cy, ty = sums(np.diff(z, axis=0), cell[:-1, :])            # y profiles (along columns)
    with np.errstate(invalid="ignore", divide="ignore"):
        rx = np.where(tx > 0, cx / np.where(tx > 0, tx, 1.0), np.nan)
        ry = np.where(ty > 0, cy / np.where(ty > 0, ty, 1.0), np.nan)
    both = np.stack([rx, ry])
    have = np.isfinite(both).sum(axis=0)
    grid = np.where(have > 0, np.nansum(both, axis=0) / np.maximum(have, 1), np.nan)
    n_px = np.bincount(cell.ravel(), minlength=n)
    n_ok = np.bincount(cell.ravel(), weights=valid.ravel().astype(np.float64), minlength=n)
    frac = n_ok / np.maximum(n_px, 1)
    grid[frac < min_valid] = np.nan

    site_parts = [c.sum() / t.sum() for c, t in ((cx, tx), (cy, ty)) if t.sum() > 0]
    site = float(np.mean(site_parts)) if site_parts else float("nan")
    return grid.reshape(gh, gw).astype(np.float32), site


# the 8 neighbours in ring order (d_row, d_col); consecutive pairs are adjacent (Jenness 2004 Fig. 2)
_RING = ((-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1))


def surface_area_ratio(dem: np.ndarray, gsd_m: float) -> float:
    """Surface area over planar area of the valid DEM (Jenness 2004): per cell with all eight
    neighbours valid, the eight centre-neighbour-neighbour triangles in 3-D, a quarter of each
    (the part inside the cell, edges halved) summed; the site ratio is the sum of these areas
    over the sum of the cells' planar areas gsd^2. NaN when no cell has a full neighbourhood."""
    z = _check_dem(dem, gsd_m)
    H, W = z.shape
    if H < 3 or W < 3:
        return float("nan")
    c = z[1:-1, 1:-1]

    def nb(dr: int, dc: int) -> np.ndarray:
        return z[1 + dr:H - 1 + dr, 1 + dc:W - 1 + dc]

    ok = np.isfinite(c)
    for dr, dc in _RING:
        ok &= np.isfinite(nb(dr, dc))
    if not ok.any():
        return float("nan")
    area = np.zeros_like(c)
    for k in range(8):
        (ar, ac), (br, bc) = _RING[k], _RING[(k + 1) % 8]
        # vectors C->A and C->B in metres: x = col * gsd, y = -row * gsd (north-up), z
        ax, ay, az = ac * gsd_m, -ar * gsd_m, nb(ar, ac) - c
        bx, by, bz = bc * gsd_m, -br * gsd_m, nb(br, bc) - c
        cross_x = ay * bz - az * by
        cross_y = az * bx - ax * bz
        cross_z = ax * by - ay * bx
        area += 0.5 * np.sqrt(cross_x ** 2 + cross_y ** 2 + cross_z ** 2) / 4.0
    return float(area[ok].sum() / (ok.sum() * gsd_m ** 2))
