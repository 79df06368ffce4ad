"""Baseline nodes: baseline.colmap, COLMAP SfM on the rectified crops (I/O around
stages/baseline_colmap.py), the COLMAP row of the paper's Tables I and III.

Artifact ``baseline.colmap``:
- ``trajectory.parquet`` the registered frames of the largest model: stamp_s, name, x..qz
  (T_world_cam in COLMAP's own, unscaled world frame);
- ``aligned_<against>.parquet`` (against = reference | truth): stamp_s, name, x, y, z of the
  registered frames after the Sim(3) Umeyama fit to that trajectory (COLMAP has no metric
  scale), with the reference positions beside them (ref_x, ref_y, ref_z);
- ``ate.parquet`` method, against, align, ate_m, matched, path_length_m, ref_path_length_m, scale;
- ``sparse/`` the largest model in COLMAP's text format (cameras.txt, images.txt, points3D.txt).
Figures: frames, frames_registered, models, points3d, pairs, matching, ate_m (vs reference),
ate_truth_m, path_length_m (aligned to the reference, else to truth), sim3_scale; an unavailable
one is "n/a (reason)". Timings (never keyed): extract_s, match_s, map_s, total_s.
"""
from __future__ import annotations

import logging
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

from flows.stage import resolve, stage, submit
from stages import evaluate_trajectory as ev_alg
from stages.baseline_colmap import BaselineSection, run_colmap
from stages.ekf import pose_rows
from stages.geometry import matrix_to_quat_wxyz
from storage import formats
from storage.artifacts import IngestArtifact
from storage.errors import StageError
from storage.store import Manifest

logger = logging.getLogger(__name__)

KEYED = ("matching", "exhaustive_max_frames", "sequential_overlap", "loop_candidates", "vocabulary_words",
         "max_num_features", "min_num_matches", "seed")


def crop_inputs(rectify: Manifest) -> tuple[pd.DataFrame, np.ndarray, tuple[int, int]]:
    """The rectified frames (ok rows of rectify's frames.parquet), their common crop K [3, 3]
    and crop size (width, height), from each frame's intrinsics.json."""
    t = formats.read_table(rectify.path("frames.parquet"))
    t = t[t["ok"].to_numpy(bool)].reset_index(drop=True)
    if len(t) < 2:
        raise StageError(f"baseline.colmap: {rectify.path('frames.parquet')} lists {len(t)} rectified frame(s); "
                         "COLMAP needs at least 2")
    K = size = None
    for name, art in zip(t["name"], t["artifact"]):
        c = formats.read_json(Path(art) / "intrinsics.json")["crop"]
        Ki, si = np.asarray(c["K"], float), (int(c["width"]), int(c["height"]))
        if K is None:
            K, size = Ki, si
        elif si != size or not np.allclose(Ki, K, rtol=0, atol=1e-9):
            raise StageError(f"baseline.colmap: frame {name} has crop intrinsics {Ki.tolist()} {si}, the first frame "
                             f"{K.tolist()} {size} ({Path(art) / 'intrinsics.json'}); one camera is assumed")
    return t, K, size


@stage("baseline.colmap", version="1", config_fields=KEYED, config_unkeyed=("threads",))
def baseline_colmap(out: Path, cfg: BaselineSection, rectify: Manifest, trajectories: dict,
                    camera_offset_s: float, max_time_diff_s: float) -> dict:
    """``trajectories``: against -> the reference / truth trajectory file (keyed by its bytes,
    so a change elsewhere in the survey, e.g. a sensor file, never reruns the SfM)."""
    from flows.nodes.navigation import associate_reference

    frames, K, size = crop_inputs(rectify)
    with tempfile.TemporaryDirectory(prefix="reefmap-colmap-") as work:
        r = run_colmap([Path(a) / "crop.png" for a in frames["artifact"]], list(frames["name"].astype(str)), K,
                       size, cfg, Path(work))
        if r.reconstruction is not None:
            (out / "sparse").mkdir()
            r.reconstruction.write_text(str(out / "sparse"))
    stamp = dict(zip(frames["name"].astype(str), frames["stamp_s"].to_numpy(float)))
    st = np.array([stamp[n] for n in r.names], float)
    formats.write_table(out / "trajectory.parquet", pd.DataFrame({"stamp_s": st, "name": r.names,
                                                                  **pose_rows(r.T_world_cam)}))
    figs: dict = {"frames": r.frames, "frames_registered": len(r.names), "models": r.models, "points3d": r.points3d,
                  "mean_reproj_error_px": round(r.mean_reproj_error_px, 4) if np.isfinite(r.mean_reproj_error_px)
                  else None, "pairs": r.pairs, "matching": r.matching}
    rows = []
    reg = pd.DataFrame({"name": r.names, "stamp_s": st})
    for against, path in sorted(trajectories.items()):
        ref_df = formats.read_trajectory_csv(path)
        offset_s = camera_offset_s if against == "reference" else 0.0   # reference/: camera clock; truth/: common
        key = "ate_m" if against == "reference" else "ate_truth_m"
        try:
            a = associate_reference(against, path, ref_df, offset_s, reg, max_time_diff_s)
        except StageError as e:
            figs[key] = f"n/a (COLMAP registered {len(r.names)} of {r.frames} frames; {e})"
            continue
        fi, ri = a.frame_index, a.ref_index
        ref = ev_alg.Traj(st[fi], ref_df[["x", "y", "z"]].to_numpy(float)[ri],
                          ref_df[["qw", "qx", "qy", "qz"]].to_numpy(float)[ri])
        T = r.T_world_cam[fi]
        # Sim(3): COLMAP's reconstruction has no metric scale (Umeyama 1991 with scale, evo)
        res = ev_alg.ate(ev_alg.Traj(st[fi], T[:, :3, 3], matrix_to_quat_wxyz(T[:, :3, :3])), ref, "sim3",
                         max_time_diff_s)
        rows.append({"method": "colmap", "against": against, "align": "sim3", "ate_m": res.ate_rmse_m,
                     "matched": res.matched, "path_length_m": res.path_length_m,
                     "ref_path_length_m": res.ref_path_length_m, "scale": res.scale})
        formats.write_table(out / f"aligned_{against}.parquet", pd.DataFrame({
            "stamp_s": st[fi], "name": np.asarray(r.names)[fi],
            "x": res.aligned_xyz[:, 0], "y": res.aligned_xyz[:, 1], "z": res.aligned_xyz[:, 2],
            "ref_x": res.ref_xyz[:, 0], "ref_y": res.ref_xyz[:, 1], "ref_z": res.ref_xyz[:, 2]}))
        figs[key] = round(res.ate_rmse_m, 4)
        figs.setdefault("path_length_m", round(res.path_length_m, 3))
        figs.setdefault("sim3_scale", round(res.scale, 6))
        figs[f"{against}.matched"] = res.matched
    formats.write_table(out / "ate.parquet", pd.DataFrame(rows, columns=[
        "method", "against", "align", "ate_m", "matched", "path_length_m", "ref_path_length_m", "scale"]))
    if not rows:
        why = "no reference or truth trajectory matched" if trajectories else \
            "the survey has no reference/trajectory.csv and no truth/trajectory.csv"
        figs.setdefault("ate_m", f"n/a ({why})")
        figs["path_length_m"] = f"n/a (no metric scale: {why})"
    figs.setdefault("ate_m", "n/a (the survey has no reference/trajectory.csv)")
    logger.info("baseline.colmap: %d of %d frames registered (%d model(s)), ATE %s m (truth %s m)",
                len(r.names), r.frames, r.models, figs.get("ate_m"), figs.get("ate_truth_m"))
    return {**figs, "timings": r.timings}


# -- wiring ------------------------------------------------------------------------------------
def evaluation_trajectories(ingest: Manifest) -> tuple[dict[str, Path], float]:
    """(against -> trajectory file, clock_offsets_s.camera) of the survey (navigation's
    reference_trajectories: reference/ on the camera clock, truth/ on the common clock)."""
    from flows.nodes.navigation import reference_trajectories

    refs = reference_trajectories(IngestArtifact(ingest).survey)
    offset = refs["reference"][2] if "reference" in refs else 0.0
    return {k: v[0] for k, v in refs.items()}, float(offset)


def baseline(ctx, cfg: BaselineSection, max_time_diff_s: float, ingest: Manifest, rectify: Manifest) -> dict:
    """baseline.colmap (flows.stage.submit: a future inside a Prefect flow, a Manifest outside)."""
    trajectories, offset = evaluation_trajectories(resolve(ingest))
    return {"baseline.colmap": submit(baseline_colmap, ctx, cfg, rectify=rectify, trajectories=trajectories,
                                      camera_offset_s=offset, max_time_diff_s=max_time_diff_s)}
