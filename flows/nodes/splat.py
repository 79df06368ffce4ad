"""ReefMapGS loop nodes: rings -> splat.seed -> splat.ring (one per ring) -> splat (final pass).

Artifacts:
- rings: ``rings.parquet`` one row per graph pose: index, stamp_s, name, ring (-1 = unusable),
  heldout, distance_m, sigma_pos_m, usable, reason, x..qz (the initial T_world_cam);
  ``rings.json`` per-ring figures and the scene extent.
- splat.seed / splat.ring (item ``ring-000``, ``ring-001``, ...): the loop's state after that
  ring — ``map.npz`` (Gaussians, Adam moments, step), ``map.ply`` (standard 3DGS PLY),
  ``graph_state.npz`` (the graph's current estimate [N, 4, 4], σ_pos, cov, the 3DGS pose
  priors so far, re-solve count), ``poses.parquet`` (per frame: status seed | refined |
  rejected | pending, the pose the map uses, the tracking figures), ``tracks.parquet``
  (this ring's tracking results).
- splat: the final map after a pass over every frame: ``map.ply``, ``map.npz``,
  ``trajectory.parquet`` + ``trajectory.tum`` (the loop's trajectory, whose ATE is ``ate_m``: the
  graph re-solved with every 3DGS prior when ``reopt``, else the map's poses; with sigma_pos_m),
  ``trajectory_map.parquet`` + ``.tum`` (the poses the map is built and rendered with: refined where
  tracking was accepted, the graph's elsewhere), ``ate.parquet``.
  With ``splat.reopt_odom_scale`` each re-solve (a ring's, the final one) also estimates the
  odometry's horizontal scale: figures ``odom_scale`` (taken), ``odom_scale_minimum``,
  ``odom_scale_chi2`` (its likelihood-ratio statistic against 1), ``odom_scale_solves``; with
  ``splat.reopt_odom_heading`` also the odometry's heading misalignment (``odom_heading_deg``,
  ``odom_heading_minimum_deg``, ``odom_heading_chi2``). Both are recomputed from the priors at every
  re-solve, so they need no state of their own.

Each ring iteration is keyed on the previous ring's artifact, the rings artifact, the
upstream artifacts and the config, and it rebuilds everything it needs (the map, the
optimiser, the graph with its priors and warm-start values) from those files: a run killed
in ring k resumes at ring k and continues exactly as an uninterrupted run would.
"""
from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Optional

import numpy as np
import pandas as pd
import torch

from flows.progress import Progress
from flows.stage import stage
from stages import ekf as ekf_alg
from stages import evaluate_trajectory as ev_alg
from stages.geometry import T_from_xyz_quat, matrix_to_quat_wxyz
from stages.graph import GraphSection, PoseGraph
from stages.splat import bridge
from stages.splat.config import EvaluateRenderSection, RingsSection, SplatSection, UncertaintySection
from stages.splat.frames import Frame
from stages.splat.gaussians import GaussianMap, scene_extent
from stages.splat.loop import inv, map_params, ring_iteration, seed_map
from stages.splat.mapping import BetaWeighting, optimise
from stages.splat.odom_scale import ScaleFit, solve_scaled
from stages.splat.ply import to_ply_fields
from stages.splat.rings import NOT_KEYFRAME, assign_rings, ring_table, rule_sigmas, should_resolve
from stages.splat.track import rejection_counts
from stages.splat.uncertainty import BetaModel, BetaParams
from storage import formats
from storage.errors import RenderError, StageError
from storage.store import Manifest

logger = logging.getLogger(__name__)
POSE_COLS = ["x", "y", "z", "qw", "qx", "qy", "qz"]


# -- helpers (I/O) ----------------------------------------------------------------------
def _poses_of(df: pd.DataFrame) -> np.ndarray:
    return T_from_xyz_quat(df[["x", "y", "z"]].to_numpy(float), df[["qw", "qx", "qy", "qz"]].to_numpy(float))


def resolve_threads(cfg: SplatSection) -> int:
    """torch threads of the splat stages: the config's, else this machine's cores. The count is
    passed to the stages as a keyed input: the cpu kernels sum the pose gradient per thread,
    so another count gives another float rounding (and another artifact)."""
    if cfg.threads:
        return int(cfg.threads)
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def resolve_numerics(cfg: SplatSection) -> str:
    """What the splat stages' float rounding depends on besides their inputs, passed to them as a
    keyed input (as the thread count): the render backend ``auto`` resolves to here, the cpu
    kernels' ISA and torch's CPU capability. Each ISA sums the backward pass in its own lane
    order (measured, one scene: avx2 and generic give the same render and pose gradients up to
    4e-4 apart), and the loop amplifies that (README: ≤ 2e-7 moved the demo's ATE by 7 mm), so
    a ring resumed on a machine with other kernels would continue another run's trajectory. A
    workdir moved to such a machine recomputes the loop; to share one across machines, pin
    ``REEFMAP_RENDER_ISA`` and ``ATEN_CPU_CAPABILITY`` to an ISA they all have."""
    import torch

    from stages.render import cpu as cpu_render

    cap = f"torch:{torch.backends.cpu.get_cpu_capability()}"
    if cfg.backend == "gsplat":
        return f"gsplat {cap}"
    if cfg.backend == "reference":
        return f"reference {cap}"
    try:
        return f"cpu:{cpu_render.kernel_isa()} {cap}"
    except RenderError:
        # backend cpu: the stage itself fails with the build error; auto falls back as stages.render does
        return f"{'cpu:unavailable' if cfg.backend == 'cpu' else 'reference'} {cap}"


def _rectified(rectify: Manifest) -> pd.DataFrame:
    return formats.read_table(rectify.path("frames.parquet")).set_index("name")


def _depths(monodepth: Manifest) -> pd.DataFrame:
    return formats.read_table(monodepth.path("frames.parquet")).set_index("name")


def _reference_T_world_cam(survey: dict, names: np.ndarray, stamps: np.ndarray,
                           T_graph: np.ndarray, max_diff_s: float) -> np.ndarray:
    """Reference poses of the frames, moved into the tag frame by the SE(3) Umeyama fit of the
    reference camera centres to the graph's (the reference may be in any world frame)."""
    from evo.core.geometry import umeyama_alignment

    from flows.nodes.navigation import associate_reference, reference_trajectories

    refs = reference_trajectories(survey)
    if "reference" not in refs:
        raise StageError("splat.poses=reference, but the survey has no reference/trajectory.csv; "
                         "use splat.poses=graph or add the reference trajectory")
    path, df, offset = refs["reference"]
    frames = pd.DataFrame({"name": names, "stamp_s": stamps})
    a = associate_reference("reference", path, df, offset, frames, max_diff_s)
    T_ref = _poses_of(df.iloc[a.ref_index])
    R, t, _ = umeyama_alignment(T_ref[:, :3, 3].T, T_graph[a.frame_index, :3, 3].T, False)
    A = np.eye(4)
    A[:3, :3], A[:3, 3] = R, t
    out = np.full((len(names), 4, 4), np.nan)
    out[a.frame_index] = A @ T_ref
    return out


# -- rings ------------------------------------------------------------------------------
@stage("rings", version="1")
def rings(out: Path, cfg: RingsSection, ingest: Manifest, graph: Manifest, rectify: Manifest,
          monodepth: Manifest, poses: str, max_time_diff_s: float) -> dict:
    survey = formats.read_json(ingest.path("survey.json"))
    traj = formats.read_table(graph.path("trajectory.parquet"))
    T = _poses_of(traj)
    names = traj["name"].astype(str).to_numpy()
    stamps = traj["stamp_s"].to_numpy(float)
    if poses == "reference":
        T = _reference_T_world_cam(survey, names, stamps, T, max_time_diff_s)
    rect, dep = _rectified(rectify), _depths(monodepth)
    usable, reason = [], []
    for i, n in enumerate(names):
        why = ""
        if n not in rect.index or not bool(rect.loc[n, "ok"]):
            why = "not rectified"
        elif n not in dep.index or not bool(dep.loc[n, "ok"]):
            why = "no depth map"
        elif not np.isfinite(T[i]).all():
            why = "no reference pose" if poses == "reference" else "no pose"
        elif cfg.keyframe_every > 1 and i % cfg.keyframe_every:
            why = f"{NOT_KEYFRAME} (rings.keyframe_every {cfg.keyframe_every})"
        usable.append(why == "")
        reason.append(why)
    usable = np.asarray(usable)
    if usable.sum() == 0:
        raise StageError(f"rings: none of the {len(names)} frames is usable (rectified, with a depth map and a "
                         f"pose); see the rectify and monodepth artifacts' frames.parquet")
    r = assign_rings(np.where(np.isfinite(T), T, 0.0), usable, cfg.ring_width_m, cfg.min_ring_frames,
                     cfg.seed_min_frames, cfg.heldout_every)
    sigma = traj["sigma_pos_m"].to_numpy(float)
    table = ring_table(r, sigma)
    formats.write_table(out / "rings.parquet", pd.DataFrame({
        "index": np.arange(len(names)), "stamp_s": stamps, "name": names, "ring": r.ring, "heldout": r.heldout,
        "distance_m": r.distance_m, "sigma_pos_m": sigma, "usable": usable, "reason": reason,
        **ekf_alg.pose_rows(np.where(np.isfinite(T), T, np.eye(4)))}))
    extent = scene_extent(T[usable])
    formats.write_json(out / "rings.json", {"rings": table, "extent_m": extent, "poses": poses,
                                            "heldout_every": cfg.heldout_every})
    seed_s = table[0]["mean_sigma_pos_m"] if table else None
    others = [t["mean_sigma_pos_m"] for t in table[1:] if t["mean_sigma_pos_m"] is not None]
    if seed_s is not None and others and seed_s > min(others):
        logger.warning("rings: the seed ring's mean σ_pos %.4f m is not the lowest (%.4f m): the tag region is "
                       "not the best-constrained one", seed_s, min(others))
    non_key = int(sum(w.startswith(NOT_KEYFRAME) for w in reason))
    unusable = int((~usable).sum()) - non_key
    logger.info("rings: %d rings of %.2f m, seed %d frames, %d held out, %d unusable, %d not keyframes", r.count,
                cfg.ring_width_m, table[0]["frames"] if table else 0, int(r.heldout.sum()), unusable, non_key)
    return {"rings": r.count, "seed_frames": table[0]["frames"] if table else 0,
            "heldout_frames": int(r.heldout.sum()), "unusable_frames": unusable, "non_keyframes": non_key,
            "extent_m": round(extent, 3), "per_ring": table}


def _load_frames(rings_df: pd.DataFrame, rows: np.ndarray, rectify: Manifest, monodepth: Manifest,
                 features: Optional[Manifest] = None) -> list[Frame]:
    from flows.nodes.features import load_features

    rect, dep = _rectified(rectify), _depths(monodepth)
    feats = load_features(features, [str(rings_df.iloc[int(i)]["name"]) for i in rows])
    frames = []
    for i in rows:
        row = rings_df.iloc[int(i)]
        n = str(row["name"])
        a = Path(rect.loc[n, "artifact"])
        intr = formats.read_json(a / "intrinsics.json")["crop"]
        rgb = formats.read_png(a / "crop.png")
        scale = 65535.0 if rgb.dtype == np.uint16 else 255.0
        depth = formats.read_exr(monodepth.path(dep.loc[n, "depth"]))
        depth = np.asarray(depth, np.float32).reshape(rgb.shape[:2])
        ft = torch.as_tensor(feats[n]) if n in feats else None   # float16 as stored; β's MLP casts per use
        frames.append(Frame(int(row["index"]), n, float(row["stamp_s"]), int(row["ring"]), bool(row["heldout"]),
                            torch.as_tensor(rgb.astype(np.float32) / scale), depth, np.asarray(intr["K"], np.float64),
                            ft))
    return frames


# -- β: the uncertainty MLP (paper Eq. 3-4), trained with the map and carried from ring to ring
def beta_params(u: UncertaintySection, seed: int) -> BetaParams:
    return BetaParams(u.hidden, u.dropout, u.beta_min, u.lr, u.lambda_var, u.lambda_log, u.sim_threshold,
                      seed=seed, residual=u.residual)


def _new_beta(u: Optional[UncertaintySection], frames: list[Frame], seed: int) -> Optional[BetaModel]:
    ch = next((int(f.feats.shape[-1]) for f in frames if f.feats is not None), None)
    if u is None or ch is None:
        return None
    return BetaModel(ch, beta_params(u, seed))


def _beta_examples(out: Path, beta: Optional[BetaModel], frames: list[Frame], n: int, tag: str) -> list[str]:
    """Frame | β side by side (β colour-mapped from beta_min to the frame's max), PNG, for
    the first ``n`` frames with features."""
    if beta is None or n <= 0:
        return []
    import matplotlib

    cmap = matplotlib.colormaps["magma"]
    (out / "beta").mkdir(exist_ok=True)
    done = []
    for f in [f for f in frames if f.feats is not None][:n]:
        b = beta.beta_image(f.feats, tuple(f.rgb.shape[:2])).numpy()
        lo, hi = float(beta.p.beta_min), max(float(b.max()), float(beta.p.beta_min) + 1e-6)
        col = cmap(np.clip((b - lo) / (hi - lo), 0, 1))[..., :3]
        img = np.concatenate([f.rgb.numpy(), col], 1)
        name = f"{tag}_{Path(f.name).stem}.png"
        formats.write_png(out / "beta" / name, (img * 255 + 0.5).astype(np.uint8))
        np.save(out / "beta" / f"{tag}_{Path(f.name).stem}.npy", b.astype(np.float16))
        done.append(f"beta/{name}")
    return done


def _beta_figures(w: Optional[BetaWeighting]) -> dict:
    if w is None:
        return {}
    ls = [x for x in w.losses if np.isfinite(x)]
    return {"beta_steps": len(w.losses), "beta_loss": _r(float(np.mean(ls[-50:]))) if ls else None}


# -- state between rings ----------------------------------------------------------------------
class LoopState:
    """What one ring hands the next (read from / written to a ring artifact)."""

    def __init__(self, gmap: GaussianMap, step: int, estimate: np.ndarray, sigma_pos: np.ndarray, cov: np.ndarray,
                 prior_index: np.ndarray, prior_T: np.ndarray, resolves: int, poses: pd.DataFrame,
                 beta: Optional[BetaModel] = None, prior_cov: Optional[np.ndarray] = None):
        self.gmap, self.step, self.beta = gmap, step, beta
        self.estimate, self.sigma_pos, self.cov = estimate, sigma_pos, cov
        self.prior_index, self.prior_T, self.resolves = prior_index, prior_T, resolves
        # [P, 6, 6] each prior's covariance with splat.sigma_3dgs: tracked; [0, 6, 6] with fixed
        self.prior_cov = np.zeros((0, 6, 6)) if prior_cov is None else prior_cov
        self.poses = poses

    @classmethod
    def read(cls, m: Manifest, beta: Optional[BetaParams] = None) -> "LoopState":
        gmap, extra = GaussianMap.from_npz(m.path("map.npz"))
        g = np.load(m.path("graph_state.npz"))
        b = BetaModel.from_npz(m.path("beta.npz"), beta) if beta is not None and m.path("beta.npz").is_file() else None
        return cls(gmap, int(extra["step"]), g["estimate"], g["sigma_pos"], g["cov"], g["prior_index"],
                   g["prior_T"], int(g["resolves"]), formats.read_table(m.path("poses.parquet")), b, g["prior_cov"])

    def write(self, out: Path) -> None:
        (out / "map.npz").write_bytes(self.gmap.to_npz_bytes({"step": np.asarray(self.step, np.int64)}))
        formats.write_ply(out / "map.ply", to_ply_fields(self.gmap.arrays()))
        with open(out / "graph_state.npz", "wb") as f:
            np.savez(f, estimate=self.estimate, sigma_pos=self.sigma_pos, cov=self.cov,
                     prior_index=self.prior_index.astype(np.int64), prior_T=self.prior_T,
                     prior_cov=self.prior_cov, resolves=np.asarray(self.resolves, np.int64))
        formats.write_table(out / "poses.parquet", self.poses)
        if self.beta is not None:
            (out / "beta.npz").write_bytes(self.beta.to_npz_bytes())

    def mapped_T(self) -> dict[str, np.ndarray]:
        """name -> T_world_cam the map uses, for every frame mapped so far."""
        p = self.poses[self.poses["status"] != "pending"]
        T = _poses_of(p)
        return dict(zip(p["name"].astype(str), T))


def _initial_poses_table(rings_df: pd.DataFrame) -> pd.DataFrame:
    n = len(rings_df)
    return pd.DataFrame({
        "index": rings_df["index"].to_numpy(), "name": rings_df["name"].astype(str).to_numpy(),
        "stamp_s": rings_df["stamp_s"].to_numpy(), "ring": rings_df["ring"].to_numpy(),
        "heldout": rings_df["heldout"].to_numpy(), "status": np.full(n, "pending", object),
        **{c: rings_df[c].to_numpy(float) for c in POSE_COLS},
        "correction_m": np.full(n, np.nan), "correction_deg": np.full(n, np.nan),
        "loss_initial": np.full(n, np.nan), "loss_final": np.full(n, np.nan),
        "iterations": np.zeros(n, np.int64), "reason": np.full(n, "", object)})


def _set_pose(df: pd.DataFrame, rows: np.ndarray, T: np.ndarray) -> None:
    xyz, q = T[:, :3, 3], matrix_to_quat_wxyz(T[:, :3, :3])
    for j, c in enumerate(("x", "y", "z")):
        df.loc[rows, c] = xyz[:, j]
    for j, c in enumerate(("qw", "qx", "qy", "qz")):
        df.loc[rows, c] = q[:, j]


def _heldout_follow(poses: pd.DataFrame, estimate: np.ndarray, ring: int) -> None:
    """After ring ``ring``'s re-solve (``map_poses: graph``): the earlier rings' held-out frames take the
    re-solved poses, as the mapped frames around them do (this ring's own frames already have them). They
    are rendered at these poses (evaluate_render), against a map that moved with the graph; left at the
    pose of their own ring they had been off by every later re-solve's shift."""
    held = poses.index[(poses["status"] != "pending") & poses["heldout"].to_numpy(bool)
                       & (poses["ring"].to_numpy() != ring)].to_numpy()
    if len(held):
        _set_pose(poses, held, np.asarray(estimate)[held])


def _progress_fn(p: Progress):
    return lambda k, **post: p.update(k, **post) if k else None


# -- splat.seed ------------------------------------------------------------------------------
# What the seed does not read: tracking, the 3DGS pose factors and the re-solve, the final pass. Changing
# one (a Table II reopt run, splat.sigma_3dgs) reuses the seed; every other splat field keys it.
SEED_UNREAD = ("reopt", "sigma_3dgs_rot_rad", "sigma_3dgs_m", "sigma_3dgs", "reopt_factor", "reopt_sigma", "map_poses",
               "final_iterations_per_frame", "reopt_odom_scale", "odom_scale_sigma", "odom_scale_range",
               "odom_scale_min_chi2", "reopt_odom_heading", "odom_heading_sigma_deg", "odom_heading_range_deg",
               *(f for f in SplatSection.model_fields if f.startswith("track_")))
SEED_FIELDS = tuple(f for f in SplatSection.model_fields if f not in SEED_UNREAD)


@stage("splat.seed", version="1", config_fields=SEED_FIELDS)
def splat_seed(out: Path, cfg: SplatSection, rings: Manifest, graph: Manifest, rectify: Manifest,
               monodepth: Manifest, ingest: Manifest, threads: int, numerics: str = "",
               ucfg: Optional[UncertaintySection] = None, features: Optional[Manifest] = None) -> dict:
    torch.set_num_threads(threads)
    rdf = formats.read_table(rings.path("rings.parquet"))
    extent = float(formats.read_json(rings.path("rings.json"))["extent_m"])
    traj = formats.read_table(graph.path("trajectory.parquet"))
    cov = np.stack(traj["cov_6x6"].map(lambda c: np.asarray(c, float).reshape(6, 6)))
    ring = rdf["ring"].to_numpy()
    held = rdf["heldout"].to_numpy(bool)
    if cfg.schedule == "batch":
        rows = np.flatnonzero((ring >= 0) & ~held)
    else:
        rows = np.flatnonzero((ring == 0) & ~held)
    frames = _load_frames(rdf, rows, rectify, monodepth, features)
    for f in frames:
        f.ring = 0 if cfg.schedule == "batch" else f.ring
    beta = _new_beta(ucfg, frames, cfg.seed)
    weighting = BetaWeighting(beta) if beta is not None else None
    T0 = _poses_of(rdf)
    T_by_name = {f.name: T0[f.index] for f in frames}
    points = _sfm_points(ingest, rdf, T0) if cfg.init == "sfm" else None
    n_frames_total = int(((ring >= 0) & ~held).sum())
    if cfg.schedule == "batch":
        # the same number of steps the incremental schedule spends on all rings
        steps = max(cfg.map_min_iterations, cfg.map_iterations_per_frame * n_frames_total)
    else:
        steps = max(cfg.map_min_iterations, cfg.map_iterations_per_frame * len(frames))
    with Progress(steps, "splat.seed", unit="steps") as prog:
        gmap, step, rep, n0 = seed_map(frames, T_by_name, cfg, extent, steps, cfg.backend, points,
                                       progress=_progress_fn(prog), weights=weighting)
    poses = _initial_poses_table(rdf)
    done = rows if cfg.schedule == "incremental" else np.flatnonzero(ring >= 0)
    poses.loc[done, "status"] = "seed"
    state = LoopState(gmap, step, T0.copy(), traj["sigma_pos_m"].to_numpy(float), cov, np.zeros(0, np.int64),
                      np.zeros((0, 4, 4)), 0, poses, beta)
    state.write(out)
    examples = _beta_examples(out, beta, frames, ucfg.examples_per_ring if ucfg else 0, "ring000")
    logger.info("splat.seed: %d frames, %d Gaussians from %s -> %d after %d steps (L1 %.4f)", len(frames), n0,
                cfg.init, gmap.num, rep.steps, rep.mean_l1)
    return {"frames": len(frames), "gaussians_initial": n0, "gaussians": gmap.num, "steps": rep.steps,
            "mean_l1": round(rep.mean_l1, 5), "cloned": rep.cloned, "split": rep.split, "pruned": rep.pruned,
            "init": cfg.init, "schedule": cfg.schedule, **_beta_figures(weighting),
            **({"beta_examples": examples} if examples else {})}


def _sfm_points(ingest: Manifest, rdf: pd.DataFrame, T_world_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The reference sparse cloud in the tag frame: its images' camera centres fitted (SE(3)
    Umeyama) to the frames' poses, colours from the COLMAP points."""
    import pycolmap
    from evo.core.geometry import umeyama_alignment

    from stages.monodepth.reference import image_key

    survey = formats.read_json(ingest.path("survey.json"))
    sp = survey.get("reference_sparse")
    if not sp:
        raise StageError("splat.init=sfm needs the survey's reference/sparse COLMAP model; use splat.init=monodepth")
    rec = pycolmap.Reconstruction(str(sp))
    by_key = {image_key(n): i for i, n in enumerate(rdf["name"].astype(str))}
    A, B = [], []
    for _, im in rec.images.items():
        i = by_key.get(image_key(im.name))
        if i is None or not im.has_pose:
            continue
        Tcw = np.eye(4)
        Tcw[:3, :] = np.asarray(im.cam_from_world().matrix())
        A.append(inv(Tcw)[:3, 3])
        B.append(T_world_cam[i, :3, 3])
    if len(A) < 3:
        raise StageError(f"splat.init=sfm: only {len(A)} images of {sp} match frames; cannot place the cloud")
    R, t, _ = umeyama_alignment(np.array(A).T, np.array(B).T, False)
    ids = sorted(rec.points3D)
    xyz = np.array([rec.points3D[i].xyz for i in ids], np.float64).reshape(-1, 3)
    rgb = np.array([rec.points3D[i].color for i in ids], np.float64).reshape(-1, 3) / 255.0
    return xyz @ R.T + t, rgb


# -- splat.ring -------------------------------------------------------------------------------
@stage("splat.ring", version="1")
def splat_ring(out: Path, cfg: SplatSection, prev: Manifest, rings: Manifest, ring: int, rectify: Manifest,
               monodepth: Manifest, ingest: Manifest, ekf: Manifest, landmark: Manifest, attitude: Manifest,
               graph_cfg: GraphSection, threads: int, numerics: str = "",
               ucfg: Optional[UncertaintySection] = None, features: Optional[Manifest] = None) -> dict:
    torch.set_num_threads(threads)
    rdf = formats.read_table(rings.path("rings.parquet"))
    info = formats.read_json(rings.path("rings.json"))
    extent = float(info["extent_m"])
    st = LoopState.read(prev, beta_params(ucfg, cfg.seed) if ucfg is not None else None)
    ring_of = rdf["ring"].to_numpy()
    new_rows = np.flatnonzero(ring_of == ring)
    mapped = st.poses[(st.poses["status"] != "pending") & ~st.poses["heldout"].to_numpy(bool)]
    loaded = _load_frames(rdf, np.concatenate([new_rows, mapped.index.to_numpy()]), rectify, monodepth, features)
    new_frames, mapped_frames = loaded[:len(new_rows)], loaded[len(new_rows):]
    if st.beta is None:   # β switched on after the seed: it starts here
        st.beta = _new_beta(ucfg, loaded, cfg.seed)
    weighting = BetaWeighting(st.beta) if st.beta is not None else None
    T_init = {f.name: st.estimate[f.index] for f in new_frames}
    with Progress(len(new_frames), f"splat ring {ring}: track", unit="frames") as pt:
        steps = max(cfg.map_min_iterations, cfg.map_iterations_per_frame * sum(not f.heldout for f in new_frames))
        with Progress(steps, f"splat ring {ring}: map", unit="steps") as pm:
            def both(k, **post):
                if post.get("stage") == "track":
                    pt.update(1)
                elif k:
                    pm.update(k, **post)
            # -- factors: accepted refined poses become Σ_3DGS priors; the re-solve rule (paper Sec. III-C).
            # Run between tracking and mapping, so that with map_poses: graph the ring is mapped at the
            # re-solved poses.
            seed_sigma, frontier_sigma = rule_sigmas(st.sigma_pos, rdf["sigma_pos_m"].to_numpy(float), ring_of,
                                                     ring, cfg.reopt_sigma)
            solved = {"prior_index": st.prior_index, "prior_T": st.prior_T, "prior_cov": st.prior_cov,
                      "estimate": st.estimate,
                      "sigma": st.sigma_pos, "cov": st.cov, "resolves": st.resolves, "resolved": False, "scale": None}

            def resolve(tracks: dict) -> Optional[dict]:
                acc = [f for f in new_frames if tracks[f.name].accepted]
                if not (_reopt(cfg) and acc):
                    return None
                solved["prior_index"] = np.concatenate([st.prior_index, np.array([f.index for f in acc], np.int64)])
                T_acc = np.stack([inv(tracks[f.name].T_cam_world) for f in acc])
                solved["prior_T"] = np.concatenate([st.prior_T, T_acc])
                if cfg.sigma_3dgs == "tracked":
                    solved["prior_cov"] = np.concatenate([st.prior_cov, bridge.tracked_prior_covariances(
                        [tracks[f.name].cov_x for f in acc], cfg.track_dof, T_acc[:, :3, :3],
                        cfg.sigma_3dgs_rot_rad, cfg.sigma_3dgs_m)])
                if not should_resolve(frontier_sigma, seed_sigma, cfg.reopt_factor):
                    return None
                solved["estimate"], solved["sigma"], solved["cov"], solved["scale"] = _resolve(
                    graph_cfg, ingest, ekf, landmark, attitude, st.estimate, solved["prior_index"], solved["prior_T"],
                    solved["prior_cov"], cfg)
                solved["resolves"] += 1
                solved["resolved"] = True
                if cfg.map_poses != "graph":
                    return None
                return {f.name: solved["estimate"][f.index] for f in loaded}

            res = ring_iteration(st.gmap, st.step, ring, new_frames, mapped_frames, T_init, st.mapped_T(), cfg,
                                 extent, cfg.backend, progress=both, weights=weighting,
                                 sigma_pos={f.name: float(st.sigma_pos[f.index]) for f in new_frames},
                                 resolve=resolve)
    poses = st.poses.copy()
    rows = np.array([f.index for f in new_frames], np.int64)
    T_new = np.stack([res.T_world_cam[f.name] for f in new_frames]) if new_frames else np.zeros((0, 4, 4))
    if len(rows):
        _set_pose(poses, rows, T_new)
    if mapped_frames:      # the earlier rings' frames, moved with the re-solve when map_poses is graph
        _set_pose(poses, np.array([f.index for f in mapped_frames], np.int64),
                  np.stack([res.T_world_cam_mapped[f.name] for f in mapped_frames]))
    if solved["resolved"] and cfg.map_poses == "graph":
        _heldout_follow(poses, solved["estimate"], ring)
    # each new prior's σ in the world frame (horizontal translation, yaw): what its covariance weighs
    new_cov = solved["prior_cov"][len(st.prior_cov):]
    prior_sig = {}
    if len(new_cov):
        for j, i in enumerate(solved["prior_index"][len(st.prior_index):]):
            R = solved["prior_T"][len(st.prior_index) + j][:3, :3]
            prior_sig[int(i)] = (float(np.sqrt(np.trace((R @ new_cov[j][3:, 3:] @ R.T)[:2, :2]) / 2)),
                                 float(np.degrees(np.sqrt((R @ new_cov[j][:3, :3] @ R.T)[2, 2]))))
    tracks = []
    for f in new_frames:
        r = res.tracks[f.name]
        poses.loc[f.index, ["status", "reason"]] = ["refined" if r.accepted else "rejected", r.reason]
        poses.loc[f.index, ["correction_m", "correction_deg", "loss_initial", "loss_final"]] = [
            r.correction_m, r.correction_deg, r.loss_initial, r.loss_final]
        poses.loc[f.index, "iterations"] = r.iterations
        tracks.append({"name": f.name, "index": f.index, "heldout": f.heldout, "accepted": r.accepted,
                       "reason": r.reason, "loss_initial": r.loss_initial, "loss_final": r.loss_final,
                       "iterations": r.iterations, "pixels": r.pixels, "correction_m": r.correction_m,
                       "correction_deg": r.correction_deg,
                       "prior_sigma_xy_m": prior_sig.get(f.index, (np.nan, np.nan))[0],
                       "prior_sigma_yaw_deg": prior_sig.get(f.index, (np.nan, np.nan))[1]})
    tdf = pd.DataFrame(tracks, columns=["name", "index", "heldout", "accepted", "reason", "loss_initial",
                                        "loss_final", "iterations", "pixels", "correction_m", "correction_deg",
                                        "prior_sigma_xy_m", "prior_sigma_yaw_deg"])
    acc = tdf[tdf["accepted"]] if len(tdf) else tdf
    prior_index, prior_T, prior_cov = solved["prior_index"], solved["prior_T"], solved["prior_cov"]
    estimate, sigma, cov, resolves, resolved = (solved[k] for k in ("estimate", "sigma", "cov", "resolves",
                                                                    "resolved"))
    if not resolved:
        res.seconds.pop("resolve_s", None)
    state = LoopState(st.gmap, res.step, estimate, sigma, cov, prior_index, prior_T, resolves, poses, st.beta,
                      prior_cov)
    state.write(out)
    formats.write_table(out / "tracks.parquet", tdf)
    examples = _beta_examples(out, st.beta, [f for f in new_frames if not f.heldout],
                              ucfg.examples_per_ring if ucfg else 0, f"ring{ring:03d}")
    n_acc = int(tdf["accepted"].sum()) if len(tdf) else 0
    rejected_by = rejection_counts(tdf.loc[~tdf["accepted"].astype(bool), "reason"]) if len(tdf) else {}
    figs = {"ring": ring, "frames": len(new_frames), "heldout": int(sum(f.heldout for f in new_frames)),
            "refined": n_acc, "rejected": int(len(tdf) - n_acc), "abandoned": rejected_by.get("abandoned", 0),
            "rejected_by": rejected_by,
            "mean_correction_m": round(float(acc["correction_m"].mean()), 5) if n_acc else None,
            "mean_correction_deg": round(float(acc["correction_deg"].mean()), 4) if n_acc else None,
            "added": res.added, "gaussians": st.gmap.num, "steps": res.report.steps,
            "mean_l1": round(res.report.mean_l1, 5), "cloned": res.report.cloned, "split": res.report.split,
            "pruned": res.report.pruned, "resolved": resolved, "frontier_sigma_pos_m": _r(frontier_sigma),
            "seed_sigma_pos_m": _r(seed_sigma), "priors": int(len(prior_index)),
            **(_scale_figures(solved["scale"], cfg) if resolved else {}), **_beta_figures(weighting),
            **({"beta_examples": examples} if examples else {}),
            "timings": {**{k: round(v, 3) for k, v in res.seconds.items()},
                        "track_per_frame_s": round(res.seconds["track_s"] / max(len(new_frames), 1), 4),
                        "map_per_step_s": round(res.seconds["map_s"] / max(res.report.steps, 1), 4)}}
    logger.info("splat ring %d: %d frames (%d refined, %d rejected), +%d Gaussians -> %d, %d steps, L1 %.4f%s",
                ring, figs["frames"], figs["refined"], figs["rejected"], res.added, st.gmap.num, res.report.steps,
                res.report.mean_l1, ", graph re-solved" if resolved else "")
    return figs


def _reopt(cfg: SplatSection) -> bool:
    """Re-optimisation feeds refined poses back into the pose graph: with reference poses
    (an oracle, Table II's reference rows) there is no graph in the loop, so it is off."""
    return cfg.reopt and cfg.poses == "graph" and cfg.schedule == "incremental"


def _scale_figures(fit: Optional[ScaleFit], cfg: SplatSection) -> dict:
    """``odom_scale``: the odometry's horizontal scale of the last re-solve (1 = as the EKF had it)."""
    if fit is None:
        why = ("splat.reopt_odom_scale is off" if not cfg.reopt_odom_scale
               else "no re-solve (reopt off, or no refined pose)")
        return {"odom_scale": f"n/a ({why})"}
    heading = ({"odom_heading_deg": round(float(np.degrees(fit.heading_rad)), 4),
                "odom_heading_minimum_deg": round(float(np.degrees(fit.heading_minimum_rad)), 4),
                "odom_heading_chi2": round(fit.heading_chi2, 3)} if cfg.reopt_odom_heading
               else {"odom_heading_deg": "n/a (splat.reopt_odom_heading is off)"})
    return {"odom_scale": round(fit.scale, 5), "odom_scale_minimum": round(fit.minimum, 5),
            "odom_scale_chi2": round(fit.chi2, 3), "odom_scale_solves": fit.evaluations, **heading}


def _r(x: float, nd: int = 5):
    return round(float(x), nd) if np.isfinite(x) else None


def _resolve(graph_cfg: GraphSection, ingest: Manifest, ekf: Manifest, landmark: Manifest, attitude: Manifest,
             estimate: np.ndarray, prior_index: np.ndarray, prior_T: np.ndarray, prior_cov: np.ndarray,
             cfg: SplatSection) -> tuple[np.ndarray, np.ndarray, np.ndarray, Optional[ScaleFit]]:
    """The graph rebuilt from its artifacts, every 3DGS prior so far (Σ_3DGS, paper Eq. 1-2; with
    ``splat.sigma_3dgs: tracked`` each its own covariance ``prior_cov``), warm-started from
    ``estimate``, solved with marginals. With ``splat.reopt_odom_scale`` the odometry's horizontal
    scale is estimated first (profile likelihood, stages/splat/odom_scale.py) and the graph is
    solved at it; the fit is returned (None without)."""
    from flows.nodes.navigation import _poses, build_pose_graph

    pg1, odo = build_pose_graph(graph_cfg, ingest, ekf, landmark, attitude)
    if pg1.N != len(estimate):
        raise StageError(f"splat: the graph has {pg1.N} poses, the loop state {len(estimate)}; the graph artifact "
                         "changed under the loop (recompute from the rings stage)")
    if cfg.sigma_3dgs == "tracked" and len(prior_cov) != len(prior_index):
        raise StageError(f"splat: {len(prior_index)} pose priors but {len(prior_cov)} covariances in the loop "
                         "state; it was written with splat.sigma_3dgs: fixed (recompute from the rings stage)")
    rel = np.stack(odo["rel_cov_6x6"].map(lambda c: np.asarray(c, float).reshape(6, 6)))

    def add_priors(pg: PoseGraph) -> None:
        if cfg.sigma_3dgs == "tracked":
            pg.add_pose_priors(prior_index, prior_T, covariances=prior_cov)
        else:
            pg.add_pose_priors(prior_index, prior_T, bridge.sigma3dgs(cfg.sigma_3dgs_rot_rad, cfg.sigma_3dgs_m))

    # each graph from the inputs build_pose_graph read, its odometry's horizontal scale the trial's
    sol, fit = solve_scaled(lambda T: PoseGraph(graph_cfg, T, rel, pg1.T_body_cam, pg1.det, pg1.depth_m,
                                                pg1.up_in_body, pg1.stamp_s, pg1.segment),
                            _poses(odo), estimate, add_priors, cfg.reopt_odom_scale, cfg.odom_scale_sigma,
                            cfg.odom_scale_range, cfg.odom_scale_min_chi2,
                            np.radians(cfg.odom_heading_sigma_deg) if cfg.reopt_odom_heading else 0.0,
                            np.radians(cfg.odom_heading_range_deg))
    if fit is not None:
        logger.info("splat: odometry horizontal scale %.5f (profile minimum %.5f, χ² %.2f against 1, %s; "
                    "%d graph solves)", fit.scale, fit.minimum, fit.chi2,
                    "taken" if fit.scale == fit.minimum else
                    f"below splat.odom_scale_min_chi2 {cfg.odom_scale_min_chi2:g}, kept 1", fit.evaluations)
        if cfg.reopt_odom_heading:
            logger.info("splat: odometry heading %.3f deg (profile minimum %.3f deg, χ² %.2f against 0)",
                        np.degrees(fit.heading_rad), np.degrees(fit.heading_minimum_rad), fit.heading_chi2)
    return sol.T_world_cam, sol.sigma_pos_m, sol.cov, fit


# -- splat (final pass) -------------------------------------------------------------------------
@stage("splat", version="1")
def splat_final(out: Path, cfg: SplatSection, last: Manifest, rings: Manifest, rectify: Manifest,
                monodepth: Manifest, ingest: Manifest, ekf: Manifest, landmark: Manifest, attitude: Manifest,
                graph_cfg: GraphSection, ring_artifacts: list, threads: int, max_time_diff_s: float,
                numerics: str = "", ucfg: Optional[UncertaintySection] = None, features: Optional[Manifest] = None,
                beta_off: Optional[str] = None) -> dict:
    torch.set_num_threads(threads)
    rdf = formats.read_table(rings.path("rings.parquet"))
    extent = float(formats.read_json(rings.path("rings.json"))["extent_m"])
    st = LoopState.read(last, beta_params(ucfg, cfg.seed) if ucfg is not None else None)
    ring_figures = [m.figures for m in ring_artifacts]
    poses = st.poses.copy()
    # frames the loop never reached keep the graph's latest estimate
    pend = poses.index[poses["status"] == "pending"].to_numpy()
    if len(pend):
        _set_pose(poses, pend, st.estimate[pend])
    T_final = _poses_of(poses)
    mapped = poses[(poses["status"] != "pending") & ~poses["heldout"].to_numpy(bool)]
    frames = _load_frames(rdf, mapped.index.to_numpy(), rectify, monodepth, features)
    if st.beta is None:
        st.beta = _new_beta(ucfg, frames, cfg.seed)
    weighting = BetaWeighting(st.beta) if st.beta is not None else None
    steps = cfg.final_iterations_per_frame * len(frames)
    bg = torch.tensor(cfg.background, dtype=torch.float32)
    with Progress(max(steps, 1), "splat final pass", unit="steps") as prog:
        step, rep = optimise(st.gmap, frames, {f.name: inv(T_final[f.index]) for f in frames}, steps,
                             map_params(cfg, extent, cfg.backend), np.random.default_rng([cfg.seed, 10**6]),
                             st.step, bg, weights=weighting, progress=_progress_fn(prog))
    (out / "map.npz").write_bytes(st.gmap.to_npz_bytes({"step": np.asarray(step, np.int64)}))
    if st.beta is not None:
        (out / "beta.npz").write_bytes(st.beta.to_npz_bytes())
    formats.write_ply(out / "map.ply", to_ply_fields(st.gmap.arrays()))
    # the loop's trajectory: with reopt, one last solve of the graph with every 3DGS prior (paper
    # Eq. 1-2); without, the poses the map is built with
    estimate, sigma, scale_fit = st.estimate, st.sigma_pos, None
    if _reopt(cfg) and len(st.prior_index):
        estimate, sigma, _, scale_fit = _resolve(graph_cfg, ingest, ekf, landmark, attitude, st.estimate,
                                                 st.prior_index, st.prior_T, st.prior_cov, cfg)
    T_loop = estimate if _reopt(cfg) else T_final
    stamps = poses["stamp_s"].to_numpy(float)
    base = {"stamp_s": poses["stamp_s"], "name": poses["name"], "status": poses["status"], "ring": poses["ring"],
            "heldout": poses["heldout"]}
    formats.write_table(out / "trajectory.parquet", pd.DataFrame({**base, **ekf_alg.pose_rows(T_loop),
                                                                  "sigma_pos_m": sigma}))
    _write_tum(out / "trajectory.tum", stamps, T_loop)
    formats.write_table(out / "trajectory_map.parquet", pd.DataFrame({**base, **{c: poses[c] for c in POSE_COLS}}))
    _write_tum(out / "trajectory_map.tum", stamps, T_final)
    survey = formats.read_json(ingest.path("survey.json"))
    ate_rows = trajectory_ate(survey, poses["name"].astype(str).to_numpy(), stamps,
                              {"splat": T_loop, "splat_map": T_final}, max_time_diff_s)
    formats.write_table(out / "ate.parquet", pd.DataFrame(ate_rows, columns=["method", "against", "ate_m", "matched"]))
    acc = poses[poses["status"] == "refined"]
    figs = {"rings_done": (1 + len(ring_figures)) if cfg.schedule == "incremental" else 0, "reopt_count": st.resolves,
            "frames_refined": int(len(acc)), "frames_rejected": int((poses["status"] == "rejected").sum()),
            "rejected_by": rejection_counts(poses.loc[poses["status"] == "rejected", "reason"]),
            "mean_correction_m": _r(acc["correction_m"].mean()) if len(acc) else None,
            "mean_correction_deg": _r(acc["correction_deg"].mean(), 4) if len(acc) else None,
            "gaussians": st.gmap.num, "final_steps": rep.steps, "final_mean_l1": _r(rep.mean_l1),
            "priors": int(len(st.prior_index)), **_scale_figures(scale_fit, cfg), "schedule": cfg.schedule, "reopt": _reopt(cfg), "poses": cfg.poses,
            "init": cfg.init, "per_ring": ring_figures,
            "uncertainty": (features.figures.get("source") if features is not None and st.beta is not None
                            else (beta_off or "n/a (no features)")), **_beta_figures(weighting)}
    for r in ate_rows:
        suffix = {"reference": "", "truth": "_truth"}.get(r["against"], "_tag_frame_truth")
        key = "ate" if r["method"] == "splat" else "ate_map"
        figs[f"{key}{suffix}_m"] = round(r["ate_m"], 4)
    for k, f in (("ate", "reference/trajectory.csv"), ("ate_truth", "truth/trajectory.csv"),
                 ("ate_tag_frame_truth", "truth/trajectory.csv")):
        for m in (k, k.replace("ate", "ate_map", 1)):
            figs.setdefault(f"{m}_m", f"n/a (the survey has no {f})")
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


def _write_tum(path: Path, stamp_s: np.ndarray, T: np.ndarray) -> None:
    """TUM text: stamp tx ty tz qx qy qz qw (Sturm et al. 2012; evo's ``tum`` format)."""
    q = matrix_to_quat_wxyz(T[:, :3, :3])
    with open(path, "w") as f:
        for s, t, qq in zip(stamp_s, T[:, :3, 3], q):
            f.write(f"{s:.9f} {t[0]:.9f} {t[1]:.9f} {t[2]:.9f} {qq[1]:.9f} {qq[2]:.9f} {qq[3]:.9f} {qq[0]:.9f}\n")


def trajectory_ate(survey: dict, names: np.ndarray, stamps: np.ndarray, estimates: dict[str, np.ndarray],
                   max_diff_s: float) -> list[dict]:
    """ATE RMSE (SE(3) Umeyama, evo; as graph.ate_m) of each estimate [N, 4, 4] against the
    survey's reference and truth trajectories (the evaluate_trajectory association)."""
    from flows.nodes.navigation import (TAG_FRAME, associate_reference, reference_trajectories, tag_frame_error,
                                        truth_T_tag_world)

    frames = pd.DataFrame({"name": names, "stamp_s": stamps})
    rows = []
    for against, (path, df, offset) in reference_trajectories(survey).items():
        a = associate_reference(against, path, df, offset, frames, max_diff_s)
        ref = ev_alg.Traj(stamps[a.frame_index], df[["x", "y", "z"]].to_numpy(float)[a.ref_index],
                          df[["qw", "qx", "qy", "qz"]].to_numpy(float)[a.ref_index])
        T_tag_world = truth_T_tag_world(survey)[0] if against == "truth" else None
        for method, T in estimates.items():
            Tm = T[a.frame_index]
            est = ev_alg.Traj(stamps[a.frame_index], Tm[:, :3, 3], matrix_to_quat_wxyz(Tm[:, :3, :3]))
            r = ev_alg.ate(est, ref, "se3", max_diff_s)
            rows.append({"method": method, "against": against, "ate_m": r.ate_rmse_m, "matched": r.matched})
            if T_tag_world is not None:   # unaligned, in the tag frame (as graph.ate_tag_frame_truth_m)
                u = tag_frame_error(est, ref, T_tag_world, max_diff_s)
                rows.append({"method": method, "against": TAG_FRAME, "ate_m": u.ate_rmse_m, "matched": u.matched})
    return rows


# -- wiring --------------------------------------------------------------------------------------
def ring_items(n: int) -> list[str]:
    return [f"ring-{k:03d}" for k in range(n)]


# -- evaluate_render --------------------------------------------------------------------------
@stage("evaluate_render", version="1")
def evaluate_render(out: Path, cfg: EvaluateRenderSection, splat: Manifest, rings: Manifest, rectify: Manifest,
                    monodepth: Manifest, background: tuple, backend: str, threads: int,
                    lpips_dir: Optional[Path] = None, ingest: Optional[Manifest] = None,
                    ucfg: Optional[UncertaintySection] = None, features: Optional[Manifest] = None,
                    track: Optional[SplatSection] = None) -> dict:
    """PSNR / SSIM (/ LPIPS) of the final map rendered at the final poses, on the frames the
    map was trained on (as the paper) and on the held-out frames (tracked only).

    With ``cfg.track_heldout`` (and ``track``, the splat section whose tracking settings apply)
    each held-out frame is also tracked against the final, frozen map from its final pose and
    rendered there (``*_heldout_tracked`` figures): test-time pose refinement, the evaluation
    protocol of pose-optimising radiance fields (BARF, Lin et al. 2021, Sec. 4; CF-3DGS, Fu et al.
    2024), so that the figure measures the map and not the pose a schedule left the frame at. A
    refinement that tracking rejects (loss not lower, step too large, too little coverage), or one
    that renders the whole frame worse (:func:`_tracked_row`), leaves the final pose.

    On a survey with distractor truth masks (``truth/distractors/<stem>.png``, the simulator's):
    PSNR on the static pixels only, and, with β on, the AUC of β against the masks (paper
    issue 15: β should be high on the distractors)."""
    from stages.splat.uncertainty import auc
    from stages.render import render
    from stages.splat.losses import psnr, ssim

    torch.set_num_threads(threads)
    rdf = formats.read_table(rings.path("rings.parquet"))
    traj = formats.read_table(splat.path("trajectory_map.parquet"))
    T = _poses_of(traj)
    gmap, _ = GaussianMap.from_npz(splat.path("map.npz"))
    g = gmap.detached()
    lp, lp_reason = None, "n/a (no evaluate_render.lpips_weights folder: LPIPS needs pretrained VGG weights)"
    if lpips_dir is not None:
        from stages.splat.lpips import load_lpips

        lp, lp_reason = load_lpips(lpips_dir), ""
    rows_eval = np.flatnonzero(rdf["ring"].to_numpy() >= 0)
    frames = _load_frames(rdf, rows_eval, rectify, monodepth, features)
    masks = _distractor_masks(ingest, rectify, [f.name for f in frames])
    beta = (BetaModel.from_npz(splat.path("beta.npz"), beta_params(ucfg, 0))
            if ucfg is not None and splat.path("beta.npz").is_file() else None)
    b_scores, b_labels = [], []
    bg = torch.tensor(background, dtype=torch.float32)
    tp = _heldout_track_params(cfg, track, backend)
    (out / "examples").mkdir()
    shown: dict[int, int] = {}
    rows = []
    with Progress(len(frames), "evaluate_render") as prog:
        for f in frames:
            with torch.no_grad():
                r = render(g, f.camera, torch.as_tensor(inv(T[f.index]), dtype=torch.float32), bg, backend=backend)
                pred = r.color.clamp(0, 1)
                row = {"name": f.name, "ring": f.ring, "heldout": f.heldout, "psnr_db": psnr(pred, f.rgb),
                       "ssim": float(ssim(pred, f.rgb)), "lpips": float(lp(pred, f.rgb)) if lp is not None else np.nan,
                       "coverage": float((r.alpha > 0.5).float().mean())}
                mk = masks.get(f.name)
                m = mk["any"] if mk is not None else None
                row["distractor_frac"] = float((m > 0.01).mean()) if m is not None else np.nan
                row["psnr_static_db"] = _psnr_where(pred, f.rgb, m <= 0.01) if m is not None else np.nan
                if m is not None and beta is not None and f.feats is not None:
                    b = beta.beta_image(f.feats, tuple(f.rgb.shape[:2])).numpy()
                    b_scores.append(b.ravel())
                    b_labels.append({k: (v > 0.5).ravel() for k, v in mk.items()} | {"static": (m <= 0.01).ravel()})
            row.update(_tracked_row(g, f, inv(T[f.index]), bg, tp, backend, lp, row,
                                    beta.weight(f.feats, tuple(f.rgb.shape[:2]))
                                    if beta is not None and f.feats is not None else None)
                       if tp is not None and f.heldout else dict(_UNTRACKED))
            rows.append(row)
            if shown.get(f.ring, 0) < cfg.examples_per_ring:
                shown[f.ring] = shown.get(f.ring, 0) + 1
                err = (pred - f.rgb).abs().mean(-1, keepdim=True).expand(-1, -1, 3).clamp(0, 1)
                img = torch.cat([f.rgb, pred, err / max(float(err.max()), 1e-6)], 1)
                formats.write_png(out / "examples" / f"ring{f.ring:03d}_{Path(f.name).stem}.png",
                                  (img.numpy() * 255 + 0.5).astype(np.uint8))
            prog.update(1)
    df = pd.DataFrame(rows, columns=["name", "ring", "heldout", "psnr_db", "ssim", "lpips", "coverage",
                                     "distractor_frac", "psnr_static_db", *_UNTRACKED])
    formats.write_table(out / "frames.parquet", df)
    tr, ho = df[~df["heldout"]], df[df["heldout"]]

    def mean(s):
        return round(float(s.mean()), 4) if len(s) and np.isfinite(s).all() else None

    figs = {"frames": int(len(tr)), "heldout_frames": int(len(ho)),
            "psnr_db": mean(tr["psnr_db"]), "ssim": mean(tr["ssim"]),
            "lpips": mean(tr["lpips"]) if lp is not None else lp_reason,
            "psnr_heldout_db": mean(ho["psnr_db"]), "ssim_heldout": mean(ho["ssim"]),
            "lpips_heldout": mean(ho["lpips"]) if lp is not None else lp_reason,
            "coverage": mean(df["coverage"])}
    figs.update(_tracked_figures(ho, tp, lp, lp_reason, cfg))
    if not len(ho):
        figs["psnr_heldout_db"] = figs["ssim_heldout"] = _no_heldout_reason(rings, rdf)
        for k in ("psnr_heldout_tracked_db", "ssim_heldout_tracked"):
            figs[k] = figs["psnr_heldout_db"]
    figs.update(_distractor_figures(df, masks, beta, b_scores, b_labels, auc))
    logger.info("evaluate_render: PSNR %s dB / SSIM %s on %d training frames, %s dB / %s on %d held-out",
                figs["psnr_db"], figs["ssim"], figs["frames"], figs["psnr_heldout_db"], figs["ssim_heldout"],
                figs["heldout_frames"])
    return figs


# the per-frame columns of test-time tracking (NaN / False on training frames, or with it off)
_UNTRACKED = {"psnr_tracked_db": np.nan, "ssim_tracked": np.nan, "lpips_tracked": np.nan, "tracked": False,
              "tracked_correction_m": np.nan, "tracked_correction_deg": np.nan, "tracked_reason": ""}


def _heldout_track_params(cfg: EvaluateRenderSection, track: Optional[SplatSection], backend: str):
    """The tracking settings of test-time pose refinement: the loop's own (``track``), with its abort
    limits and no innovation gate (the final map, not the graph, is what the frame is held against)."""
    if not cfg.track_heldout or track is None:
        return None
    from stages.splat.loop import track_params
    from stages.splat.track import abort_bounds

    return abort_bounds(track_params(track, backend), track.track_abort_factor)


def _tracked_row(g, f: Frame, T_cam_world: np.ndarray, bg: torch.Tensor, tp, backend: str, lp, at_final: dict,
                 weight: Optional[torch.Tensor] = None) -> dict:
    """A held-out frame tracked against the frozen map ``g`` from its final pose ``T_cam_world`` and
    rendered at the refined pose. The final pose stands (its figures ``at_final``: psnr_db, ssim,
    lpips) where tracking rejects the refinement, or where the refined pose renders the whole frame
    worse: tracking's loss counts only the pixels covered at both poses, and on tektite a few accepted
    refinements slid to poses 5 dB worse over the frame. ``weight``: β's per-pixel weights, as the
    loop tracks with them."""
    from stages.render import render
    from stages.splat.losses import psnr, ssim
    from stages.splat.track import track_frame

    r = track_frame(g, f.camera, T_cam_world, f.rgb, bg, tp, weight=weight)
    reason = r.reason
    if r.accepted:
        with torch.no_grad():
            pred = render(g, f.camera, torch.as_tensor(r.T_cam_world, dtype=torch.float32), bg,
                          backend=backend).color.clamp(0, 1)
            p = psnr(pred, f.rgb)
        if p >= at_final["psnr_db"]:
            return {"psnr_tracked_db": p, "ssim_tracked": float(ssim(pred, f.rgb)),
                    "lpips_tracked": float(lp(pred, f.rgb)) if lp is not None else np.nan, "tracked": True,
                    "tracked_correction_m": r.correction_m, "tracked_correction_deg": r.correction_deg,
                    "tracked_reason": ""}
        reason = f"the refined pose renders the frame worse (PSNR {p:.2f} < {at_final['psnr_db']:.2f} dB)"
    return {"psnr_tracked_db": at_final["psnr_db"], "ssim_tracked": at_final["ssim"],
            "lpips_tracked": at_final["lpips"], "tracked": False, "tracked_correction_m": 0.0,
            "tracked_correction_deg": 0.0, "tracked_reason": reason}


def _tracked_figures(ho: pd.DataFrame, tp, lp, lp_reason: str, cfg: EvaluateRenderSection) -> dict:
    """``*_heldout_tracked``: the held-out frames' means after test-time tracking; n/a with the reason
    when it is off."""
    if tp is None:
        why = ("n/a (evaluate_render.track_heldout is off)" if not cfg.track_heldout
               else "n/a (no tracking settings given)")
        return dict.fromkeys(("psnr_heldout_tracked_db", "ssim_heldout_tracked", "lpips_heldout_tracked",
                              "heldout_tracked", "heldout_tracked_correction_m"), why)
    ok = ho[ho["tracked"].astype(bool)]
    return {"psnr_heldout_tracked_db": round(float(ho["psnr_tracked_db"].mean()), 4) if len(ho) else None,
            "ssim_heldout_tracked": round(float(ho["ssim_tracked"].mean()), 4) if len(ho) else None,
            "lpips_heldout_tracked": (round(float(ho["lpips_tracked"].mean()), 4) if len(ho) else None)
            if lp is not None else lp_reason,
            "heldout_tracked": int(len(ok)),
            "heldout_tracked_correction_m": round(float(ok["tracked_correction_m"].mean()), 5) if len(ok) else None}


def _no_heldout_reason(rings: Manifest, rdf: pd.DataFrame) -> str:
    every = formats.read_json(rings.path("rings.json")).get("heldout_every")
    if not every:
        return "n/a (no held-out frames: rings.heldout_every is 0)"
    n = int((rdf["ring"] >= 0).sum())
    return (f"n/a (no held-out frames: rings.heldout_every is {every}, and the loop has {n} frame(s); "
            "each ring keeps at least one frame for mapping)")


def _psnr_where(pred: torch.Tensor, target: torch.Tensor, where: np.ndarray) -> float:
    """[dB] PSNR over the pixels ``where`` [H, W] is true (NaN when none)."""
    from stages.splat.losses import psnr

    w = torch.as_tensor(np.asarray(where, bool))
    return psnr(pred[w], target[w]) if bool(w.any()) else float("nan")


def _distractor_masks(ingest: Optional[Manifest], rectify: Manifest, names: list[str]) -> dict[str, np.ndarray]:
    """name -> [h, w] float mask in the crop (0 static .. 1 distractor) from the survey's
    ``truth/distractors/<stem>.png`` (the image's own pixel grid), rectified and cropped
    exactly as the frames are (the rectify artifact's config)."""
    if ingest is None:
        return {}
    from stages import rectify as rect_alg
    from stages.rectify import RectifySection

    survey = formats.read_json(ingest.path("survey.json"))
    d = Path(survey.get("root", "")) / "truth" / "distractors"
    if not d.is_dir():
        return {}
    r = rect_alg.make_rectifier(dict(survey["camera"]), RectifySection.model_validate(rectify.config))
    types = d.parent / "distractor_types"

    def crop(m: np.ndarray) -> np.ndarray:
        m = (m if m.ndim == 2 else m[..., 0]).astype(np.float32)
        return rect_alg.rectify(m[..., None], r, "linear").crop.reshape(r.crop_size[1], r.crop_size[0])

    out = {}
    for n in names:
        p = d / f"{Path(n).stem}.png"
        if p.is_file():
            out[n] = {"any": crop(formats.read_png(p) / 255.0)}
            tp = types / p.name
            if tp.is_file():   # one bit per source (stages/simulate/distractors.py): 1 fish, 2 marine snow, 4 shadow
                t = formats.read_png(tp)
                t = t if t.ndim == 2 else t[..., 0]
                out[n]["transient"] = crop(((t & 3) > 0).astype(np.float32))
                out[n]["shadow"] = crop(((t & 4) > 0).astype(np.float32))
    return out


def _distractor_figures(df: pd.DataFrame, masks: dict, beta, b_scores: list, b_labels: list, auc) -> dict:
    if not masks:
        why = "n/a (the survey has no truth/distractors masks)"
        return {"psnr_static_db": why, "psnr_static_heldout_db": why, "beta_auc": why}
    tr, ho = df[~df["heldout"] & df["psnr_static_db"].notna()], df[df["heldout"] & df["psnr_static_db"].notna()]
    figs = {"psnr_static_db": round(float(tr["psnr_static_db"].mean()), 4) if len(tr) else None,
            "psnr_static_heldout_db": round(float(ho["psnr_static_db"].mean()), 4) if len(ho) else None,
            "distractor_pixel_frac": round(float(df["distractor_frac"].mean()), 5)}
    if beta is None:
        figs["beta_auc"] = "n/a (β off)"
    elif b_scores:
        s = np.concatenate(b_scores)
        lab = {k: np.concatenate([d[k] for d in b_labels]) for k in b_labels[0]}
        static = lab["static"]
        a = auc(s, lab["any"])
        figs["beta_auc"] = round(a, 4) if np.isfinite(a) else "n/a (no distractor pixel in the masks)"
        figs["beta_mean_distractor"] = round(float(s[lab["any"]].mean()), 4) if lab["any"].any() else None
        figs["beta_mean_static"] = round(float(s[static].mean()), 4) if static.any() else None
        # per kind (the simulator's type bits): each kind's pixels against the static ones only
        for kind in ("transient", "shadow"):
            if kind in lab:
                y = lab[kind]
                keep = y | static
                ak = auc(s[keep], y[keep])
                figs[f"beta_auc_{kind}"] = (round(ak, 4) if np.isfinite(ak)
                                            else f"n/a (no {kind} pixel in the masks)")
    else:
        figs["beta_auc"] = "n/a (no frame with both a mask and features)"
    return figs
