"""graph: EKF odometry + tag detections -> T_world_cam with marginal covariances (GTSAM).

The pose graph of the ReefMapGS paper: one Pose3 X(i) = T_world_cam per frame, odometry
BetweenFactorPose3 between consecutive frames with the EKF's relative-pose covariance
(through the camera extrinsic), the landmark L(0) = T_world_tag held at identity by a
tight prior (world = tag frame), a camera→tag BetweenFactorPose3 per detection with a
robust noise model (Huber by default, as the paper), solved by Levenberg-Marquardt
(Dellaert & Kaess 2017, "Factor graphs for robot perception").

Robustness. Huber bounds a gross outlier's influence but does not remove it;
GemanMcClure / Cauchy do (redescending). With ``graduated`` the graph is solved with
Huber first and the configured kernel is applied warm-started from that solution
(a two-step graduated non-convexity, cf. Yang et al. 2020 "GNC"), so a redescending
kernel does not reject good detections just because the initial guess has drifted.

Anchoring. The relation T_world_odom is initialised from the first
``anchor_detections`` tag detections (the medoid of their candidates, so one bad first
detection cannot poison it). With no detection at all, ``on_no_tag`` decides: ``error``
(default: a StageError that says what to check) or ``odometry`` (world := odom frame,
X(0) held by a prior, a warning, and ``anchored = False`` in the result).

Heading per IMU segment. Without a magnetometer the odometry heading drifts with the
z-gyro bias, and across an IMU gap it carries an unknown step (the turn nobody measured). The
frames are split into continuous IMU segments (``segment``, from the EKF; −1 inside a gap); each
segment gets its own heading drift, fitted to its own tag sightings, and its own initial
T_world_odom, so a gap neither bends the drift fit of the rest of the survey nor leaves the
frames after it with the wrong heading. The odometry factors across a gap carry the EKF's grown
heading covariance, so the first tag sightings after the gap re-anchor the heading. A segment
whose sightings span less than ``yaw_drift_min_span_s`` takes the span-weighted mean drift of the
fitted segments (the same gyro, unless it was power-cycled). Outliers are judged only against
this per-segment heading (graduated kernels start from the Huber solution of the anchored graph).

Beyond the paper (off by default): absolute depth factors (PoseTranslationPrior3D on
the camera's world z, the water-surface level in tag coordinates estimated from the
first solve) and roll/pitch factors from gravity (AttitudeFactorPose3, GTSAM's
Pose3AttitudeFactor: nRef = world up, bMeasured = the up direction seen by the
attitude filter in the camera frame; this assumes the tag lies level).

Later stages (3DGS tracking, Σ_3DGS) add pose priors with :meth:`PoseGraph.add_pose_priors`
and re-solve with :meth:`PoseGraph.solve` warm-started from the last estimate.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Literal, Sequence

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X
from pydantic import Field

from stages.geometry import invert_T, nearest_psd, so3_log, transform_covariance
from storage.config_base import Section
from storage.errors import StageError

logger = logging.getLogger(__name__)

CHI2_6_999 = 22.458   # χ²(6) 99.9 % quantile


class GraphSection(Section):
    """GTSAM pose graph: odometry + tag factors, robust kernel, Levenberg-Marquardt."""

    robust_kernel: Literal["huber", "geman_mcclure", "cauchy", "none"] = "huber"  # tag-factor kernel (paper: huber)
    kernel_k: float = Field(1.345, gt=0)               # kernel threshold [whitened residual units]
    robust_odometry: bool = False                      # also put the kernel on the odometry factors
    graduated: bool = True                             # solve with huber first, then the configured kernel
    tag_cov_scale: float = Field(1.0, gt=0)            # multiplies the detections' cov_6x6
    tag_min_sigma_rad: float = Field(0.002, gt=0)      # [rad] floor of the tag rotation sigmas
    tag_min_sigma_m: float = Field(0.003, gt=0)        # [m] floor of the tag translation sigmas
    odom_cov_scale: float = Field(1.0, gt=0)           # multiplies the EKF relative covariances
    odom_min_sigma_rad: float = Field(1e-4, gt=0)      # [rad] floor of the odometry rotation sigmas
    odom_min_sigma_m: float = Field(5e-4, gt=0)        # [m] floor of the odometry translation sigmas
    landmark_prior_sigma: float = Field(1e-6, gt=0)    # [rad, m] prior holding L0 at the world origin
    anchor_detections: int = Field(10, ge=1)           # detections used to initialise T_world_odom (medoid)
    on_no_tag: Literal["error", "odometry"] = "error"  # no detection: fail | world := odom frame with a warning
    max_iterations: int = Field(100, ge=1)             # LM iterations
    relative_error_tol: float = Field(1e-7, gt=0)      # LM relative error decrease to stop
    outlier_chi2: float = Field(CHI2_6_999, gt=0)      # tag factor counted rejected above this Mahalanobis² (χ²(6) 99.9 %)
    depth_factors: bool = False                        # beyond the paper: absolute depth on every pose
    depth_sigma_m: float = Field(0.02, gt=0)           # [m] std of a depth factor
    gravity_factors: bool = False                      # beyond the paper: roll/pitch from gravity on every pose
    gravity_sigma_rad: float = Field(0.01, gt=0)       # [rad] std of a gravity-direction factor
    marginals: bool = True                             # compute marginal covariances of every pose
    yaw_drift_correction: bool = True                  # fit a constant heading drift (z-gyro bias) to the tag
                                                       # sightings and remove it from the odometry before solving
    yaw_drift_min_span_s: float = Field(30.0, gt=0)    # [s] detections must span this long to fit the drift
    gap_turn_rate_walk: float = Field(0.01, ge=0)      # [rad/s/√s] random walk of the body rates across an IMU gap
                                                       # (turn-rate smoothness factors; 0: none)
    consider_scale_sigma: float = Field(0.02, ge=0)    # [fraction] the odometry's horizontal scale is uncertain by this, unestimated (DVL ±0.4 % + sound speed up to ~3 %): added to the marginals (consider covariance, stages/splat/odom_scale.py); 0 = off
    consider_heading_sigma_deg: float = Field(2.0, ge=0)  # [deg] ... and its heading misalignment (uncalibrated DVL mounts 0.5-2 deg); 0 = off


@dataclass(frozen=True)
class TagDetections:
    frame_index: np.ndarray   # [M] int, index of the frame (pose) of each detection
    T_cam_tag: np.ndarray     # [M, 4, 4]
    cov: np.ndarray           # [M, 6, 6] GTSAM tangent order [rot, trans]


@dataclass(frozen=True)
class GraphSolution:
    T_world_cam: np.ndarray   # [N, 4, 4]
    cov: np.ndarray           # [N, 6, 6] marginal covariances (GTSAM order, right perturbation); NaN if off
    sigma_pos_m: np.ndarray   # [N] sqrt(trace of the position covariance)
    T_world_odom: np.ndarray  # [4, 4] the anchor after the solve (first frame's relation)
    tag_factors: int
    outliers: np.ndarray      # [M] bool, tag factors whose final Mahalanobis² > outlier_chi2
    tag_mahalanobis2: np.ndarray  # [M]
    iterations: int
    error_initial: float
    error_final: float
    solve_s: float
    anchored: bool
    yaw_drift_radps: float = 0.0  # heading drift removed from the odometry (span-weighted over segments; 0: none)
    segments: tuple = ()          # SegmentReport per IMU segment (and one for the frames inside gaps)


@dataclass(frozen=True)
class SegmentDrift:
    """Heading-drift fit of one continuous IMU segment (``segment`` −1: the frames inside gaps)."""
    segment: int
    first_frame: int
    last_frame: int
    t_start_s: float
    t_end_s: float
    yaw_drift_radps: float    # removed from the odometry over this segment
    source: str               # fit (own sightings) | pooled (mean of the fitted segments) | none | gap
    sightings: int            # tag sightings on the segment's frames
    anchoring: int            # sightings kept by the drift fit (3·MAD), i.e. those that anchor the heading
    span_s: float             # time spanned by the anchoring sightings


@dataclass(frozen=True)
class SegmentReport:
    """Per-segment figures of a solve: the drift, its anchoring sightings, the rejected ones."""
    drift: SegmentDrift
    rejected_frames: tuple    # frame index of each tag factor beyond outlier_chi2
    rejected_mahalanobis2: tuple  # their squared Mahalanobis distances

    def as_dict(self) -> dict:
        d = dict(self.drift.__dict__)
        d.update(rejected_frames=[int(i) for i in self.rejected_frames],
                 rejected_mahalanobis2=[round(float(m), 3) for m in self.rejected_mahalanobis2])
        return d


def kernel(name: str, k: float):
    """GTSAM m-estimator by name (None for plain least squares)."""
    me = gtsam.noiseModel.mEstimator
    return {"huber": lambda: me.Huber.Create(k), "geman_mcclure": lambda: me.GemanMcClure.Create(k),
            "cauchy": lambda: me.Cauchy.Create(k), "none": lambda: None}[name]()


def _gaussian(cov: np.ndarray, min_sig_rot: float, min_sig_trans: float):
    C = nearest_psd(cov, 1e-16)
    floor = np.array([min_sig_rot] * 3 + [min_sig_trans] * 3) ** 2
    C = C + np.diag(np.maximum(floor - np.diag(C), 0.0))
    return gtsam.noiseModel.Gaussian.Covariance(C)


def _robust(model, name: str, k: float):
    m = kernel(name, k)
    return model if m is None else gtsam.noiseModel.Robust.Create(m, model)


def _pose(T: np.ndarray) -> gtsam.Pose3:
    return gtsam.Pose3(np.asarray(T, np.float64))


def _anchor_candidates(T_odom_body, T_body_cam, det: TagDetections) -> np.ndarray:
    """[M, 4, 4] T_world_odom implied by each detection (T_cam_tag⁻¹ T_body_cam⁻¹ T_odom_body⁻¹)."""
    return invert_T(det.T_cam_tag) @ invert_T(T_body_cam) @ invert_T(T_odom_body[det.frame_index])


def _drift_fit(t: np.ndarray, psi: np.ndarray, min_span_s: float) -> tuple[float, np.ndarray] | None:
    """Slope [rad/s] of ψ = a + s (t − t_0) by least squares with 3·MAD outlier rejection (a few
    iterations) and the mask of the kept samples; None when fewer than 3 samples span min_span_s.
    t [M] s sorted, psi [M] rad unwrapped."""
    if len(t) < 3 or t[-1] - t[0] < min_span_s:
        return None
    keep = np.ones(len(t), bool)
    s = 0.0
    for _ in range(5):
        if keep.sum() < 3 or np.ptp(t[keep]) < min_span_s:
            break
        A = np.stack([np.ones(keep.sum()), t[keep] - t[0]], 1)
        a, s = np.linalg.lstsq(A, psi[keep], rcond=None)[0]
        r = psi - a - s * (t - t[0])
        mad = 1.4826 * np.median(np.abs(r[keep])) + 1e-3
        new = np.abs(r) < 3 * mad
        if (new == keep).all():
            break
        keep = new
    return float(s), keep


def _candidate_yaws(T_odom_body, T_body_cam, det: TagDetections, stamp_s) -> tuple[np.ndarray, np.ndarray]:
    """Stamps [M] (sorted) and unwrapped yaws [M] of the T_world_odom implied by each detection."""
    C = _anchor_candidates(T_odom_body, T_body_cam, det)
    t = stamp_s[det.frame_index]
    o = np.argsort(t, kind="stable")
    return t[o], np.unwrap(np.arctan2(C[o, 1, 0], C[o, 0, 0]))


def fit_yaw_drift(T_odom_body: np.ndarray, T_body_cam: np.ndarray, det: TagDetections, stamp_s: np.ndarray,
                  min_span_s: float) -> float:
    """Heading drift rate [rad/s] of the odometry frame: the yaw of T_world_odom implied by each
    detection is ψ_j = a + s (t_j − t_0) when the odometry yaw carries a constant z-gyro bias −s
    (no magnetometer: the EKF cannot see it, only the tag can). Least squares on the unwrapped
    yaws with 3·MAD outlier rejection (a few iterations); 0 when the sightings span < min_span_s.
    One continuous IMU segment: see :func:`fit_segment_drifts` for several."""
    if len(det.frame_index) < 3:
        return 0.0
    r = _drift_fit(*_candidate_yaws(T_odom_body, T_body_cam, det, stamp_s), min_span_s)
    return 0.0 if r is None else r[0]


def _subset(det: TagDetections, m: np.ndarray) -> TagDetections:
    return TagDetections(det.frame_index[m], det.T_cam_tag[m], det.cov[m])


def fit_segment_drifts(T_odom_body: np.ndarray, T_body_cam: np.ndarray, det: TagDetections, stamp_s: np.ndarray,
                       segment: np.ndarray, min_span_s: float, enabled: bool = True) -> list[SegmentDrift]:
    """One :class:`SegmentDrift` per IMU segment 0..K−1 (segment [N] int per frame, −1 inside a
    gap), the drift fitted to that segment's sightings only (:func:`_drift_fit`); segments whose
    sightings span less than ``min_span_s`` take the mean of the fitted drifts weighted by their
    spans (a pooled estimate of one gyro's bias). A last entry ``segment = −1`` counts the frames
    inside gaps (no drift: the EKF holds the attitude there)."""
    seg_det = segment[det.frame_index] if len(det.frame_index) else np.zeros(0, int)
    fits = []
    for k in range(int(segment.max()) + 1 if len(segment) else 0):
        frames = np.flatnonzero(segment == k)
        if len(frames) == 0:
            continue
        m = seg_det == k
        r = None
        if enabled and m.sum() >= 3:
            t, psi = _candidate_yaws(T_odom_body, T_body_cam, _subset(det, m), stamp_s)
            r = _drift_fit(t, psi, min_span_s)
        rate, keep = (r[0], r[1]) if r is not None else (0.0, np.zeros(0, bool))
        span = float(np.ptp(t[keep])) if keep.any() else 0.0
        fits.append([k, int(frames[0]), int(frames[-1]), float(stamp_s[frames[0]]), float(stamp_s[frames[-1]]),
                     rate, "fit" if r is not None else "none", int(m.sum()), int(keep.sum()), span])
    fitted = [f for f in fits if f[6] == "fit"]
    if fitted and len(fitted) < len(fits):
        pooled = float(np.average([f[5] for f in fitted], weights=[max(f[9], 1e-9) for f in fitted]))
        for f in fits:
            if f[6] == "none":
                f[5], f[6] = pooled, "pooled"
    out = [SegmentDrift(*f) for f in fits]
    gap = np.flatnonzero(segment < 0)
    if len(gap):
        out.append(SegmentDrift(-1, int(gap[0]), int(gap[-1]), float(stamp_s[gap[0]]), float(stamp_s[gap[-1]]),
                                0.0, "gap", int((seg_det < 0).sum()), 0, 0.0))
    return out


def remove_yaw_drift(T_odom_body: np.ndarray, stamp_s: np.ndarray, rate_radps,
                     segment: np.ndarray | None = None) -> np.ndarray:
    """[N, 4, 4] odometry with the heading drift removed: R'_i = Rz(φ_i) R_i and the position
    increments rotated by the drift at their midpoint, φ_i = Σ_{j≤i} s_j (t_j − t_{j−1}) (frame 0
    unchanged). ``rate_radps``: one rate [rad/s], or one per segment [K] with ``segment`` [N] (the
    interval (j−1, j) drifts at its segment's rate when both frames lie in it, else not at all:
    across a gap the EKF holds the attitude)."""
    rates = np.atleast_1d(np.asarray(rate_radps, np.float64))
    if len(T_odom_body) == 0 or not rates.any():
        return T_odom_body
    from stages.geometry import yaw_rotation

    seg = np.zeros(len(T_odom_body), int) if segment is None else np.asarray(segment, int)
    same = (seg[1:] == seg[:-1]) & (seg[1:] >= 0)
    r = np.where(same, rates[np.clip(seg[1:], 0, len(rates) - 1)], 0.0)
    if len(rates) == 1 and seg[0] >= 0 and (seg == seg[0]).all():
        phi = rates[0] * (stamp_s - stamp_s[0])          # one segment: exactly s (t_i − t_0)
    else:
        phi = np.concatenate([[0.0], np.cumsum(r * np.diff(stamp_s))])
    out = np.array(T_odom_body, np.float64, copy=True)
    for i in range(len(out)):
        out[i, :3, :3] = yaw_rotation(phi[i]) @ T_odom_body[i, :3, :3]
        if i:
            dp = T_odom_body[i, :3, 3] - T_odom_body[i - 1, :3, 3]
            out[i, :3, 3] = out[i - 1, :3, 3] + yaw_rotation(0.5 * (phi[i] + phi[i - 1])) @ dp
    return out


def anchor_from_detections(T_odom_body: np.ndarray, T_body_cam: np.ndarray, det: TagDetections,
                           k: int) -> np.ndarray:
    """T_world_odom [4, 4]: the medoid of the candidates of the first ``k`` detections,
    T_world_odom = T_cam_tag⁻¹ · T_body_cam⁻¹ · T_odom_body⁻¹ (world = tag frame)."""
    idx = np.argsort(det.frame_index, kind="stable")[:k]
    cands = [invert_T(det.T_cam_tag[j]) @ invert_T(T_body_cam) @ invert_T(T_odom_body[det.frame_index[j]])
             for j in idx]
    if len(cands) == 1:
        return cands[0]
    cost = np.zeros(len(cands))
    for a, A in enumerate(cands):
        for B in cands:
            cost[a] += np.linalg.norm(A[:3, 3] - B[:3, 3]) + np.linalg.norm(so3_log(A[:3, :3].T @ B[:3, :3]))
    return cands[int(np.argmin(cost))]


def _rate_difference(Ra: gtsam.Rot3, Rb: gtsam.Rot3, Rc: gtsam.Rot3, dt_ab: float, dt_bc: float) -> np.ndarray:
    """[3] rad/s: mean body rate over (b, c) minus that over (a, b), Log(R_bᵀR_c)/Δt − Log(R_aᵀR_b)/Δt."""
    return gtsam.Rot3.Logmap(Rb.between(Rc)) / dt_bc - gtsam.Rot3.Logmap(Ra.between(Rb)) / dt_ab


def turn_rate_factor(keys: Sequence[int], dt_ab: float, dt_bc: float, sigma_radps: float) -> gtsam.CustomFactor:
    """Smoothness of the body angular rate over three consecutive poses where no gyro measured it
    (an IMU gap): the rate is a random walk, so the difference of the mean rates of two adjacent
    intervals is ~ N(0, σ² I) (a second-order motion prior, cf. Barfoot 2017 §11.3 "white-noise-on-
    acceleration" priors, here on SO(3) only). Jacobians by central differences in the Pose3
    tangent (rotation part only: the translation does not enter)."""
    def err(this, v: gtsam.Values, H):
        P = [v.atPose3(k) for k in this.keys()]
        R = [p.rotation() for p in P]
        e = _rate_difference(*R, dt_ab, dt_bc)
        if H is not None:
            eps = 1e-6
            for j in range(3):
                J = np.zeros((3, 6))
                for a in range(3):
                    d = np.zeros(3)
                    d[a] = eps
                    Rp, Rm = list(R), list(R)
                    Rp[j], Rm[j] = R[j].retract(d), R[j].retract(-d)
                    J[:, a] = (_rate_difference(*Rp, dt_ab, dt_bc) - _rate_difference(*Rm, dt_ab, dt_bc)) / (2 * eps)
                H[j] = J
        return e

    return gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(3, sigma_radps), list(keys), err)


def _runs(a: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) of the runs of equal values in a [N]."""
    cut = np.flatnonzero(np.diff(a)) + 1
    edges = np.concatenate([[0], cut, [len(a)]])
    return [(int(x), int(y)) for x, y in zip(edges[:-1], edges[1:])]


class PoseGraph:
    """The navigation pose graph; mutable so later stages can add priors and re-solve.

    Poses are X(i) = T_world_cam of frame i, the tag is L(0)."""

    def __init__(self, cfg: GraphSection, T_odom_body: np.ndarray, rel_cov_body: np.ndarray,
                 T_body_cam: np.ndarray, det: TagDetections, depth_m: np.ndarray | None = None,
                 up_in_body: np.ndarray | None = None, stamp_s: np.ndarray | None = None,
                 segment: np.ndarray | None = None):
        """T_odom_body [N, 4, 4] EKF poses at the frames; rel_cov_body [N, 6, 6] covariance of
        T_{i-1}⁻¹ T_i (row 0 unused); det: tag detections; depth_m [N] body depth (depth
        factors); up_in_body [N, 3] gravity-up direction in the body (gravity factors); stamp_s [N]
        frame stamps [s] for the yaw-drift fit (default: the frame index, i.e. uniform frames);
        segment [N] int continuous IMU segment of each frame, −1 inside a gap (default: one segment)."""
        self.cfg = cfg
        self.N = len(T_odom_body)
        self.T_body_cam = np.asarray(T_body_cam, np.float64)
        self.stamp_s = np.arange(self.N, dtype=np.float64) if stamp_s is None else np.asarray(stamp_s, np.float64)
        self.segment = np.zeros(self.N, int) if segment is None else np.asarray(segment, int)
        if self.segment.shape != (self.N,):
            raise StageError(f"graph: segment has shape {self.segment.shape}, expected ({self.N},) (one per frame)")
        self.det = det
        self.drifts = fit_segment_drifts(T_odom_body, self.T_body_cam, det, self.stamp_s, self.segment,
                                         cfg.yaw_drift_min_span_s, cfg.yaw_drift_correction)
        seg_fits = [f for f in self.drifts if f.segment >= 0]
        rates = np.zeros(int(self.segment.max()) + 1 if self.N else 1)
        for f in seg_fits:
            rates[f.segment] = f.yaw_drift_radps
        spans = np.array([f.t_end_s - f.t_start_s for f in seg_fits if f.source != "none"])
        self.yaw_drift_radps = float(np.average([f.yaw_drift_radps for f in seg_fits if f.source != "none"],
                                                weights=np.maximum(spans, 1e-9))) if len(spans) else 0.0
        if rates.any():
            for f in seg_fits:
                logger.info("graph: IMU segment %d (frames %d-%d): heading drift %.5f rad/s (%s, %d of %d sightings "
                            "anchor it) removed", f.segment, f.first_frame, f.last_frame, f.yaw_drift_radps, f.source,
                            f.anchoring, f.sightings)
            T_odom_body = remove_yaw_drift(T_odom_body, self.stamp_s, rates, self.segment)
        self.T_odom_body = T_odom_body
        self.depth_m = depth_m
        self.up_in_body = up_in_body
        self.anchored = len(det.frame_index) > 0
        if not self.anchored:
            if cfg.on_no_tag == "error":
                raise StageError(
                    f"graph: no tag detection in any of the {self.N} frames, so the world (tag) frame is undefined; "
                    "check survey.yaml landmark (family, id, size_m) and the landmark stage's detections.parquet, "
                    "or set graph.on_no_tag=odometry to output the trajectory in the odometry frame")
            logger.warning("graph: no tag detected in %d frames: world := odometry frame (unanchored)", self.N)
            self.T_world_odom = np.eye(4)
            anchors = np.tile(np.eye(4), (self.N, 1, 1))
        else:
            anchors = self._segment_anchors(T_odom_body)
            self.T_world_odom = anchors[0]
        T_cam_body = invert_T(self.T_body_cam)
        # -- base factors: odometry, landmark prior (or first-pose prior)
        self.base = gtsam.NonlinearFactorGraph()
        self.values = gtsam.Values()
        T_wc0 = anchors @ T_odom_body @ self.T_body_cam
        for i in range(self.N):
            self.values.insert(X(i), _pose(T_wc0[i]))
        self.values.insert(L(0), gtsam.Pose3())
        sig = cfg.landmark_prior_sigma
        self.base.add(gtsam.PriorFactorPose3(L(0), gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, sig)))
        if not self.anchored:
            self.base.add(gtsam.PriorFactorPose3(X(0), _pose(T_wc0[0]), gtsam.noiseModel.Isotropic.Sigma(6, 1e-4)))
        for i in range(1, self.N):
            T_rel_body = invert_T(T_odom_body[i - 1]) @ T_odom_body[i]
            T_rel_cam = T_cam_body @ T_rel_body @ self.T_body_cam
            # T_c(i-1)⁻¹ T_c(i) = T_cb T_rel_body T_bc: cov transported by Ad(T_cam_body)
            C = transform_covariance(T_cam_body, rel_cov_body[i]) * cfg.odom_cov_scale
            model = _gaussian(C, cfg.odom_min_sigma_rad, cfg.odom_min_sigma_m)
            if cfg.robust_odometry:
                model = _robust(model, cfg.robust_kernel, cfg.kernel_k)
            self.base.add(gtsam.BetweenFactorPose3(X(i - 1), X(i), _pose(T_rel_cam), model))
        if cfg.gap_turn_rate_walk > 0 and self.N >= 3:
            # intervals (i-1, i) without gyro: crossing a segment boundary or inside a gap
            blind = np.concatenate([[False], (self.segment[1:] != self.segment[:-1]) | (self.segment[1:] < 0)])
            dts = np.diff(self.stamp_s)
            for i in range(1, self.N - 1):
                if (blind[i] or blind[i + 1]) and dts[i - 1] > 0 and dts[i] > 0:
                    sig = cfg.gap_turn_rate_walk * np.sqrt(0.5 * (dts[i - 1] + dts[i]))
                    self.base.add(turn_rate_factor([X(i - 1), X(i), X(i + 1)], dts[i - 1], dts[i], sig))
        if cfg.gravity_factors and up_in_body is not None:
            R_cam_body = T_cam_body[:3, :3]
            model = gtsam.noiseModel.Isotropic.Sigma(2, cfg.gravity_sigma_rad)
            for i in range(self.N):
                self.base.add(gtsam.AttitudeFactorPose3(X(i), gtsam.Unit3(np.array([0.0, 0.0, 1.0])), model,
                                                        gtsam.Unit3(R_cam_body @ up_in_body[i])))
        self._depth_factors: list = []
        self._priors: list = []
        self.estimate: gtsam.Values | None = None
        self.graph: gtsam.NonlinearFactorGraph | None = None

    def _segment_anchors(self, T_odom_body: np.ndarray) -> np.ndarray:
        """[N, 4, 4] initial T_world_odom of every frame: its segment's medoid anchor
        (:func:`anchor_from_detections` on that segment's sightings). A segment without
        sightings, and the frames inside a gap, keep the anchor of the segment before them
        (the odometry chain), or of the first anchored one after them at the start."""
        seg_det = self.segment[self.det.frame_index]
        out = np.empty((self.N, 4, 4))
        last = None
        pending = []
        for s0, s1 in _runs(self.segment):
            k = self.segment[s0]
            m = (seg_det == k) if k >= 0 else np.zeros(len(seg_det), bool)
            if m.any():
                last = anchor_from_detections(T_odom_body, self.T_body_cam, _subset(self.det, m),
                                              self.cfg.anchor_detections)
                for a, b in pending:
                    out[a:b] = last
                pending = []
            if last is None:
                pending.append((s0, s1))
            else:
                out[s0:s1] = last
        return out

    # -- tag factors --------------------------------------------------------------
    def _tag_models(self, kernel_name: str):
        out = []
        for j in range(len(self.det.frame_index)):
            g = _gaussian(self.det.cov[j] * self.cfg.tag_cov_scale, self.cfg.tag_min_sigma_rad, self.cfg.tag_min_sigma_m)
            out.append(_robust(g, kernel_name, self.cfg.kernel_k))
        return out

    def _tag_factors(self, kernel_name: str) -> list:
        return [gtsam.BetweenFactorPose3(X(int(i)), L(0), _pose(T), m)
                for i, T, m in zip(self.det.frame_index, self.det.T_cam_tag, self._tag_models(kernel_name))]

    # -- later stages ---------------------------------------------------------------
    def add_pose_priors(self, indices: Sequence[int], T_world_cam: Sequence[np.ndarray],
                        sigma6: Sequence[float] | np.ndarray | None = None,
                        covariances: np.ndarray | None = None) -> int:
        """Prior factors on poses (e.g. refined by 3DGS tracking, Σ_3DGS).

        indices [K] frame indices; T_world_cam [K] 4x4 poses; either sigma6 [6] (shared) or
        [K, 6] std in GTSAM tangent order [rot rad, trans m], or covariances [K, 6, 6] in that
        order (full, positive definite). Returns the number of priors now in the graph. Call
        :meth:`solve` (warm start) afterwards."""
        if (sigma6 is None) == (covariances is None):
            raise ValueError("add_pose_priors: give either sigma6 or covariances")
        if covariances is not None:
            C = np.asarray(covariances, np.float64)
            if C.shape != (len(indices), 6, 6):
                raise ValueError(f"add_pose_priors: covariances of shape {C.shape}, expected ({len(indices)}, 6, 6)")
            models = [gtsam.noiseModel.Gaussian.Covariance(c) for c in C]
        else:
            s = np.broadcast_to(np.asarray(sigma6, np.float64), (len(indices), 6))
            models = [gtsam.noiseModel.Diagonal.Sigmas(si) for si in s]
        for i, T, m in zip(indices, T_world_cam, models):
            if not 0 <= int(i) < self.N:
                raise StageError(f"graph: pose prior for frame index {i}, but the graph has {self.N} poses")
            self._priors.append(gtsam.PriorFactorPose3(X(int(i)), _pose(T), m))
        return len(self._priors)

    def clear_pose_priors(self) -> None:
        self._priors = []

    def _assemble(self, kernel_name: str) -> gtsam.NonlinearFactorGraph:
        g = gtsam.NonlinearFactorGraph(self.base)
        for f in self._tag_factors(kernel_name) if self.anchored else []:
            g.add(f)
        for f in self._depth_factors + self._priors:
            g.add(f)
        return g

    def _lm(self, graph, values) -> tuple[gtsam.Values, int]:
        p = gtsam.LevenbergMarquardtParams()
        p.setMaxIterations(self.cfg.max_iterations)
        p.setRelativeErrorTol(self.cfg.relative_error_tol)
        p.setAbsoluteErrorTol(1e-9)
        opt = gtsam.LevenbergMarquardtOptimizer(graph, values, p)
        res = opt.optimize()
        return res, int(opt.iterations())

    def _add_depth_factors(self, est: gtsam.Values) -> None:
        """z_world(cam_i) = z_surface − depth_i + (R_world_body t_body_cam)_z, z_surface from ``est``."""
        T_wc = np.stack([est.atPose3(X(i)).matrix() for i in range(self.N)])
        R_wb = T_wc[:, :3, :3] @ self.T_body_cam[:3, :3].T
        lever_z = (R_wb @ self.T_body_cam[:3, 3])[:, 2]
        ok = np.isfinite(self.depth_m)
        z_surf = float(np.median(T_wc[ok, 2, 3] + self.depth_m[ok] - lever_z[ok]))
        logger.info("graph: depth factors with the surface at z = %.3f m (tag frame)", z_surf)
        model = gtsam.noiseModel.Diagonal.Sigmas(np.array([1e3, 1e3, self.cfg.depth_sigma_m]))
        self._depth_factors = [
            gtsam.PoseTranslationPrior3D(X(i), np.array([T_wc[i, 0, 3], T_wc[i, 1, 3],
                                                         z_surf - self.depth_m[i] + lever_z[i]]), model)
            for i in np.flatnonzero(ok)]

    def solve(self, warm_start: bool = True, marginals: bool | None = None) -> GraphSolution:
        """Levenberg-Marquardt from the last estimate (``warm_start``) or the odometry guess."""
        t0 = time.perf_counter()
        cfg = self.cfg
        values = self.estimate if (warm_start and self.estimate is not None) else self.values
        stages = [cfg.robust_kernel]
        if cfg.graduated and cfg.robust_kernel not in ("huber", "none") and self.estimate is None:
            stages = ["huber", cfg.robust_kernel]
        it = 0
        err0 = None
        for name in stages:
            graph = self._assemble(name)
            if err0 is None:
                err0 = graph.error(values)
            values, n = self._lm(graph, values)
            it += n
        if cfg.depth_factors and self.depth_m is not None and not self._depth_factors:
            self._add_depth_factors(values)
            graph = self._assemble(stages[-1])
            values, n = self._lm(graph, values)
            it += n
        self.estimate, self.graph = values, graph
        T = np.stack([values.atPose3(X(i)).matrix() for i in range(self.N)])
        want = cfg.marginals if marginals is None else marginals
        cov = np.full((self.N, 6, 6), np.nan)
        if want:
            marg = gtsam.Marginals(graph, values)
            for i in range(self.N):
                cov[i] = marg.marginalCovariance(X(i))
        sigma = np.sqrt(np.trace(cov[:, 3:, 3:], axis1=1, axis2=2))
        m2 = self.tag_mahalanobis2(values)
        T_world_odom = T[0] @ invert_T(self.T_body_cam) @ invert_T(self.T_odom_body[0])
        out = m2 > cfg.outlier_chi2
        sol = GraphSolution(T, cov, sigma, T_world_odom, len(m2), out, m2, it, float(err0),
                            float(graph.error(values)), time.perf_counter() - t0, self.anchored,
                            self.yaw_drift_radps, self.segment_reports(m2))
        logger.info("graph: %d poses, %d tag factors (%d beyond χ² %.1f), %d LM iterations, error %.3g -> %.3g, "
                    "%.2f s", self.N, sol.tag_factors, sol.outliers.sum(), cfg.outlier_chi2, it, sol.error_initial,
                    sol.error_final, sol.solve_s)
        return sol

    def segment_reports(self, m2: np.ndarray) -> tuple[SegmentReport, ...]:
        """Per IMU segment: its drift fit and the tag factors beyond ``outlier_chi2`` (m2 [M])."""
        seg_det = self.segment[self.det.frame_index] if len(m2) else np.zeros(0, int)
        out = []
        for f in self.drifts:
            j = np.flatnonzero((seg_det == f.segment) & (m2 > self.cfg.outlier_chi2))
            out.append(SegmentReport(f, tuple(int(i) for i in self.det.frame_index[j]), tuple(float(v) for v in m2[j])))
        return tuple(out)

    def tag_mahalanobis2(self, values: gtsam.Values) -> np.ndarray:
        """[M] squared Mahalanobis distance of each tag factor under its Gaussian (no kernel)."""
        if not self.anchored:
            return np.zeros(0)
        out = []
        for f in self._tag_factors("none"):
            e = f.unwhitenedError(values)
            out.append(float(e @ np.linalg.solve(f.noiseModel().covariance(), e)))
        return np.asarray(out)
