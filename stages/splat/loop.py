"""One seed and one ring iteration of the ReefMapGS loop (paper Sec. III-C), pure: frames,
poses and the map in, the map and the refined poses out. The node module
(:mod:`flows.nodes.splat`) reads and writes the artifacts around these and does the graph
side (3DGS pose factors, the re-solve rule).

ring iteration k:
  1. track every frame of ring k against the map, from its current graph pose;
  2. grow the map from metric depth where it is empty, at the refined poses;
  3. optimise the map over every mapped frame so far, sampling rings evenly;
(4. factors and 5. checkpoint are the node's.)
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace
from typing import Callable, Optional, Sequence

import numpy as np
import torch

from .config import SplatSection
from .frames import Frame
from .gaussians import GaussianMap, LearningRates, init_arrays, voxel_downsample
from .mapping import MapParams, MapReport, Weights, grow_from_depth, optimise
from . import bridge
from .track import TrackParams, TrackResult, abort_bounds, gate, screen, track_frame

logger = logging.getLogger(__name__)


def map_params(sp: SplatSection, extent: float, backend: str) -> MapParams:
    return MapParams(lambda_ssim=sp.map.lambda_ssim, lambda_depth_tv=sp.map.lambda_depth_tv,
                     lambda_depth=sp.map.lambda_depth, densify_every=sp.densify.every,
                     densify_grad=sp.densify.grad, percent_dense=sp.densify.percent_dense, prune_opacity=sp.densify.prune_opacity,
                     prune_screen_frac=sp.densify.prune_screen_frac, opacity_reset_every=sp.densify.opacity_reset_every,
                     opacity_reset_min_visits=sp.densify.opacity_reset_min_visits, new_ring_share=sp.map.new_ring_share,
                     max_gaussians=sp.densify.max_gaussians,
                     extent=extent, backend=backend)


def track_params(sp: SplatSection, backend: str) -> TrackParams:
    return TrackParams(sp.track.iterations, sp.track.lr_rot, sp.track.lr_trans, sp.track.min_alpha,
                       sp.track.min_pixels, sp.track.downscale, sp.track.converged, sp.track.max_step_m,
                       sp.track.max_step_deg, backend, sp.track.optimizer, sp.track.dof, sp.track.min_coverage,
                       jacobian=sp.track.jacobian, alpha_weight=sp.track.alpha_weight,
                       # the correlated-pixel sandwich only where its covariance is used as measured
                       hac_bandwidth_px=(sp.track.hac_bandwidth_px if sp.track.prior == "graph"
                                         or sp.factors.sigma == "measured" else 0.0))


def outlier_chi2(sp: SplatSection) -> float:
    """The gross-outlier threshold of MAP tracking: the ``outlier_p`` quantile of χ² with the refined dof."""
    from scipy.stats import chi2

    return float(chi2.ppf(sp.track.outlier_p, {"xy_yaw": 3, "xyz_yaw": 4}.get(sp.track.dof, 6)))


def learning_rates(sp: SplatSection, extent: float) -> LearningRates:
    # 3DGS scales the position lr by the scene extent (spatial_lr_scale = cameras_extent)
    return LearningRates(sp.map.lr_means * extent, sp.map.lr_log_scales, sp.map.lr_opacity, sp.map.lr_colors)


def inv(T: np.ndarray) -> np.ndarray:
    return np.linalg.inv(np.asarray(T, np.float64))


def seed_map(frames: Sequence[Frame], T_world_cam: dict[str, np.ndarray], sp: SplatSection, extent: float,
             steps: int, backend: str, points: Optional[tuple[np.ndarray, np.ndarray]] = None,
             progress: Optional[Callable] = None, weights: Weights = None) -> tuple[GaussianMap, int, MapReport, int]:
    """Gaussians from the metric depth of ``frames`` (or ``points`` = (xyz [M, 3], rgb [M, 3]),
    the reference cloud for ``init: sfm``), voxel-downsampled, kNN scale, low opacity;
    then ``steps`` mapping steps on those frames. Returns (map, global step, report, initial count)."""
    if points is None:
        P, C = [], []
        for f in frames:
            p, c = f.backproject(T_world_cam[f.name], sp.grow.seed_pixel_stride)
            P.append(p)
            C.append(c)
        pts = np.concatenate(P) if P else np.zeros((0, 3))
        col = np.concatenate(C) if C else np.zeros((0, 3))
    else:
        pts, col = points
    pts, col = voxel_downsample(pts, col, sp.grow.voxel_m)
    if len(pts) > sp.densify.max_gaussians:
        keep = np.random.default_rng(sp.seed).choice(len(pts), sp.densify.max_gaussians, replace=False)
        pts, col = pts[np.sort(keep)], col[np.sort(keep)]
    gmap = GaussianMap(init_arrays(pts, col, sp.grow.opacity, sp.grow.knn), learning_rates(sp, extent))
    n0 = gmap.num
    bg = torch.tensor(sp.background, dtype=torch.float32)
    rng = np.random.default_rng([sp.seed, 0])
    step, rep = optimise(gmap, frames, {f.name: inv(T_world_cam[f.name]) for f in frames}, steps,
                         map_params(sp, extent, backend), rng, 0, bg, weights=weights, progress=progress)
    return gmap, step, rep, n0


@dataclass
class RingOutcome:
    tracks: dict[str, TrackResult] = field(default_factory=dict)   # frame name -> result
    T_world_cam: dict[str, np.ndarray] = field(default_factory=dict)  # the poses the ring's frames are mapped at
    T_world_cam_mapped: dict[str, np.ndarray] = field(default_factory=dict)  # ...and the earlier rings' frames
    added: int = 0
    step: int = 0
    report: MapReport = field(default_factory=MapReport)
    seconds: dict = field(default_factory=dict)   # wall time per phase (track, grow, map): a timing, never keyed


def ring_iteration(gmap: GaussianMap, step: int, ring: int, new_frames: Sequence[Frame],
                   mapped_frames: Sequence[Frame], T_world_cam_init: dict[str, np.ndarray],
                   T_world_cam_mapped: dict[str, np.ndarray], sp: SplatSection, extent: float, backend: str,
                   progress: Optional[Callable] = None, weights: Weights = None,
                   sigma_pos: Optional[dict[str, float]] = None, prior_cov: Optional[dict[str, np.ndarray]] = None,
                   floor_m: Optional[float] = None, resolve: Optional[Callable[[dict[str, TrackResult]], Optional[dict[str, np.ndarray]]]] = None
                   ) -> RingOutcome:
    """Track, grow and map for one ring. ``new_frames``: the ring's frames (held-out ones
    are tracked only); ``mapped_frames``: the frames of earlier rings, mapped at
    ``T_world_cam_mapped``; ``T_world_cam_init``: the current graph pose of each new frame;
    ``sigma_pos``: its graph position σ [m], for the gate (``track_gate_sigmas``); ``prior_cov``: its graph
    marginal [6, 6] (GTSAM tangent order), the prior of MAP tracking (``splat.track.prior: graph``), which
    replaces the gate with :func:`stages.splat.track.screen`; ``floor_m``: the translation floor of its
    factors (None: ``splat.factors.sigma_floor_m``).

    ``resolve``: called with the tracking results before the map grows; when it returns poses
    (name -> T_world_cam, the pose graph re-solved with the ring's 3DGS priors), the ring's and
    the earlier rings' frames are grown and mapped at those poses (``splat.resolve.map_poses: graph``),
    else at the refined ones."""
    bg = torch.tensor(sp.background, dtype=torch.float32)
    tp = track_params(sp, backend)
    out = RingOutcome()
    g = gmap.detached()
    t0 = time.perf_counter()
    floor = bridge.floor_cov(sp.track.dof, sp.factors.sigma_floor_m if floor_m is None else floor_m,
                             sp.factors.sigma_floor_rad)
    chi2 = outlier_chi2(sp)
    for f in new_frames:
        w = weights.weight(f) if weights is not None and not isinstance(weights, dict) else None
        sig = float(sigma_pos.get(f.name, float("nan"))) if sigma_pos is not None else float("nan")
        T0 = inv(T_world_cam_init[f.name])
        Sx = None if prior_cov is None or f.name not in prior_cov else bridge.graph_cov_to_tracked(
            prior_cov[f.name], sp.track.dof, T_world_cam_init[f.name][:3, :3])
        if Sx is None:
            tpf = abort_bounds(tp, sp.track.abort_factor, sig, sp.track.gate_sigmas)
            r = track_frame(g, f.camera, T0, f.rgb, bg, tpf, weight=w)
            if sigma_pos is not None:
                r = gate(r, T0, sig, sp.track.gate_sigmas)
        else:
            r = track_frame(g, f.camera, T0, f.rgb, bg, replace(abort_bounds(tp, sp.track.abort_factor), prior_cov=Sx),
                            weight=w)
            r = screen(r, T0, Sx, floor, chi2, sp.factors.sigma_cap_m, sp.factors.sigma_cap_deg)
        out.tracks[f.name] = r
        out.T_world_cam[f.name] = inv(r.T_cam_world)
        if progress is not None:
            progress(0, stage="track")
    t_track = time.perf_counter()
    moved = resolve(out.tracks) if resolve is not None else None
    if moved is not None:
        out.T_world_cam = {f.name: np.asarray(moved[f.name], np.float64) for f in new_frames}
        T_world_cam_mapped = {f.name: np.asarray(moved[f.name], np.float64) for f in mapped_frames}
    out.T_world_cam_mapped = {f.name: np.asarray(T_world_cam_mapped[f.name], np.float64) for f in mapped_frames}
    t1 = time.perf_counter()
    for f in new_frames:
        if f.heldout:
            continue
        out.added += grow_from_depth(gmap, f, out.T_world_cam[f.name], sp.grow.alpha, sp.grow.pixel_stride,
                                     sp.grow.voxel_m, sp.grow.opacity, sp.grow.knn, bg, backend)
    train_new = [f for f in new_frames if not f.heldout]
    frames = list(mapped_frames) + train_new
    poses = {**{f.name: inv(T_world_cam_mapped[f.name]) for f in mapped_frames},
             **{f.name: inv(out.T_world_cam[f.name]) for f in train_new}}
    steps = max(sp.map.min_iterations, sp.map.iterations_per_frame * len(train_new))
    rng = np.random.default_rng([sp.seed, ring + 1])
    t2 = time.perf_counter()
    out.step, out.report = optimise(gmap, frames, poses, steps, map_params(sp, extent, backend), rng, step, bg,
                                    weights=weights, progress=progress, new_ring=ring)
    out.seconds = {"track_s": t_track - t0, "resolve_s": t1 - t_track, "grow_s": t2 - t1,
                   "map_s": time.perf_counter() - t2}
    return out
