"""Per-frame anchoring of a metric depth prediction to measured depth (pure functions).

The network's weakest part is the low-frequency shape of a frame's depth: its scale and the tilt
of the terrain under the camera. On the demo's held-out frames the model's AbsRel was 0.0162; with
the best plane of each frame's truth put in place of the model's own plane it was 0.0085, and a
per-frame plane alone (the oracle) 0.0131 (measured; docs/RESULTS.md): the relief the network
predicts is good, its plane is not. A frame the survey's reference cloud covers has tens of
metric points; a frame with a DVL altitude has one. So the written depth keeps the network's
relief and takes its plane from those measurements:

- **plane** (``reference`` points, enough of them and spread over the image):
  1/d' = a/d + b + c x̄ + e ȳ,  x̄ = (u − cx)/fx,  ȳ = (v − cy)/fy.
  A plane n·X = 1 in the camera frame has inverse depth n·(x̄, ȳ, 1), linear in normalised image
  coordinates, so the correction adds a 3-D plane in inverse depth to the prediction scaled by a
  (the scale-and-shift alignment of MiDaS, Ranftl et al. 2020 eq. 4, in disparity, with the shift
  a plane instead of a constant). a = 1/s with s the points' median ratio z/d; (b, c, e) fitted
  robustly: Huber IRLS (Huber 1964) with σ from the MAD and a hard 3σ rejection, as
  :func:`stages.monodepth.align.huber_irls`, the IRLS of the pseudo-GT's scale-shift fit.
- **scale** (fewer or clustered points): d' = s d, s the median of z_i / d_i (one parameter,
  robust to half the points being outliers).
- **dvl**: the DVL anchor's scale at the altitude beam's footprint
  (:func:`stages.monodepth.geometry.anchor_scale`).

Every anchor is stored as the four coefficients (a, b, c, e) of the inverse-depth form (a scale s
is (1/s, 0, 0, 0)), so the network's raw output is recoverable from the written depth
(:func:`unapply`).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from stages.monodepth.align import huber_irls


class Anchor(NamedTuple):
    kind: str                 # "plane" | "scale" | "dvl" | "none"
    coef: tuple[float, float, float, float]   # (a, b, c, e): 1/d' = a/d + b + c x̄ + e ȳ
    points: int               # measured points the fit used (inliers for plane, all for scale; 1 for dvl)
    sigma_rel: float          # robust relative residual of the points after the fit (nan for dvl / none)
    why: str                  # why a simpler kind was taken ("" when the preferred one was)


IDENTITY = (1.0, 0.0, 0.0, 0.0)


def normalised(K: np.ndarray, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """x̄ = (u − cx)/fx, ȳ = (v − cy)/fy of pixel coordinates (pixel centres at integers)."""
    return (np.asarray(u, np.float64) - K[0, 2]) / K[0, 0], (np.asarray(v, np.float64) - K[1, 2]) / K[1, 1]


def apply(depth_m: np.ndarray, coef, K: np.ndarray) -> np.ndarray:
    """[H, W] depth d' with 1/d' = a/d + b + c x̄ + e ȳ; 0 where d is 0 or 1/d' ≤ 0."""
    a, b, c, e = (float(x) for x in coef)
    H, W = depth_m.shape
    xb, yb = normalised(K, np.arange(W)[None, :], np.arange(H)[:, None])
    d = np.asarray(depth_m, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(d > 0, a / d, np.nan) + b + c * xb + e * yb
        out = np.where(np.isfinite(inv) & (inv > 0), 1.0 / inv, 0.0)
    return out.astype(np.float32)


def unapply(depth_m: np.ndarray, coef, K: np.ndarray) -> np.ndarray:
    """The inverse of :func:`apply`: the depth before the anchor (0 where ``depth_m`` is 0).
    1/d = (1/d' − b − c x̄ − e ȳ) / a is itself an anchor, of coefficients (1/a, −b/a, −c/a, −e/a)."""
    a, b, c, e = (float(x) for x in coef)
    return apply(depth_m, (1.0 / a, -b / a, -c / a, -e / a), K)


def sample(depth_m: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """[N] depth at the nearest pixel of each point (0 off the image)."""
    H, W = depth_m.shape
    u, v = np.round(uv[:, 0]).astype(np.int64), np.round(uv[:, 1]).astype(np.int64)
    inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
    out = np.zeros(len(uv), np.float64)
    out[inside] = depth_m[v[inside], u[inside]]
    return out


def _in_bounds(coef: np.ndarray, depth_m: np.ndarray, K: np.ndarray, max_ratio: float) -> bool:
    """Whether the correction d'/d = 1 / (a + d (b + c x̄ + e ȳ)) stays in [1/max_ratio, max_ratio] at
    the image's corners and centre, where a tilt extrapolated past the points shows first."""
    H, W = depth_m.shape
    cu = np.array([0.0, W - 1.0, 0.0, W - 1.0, 0.5 * (W - 1)])
    cv = np.array([0.0, 0.0, H - 1.0, H - 1.0, 0.5 * (H - 1)])
    dc = sample(depth_m, np.column_stack([cu, cv]))
    cx, cy = normalised(K, cu, cv)
    v = dc > 0
    if coef[0] <= 0 or not v.any():
        return False
    ratio = 1.0 / (coef[0] + dc[v] * (coef[1] + coef[2] * cx[v] + coef[3] * cy[v]))
    return bool(np.all(np.isfinite(ratio)) and np.all(ratio >= 1.0 / max_ratio) and np.all(ratio <= max_ratio))


def fit(depth_m: np.ndarray,  # [H, W] the prediction, 0 = invalid
        K: np.ndarray,  # [3, 3] its intrinsics
        uv: np.ndarray,  # [N, 2] px, measured points in the same grid
        z_m: np.ndarray,  # [N] m, their measured depths
        *, kind: str = "plane", min_points: int = 30, min_scale_points: int = 5, min_spread: float = 0.1,
        max_ratio: float = 1.5, huber_k: float = 1.345) -> Anchor:
    """The anchor of one frame to its measured points (module docstring). ``kind`` "plane" falls
    back to "scale" when there are fewer than ``min_points`` points, when their spread (std of u / W
    or v / H) is under ``min_spread``, or when the fitted correction d'/d leaves
    [1/max_ratio, max_ratio] at a corner of the image (an extrapolated tilt) even with the scale
    held at the points' median ratio; "scale" needs
    ``min_scale_points``; below that the result is kind "none" (the caller falls back to the DVL)."""
    H, W = depth_m.shape
    d = sample(depth_m, uv)
    ok = (d > 0) & np.isfinite(z_m) & (z_m > 0)
    uv, z, d = np.asarray(uv, np.float64)[ok], np.asarray(z_m, np.float64)[ok], d[ok]
    n = len(z)
    why = ""
    if kind == "plane":
        spread = min(float(np.std(uv[:, 0])) / W, float(np.std(uv[:, 1])) / H) if n else 0.0
        if n < min_points:
            why = f"{n} points (< {min_points})"
        elif spread < min_spread:
            why = f"points clustered (spread {spread:.3f} < {min_spread})"
        else:
            xb, yb = normalised(K, uv[:, 0], uv[:, 1])
            y = 1.0 / z
            a = 1.0 / float(np.median(z / d))
            # the scale from the median ratio, then the plane: fitting a with the plane would trade
            # one for the other (1/d of a nearly planar prediction is almost collinear with the
            # plane; on the demo a wandered from 0.005 to 1.46, discarding the network's relief)
            plane, inl, _ = huber_irls(np.column_stack([np.ones(n), xb, yb]), y - a / d, np.zeros(3), huber_k, 30)
            coef = np.concatenate([[a], plane])
            if _in_bounds(coef, depth_m, K, max_ratio):
                rel = (a / d + plane[0] + plane[1] * xb + plane[2] * yb - y) * z
                sig = 1.4826 * float(np.median(np.abs(rel[inl]))) if inl.any() else float("nan")
                return Anchor("plane", tuple(float(c) for c in coef), int(inl.sum()), sig, why)
            why = "plane correction out of bounds"
    if n < min_scale_points:
        return Anchor("none", IDENTITY, n, float("nan"), why or f"{n} points (< {min_scale_points})")
    s = float(np.median(z / d))
    if not (np.isfinite(s) and s > 0):
        return Anchor("none", IDENTITY, n, float("nan"), "degenerate scale")
    rel = (s * d - z) / z
    sig = 1.4826 * float(np.median(np.abs(rel - np.median(rel))))
    return Anchor("scale", (1.0 / s, 0.0, 0.0, 0.0), n, sig, why)
