"""ReefMapGS loop nodes: rings -> splat.seed -> splat.ring (one per ring) -> splat (final pass).

Thin adapters: each reads its artifacts (``flows.nodes.splat_io``), calls the pure step in
``stages/splat/`` (``rings.plan_rings``, ``ring_step.seed_step`` / ``ring_step`` / ``final_pass``)
and writes what it returns. Artifacts:

- rings: ``rings.parquet`` one row per graph pose: index, stamp_s, name, ring (-1 = unusable),
  heldout, distance_m, sigma_pos_m, usable, reason, x..qz (the initial T_world_cam);
  ``rings.json`` per-ring figures and the scene extent.
- splat.seed / splat.ring (item ``ring-000``, ``ring-001``, ...): the loop's state after that
  ring (``flows.nodes.splat_io``: map.npz, map.ply, graph_state.npz, poses.parquet, beta.npz) and
  ``tracks.parquet`` (this ring's tracking results).
- splat: the final map after a pass over every frame: ``map.ply``, ``map.npz``,
  ``trajectory.parquet`` + ``trajectory.tum`` (the loop's trajectory, whose ATE is ``ate_m``: the
  graph re-solved with every 3DGS prior when ``reopt``, else the map's poses; with sigma_pos_m),
  ``trajectory_map.parquet`` + ``.tum`` (the poses the map is built and rendered with: refined where
  tracking was accepted, the graph's elsewhere), ``ate.parquet``.
  With ``splat.resolve.odom_scale`` each re-solve (a ring's, the final one) also estimates the
  odometry's horizontal scale: figures ``odom_scale`` (taken), ``odom_scale_minimum``,
  ``odom_scale_chi2`` (its likelihood-ratio statistic against 1), ``odom_scale_solves``; with
  ``splat.resolve.odom_heading`` also the odometry's heading misalignment (``odom_heading_deg``,
  ``odom_heading_minimum_deg``, ``odom_heading_chi2``). Both are recomputed from the priors at every
  re-solve, so they need no state of their own.

Each ring iteration is keyed on the previous ring's artifact, the rings artifact, the
upstream artifacts and the config, and it rebuilds everything it needs (the map, the
optimiser, the graph with its priors and warm-start values) from those files: a run killed
in ring k resumes at ring k and continues exactly as an uninterrupted run would.
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Optional

import numpy as np
import pandas as pd
import torch

from flows.nodes import splat_io as io
from flows.progress import Progress
from flows.stage import stage
from stages import ekf as ekf_alg
from stages.geometry import poses_of
from stages.graph import GraphSection
from stages.splat.config import RingsSection, SplatSection, UncertaintySection
from stages.splat.gaussians import scene_extent
from stages.splat.ring_step import (beta_figures, final_pass, final_rows, ring_map_steps, ring_rows, ring_step,
                                    seed_rows, seed_step, seed_steps)
from stages.splat.rings import plan_rings
from stages.splat.state import POSE_COLS
from storage import formats
from storage.artifacts import IngestArtifact
from storage.errors import StageError
from storage.store import Manifest

logger = logging.getLogger(__name__)


def _progress_fn(p: Progress):
    return lambda k, **post: p.update(k, **post) if k else None


def ring_items(n: int) -> list[str]:
    return [f"ring-{k:03d}" for k in range(n)]


# -- rings ------------------------------------------------------------------------------
@stage("rings", version="1")
def rings(out: Path, cfg: RingsSection, ingest: Manifest, graph: Manifest, rectify: Manifest,
          monodepth: Manifest, poses: str, max_time_diff_s: float) -> dict:
    traj = formats.read_table(graph.path("trajectory.parquet"))
    T = poses_of(traj)
    names = traj["name"].astype(str).to_numpy()
    stamps = traj["stamp_s"].to_numpy(float)
    if poses == "reference":
        T = io.reference_T_world_cam(IngestArtifact(ingest).survey, names, stamps, T, max_time_diff_s)
    rect, dep = io.frame_table(rectify), io.frame_table(monodepth)
    sigma = traj["sigma_pos_m"].to_numpy(float)
    plan = plan_rings(T, np.array([n in rect.index and bool(rect.loc[n, "ok"]) for n in names], bool),
                      np.array([n in dep.index and bool(dep.loc[n, "ok"]) for n in names], bool), sigma,
                      cfg.ring_width_m, cfg.min_ring_frames, cfg.seed_min_frames, cfg.heldout_every,
                      cfg.keyframe_every, "no reference pose" if poses == "reference" else "no pose")
    if plan.usable.sum() == 0:
        raise StageError(f"rings: none of the {len(names)} frames is usable (rectified, with a depth map and a "
                         f"pose); see the rectify and monodepth artifacts' frames.parquet")
    r, table = plan.rings, plan.table
    formats.write_table(out / "rings.parquet", pd.DataFrame({
        "index": np.arange(len(names)), "stamp_s": stamps, "name": names, "ring": r.ring, "heldout": r.heldout,
        "distance_m": r.distance_m, "sigma_pos_m": sigma, "usable": plan.usable, "reason": plan.reason,
        **ekf_alg.pose_rows(np.where(np.isfinite(T), T, np.eye(4)))}))
    extent = scene_extent(T[plan.usable])
    formats.write_json(out / "rings.json", {"rings": table, "extent_m": extent, "poses": poses,
                                            "heldout_every": cfg.heldout_every})
    seed_s = table[0]["mean_sigma_pos_m"] if table else None
    others = [t["mean_sigma_pos_m"] for t in table[1:] if t["mean_sigma_pos_m"] is not None]
    if seed_s is not None and others and seed_s > min(others):
        logger.warning("rings: the seed ring's mean σ_pos %.4f m is not the lowest (%.4f m): the tag region is "
                       "not the best-constrained one", seed_s, min(others))
    logger.info("rings: %d rings of %.2f m, seed %d frames, %d held out, %d unusable, %d not keyframes", r.count,
                cfg.ring_width_m, table[0]["frames"] if table else 0, int(r.heldout.sum()), plan.unusable,
                plan.non_keyframes)
    return {"rings": r.count, "seed_frames": table[0]["frames"] if table else 0,
            "heldout_frames": int(r.heldout.sum()), "unusable_frames": plan.unusable,
            "non_keyframes": plan.non_keyframes, "extent_m": round(extent, 3), "per_ring": table}


def _rings_inputs(rings: Manifest) -> tuple[pd.DataFrame, float]:
    return formats.read_table(rings.path("rings.parquet")), float(formats.read_json(rings.path("rings.json"))["extent_m"])


# -- splat.seed ------------------------------------------------------------------------------
# What the seed does not read: tracking, the 3DGS pose factors and the re-solve, the final pass. Changing
# one (a Table II reopt run, splat.factors.sigma) reuses the seed; every other splat field keys it.
SEED_UNREAD = ("reopt", "track", "factors", "resolve", "final")
SEED_FIELDS = tuple(f for f in SplatSection.model_fields if f not in SEED_UNREAD)


@stage("splat.seed", version="1", config_fields=SEED_FIELDS)
def splat_seed(out: Path, cfg: SplatSection, rings: Manifest, graph: Manifest, rectify: Manifest,
               monodepth: Manifest, ingest: Manifest, threads: int, numerics: str = "",
               ucfg: Optional[UncertaintySection] = None, features: Optional[Manifest] = None) -> dict:
    torch.set_num_threads(threads)
    rdf, extent = _rings_inputs(rings)
    traj = formats.read_table(graph.path("trajectory.parquet"))
    cov = np.stack(traj["cov_6x6"].map(lambda c: np.asarray(c, float).reshape(6, 6)))
    frames = io.load_frames(rdf, seed_rows(rdf, cfg), rectify, monodepth, features)
    points = (io.sfm_points(IngestArtifact(ingest).survey, rdf, poses_of(rdf))
              if cfg.init == "sfm" else None)
    n = int(((rdf["ring"].to_numpy() >= 0) & ~rdf["heldout"].to_numpy(bool)).sum()) \
        if cfg.schedule == "batch" else len(frames)
    with Progress(seed_steps(cfg, n), "splat.seed", unit="steps") as prog:
        res = seed_step(rdf, frames, cov, traj["sigma_pos_m"].to_numpy(float), cfg, extent, ucfg, points,
                        progress=_progress_fn(prog))
    io.write_state(out, res.state)
    examples = io.beta_examples(out, res.state.beta, frames, ucfg.examples_per_ring if ucfg else 0, "ring000")
    f = res.figures
    logger.info("splat.seed: %d frames, %d Gaussians from %s -> %d after %d steps (L1 %.4f)", f["frames"],
                f["gaussians_initial"], cfg.init, f["gaussians"], f["steps"], f["mean_l1"])
    return {**f, **({"beta_examples": examples} if examples else {})}


# -- splat.ring -------------------------------------------------------------------------------
@stage("splat.ring", version="1")
def splat_ring(out: Path, cfg: SplatSection, prev: Manifest, rings: Manifest, ring: int, rectify: Manifest,
               monodepth: Manifest, ingest: Manifest, ekf: Manifest, landmark: Manifest, attitude: Manifest,
               graph_cfg: GraphSection, threads: int, numerics: str = "",
               ucfg: Optional[UncertaintySection] = None, features: Optional[Manifest] = None) -> dict:
    torch.set_num_threads(threads)
    rdf, extent = _rings_inputs(rings)
    st = io.read_state(prev, ucfg, cfg.seed)
    new_rows, mapped_rows = ring_rows(st, rdf, ring)
    loaded = io.load_frames(rdf, np.concatenate([new_rows, mapped_rows]), rectify, monodepth, features)
    new_frames, mapped_frames = loaded[:len(new_rows)], loaded[len(new_rows):]
    with Progress(len(new_frames), f"splat ring {ring}: track", unit="frames") as pt, \
            Progress(ring_map_steps(cfg, new_frames), f"splat ring {ring}: map", unit="steps") as pm:
        def both(k, **post):
            if post.get("stage") == "track":
                pt.update(1)
            elif k:
                pm.update(k, **post)
        res = ring_step(st, ring, rdf, new_frames, mapped_frames, cfg, extent,
                        io.graph_problem(graph_cfg, ingest, ekf, landmark, attitude), ucfg, progress=both)
    io.write_state(out, res.state)
    formats.write_table(out / "tracks.parquet", res.tracks)
    examples = io.beta_examples(out, res.state.beta, [f for f in new_frames if not f.heldout],
                                ucfg.examples_per_ring if ucfg else 0, f"ring{ring:03d}")
    f = res.figures
    logger.info("splat ring %d: %d frames (%d refined, %d rejected), +%d Gaussians -> %d, %d steps, L1 %.4f%s",
                ring, f["frames"], f["refined"], f["rejected"], f["added"], f["gaussians"], f["steps"],
                f["mean_l1"], ", graph re-solved" if f["resolved"] else "")
    return {**f, **({"beta_examples": examples} if examples else {}), "timings": res.timings}


# -- splat (final pass) -------------------------------------------------------------------------
@stage("splat", version="1")
def splat_final(out: Path, cfg: SplatSection, last: Manifest, rings: Manifest, rectify: Manifest,
                monodepth: Manifest, ingest: Manifest, ekf: Manifest, landmark: Manifest, attitude: Manifest,
                graph_cfg: GraphSection, ring_artifacts: list, threads: int, max_time_diff_s: float,
                numerics: str = "", ucfg: Optional[UncertaintySection] = None, features: Optional[Manifest] = None,
                beta_off: Optional[str] = None) -> dict:
    torch.set_num_threads(threads)
    rdf, extent = _rings_inputs(rings)
    st = io.read_state(last, ucfg, cfg.seed)
    frames = io.load_frames(rdf, final_rows(st), rectify, monodepth, features)
    with Progress(max(cfg.final.iterations_per_frame * len(frames), 1), "splat final pass", unit="steps") as prog:
        res = final_pass(st, frames, cfg, extent, io.graph_problem(graph_cfg, ingest, ekf, landmark, attitude),
                         ucfg, progress=_progress_fn(prog))
    io.write_map(out, res.state.gmap, res.step, res.state.beta)
    poses = res.poses
    stamps = poses["stamp_s"].to_numpy(float)
    base = {"stamp_s": poses["stamp_s"], "name": poses["name"], "status": poses["status"], "ring": poses["ring"],
            "heldout": poses["heldout"]}
    formats.write_table(out / "trajectory.parquet", pd.DataFrame({**base, **ekf_alg.pose_rows(res.T_loop),
                                                                  "sigma_pos_m": res.sigma_pos,
                                                                  "cov_6x6": [c.ravel().tolist() for c in res.cov]}))
    io.write_tum(out / "trajectory.tum", stamps, res.T_loop)
    formats.write_table(out / "trajectory_map.parquet", pd.DataFrame({**base, **{c: poses[c] for c in POSE_COLS}}))
    io.write_tum(out / "trajectory_map.tum", stamps, res.T_map)
    ate_rows = io.trajectory_ate(IngestArtifact(ingest).survey, poses["name"].astype(str).to_numpy(),
                                 stamps, {"splat": res.T_loop, "splat_map": res.T_map}, max_time_diff_s)
    formats.write_table(out / "ate.parquet", pd.DataFrame(ate_rows, columns=["method", "against", "ate_m", "matched"]))
    ring_figures = [m.figures for m in ring_artifacts]
    figs = {"rings_done": (1 + len(ring_figures)) if cfg.schedule == "incremental" else 0, **res.figures,
            "per_ring": ring_figures,
            "uncertainty": (features.figures.get("source") if features is not None and res.state.beta is not None
                            else (beta_off or "n/a (no features)")), **beta_figures(res.weighting)}
    figs.update(_ate_figures(ate_rows))
    figs.update(io.loop_nees(IngestArtifact(ingest).survey, poses["name"].astype(str).to_numpy(), stamps, res.T_loop,
                             res.cov, max_time_diff_s) if cfg.reopt else
                {"nees_pos": "n/a (reopt off: the map's poses have no marginals)"})
    # where the time went (timings: never keyed): the rings' phases and this final pass
    tot: dict = {}
    for m in ring_artifacts:
        for k, v in (getattr(m, "timings", None) or {}).items():
            if k in ("track_s", "grow_s", "map_s", "resolve_s"):
                tot[k] = round(tot.get(k, 0.0) + float(v), 3)
    figs["timings"] = {**tot, "rings_wall_s": round(sum(float(m.wall_s) for m in ring_artifacts), 3)}
    logger.info("splat: %d rings, %d refined / %d rejected, %d re-solves, %d Gaussians, ATE %s m (truth %s m)",
                figs["rings_done"], figs["frames_refined"], figs["frames_rejected"], figs["reopt_count"],
                figs["gaussians"], figs["ate_m"], figs["ate_truth_m"])
    return figs


def _ate_figures(ate_rows: list[dict]) -> dict:
    """``ate_m`` / ``ate_map_m`` (+ ``_truth``, ``_tag_frame_truth``) from the ATE rows; n/a with the
    missing file where the survey has no such trajectory."""
    figs = {}
    for r in ate_rows:
        suffix = {"reference": "", "truth": "_truth"}.get(r["against"], "_tag_frame_truth")
        key = "ate" if r["method"] == "splat" else "ate_map"
        figs[f"{key}{suffix}_m"] = round(r["ate_m"], 4)
    for k, f in (("ate", "reference/trajectory.csv"), ("ate_truth", "truth/trajectory.csv"),
                 ("ate_tag_frame_truth", "truth/trajectory.csv")):
        for m in (k, k.replace("ate", "ate_map", 1)):
            figs.setdefault(f"{m}_m", f"n/a (the survey has no {f})")
    return figs
