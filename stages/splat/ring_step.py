"""The ReefMapGS loop's three steps as pure functions (paper Sec. III-C): the seed, one ring, the
final pass. Frames, a :class:`~stages.splat.state.RingState` and the splat section in; the next
state and the step's figures out. No Prefect, no artifact store, no files: the flow layer
(``flows.nodes.splat``) loads the frames and the previous state from artifacts, calls these and
writes what they return.

ring step k (after the seed, ring 0):
  1. track every frame of ring k against the map, from its current graph pose;
  2. turn the accepted refinements into 3DGS pose priors (Σ_3DGS, paper Eq. 1-2) and, when the
     re-solve rule allows (the frontier's σ under ``reopt_factor`` × the seed's), re-solve the graph;
  3. grow the map from metric depth where it is empty, at the refined (or re-solved) poses;
  4. optimise the map over every mapped frame so far, sampling rings evenly.
(1, 3 and 4 are :func:`stages.splat.loop.ring_iteration`; 2 is its ``resolve`` callback, here.)
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Optional, Sequence

import numpy as np
import pandas as pd
import torch

from stages.geometry import poses_of

from . import bridge
from .config import SplatSection, UncertaintySection
from .frames import Frame
from .loop import inv, map_params, ring_iteration, seed_map
from .mapping import BetaWeighting, MapReport, optimise
from .resolve import GraphProblem, reopt_enabled, resolve_graph, scale_figures
from .rings import factors_disagree, rule_sigmas, should_resolve
from .state import RingState, heldout_follow, initial_poses_table, set_pose
from .track import rejection_counts
from .uncertainty import BetaModel, BetaParams

Progress = Optional[Callable[..., None]]   # progress(k, **postfix): k steps done (0: a tracked frame)
GraphLoader = Callable[[], GraphProblem]    # reads the graph's inputs when a re-solve needs them

TRACK_COLUMNS = ["name", "index", "heldout", "accepted", "reason", "loss_initial", "loss_final", "iterations",
                 "pixels", "coverage", "correction_m", "correction_deg", "prior_sigma_xy_m", "prior_sigma_yaw_deg",
                 "graph_sigma_xy_m", "graph_sigma_yaw_deg", "outlier_d2", "inflation"]


def r5(x: float, nd: int = 5):
    """A figure rounded to ``nd`` places, None when not finite."""
    return round(float(x), nd) if np.isfinite(x) else None


# -- β: the uncertainty MLP (paper Eq. 3-4), trained with the map and carried from ring to ring
def beta_params(u: UncertaintySection, seed: int) -> BetaParams:
    return BetaParams(u.hidden, u.dropout, u.beta_min, u.lr, u.lambda_var, u.lambda_log, u.sim_threshold,
                      seed=seed, residual=u.residual)


def new_beta(u: Optional[UncertaintySection], frames: Sequence[Frame], seed: int) -> Optional[BetaModel]:
    """A fresh β model sized to the frames' features; None with β off or no frame with features."""
    ch = next((int(f.feats.shape[-1]) for f in frames if f.feats is not None), None)
    if u is None or ch is None:
        return None
    return BetaModel(ch, beta_params(u, seed))


def beta_figures(w: Optional[BetaWeighting]) -> dict:
    if w is None:
        return {}
    ls = [x for x in w.losses if np.isfinite(x)]
    return {"beta_steps": len(w.losses), "beta_loss": r5(float(np.mean(ls[-50:]))) if ls else None}


@dataclass
class StepResult:
    """A seed or ring step's output: the state to hand on, its figures (keyed content) and, for a
    ring, the tracking table (``tracks.parquet``)."""

    state: RingState
    figures: dict
    tracks: pd.DataFrame = field(default_factory=lambda: pd.DataFrame(columns=TRACK_COLUMNS))
    timings: dict = field(default_factory=dict)   # wall seconds per phase: never keyed


# -- the seed (ring 0) ------------------------------------------------------------------------
def seed_rows(rings_df: pd.DataFrame, sp: SplatSection) -> np.ndarray:
    """The rows the seed maps: ring 0 (incremental), or every usable frame (batch); never held-out ones."""
    ring, held = rings_df["ring"].to_numpy(), rings_df["heldout"].to_numpy(bool)
    return np.flatnonzero(((ring >= 0) if sp.schedule == "batch" else (ring == 0)) & ~held)


def seed_step(rings_df: pd.DataFrame, frames: list[Frame], graph_cov: np.ndarray, graph_sigma: np.ndarray,
              sp: SplatSection, extent: float, ucfg: Optional[UncertaintySection] = None,
              points: Optional[tuple[np.ndarray, np.ndarray]] = None, progress: Progress = None) -> StepResult:
    """The map seeded on ``frames`` (the rows of :func:`seed_rows`, in that order) at their rings-stage
    poses; the graph's marginals ``graph_cov`` [N, 6, 6] / ``graph_sigma`` [N] start the loop's state."""
    ring = rings_df["ring"].to_numpy()
    held = rings_df["heldout"].to_numpy(bool)
    rows = seed_rows(rings_df, sp)
    for f in frames:
        f.ring = 0 if sp.schedule == "batch" else f.ring
    beta = new_beta(ucfg, frames, sp.seed)
    weighting = BetaWeighting(beta) if beta is not None else None
    T0 = poses_of(rings_df)
    T_by_name = {f.name: T0[f.index] for f in frames}
    # batch: the same number of steps the incremental schedule spends on all rings
    n = int(((ring >= 0) & ~held).sum()) if sp.schedule == "batch" else len(frames)
    steps = seed_steps(sp, n)
    gmap, step, rep, n0 = seed_map(frames, T_by_name, sp, extent, steps, sp.backend, points,
                                   progress=progress, weights=weighting)
    poses = initial_poses_table(rings_df)
    done = rows if sp.schedule == "incremental" else np.flatnonzero(ring >= 0)
    poses.loc[done, "status"] = "seed"
    state = RingState(gmap, step, T0.copy(), np.asarray(graph_sigma, float), graph_cov, np.zeros(0, np.int64),
                      np.zeros((0, 4, 4)), 0, poses, beta)
    figs = {"frames": len(frames), "gaussians_initial": n0, "gaussians": gmap.num, "steps": rep.steps,
            "mean_l1": round(rep.mean_l1, 5), "cloned": rep.cloned, "split": rep.split, "pruned": rep.pruned,
            "init": sp.init, "schedule": sp.schedule, **beta_figures(weighting)}
    return StepResult(state, figs)


def seed_steps(sp: SplatSection, frames: int) -> int:
    """Mapping steps of a seed over ``frames`` frames (the batch schedule: every usable frame)."""
    return max(sp.map.min_iterations, sp.map.iterations_per_frame * frames)


def ring_map_steps(sp: SplatSection, new_frames: Sequence[Frame]) -> int:
    """Mapping steps of a ring: per new training frame, at least ``map_min_iterations``."""
    return max(sp.map.min_iterations, sp.map.iterations_per_frame * sum(not f.heldout for f in new_frames))


# -- one ring ---------------------------------------------------------------------------------
def ring_rows(state: RingState, rings_df: pd.DataFrame, ring: int) -> tuple[np.ndarray, np.ndarray]:
    """(the ring's own rows, the rows of every earlier mapped training frame): the frames a ring step reads."""
    new_rows = np.flatnonzero(rings_df["ring"].to_numpy() == ring)
    mapped = state.poses[(state.poses["status"] != "pending") & ~state.poses["heldout"].to_numpy(bool)]
    return new_rows, mapped.index.to_numpy()


def ring_step(state: RingState, ring: int, rings_df: pd.DataFrame, new_frames: list[Frame],
              mapped_frames: list[Frame], sp: SplatSection, extent: float, graph: Optional[GraphLoader] = None,
              ucfg: Optional[UncertaintySection] = None, progress: Progress = None) -> StepResult:
    """Ring ``ring`` (≥ 1) from ``state`` (the previous ring's, whose map it updates in place):
    ``new_frames``/``mapped_frames`` are the rows of :func:`ring_rows`; ``graph`` loads the pose graph
    when the re-solve rule calls for it (None: no re-solve)."""
    st = state
    ring_of = rings_df["ring"].to_numpy()
    loaded = [*new_frames, *mapped_frames]
    if st.beta is None:   # β switched on after the seed: it starts here
        st.beta = new_beta(ucfg, loaded, sp.seed)
    weighting = BetaWeighting(st.beta) if st.beta is not None else None
    T_init = {f.name: st.estimate[f.index] for f in new_frames}
    # -- factors: accepted refined poses become Σ_3DGS priors; the re-solve rule (paper Sec. III-C). Run
    # between tracking and mapping, so that with map_poses: graph the ring is mapped at the re-solved poses.
    seed_sigma, frontier_sigma = rule_sigmas(st.sigma_pos, rings_df["sigma_pos_m"].to_numpy(float), ring_of, ring,
                                             sp.resolve.sigma)
    solved = {"prior_index": st.prior_index, "prior_T": st.prior_T, "prior_cov": st.prior_cov,
              "estimate": st.estimate, "sigma": st.sigma_pos, "cov": st.cov, "resolves": st.resolves,
              "resolved": False, "scale": None, "why": "no: no new factor" if reopt_enabled(sp) else "no: reopt off"}

    def resolve(tracks: dict) -> Optional[dict]:
        acc = [f for f in new_frames if tracks[f.name].accepted]
        if not (reopt_enabled(sp) and acc):
            return None
        solved["prior_index"] = np.concatenate([st.prior_index, np.array([f.index for f in acc], np.int64)])
        T_acc = np.stack([inv(tracks[f.name].factor_pose(inv(T_init[f.name]))) for f in acc])
        solved["prior_T"] = np.concatenate([st.prior_T, T_acc])
        if sp.factors.sigma == "measured":
            solved["prior_cov"] = np.concatenate([st.prior_cov, bridge.measured_prior_covariances(
                [_measured_cov(tracks[f.name], sp, floor_m) for f in acc], sp.track.dof, T_acc[:, :3, :3],
                sp.factors.sigma_rot_rad, sp.factors.sigma_m)])
        elif sp.factors.sigma == "tracked":
            solved["prior_cov"] = np.concatenate([st.prior_cov, bridge.tracked_prior_covariances(
                [tracks[f.name].cov_x for f in acc], sp.track.dof, T_acc[:, :3, :3],
                sp.factors.sigma_rot_rad, sp.factors.sigma_m)])
        why = _resolve_reason(sp, frontier_sigma, seed_sigma, [tracks[f.name].outlier_d2 for f in acc])
        solved["why"] = why
        if graph is None or why.startswith("no"):
            return None
        r = resolve_graph(graph(), st.estimate, solved["prior_index"], solved["prior_T"], solved["prior_cov"], sp)
        solved.update(estimate=r.T_world_cam, sigma=r.sigma_pos_m, cov=r.cov, scale=r.scale,
                      resolves=solved["resolves"] + 1, resolved=True)
        if sp.resolve.map_poses != "graph":
            return None
        return {f.name: solved["estimate"][f.index] for f in loaded}

    prior_cov = {f.name: st.cov[f.index] for f in new_frames} if sp.track.prior == "graph" else None
    floor_m = factor_floor_m(sp, rings_df)
    res = ring_iteration(st.gmap, st.step, ring, new_frames, mapped_frames, T_init, st.mapped_T(), sp, extent,
                         sp.backend, progress=progress, weights=weighting,
                         sigma_pos={f.name: float(st.sigma_pos[f.index]) for f in new_frames}, prior_cov=prior_cov,
                         floor_m=floor_m, resolve=resolve)
    poses = st.poses.copy()
    rows = np.array([f.index for f in new_frames], np.int64)
    if len(rows):
        set_pose(poses, rows, np.stack([res.T_world_cam[f.name] for f in new_frames]))
    if mapped_frames:      # the earlier rings' frames, moved with the re-solve when map_poses is graph
        set_pose(poses, np.array([f.index for f in mapped_frames], np.int64),
                 np.stack([res.T_world_cam_mapped[f.name] for f in mapped_frames]))
    if solved["resolved"] and sp.resolve.map_poses == "graph":
        heldout_follow(poses, solved["estimate"], ring)
    prior_sig = _prior_sigmas(solved["prior_index"][len(st.prior_index):], solved["prior_T"][len(st.prior_index):],
                              solved["prior_cov"][len(st.prior_cov):])
    graph_sig = _prior_sigmas(rows, st.estimate[rows], st.cov[rows]) if len(rows) else {}
    tracks = []
    for f in new_frames:
        r = res.tracks[f.name]
        poses.loc[f.index, ["status", "reason"]] = ["refined" if r.accepted else "rejected", r.reason]
        poses.loc[f.index, ["correction_m", "correction_deg", "loss_initial", "loss_final"]] = [
            r.correction_m, r.correction_deg, r.loss_initial, r.loss_final]
        poses.loc[f.index, "iterations"] = r.iterations
        sig = prior_sig.get(f.index, (np.nan, np.nan))
        gsig = graph_sig.get(f.index, (np.nan, np.nan))
        tracks.append({"name": f.name, "index": f.index, "heldout": f.heldout, "accepted": r.accepted,
                       "reason": r.reason, "loss_initial": r.loss_initial, "loss_final": r.loss_final,
                       "iterations": r.iterations, "pixels": r.pixels, "coverage": r.coverage,
                       "correction_m": r.correction_m, "correction_deg": r.correction_deg,
                       "prior_sigma_xy_m": sig[0], "prior_sigma_yaw_deg": sig[1], "graph_sigma_xy_m": gsig[0],
                       "graph_sigma_yaw_deg": gsig[1], "outlier_d2": r.outlier_d2, "inflation": r.inflation})
    tdf = pd.DataFrame(tracks, columns=TRACK_COLUMNS)
    acc = tdf[tdf["accepted"]] if len(tdf) else tdf
    resolved = solved["resolved"]
    seconds = dict(res.seconds)
    if not resolved:
        seconds.pop("resolve_s", None)
    nxt = RingState(st.gmap, res.step, solved["estimate"], solved["sigma"], solved["cov"], solved["prior_index"],
                    solved["prior_T"], solved["resolves"], poses, st.beta, solved["prior_cov"])
    n_acc = int(tdf["accepted"].sum()) if len(tdf) else 0
    rejected_by = rejection_counts(tdf.loc[~tdf["accepted"].astype(bool), "reason"]) if len(tdf) else {}
    figs = {"ring": ring, "frames": len(new_frames), "heldout": int(sum(f.heldout for f in new_frames)),
            "refined": n_acc, "rejected": int(len(tdf) - n_acc), "abandoned": rejected_by.get("abandoned", 0),
            "rejected_by": rejected_by,
            "mean_correction_m": round(float(acc["correction_m"].mean()), 5) if n_acc else None,
            "mean_correction_deg": round(float(acc["correction_deg"].mean()), 4) if n_acc else None,
            "added": res.added, "gaussians": st.gmap.num, "steps": res.report.steps,
            "mean_l1": round(res.report.mean_l1, 5), "cloned": res.report.cloned, "split": res.report.split,
            "pruned": res.report.pruned, "resolved": resolved, "resolve_reason": solved["why"],
            "factor_floor_m": r5(floor_m) if sp.factors.sigma == "measured" else None,
            "frontier_sigma_pos_m": r5(frontier_sigma),
            "seed_sigma_pos_m": r5(seed_sigma), "priors": int(len(solved["prior_index"])),
            **(scale_figures(solved["scale"], sp) if resolved else {}), **beta_figures(weighting)}
    timings = {**{k: round(v, 3) for k, v in seconds.items()},
               "track_per_frame_s": round(seconds["track_s"] / max(len(new_frames), 1), 4),
               "map_per_step_s": round(seconds["map_s"] / max(res.report.steps, 1), 4)}
    return StepResult(nxt, figs, tdf, timings)


def _resolve_reason(sp: SplatSection, frontier_sigma: float, seed_sigma: float, d2: list) -> str:
    """Whether to re-solve after a ring with new factors, and why ("yes: ..." / "no: ..."), by
    ``splat.resolve.rule``: sigma (the paper's, Sec. III-C), every ring, or chi2 (the factors disagree with the
    graph: :func:`stages.splat.rings.factors_disagree`)."""
    rule = sp.resolve.rule
    if rule == "every":
        return "yes: every ring (splat.resolve.rule every)"
    if rule == "chi2":
        dof = {"xy_yaw": 3, "xyz_yaw": 4}.get(sp.track.dof, 6)
        bad, sf = factors_disagree(np.asarray(d2, float), dof, sp.resolve.chi2_p)
        return (f"{'yes' if bad else 'no'}: the ring's factors' summed innovation has p = {sf:.3g} "
                f"({'below' if bad else 'not below'} 1 - splat.resolve.chi2_p {1 - sp.resolve.chi2_p:g})")
    ok = should_resolve(frontier_sigma, seed_sigma, sp.resolve.factor)
    return (f"{'yes' if ok else 'no'}: frontier σ_pos {frontier_sigma:.4f} m {'within' if ok else 'beyond'} "
            f"splat.resolve.factor {sp.resolve.factor:g} x the seed's {seed_sigma:.4f} m")


def factor_floor_m(sp: SplatSection, rings_df: pd.DataFrame) -> float:
    """[m] the translation floor of the measured 3DGS factors (``splat.factors.floor``): seed = the seed ring's
    position σ per axis, sqrt(mean σ_pos² / 3) over its frames from the graph's marginals before the loop (the
    rings stage's ``sigma_pos_m``), at least ``sigma_floor_m``. A frame is tracked against a map built at the
    earlier frames' poses, so its tracked pose shares their error (docs/RESULTS.md, 2026-12-22: the residuals
    cannot see it); the seed's poses register the map to the world, and the graph's marginals say how well."""
    if sp.factors.floor != "seed":
        return sp.factors.sigma_floor_m
    s = rings_df.loc[rings_df["ring"].to_numpy() == 0, "sigma_pos_m"].to_numpy(float)
    s = s[np.isfinite(s)]
    if not len(s):
        return sp.factors.sigma_floor_m
    return max(sp.factors.sigma_floor_m, float(np.sqrt(np.mean(s ** 2) / 3.0)))


def _measured_cov(r, sp: SplatSection, floor_m: float) -> Optional[np.ndarray]:
    """A frame's measured factor covariance of x: MAP tracking's (floored by its screen), else cov_x floored."""
    if r.factor_cov_x is not None:
        return r.factor_cov_x
    if r.cov_x is None:
        return None
    return np.asarray(r.cov_x, np.float64) + bridge.floor_cov(sp.track.dof, floor_m, sp.factors.sigma_floor_rad)


def _prior_sigmas(index: np.ndarray, T: np.ndarray, cov: np.ndarray) -> dict[int, tuple[float, float]]:
    """frame index -> (horizontal translation σ [m], yaw σ [deg]) of each new prior in the world frame:
    what its covariance [6, 6] (GTSAM order: rot, trans; body frame) weighs."""
    out = {}
    for j in range(len(cov)):
        R = T[j][:3, :3]
        out[int(index[j])] = (float(np.sqrt(np.trace((R @ cov[j][3:, 3:] @ R.T)[:2, :2]) / 2)),
                              float(np.degrees(np.sqrt((R @ cov[j][:3, :3] @ R.T)[2, 2]))))
    return out


# -- the final pass -------------------------------------------------------------------------------
@dataclass
class FinalResult:
    state: RingState           # the last ring's state, its map after the final pass
    step: int
    report: MapReport
    poses: pd.DataFrame        # the pose table, pending frames at the graph's latest estimate
    T_map: np.ndarray          # [N, 4, 4] the poses the map is built and rendered with
    T_loop: np.ndarray         # [N, 4, 4] the loop's trajectory (the final re-solve with reopt, else T_map)
    sigma_pos: np.ndarray      # [N] its position σ
    cov: np.ndarray            # [N, 6, 6] its marginals (GTSAM order; NaN without reopt: the map's poses have none)
    figures: dict
    weighting: Optional[BetaWeighting] = None


def final_rows(state: RingState) -> np.ndarray:
    """The rows the final pass maps: every mapped training frame."""
    p = state.poses
    return p.index[(p["status"] != "pending") & ~p["heldout"].to_numpy(bool)].to_numpy()


def final_pass(state: RingState, frames: list[Frame], sp: SplatSection, extent: float,
               graph: Optional[GraphLoader] = None, ucfg: Optional[UncertaintySection] = None,
               progress: Progress = None) -> FinalResult:
    """``final_iterations_per_frame`` steps over every mapped frame (``frames``: :func:`final_rows`),
    then, with reopt, one last solve of the graph with every 3DGS prior (paper Eq. 1-2): the loop's
    trajectory. Without reopt the trajectory is the poses the map is built with."""
    st = state
    poses = st.poses.copy()
    # frames the loop never reached keep the graph's latest estimate
    pend = poses.index[poses["status"] == "pending"].to_numpy()
    if len(pend):
        set_pose(poses, pend, st.estimate[pend])
    T_final = poses_of(poses)
    if st.beta is None:
        st.beta = new_beta(ucfg, frames, sp.seed)
    weighting = BetaWeighting(st.beta) if st.beta is not None else None
    bg = torch.tensor(sp.background, dtype=torch.float32)
    step, rep = optimise(st.gmap, frames, {f.name: inv(T_final[f.index]) for f in frames},
                         sp.final.iterations_per_frame * len(frames), map_params(sp, extent, sp.backend),
                         np.random.default_rng([sp.seed, 10**6]), st.step, bg, weights=weighting, progress=progress)
    estimate, sigma, cov, scale_fit = st.estimate, st.sigma_pos, st.cov, None
    if reopt_enabled(sp) and len(st.prior_index) and graph is not None:
        r = resolve_graph(graph(), st.estimate, st.prior_index, st.prior_T, st.prior_cov, sp)
        estimate, sigma, cov, scale_fit = r.T_world_cam, r.sigma_pos_m, r.cov, r.scale
    T_loop = estimate if reopt_enabled(sp) else T_final
    if not reopt_enabled(sp):
        cov = np.full((len(T_final), 6, 6), np.nan)
    acc = poses[poses["status"] == "refined"]
    figs = {"reopt_count": st.resolves,
            "frames_refined": int(len(acc)), "frames_rejected": int((poses["status"] == "rejected").sum()),
            "rejected_by": rejection_counts(poses.loc[poses["status"] == "rejected", "reason"]),
            "mean_correction_m": r5(acc["correction_m"].mean()) if len(acc) else None,
            "mean_correction_deg": r5(acc["correction_deg"].mean(), 4) if len(acc) else None,
            "gaussians": st.gmap.num, "final_steps": rep.steps, "final_mean_l1": r5(rep.mean_l1),
            "priors": int(len(st.prior_index)), **scale_figures(scale_fit, sp), "schedule": sp.schedule,
            "reopt": reopt_enabled(sp), "poses": sp.poses, "init": sp.init}
    return FinalResult(st, step, rep, poses, T_final, T_loop, sigma, cov, figs, weighting)
