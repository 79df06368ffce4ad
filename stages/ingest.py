"""ingest: survey folder -> sensor tables on the common clock (pure functions).

Stamps in the files are each sensor's own clock; survey.yaml ``clock_offsets_s`` is
added to bring every stream onto the common clock (docs/ARCHITECTURE.md "Survey folder").
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

G_MPS2 = 9.80665  # standard gravity [m/s²]


def pressure_to_depth_m(pressure_pa: np.ndarray, density_kg_m3: float, surface_pressure_pa: float) -> np.ndarray:
    """Hydrostatic depth: d = (p − p_surface) / (ρ g)   (Fofonoff & Millard 1983, first order)."""
    return (np.asarray(pressure_pa, np.float64) - surface_pressure_pa) / (density_kg_m3 * G_MPS2)


def on_common_clock(df: pd.DataFrame, offset_s: float) -> pd.DataFrame:
    """A copy with ``stamp_s`` on the common clock and the file's stamp kept as ``stamp_raw_s``."""
    out = df.copy()
    out.insert(1, "stamp_raw_s", out["stamp_s"].astype(np.float64))
    out["stamp_s"] = out["stamp_raw_s"] + float(offset_s)
    return out


@dataclass(frozen=True)
class StreamStats:
    rows: int
    rate_hz: float        # median rate [Hz]
    max_gap_s: float      # longest gap between consecutive samples [s]
    duration_s: float


def stream_stats(stamp_s: np.ndarray) -> StreamStats:
    st = np.asarray(stamp_s, np.float64)
    if len(st) < 2:
        return StreamStats(len(st), float("nan"), float("nan"), 0.0)
    dt = np.diff(st)
    return StreamStats(len(st), float(1.0 / np.median(dt)), float(dt.max()), float(st[-1] - st[0]))
