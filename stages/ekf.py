"""ekf: attitude + DVL + depth -> odometry T_odom_body with covariance (pure functions).

An error-state EKF (Solà 2017 §5-6, "Quaternion kinematics for the error-state Kalman
filter") in the spirit of robot_localization's ekf_localization_node (Moore & Stouch 2014):
the filter propagates with the bias-corrected gyro and a constant-velocity model and fuses

- roll / pitch of the attitude filter, as the gravity-up direction in the body,
- DVL velocity of the DVL point in the DVL frame:  z = R_bdᵀ (v_b + ω × r_bd)  (lever arm),
  skipping invalid / NaN samples and gating the rest with a χ² test,
- pressure depth:  z = −p_z  (odom z is up, origin at the surface above the start).

Nominal state: R_odom_body, p_odom [m], v_body [m/s], gyro bias b [rad/s].
Error state (15): [δθ (world, 3), δp (3), δv (3), δb (3)] + a stochastic clone (6) of
the pose error at the previous camera stamp (Roumeliotis & Burdick 2002), so the
covariance of the relative pose between consecutive frames — what a pose-graph
odometry factor needs — is exact to first order rather than a difference of marginals.
True R = Exp(δθ) R̂. The filter itself is filterpy's ExtendedKalmanFilter on the error
state (its x is reset to 0 after every injection); by default the gyro-bias states are
Schmidt "consider" states (Schmidt 1966; Brink 2017 "Partial-update Schmidt-Kalman
filter"): they widen the covariance but are not updated (Joseph-form update).

Output covariances are in GTSAM Pose3 tangent order [rot, trans] with right perturbation
T = T̂ Exp(ξ): ξ = blockdiag(R̂ᵀ, R̂ᵀ) [δθ; δp].
Yaw: the z-gyro bias is unobservable here (no magnetometer); its prior
``gyro_bias_sigma_radps`` makes the yaw covariance grow, and the pose graph fixes heading.

IMU gaps. While the IMU is silent the filter keeps fusing DVL and depth; the attitude is held
(the mean of an unknown turn is no turn), so the position follows the held heading. Roll and
pitch get ``gap_rotation_psd`` (the attitude filter re-levels them from the accelerometer after
the gap); the heading gets the variance of an unknown yaw rate of std ``gap_yaw_rate_sigma_radps``
held over the gap, (σ_ω L)² for a gap of L seconds, spread uniformly over the gap (psd σ_ω² L),
so the relative-pose covariances of the frames across the gap carry the turn that nobody saw.
After the gap the odometry heading carries that unknown step: every frame gets the index of its
continuous IMU segment (``imu_segment``; −1 inside a gap) and the pose graph anchors each segment's
heading on its own tag sightings.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from pydantic import Field

from stages.geometry import make_T, matrix_to_quat_wxyz, quat_wxyz_to_matrix, relative_covariance, skew, so3_exp
from storage.config_base import Section
from storage.errors import StageError

logger = logging.getLogger(__name__)

NX = 15          # error state without the clone
NA = NX + 6      # with the clone of the previous frame's pose error
E_Z = np.array([0.0, 0.0, 1.0])
UNOBSERVABLE = [2, 3, 4]   # δθ_z (world yaw), δp_x, δp_y


class EkfSection(Section):
    """Error-state EKF fusing attitude, DVL velocity and depth (robot_localization style)."""

    gyro_noise_density: float = Field(2e-4, gt=0)        # [rad/s/√Hz] gyro white noise (angle random walk)
    gyro_bias_sigma_radps: float = Field(0.003, ge=0)    # [rad/s] prior std of the residual gyro bias (after attitude)
    gyro_bias_walk: float = Field(2e-5, ge=0)            # [rad/s²/√Hz] gyro bias random walk
    velocity_random_walk: float = Field(0.03, gt=0)      # [m/s/√s] unmodelled acceleration of the vehicle
    gap_rotation_psd: float = Field(1e-3, ge=0)          # [rad²/s] extra roll / pitch noise while the IMU is silent
    gap_yaw_rate_sigma_radps: float = Field(0.1, ge=0)   # [rad/s] std of the unseen yaw rate during an IMU gap
                                                         # (heading variance (σ L)² over a gap of L s)
    attitude_sigma_rad: float = Field(0.01, gt=0)        # [rad] std of the attitude filter's gravity direction
    attitude_rate_hz: float = Field(10.0, gt=0)          # [Hz] how often roll/pitch are fused
    dvl_sigma_mps: float = Field(0.01, gt=0)             # [m/s] DVL velocity noise per axis
    dvl_max_speed_mps: float = Field(3.0, gt=0)          # [m/s] faster "valid" samples are garbage and skipped
    dvl_gate_chi2: float = Field(16.27, gt=0)            # χ²(3) gate on the DVL innovation (16.27 = 99.9 %)
    depth_sigma_m: float = Field(0.02, gt=0)             # [m] depth noise
    depth_gate_chi2: float = Field(10.83, gt=0)          # χ²(1) gate on the depth innovation (99.9 %)
    initial_velocity_sigma_mps: float = Field(0.2, gt=0)  # [m/s] prior std of the initial body velocity
    initial_attitude_sigma_rad: float = Field(0.02, gt=0)  # [rad] prior std of the initial roll / pitch
    estimate_gyro_bias: bool = False                     # true: estimate the bias states | false: Schmidt "consider"
                                                         # states (their uncertainty grows the covariance, never
                                                         # updated: the attitude filter's gravity direction shares the
                                                         # gyro's errors and would make a spurious z-bias)
    observability_constrained: bool = True               # true: yaw and horizontal position are consider states
                                                         # (never updated: unobservable without a heading / position
                                                         # fix; cf. Huang et al. 2010 OC-EKF) | false: plain update


@dataclass(frozen=True)
class EkfInputs:
    imu_stamp_s: np.ndarray      # [T] s
    q_odom_body: np.ndarray      # [T, 4] wxyz (attitude output)
    omega_body: np.ndarray       # [T, 3] rad/s (bias-corrected by attitude)
    imu_gap: np.ndarray          # [T] bool
    dvl_stamp_s: np.ndarray      # [D] s
    dvl_vel: np.ndarray          # [D, 3] m/s in the DVL frame
    dvl_valid: np.ndarray        # [D] bool
    depth_stamp_s: np.ndarray    # [P] s
    depth_m: np.ndarray          # [P] m (positive down)
    frame_stamp_s: np.ndarray    # [N] s, camera stamps
    T_body_dvl: np.ndarray       # [4, 4]


@dataclass(frozen=True)
class EkfResult:
    frame_stamp_s: np.ndarray    # [N]
    T_odom_body: np.ndarray      # [N, 4, 4]
    cov: np.ndarray              # [N, 6, 6] marginal covariance, GTSAM order, right perturbation
    rel_cov: np.ndarray          # [N, 6, 6] covariance of T_{i-1}^-1 T_i (row 0: NaN)
    v_body: np.ndarray           # [N, 3] m/s
    gyro_bias: np.ndarray        # [N, 3] rad/s, the filter's residual bias estimate
    track_stamp_s: np.ndarray    # [T] full-rate track at IMU stamps
    track_T_odom_body: np.ndarray  # [T, 4, 4]
    track_v_body: np.ndarray     # [T, 3]
    dvl_used: int
    dvl_invalid: int
    dvl_rejected: int
    depth_used: int
    depth_rejected: int
    nees_input: dict | None = None
    imu_segment: np.ndarray | None = None  # [N] int, continuous IMU segment of each frame (−1: inside a gap)


def imu_segments(imu_stamp_s: np.ndarray, imu_gap: np.ndarray, frame_stamp_s: np.ndarray) -> np.ndarray:
    """[N] int: index of the continuous IMU segment each frame stamp lies in, −1 strictly inside
    a gap. Segment k starts at the first sample after the k-th gap (``imu_gap`` [T] marks those
    samples); frames before the first IMU sample belong to segment 0."""
    ts = np.asarray(imu_stamp_s, np.float64)
    g = np.flatnonzero(np.asarray(imu_gap, bool))
    g = g[g > 0]
    t = np.asarray(frame_stamp_s, np.float64)
    seg = np.searchsorted(ts[g], t, side="right").astype(int)
    for j in g:
        seg[(t > ts[j - 1]) & (t < ts[j])] = -1
    return seg


class _ErrorStateEKF(ExtendedKalmanFilter):
    """filterpy EKF whose mean is the error state: prediction of the mean is a no-op
    (the nominal state is propagated outside), P = F P Fᵀ + Q is filterpy's."""

    def predict_x(self, u=0):
        pass


# -- process and measurement models (tests/test_ekf_jacobians.py checks F and H numerically) --
def nominal_step(R: np.ndarray, p: np.ndarray, v: np.ndarray, w_body: np.ndarray, dt: float):
    """Nominal propagation over dt [s] with the bias-corrected rate w_body [3] rad/s and constant
    v_body [3] m/s: R' = R Exp(w dt), p' = p + ½ (R + R') v dt (trapezoid). Returns (R', p')."""
    R_new = R @ so3_exp(w_body * dt)
    return R_new, p + 0.5 * (R + R_new) @ v * dt


def error_transition(R: np.ndarray, v: np.ndarray, dt: float) -> np.ndarray:
    """F [NA, NA] of the error state over dt, first order (Solà 2017 §5.4.3 with the world-frame
    attitude error R = Exp(δθ) R̂ and a constant-velocity model):
    δθ' = δθ − R δb dt,  δp' = δp − [R v]× δθ dt + R δv dt;  δv, δb and the clone are kept."""
    F = np.eye(NA)
    F[0:3, 9:12] = -R * dt
    F[3:6, 0:3] = -skew(R @ v) * dt
    F[3:6, 6:9] = R * dt
    return F


def attitude_model(R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gravity-up in the body, h = Rᵀ e_z [3], and H [3, NA]: Exp(δθ)ᵀ ≈ I − [δθ]× gives
    ∂h/∂δθ = Rᵀ [e_z]×."""
    H = np.zeros((3, NA))
    H[:, 0:3] = R.T @ skew(E_Z)
    return R[2].copy(), H


def dvl_model(v: np.ndarray, w_body: np.ndarray, R_bd: np.ndarray, r_bd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Velocity of the DVL point in the DVL frame, h = R_bdᵀ (v + ω × r_bd) [3] with ω = ω_m − b,
    and H [3, NA]: ∂h/∂δv = R_bdᵀ, ∂h/∂δb = R_bdᵀ [r_bd]× (since −δb × r = r × δb)."""
    H = np.zeros((3, NA))
    H[:, 6:9] = R_bd.T
    H[:, 9:12] = R_bd.T @ skew(r_bd)
    return R_bd.T @ (v + np.cross(w_body, r_bd)), H


def depth_model(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Depth below the surface, h = −p_z [1] (odom z up), and H [1, NA]."""
    H = np.zeros((1, NA))
    H[0, 5] = -1.0
    return np.array([-p[2]]), H


def run_ekf(inp: EkfInputs, cfg: EkfSection, T_odom_body0: np.ndarray | None = None) -> EkfResult:
    """Run the filter over the IMU time base; poses at every camera stamp and IMU sample.

    ``T_odom_body0`` (tests) starts the filter at a given pose instead of
    (yaw 0, x = y = 0, z = −depth)."""
    ts = np.asarray(inp.imu_stamp_s, np.float64)
    if len(ts) < 2:
        raise StageError(f"ekf: the attitude series has {len(ts)} samples; need at least 2")
    R_att = quat_wxyz_to_matrix(inp.q_odom_body)
    Rbd, r_bd = inp.T_body_dvl[:3, :3], inp.T_body_dvl[:3, 3]
    dvl_ok = (np.asarray(inp.dvl_valid, bool) & np.isfinite(inp.dvl_vel).all(1) & np.isfinite(inp.dvl_stamp_s)
              & (np.linalg.norm(np.nan_to_num(inp.dvl_vel, nan=1e9), axis=1) <= cfg.dvl_max_speed_mps))
    dvl_invalid = int((~dvl_ok).sum())
    dep_ok = np.isfinite(inp.depth_m) & np.isfinite(inp.depth_stamp_s)
    # events: 0 imu, 1 attitude update, 2 dvl, 3 depth, 4 camera; stable sort keeps that order at ties
    att_every = max(1, int(round(1.0 / (cfg.attitude_rate_hz * np.median(np.diff(ts))))))
    att_idx = np.arange(0, len(ts), att_every)
    ev_t = np.concatenate([ts, ts[att_idx], inp.dvl_stamp_s[dvl_ok], inp.depth_stamp_s[dep_ok], inp.frame_stamp_s])
    ev_k = np.concatenate([np.zeros(len(ts), int), np.ones(len(att_idx), int), np.full(dvl_ok.sum(), 2),
                           np.full(dep_ok.sum(), 3), np.full(len(inp.frame_stamp_s), 4)])
    ev_i = np.concatenate([np.arange(len(ts)), att_idx, np.flatnonzero(dvl_ok), np.flatnonzero(dep_ok),
                           np.arange(len(inp.frame_stamp_s))])
    order = np.lexsort((ev_k, ev_t))
    ev_t, ev_k, ev_i = ev_t[order], ev_k[order], ev_i[order]
    early = inp.frame_stamp_s < ts[0]
    if early.any():
        logger.warning("ekf: %d frame(s) before the first IMU sample get the initial pose", early.sum())
    # -- initial state
    if T_odom_body0 is not None:
        R, p = T_odom_body0[:3, :3].copy(), T_odom_body0[:3, 3].copy()
    else:
        R = R_att[0].copy()
        d0 = inp.depth_m[dep_ok][np.argmin(np.abs(inp.depth_stamp_s[dep_ok] - ts[0]))] if dep_ok.any() else 0.0
        p = np.array([0.0, 0.0, -float(d0)])
    v = np.zeros(3)
    b = np.zeros(3)
    kf = _ErrorStateEKF(dim_x=NA, dim_z=3)
    P = np.zeros((NA, NA))
    P[0:2, 0:2] = np.eye(2) * cfg.initial_attitude_sigma_rad**2
    P[2, 2] = 1e-10                      # yaw 0 defines the odom frame
    P[3:6, 3:6] = np.eye(3) * 1e-10      # so does the start position (z from the depth)
    P[5, 5] = cfg.depth_sigma_m**2
    P[6:9, 6:9] = np.eye(3) * cfg.initial_velocity_sigma_mps**2
    P[9:12, 9:12] = np.eye(3) * max(cfg.gyro_bias_sigma_radps, 1e-9)**2
    P[12:15, 12:15] = np.eye(3) * 1e-12  # spare block (acc bias slot, unused)
    P[NX:, NX:] = P[0:6, 0:6]
    P[NX:, :NX] = P[0:6, :NX]
    P[:NX, NX:] = P[:NX, 0:6]
    kf.P = P
    kf.x = np.zeros(NA)
    N = len(inp.frame_stamp_s)
    out_T = np.tile(np.eye(4), (N, 1, 1))
    out_cov = np.zeros((N, 6, 6))
    out_rel = np.full((N, 6, 6), np.nan)
    out_v = np.zeros((N, 3))
    out_b = np.zeros((N, 3))
    tr_T = np.tile(np.eye(4), (len(ts), 1, 1))
    tr_v = np.zeros((len(ts), 3))
    t_cur = ts[0]
    t_cov = ts[0]
    omega = inp.omega_body[0].copy()
    in_gap = False
    gap_active = False
    gap_yaw_psd = 0.0
    prev_T = None
    used = {2: 0, 3: 0}
    rejected = {2: 0, 3: 0}
    I3 = np.eye(3)
    Rm_att = np.eye(3) * cfg.attitude_sigma_rad**2
    Rm_dvl = np.eye(3) * cfg.dvl_sigma_mps**2
    Rm_dep = np.array([[cfg.depth_sigma_m**2]])
    started = False

    def propagate_nominal(t):
        nonlocal R, p, t_cur
        dt = t - t_cur
        if dt <= 0:
            return
        R, p = nominal_step(R, p, v, omega - b, dt)
        t_cur = t

    def propagate_cov():
        nonlocal t_cov
        dt = t_cur - t_cov
        if dt <= 0:
            return
        F = error_transition(R, v, dt)
        Q = np.zeros((NA, NA))
        Q[0:3, 0:3] = I3 * (cfg.gyro_noise_density**2 * dt + cfg.gap_rotation_psd * dt * gap_active)
        Q[2, 2] += gap_yaw_psd * dt * gap_active     # world yaw: unseen turn, (σ_ω L)² over the gap
        Q[6:9, 6:9] = I3 * cfg.velocity_random_walk**2 * dt
        Q[9:12, 9:12] = I3 * cfg.gyro_bias_walk**2 * dt
        kf.F, kf.Q = F, Q
        kf.predict()
        t_cov = t_cur

    def inject():
        nonlocal R, p, v, b
        dx = kf.x
        R = so3_exp(dx[0:3]) @ R
        p = p + dx[3:6]
        v = v + dx[6:9]
        b = b + dx[9:12]
        kf.x = np.zeros(NA)

    def gated_update(z, h, H, Rm, gate):
        P = kf.P
        PHt = P @ H.T
        S = H @ PHt + Rm
        y = z - h
        Si = np.linalg.inv(S)
        if float(y @ Si @ y) > gate:
            return False
        K = PHt @ Si
        if not cfg.estimate_gyro_bias:
            K[9:15] = 0.0                      # Schmidt-Kalman: consider states keep their mean
        if cfg.observability_constrained:
            # yaw and horizontal position are unobservable here (no magnetometer, no position fix):
            # no measurement may move them. Their cross-covariances with tilt / depth / velocity are
            # linearisation artefacts once the yaw sigma reaches radians (the z-bias prior over a long
            # survey) and would make every attitude / depth update kick the position (a zig-zag
            # track twice as long as the true one). Consider states (Schmidt) for those three.
            K[UNOBSERVABLE] = 0.0
            K[NX:] = 0.0                       # the clone is a copy of the previous pose error
        if cfg.estimate_gyro_bias and not cfg.observability_constrained:
            kf.update(z, lambda _x: H, lambda _x: h, R=Rm)   # filterpy's optimal-gain update
        else:
            IKH = np.eye(NA) - K @ H           # Joseph form: valid for the suboptimal gain
            kf.P = IKH @ P @ IKH.T + K @ Rm @ K.T
            kf.x = K @ y
        inject()
        return True

    for t, k, i in zip(ev_t, ev_k, ev_i):
        if k == 4 and t < ts[0]:
            out_T[i] = make_T(R, p)
            continue
        if t > t_cur:
            propagate_nominal(t)
        if k == 0:
            started = True
            if started and gap_active:
                propagate_cov()          # close the gap interval with its extra rotation noise
            # a gap follows this sample: no gyro over it, hold the attitude, widen its covariance
            gap_active = bool(i + 1 < len(ts) and inp.imu_gap[i + 1])
            in_gap |= gap_active
            if gap_active:
                gap_yaw_psd = cfg.gap_yaw_rate_sigma_radps**2 * (ts[i + 1] - ts[i])
            omega = np.zeros(3) + b if gap_active else inp.omega_body[i]
            tr_T[i] = make_T(R, p)
            tr_v[i] = v
            continue
        if not started:
            continue
        propagate_cov()
        if k == 1:
            z = R_att[i][2]                     # R_attᵀ e_z: gravity-up in the body
            h, H = attitude_model(R)
            gated_update(z, h, H, Rm_att, np.inf)
        elif k == 2:
            h, H = dvl_model(v, omega - b, Rbd, r_bd)
            ok = gated_update(inp.dvl_vel[i], h, H, Rm_dvl, cfg.dvl_gate_chi2)
            used[2] += ok
            rejected[2] += not ok
        elif k == 3:
            h, H = depth_model(p)
            ok = gated_update(np.array([inp.depth_m[i]]), h, H, Rm_dep, cfg.depth_gate_chi2)
            used[3] += ok
            rejected[3] += not ok
        elif k == 4:
            T = make_T(R, p)
            M = np.zeros((6, 6))
            M[0:3, 0:3] = R.T
            M[3:6, 3:6] = R.T
            P = kf.P
            out_T[i] = T
            out_cov[i] = M @ P[0:6, 0:6] @ M.T
            out_v[i] = v
            out_b[i] = b
            if prev_T is not None:
                Mp = np.zeros((6, 6))
                Mp[0:3, 0:3] = prev_T[:3, :3].T
                Mp[3:6, 3:6] = prev_T[:3, :3].T
                joint = np.block([[P[NX:, NX:], P[NX:, 0:6]], [P[0:6, NX:], P[0:6, 0:6]]])
                Mj = np.zeros((12, 12))
                Mj[:6, :6] = Mp
                Mj[6:, 6:] = M
                out_rel[i] = relative_covariance(prev_T, T, Mj @ joint @ Mj.T)
            prev_T = T
            # re-clone: the clone becomes the current pose error
            P = P.copy()
            P[NX:, :] = P[0:6, :]
            P[:, NX:] = P[:, 0:6]
            kf.P = P
    seg = imu_segments(ts, inp.imu_gap, inp.frame_stamp_s)
    if in_gap:
        logger.warning("ekf: IMU gap(s) bridged with DVL and depth, attitude held, heading sigma grown by "
                       "%.3f rad/s x gap length: %d IMU segment(s), %d frame(s) inside a gap",
                       cfg.gap_yaw_rate_sigma_radps, seg.max() + 1, (seg < 0).sum())
    logger.info("ekf: DVL %d used, %d invalid, %d gated out; depth %d used, %d gated out",
                used[2], dvl_invalid, rejected[2], used[3], rejected[3])
    return EkfResult(np.asarray(inp.frame_stamp_s, np.float64), out_T, out_cov, out_rel, out_v, out_b,
                     ts, tr_T, tr_v, used[2], dvl_invalid, rejected[2], used[3], rejected[3], imu_segment=seg)


def pose_rows(T: np.ndarray) -> dict[str, np.ndarray]:
    """x, y, z, qw, qx, qy, qz columns of poses [N, 4, 4]."""
    q = matrix_to_quat_wxyz(T[:, :3, :3])
    return {"x": T[:, 0, 3], "y": T[:, 1, 3], "z": T[:, 2, 3],
            "qw": q[:, 0], "qx": q[:, 1], "qy": q[:, 2], "qz": q[:, 3]}
