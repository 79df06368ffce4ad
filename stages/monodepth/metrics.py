"""Depth error metrics (Eigen et al. 2014, sec. 4.1; the standard KITTI/NYU protocol)."""
from __future__ import annotations

from typing import NamedTuple

import numpy as np


class DepthMetrics(NamedTuple):
    absrel: float     # mean |d − d*| / d*
    delta1: float     # fraction with max(d/d*, d*/d) < 1.25
    rmse_m: float     # [m]
    pixels: int       # pixels compared


def depth_metrics(pred_m: np.ndarray, truth_m: np.ndarray, mask: np.ndarray | None = None) -> DepthMetrics:
    """Over pixels valid in both (pred > 0, truth > 0, and ``mask``). Arrays [H, W] m (any shape)."""
    ok = (pred_m > 0) & (truth_m > 0) & np.isfinite(pred_m) & np.isfinite(truth_m)
    if mask is not None:
        ok &= mask
    if not ok.any():
        return DepthMetrics(float("nan"), float("nan"), float("nan"), 0)
    p, t = pred_m[ok].astype(np.float64), truth_m[ok].astype(np.float64)
    ratio = np.maximum(p / t, t / p)
    return DepthMetrics(float(np.mean(np.abs(p - t) / t)), float(np.mean(ratio < 1.25)),
                        float(np.sqrt(np.mean((p - t) ** 2))), int(ok.sum()))


def pooled(metrics: list[DepthMetrics]) -> DepthMetrics:
    """Pixel-weighted mean over frames."""
    ms = [m for m in metrics if m.pixels > 0]
    if not ms:
        return DepthMetrics(float("nan"), float("nan"), float("nan"), 0)
    w = np.array([m.pixels for m in ms], np.float64)
    return DepthMetrics(float(np.average([m.absrel for m in ms], weights=w)),
                        float(np.average([m.delta1 for m in ms], weights=w)),
                        float(np.sqrt(np.average([m.rmse_m ** 2 for m in ms], weights=w))), int(w.sum()))
