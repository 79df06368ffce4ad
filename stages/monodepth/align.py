"""Pseudo ground truth: fit a relative prediction to sparse metric depth, or densify the
sparse depth directly.

Scale-shift alignment in the model's output space (disparity for DA-V2 relative):
    min_{s,t} Σ ρ(s·x_i + t − y_i),  y_i = 1 / z_i
the least-squares form of MiDaS (Ranftl et al. 2020, eq. 4) and MonoSDF (Yu et al. 2022,
eq. 13), made robust as in DN-Splatter (Turkulainen et al. 2024): a 2-point RANSAC start
(Fischler & Bolles 1981) refined by Huber IRLS (Huber 1964; weights w = min(1, k/|r/σ|),
σ = 1.4826 · MAD of the residuals).
"""
from __future__ import annotations

import logging
from typing import NamedTuple

import numpy as np

logger = logging.getLogger(__name__)


class ScaleShift(NamedTuple):
    scale: float
    shift: float
    inliers: np.ndarray      # [N] bool
    sigma: float             # robust residual std (target units)


def fit_scale_shift_lstsq(x: np.ndarray, y: np.ndarray, w: np.ndarray | None = None) -> tuple[float, float]:
    """Closed-form weighted least squares of y ≈ s·x + t (MiDaS eq. 4). x, y, w: [N]."""
    w = np.ones_like(x) if w is None else w
    sw, sx, sy = w.sum(), (w * x).sum(), (w * y).sum()
    sxx, sxy = (w * x * x).sum(), (w * x * y).sum()
    det = sw * sxx - sx * sx
    if abs(det) < 1e-12 * max(sw * sxx, 1e-30):
        return 0.0, float(sy / max(sw, 1e-12))
    s = (sw * sxy - sx * sy) / det
    t = (sy - s * sx) / sw
    return float(s), float(t)


def fit_scale_shift(x: np.ndarray, y: np.ndarray, inlier_rel: float = 0.05, ransac_iters: int = 200,
                    huber_k: float = 1.345, irls_iters: int = 20, seed: int = 0) -> ScaleShift:
    """Robust y ≈ s·x + t.  x: [N] model output, y: [N] target (same space, e.g. 1/z [1/m])."""
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    n = len(x)
    if n < 2:
        raise ValueError(f"scale-shift fit needs at least 2 points, got {n}")
    rng = np.random.default_rng(seed)
    tol = inlier_rel * np.abs(y) + 1e-12
    best, best_count = fit_scale_shift_lstsq(x, y), -1
    for _ in range(ransac_iters):
        i, j = rng.choice(n, 2, replace=False)
        if abs(x[i] - x[j]) < 1e-12:
            continue
        s = (y[i] - y[j]) / (x[i] - x[j])
        t = y[i] - s * x[i]
        count = int((np.abs(s * x + t - y) < tol).sum())
        if count > best_count:
            best, best_count = (s, t), count
    (s, t), inl, sigma = huber_irls(np.column_stack([x, np.ones_like(x)]), y, np.array(best, np.float64), huber_k,
                                    irls_iters, solve=lambda w: fit_scale_shift_lstsq(x, y, w))
    return ScaleShift(float(s), float(t), inl, float(sigma))


def huber_irls(A: np.ndarray, y: np.ndarray, x0: np.ndarray, huber_k: float, iters: int, solve=None
               ) -> tuple[np.ndarray, np.ndarray, float]:
    """Robust y ≈ A x from x0 by Huber IRLS (Huber 1964: weights min(1, k / |r / σ|), σ = 1.4826
    MAD of the residuals), residuals beyond 3σ rejected outright (outliers get no vote).
    ``solve(w)`` gives the weighted least-squares solution (default: numpy's lstsq on √w-scaled
    rows). Returns (x, inliers [N] = |r| < 3σ, σ)."""
    x = np.asarray(x0, np.float64)
    sigma = 1.0
    for _ in range(iters):
        r = A @ x - y
        sigma = max(1.4826 * float(np.median(np.abs(r - np.median(r)))), 1e-9 * float(np.median(np.abs(y))) + 1e-15)
        a = np.abs(r) / (huber_k * sigma)
        w = np.where(a <= 1.0, 1.0, 1.0 / np.maximum(a, 1e-12))
        w[np.abs(r) > 3.0 * sigma] = 0.0
        if solve is not None:
            x_new = np.asarray(solve(w), np.float64)
        elif (w > 0).sum() < A.shape[1]:
            break                                       # too few votes left for the unknowns
        else:
            sw = np.sqrt(w)
            x_new = np.linalg.lstsq(A * sw[:, None], y * sw, rcond=None)[0]
        done = bool(np.all(np.abs(x_new - x) <= 1e-10 * np.abs(x) + 1e-15))
        x = x_new
        if done:
            break
    r = A @ x - y
    return x, np.abs(r) < 3.0 * sigma, sigma


class DenseDepth(NamedTuple):
    depth_m: np.ndarray   # [H, W] float32, 0 where invalid
    mask: np.ndarray      # [H, W] bool


def align_relative(disparity: np.ndarray, uv: np.ndarray, z_m: np.ndarray, min_depth_m: float,
                   max_depth_m: float, **fit_kw) -> tuple[DenseDepth, ScaleShift]:
    """Dense metric depth 1/(s·d + t) from a relative disparity map fitted to sparse depth.

    disparity: [H, W] model output; uv: [N, 2] px (integer-centred) in the same grid; z_m: [N]."""
    H, W = disparity.shape
    ui = np.clip(np.round(uv[:, 0]).astype(int), 0, W - 1)
    vi = np.clip(np.round(uv[:, 1]).astype(int), 0, H - 1)
    fit = fit_scale_shift(disparity[vi, ui], 1.0 / z_m, **fit_kw)
    inv = fit.scale * disparity.astype(np.float64) + fit.shift
    ok = inv > 1.0 / max_depth_m
    depth = np.where(ok, 1.0 / np.where(ok, inv, 1.0), 0.0)
    ok &= depth > min_depth_m
    return DenseDepth(np.where(ok, depth, 0.0).astype(np.float32), ok), fit


def reject_sparse_outliers(uv: np.ndarray, z_m: np.ndarray, rel: float, k: int = 8) -> np.ndarray:
    """[N] bool keep-mask: a point whose depth differs from the median of its k image-space
    neighbours by more than ``rel`` (fraction) is an occluded or mismatched point."""
    from scipy.spatial import cKDTree

    n = len(z_m)
    if n <= k:
        return np.ones(n, bool)
    _, idx = cKDTree(uv).query(uv, k=k + 1)
    med = np.median(z_m[idx[:, 1:]], axis=1)
    return np.abs(z_m - med) <= rel * med


def densify_sparse(uv: np.ndarray, z_m: np.ndarray, shape: tuple[int, int], max_gap_px: float) -> DenseDepth:
    """Dense depth by linear interpolation of inverse depth over the Delaunay triangulation of
    the sparse points (piecewise-planar surface in disparity = planar facets in 3D are exact).

    uv: [N, 2] px, z_m: [N] m, shape (H, W). Valid inside the hull and within max_gap_px of a point."""
    from scipy.interpolate import LinearNDInterpolator
    from scipy.spatial import cKDTree

    H, W = shape
    vv, uu = np.mgrid[0:H, 0:W]
    q = np.column_stack([uu.ravel(), vv.ravel()]).astype(np.float64)
    if len(z_m) < 3:
        return DenseDepth(np.zeros(shape, np.float32), np.zeros(shape, bool))
    try:
        inv = LinearNDInterpolator(uv, 1.0 / z_m, fill_value=np.nan)(q)
    except Exception as e:  # qhull: degenerate (collinear) points
        logger.debug("densify: triangulation failed (%s)", e)
        return DenseDepth(np.zeros(shape, np.float32), np.zeros(shape, bool))
    dist, _ = cKDTree(uv).query(q, k=1)
    ok = np.isfinite(inv) & (inv > 0) & (dist <= max_gap_px)
    depth = np.zeros(len(q))
    depth[ok] = 1.0 / inv[ok]
    return DenseDepth(depth.reshape(shape).astype(np.float32), ok.reshape(shape))
