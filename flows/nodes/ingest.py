"""ingest node: survey folder -> sensors/*.parquet, frames.parquet, calibration.json."""
from __future__ import annotations

import logging
from pathlib import Path

import pandas as pd

from flows.stage import stage
from stages import ingest as alg
from storage import formats
from storage.hashing import digest_path
from storage.survey import IngestedSurvey, read_survey

logger = logging.getLogger(__name__)


@stage("ingest", version="2")
def ingest(out: Path, cfg, survey: Path) -> dict:
    s = read_survey(survey)
    off = s.meta.clock_offsets_s
    (out / "sensors").mkdir()
    figures: dict = {}
    for stream, df in s.sensors.items():
        if stream == "pressure" and "depth_m" not in df.columns:
            df = df.assign(depth_m=alg.pressure_to_depth_m(df["pressure_pa"], s.meta.water.density_kg_m3,
                                                           s.meta.water.surface_pressure_pa))
        if stream == "dvl":
            df = df.assign(valid=df["valid"].astype(bool))
        t = alg.on_common_clock(df, getattr(off, stream))
        formats.write_table(out / "sensors" / f"{stream}.parquet", t)
        st = alg.stream_stats(t["stamp_s"].to_numpy())
        figures[f"{stream}_rows"] = st.rows
        figures[f"{stream}_rate_hz"] = round(st.rate_hz, 3)
        figures[f"{stream}_max_gap_s"] = round(st.max_gap_s, 3)
        if st.max_gap_s > cfg.max_gap_warn_s:
            logger.warning("%s: longest gap %.2f s (over %.2f s)", s.sensor_files[stream], st.max_gap_s, cfg.max_gap_warn_s)
    frames = pd.DataFrame({
        "stamp_raw_s": [f.stamp_s for f in s.frames],
        "file": [str(f.path.resolve()) for f in s.frames],
        "name": [f.path.name for f in s.frames],
        "digest": [digest_path(f.path) for f in s.frames],
    })
    frames.insert(0, "stamp_s", frames["stamp_raw_s"] + off.camera)
    formats.write_table(out / "frames.parquet", frames)
    formats.write_json(out / "survey.json", IngestedSurvey(
        s.meta, s.root.resolve(), s.reference_trajectory, s.reference_sparse,
        # Content digests of what later stages read through these paths, so that a changed
        # reference or truth changes ingest's artifact digest and with it their cache keys.
        {"reference_trajectory": digest_path(s.reference_trajectory) if s.reference_trajectory else None,
         "reference_sparse": digest_path(s.reference_sparse) if s.reference_sparse else None,
         "truth": digest_path(s.root / "truth") if (s.root / "truth").is_dir() else None}).to_json())
    figures["frames"] = len(frames)
    figures["duration_s"] = round(float(frames["stamp_s"].iloc[-1] - frames["stamp_s"].iloc[0]), 3)
    return figures
