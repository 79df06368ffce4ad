"""evaluate (trajectories): ATE RMSE and path length with evo (pure functions).

ATE as the paper's Table I: associate stamps, align the estimate to the reference with
Umeyama (1991) — SE(3) for metric methods, Sim(3) for scale-free ones — then the RMSE of
the translation differences (Sturm et al. 2012, TUM RGB-D benchmark; evo's APE with
PoseRelation.translation_part). Path length: sum of the distances between consecutive
positions (evo ``path_length``).

``align="none"`` is evo's APE without ``-a``: the error in the frame both trajectories are
given in. With the truth moved into the tag's frame (:func:`in_frame`) it is the error a user
of the map sees in the tag frame, which an SE(3) alignment hides where the whole trajectory is
turned about the tag (an odometry heading misalignment: the tag cannot observe it).
"""
from __future__ import annotations

import copy
import logging
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import Field
from scipy.stats import spearmanr

from stages.geometry import match_stamps
from storage.config_base import Section
from storage.errors import StageError

logger = logging.getLogger(__name__)


class EvaluateTrajectorySection(Section):
    """Trajectory metrics against reference/ and truth/ trajectories."""

    max_time_diff_s: float = Field(0.02, gt=0)   # [s] a reference row without a matching ``image`` is the frame
    #                                              whose stamp is closer than this (one clock: docs/ARCHITECTURE.md "Survey folder")
    align_ekf: Literal["se3", "sim3"] = "se3"    # Umeyama alignment of the EKF dead reckoning (metric: se3)
    align_graph: Literal["se3", "sim3"] = "se3"  # Umeyama alignment of the graph trajectory (metric: se3)
    plot: bool = True                            # write the top-down plot (paper Fig. 4)


@dataclass(frozen=True)
class Traj:
    stamp_s: np.ndarray   # [N] s
    xyz: np.ndarray       # [N, 3] m
    q_wxyz: np.ndarray    # [N, 4]


@dataclass(frozen=True)
class AteResult:
    ate_rmse_m: float
    matched: int
    scale: float              # Sim(3) scale (1 for SE(3))
    aligned_xyz: np.ndarray   # [matched, 3] estimate after alignment, in the reference frame
    ref_xyz: np.ndarray       # [matched, 3]
    path_length_m: float      # of the (matched) estimate
    ref_path_length_m: float  # of the (matched) reference


@dataclass(frozen=True)
class Association:
    """Which reference row belongs to which frame (docs/ARCHITECTURE.md "Survey folder")."""
    frame_index: np.ndarray   # [M] int, into the frames
    ref_index: np.ndarray     # [M] int, into the reference rows
    by_image: int             # pairs matched by the reference's ``image`` column
    by_stamp: int             # pairs matched by stamp
    unmatched: int            # reference rows that match no frame


def associate_frames(frame_name: np.ndarray, frame_stamp_s: np.ndarray, ref_stamp_s: np.ndarray,
                     ref_image: np.ndarray | None, max_diff_s: float) -> Association:
    """Reference rows -> frames. A row whose ``image`` (file name) names a frame is that frame
    (exact name, else the same stem: ``123.png`` ~ ``123.dng``); any other row is the frame with
    the nearest stamp within ``max_diff_s``. ``frame_stamp_s`` [F] and ``ref_stamp_s`` [R] must be
    on one clock. A frame gets at most one row: an image match wins, then the nearest stamp."""
    names = [str(n) for n in frame_name]
    if not names:
        return Association(np.zeros(0, np.int64), np.zeros(0, np.int64), 0, 0, len(ref_stamp_s))
    by_name = {n: i for i, n in enumerate(names)}
    by_stem = {n.rsplit(".", 1)[0]: i for i, n in enumerate(names)}
    R = len(ref_stamp_s)
    fi = np.full(R, -1, np.int64)
    img = np.zeros(R, bool)
    if ref_image is not None:
        for k, im in enumerate(ref_image):
            im = str(im).strip()
            if im:
                j = by_name.get(im, by_stem.get(im.rsplit(".", 1)[0], -1))
                fi[k], img[k] = j, j >= 0
    rest = ~img
    fi[rest] = match_stamps(np.asarray(ref_stamp_s, np.float64)[rest], np.asarray(frame_stamp_s, np.float64), max_diff_s)
    dt = np.where(fi >= 0, np.abs(np.asarray(ref_stamp_s, np.float64) - np.asarray(frame_stamp_s, np.float64)[fi]), np.inf)
    dt[img] = -1.0   # image matches first
    keep = np.zeros(R, bool)
    seen: set[int] = set()
    for k in np.lexsort((np.arange(R), dt)):
        if fi[k] >= 0 and int(fi[k]) not in seen:
            seen.add(int(fi[k]))
            keep[k] = True
    ref_index = np.flatnonzero(keep)
    return Association(fi[ref_index], ref_index, int((keep & img).sum()), int((keep & ~img).sum()),
                       int(R - keep.sum()))


def _evo(t: Traj):
    from evo.core.trajectory import PoseTrajectory3D

    return PoseTrajectory3D(positions_xyz=np.asarray(t.xyz, np.float64),
                            orientations_quat_wxyz=np.asarray(t.q_wxyz, np.float64),
                            timestamps=np.asarray(t.stamp_s, np.float64))


def path_length_m(xyz: np.ndarray) -> float:
    """Sum of consecutive distances [m] of positions [N, 3]."""
    return float(np.linalg.norm(np.diff(np.asarray(xyz), axis=0), axis=1).sum()) if len(xyz) > 1 else 0.0


def in_frame(t: Traj, T_frame_world: np.ndarray) -> Traj:
    """``t`` (T_world_cam rows) expressed in another frame: T_frame_cam = T_frame_world · T_world_cam."""
    from stages.geometry import T_from_xyz_quat, matrix_to_quat_wxyz

    T = np.asarray(T_frame_world, np.float64) @ T_from_xyz_quat(np.asarray(t.xyz, np.float64),
                                                               np.asarray(t.q_wxyz, np.float64))
    return Traj(t.stamp_s, T[:, :3, 3], matrix_to_quat_wxyz(T[:, :3, :3]))


def ate(est: Traj, ref: Traj, align: Literal["se3", "sim3", "none"] = "se3", max_diff_s: float = 0.02) -> AteResult:
    """ATE RMSE [m] of ``est`` against ``ref`` after Umeyama alignment (evo), or, with
    ``align="none"``, in the frame both are given in."""
    from evo.core import metrics, sync
    from evo.core.sync import SyncException

    r, e = _evo(ref), _evo(est)
    try:
        r, e = sync.associate_trajectories(r, e, max_diff=max_diff_s)
    except SyncException as ex:
        raise StageError(f"evaluate: cannot associate the trajectory with the reference "
                         f"(max time difference {max_diff_s} s): {ex}") from ex
    if r.num_poses < 3:
        raise StageError(f"evaluate: only {r.num_poses} stamps match the reference within {max_diff_s} s; "
                         "check clock offsets or raise evaluate_trajectory.max_time_diff_s")
    e = copy.deepcopy(e)
    s = e.align(r, correct_scale=(align == "sim3"))[2] if align != "none" else 1.0
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((r, e))
    rmse = float(ape.get_statistic(metrics.StatisticsType.rmse))
    return AteResult(rmse, int(r.num_poses), float(s), np.array(e.positions_xyz), np.array(r.positions_xyz),
                     float(e.path_length), float(r.path_length))


def uncertainty_distance_spearman(sigma_pos_m: np.ndarray, xyz_world: np.ndarray) -> float:
    """Spearman ρ between per-pose uncertainty [N] and horizontal distance to the tag (world origin)."""
    d = np.linalg.norm(np.asarray(xyz_world)[:, :2], axis=1)
    ok = np.isfinite(sigma_pos_m)
    if ok.sum() < 3:
        return float("nan")
    return float(spearmanr(sigma_pos_m[ok], d[ok])[0])


@dataclass(frozen=True)
class Nees:
    """Normalised estimation error squared of poses against the truth, with their marginals: per pose
    e Σ⁻¹ e over ``dof`` components; a consistent estimator's mean is ``dof`` (χ²_dof; Bar-Shalom et al.
    2001, "Estimation with Applications to Tracking and Navigation", Sec. 5.4.2)."""

    position: np.ndarray   # [K] the camera centre's error in the world frame, dof 3
    pose: np.ndarray       # [K] the pose's error in the graph's tangent, dof 6

    def figures(self, prefix: str) -> dict:
        ok_p, ok_q = np.isfinite(self.position), np.isfinite(self.pose)
        if not ok_p.any():
            return {f"{prefix}nees_pos": "n/a (no pose with a finite covariance matched the truth)"}
        return {f"{prefix}nees_pos": round(float(np.mean(self.position[ok_p])), 3), f"{prefix}nees_pos_dof": 3,
                f"{prefix}nees_pose": round(float(np.mean(self.pose[ok_q])), 3) if ok_q.any() else None,
                f"{prefix}nees_pose_dof": 6, f"{prefix}nees_frames": int(ok_p.sum())}


def nees(T_est: np.ndarray, cov: np.ndarray, T_true: np.ndarray) -> Nees:
    """NEES of the poses ``T_est`` [K, 4, 4] (T_world_cam) with marginal covariances ``cov`` [K, 6, 6] in
    GTSAM's tangent order (rot, trans; right perturbation X · Exp(ξ), so the centre moves by R v) against
    ``T_true`` [K, 4, 4] in the same frame (the tag's: no alignment, since the marginals are in it).
    Position: e = c_true − c_est, Σ_world = R Σ_trans Rᵀ. Pose: ξ = Log(X_est⁻¹ X_true) (the SE(3) log,
    as GTSAM's Pose3::Logmap), ξᵀ Σ⁻¹ ξ. A singular or non-finite covariance gives NaN."""
    from stages.geometry import se3_log

    K = len(T_est)
    pos, pose = np.full(K, np.nan), np.full(K, np.nan)
    for k in range(K):
        C = np.asarray(cov[k], np.float64)
        if not np.all(np.isfinite(C)):
            continue
        R = T_est[k][:3, :3]
        e = T_true[k][:3, 3] - T_est[k][:3, 3]
        try:
            pos[k] = float(e @ np.linalg.solve(R @ C[3:, 3:] @ R.T, e))
            xi = se3_log(np.linalg.inv(T_est[k]) @ T_true[k])
            pose[k] = float(xi @ np.linalg.solve(C, xi))
        except np.linalg.LinAlgError:
            continue
    return Nees(pos, pose)
