"""attitude: raw IMU -> orientation series R_odom_body (pure functions).

Filters
- ``aqua``: ahrs' AQUA in IMU mode (Valenti, Dryanovski, Xiao 2015, "Keeping a good
  attitude: a quaternion-based orientation filter for IMUs and MARGs", Sensors 15) —
  gyro prediction (eq. 39-42) + accelerometer correction by a slerped delta quaternion
  (eq. 44-53), adaptive gain (eq. 60-61). ahrs' AQUA quaternion is the CONJUGATE of its
  sibling filters (it is q_body_world, "global frame relative to the local frame"):
  we conjugate it, and tests/test_navigation.py checks the result against truth.
- ``complementary``: an explicit complementary filter on SO(3) with integral gyro-bias
  feedback (Mahony, Hamel, Pflimlin 2008, IEEE TAC 53(5), eq. 32), exact quaternion
  integration q ← q ⊗ Exp(ω dt) (Solà 2017 eq. 214).

Frames and yaw. The odom frame has z up, aligned with gravity (the accelerometer reads
+g along body z when level); its yaw is the integrated gyro from yaw 0 at the first sample:
heading is unobservable without a magnetometer. Yaw drift (z-gyro bias) is left for the
pose graph, where the tag detections observe absolute heading.

Gyro bias. ``static``: the mean gyro over the first ``static_window_s`` if the vehicle is at
rest there (gyro std and |acc| − g small), else zero with a warning. ``online``
(complementary only): Mahony's integral term, which sees the roll/pitch axes only.
IMU gaps longer than ``max_gap_s`` are not integrated: the filter re-levels from the
accelerometer and keeps its yaw, and the samples after the gap are flagged ``gap``.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import Field, model_validator

from stages.geometry import matrix_to_quat_wxyz, quat_wxyz_to_matrix, so3_exp
from storage.config_base import Section
from storage.errors import StageError

logger = logging.getLogger(__name__)
G_MPS2 = 9.80665


class AttitudeSection(Section):
    """Orientation from the IMU (gravity-aligned, yaw from the integrated gyro)."""

    filter: Literal["aqua", "complementary"] = "aqua"   # aqua: ahrs AQUA (Valenti 2015) | complementary: Mahony 2008
    aqua_gain: float = Field(0.01, gt=0, le=1)          # AQUA accelerometer gain alpha (slerp ratio per sample)
    aqua_adaptive: bool = True                          # AQUA adaptive gain: less accelerometer trust when |a| != g
    kp: float = Field(1.0, ge=0)                        # [rad/s] complementary proportional gain (gravity error)
    ki: float = Field(0.02, ge=0)                       # [rad/s²] complementary integral gain (online gyro bias)
    gyro_bias: Literal["static", "online", "none"] = "static"  # how the gyro bias is estimated (online: complementary only)
    static_window_s: float = Field(2.0, gt=0)           # [s] initial window used for the static bias
    static_gyro_std_max: float = Field(0.003, gt=0)      # [rad/s] the window counts as static below this gyro std
    static_acc_dev_max: float = Field(0.1, gt=0)        # [m/s²] ... and while | |acc| - g | stays below this
    max_gap_s: float = Field(0.5, gt=0)                 # [s] longer IMU gaps are not integrated (re-level, keep yaw)

    @model_validator(mode="after")
    def _check(self):
        if self.gyro_bias == "online" and self.filter != "complementary":
            raise ValueError("gyro_bias=online needs filter=complementary (AQUA has no bias state); "
                             "use gyro_bias=static with aqua")
        return self


@dataclass(frozen=True)
class AttitudeResult:
    stamp_s: np.ndarray        # [T] s, common clock
    q_odom_body: np.ndarray    # [T, 4] wxyz, R_odom_body
    omega_body: np.ndarray     # [T, 3] rad/s, bias-corrected body angular velocity
    acc_body: np.ndarray       # [T, 3] m/s², specific force in the body frame
    gap: np.ndarray            # [T] bool, first sample after an IMU gap
    gyro_bias: np.ndarray      # [3] rad/s, the bias removed (static) or the final online estimate
    static_start: bool         # the static-bias window was at rest


def imu_to_body(gyro: np.ndarray, acc: np.ndarray, T_body_imu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotate IMU samples [T, 3] into the body frame (lever-arm terms of acc neglected: ω²r ≪ g)."""
    R = T_body_imu[:3, :3]
    return gyro @ R.T, acc @ R.T


def clean_imu(stamp_s: np.ndarray, gyro: np.ndarray, acc: np.ndarray):
    """Drop rows with NaN / inf and non-increasing stamps; returns the kept index mask [T]."""
    ok = np.isfinite(stamp_s) & np.isfinite(gyro).all(1) & np.isfinite(acc).all(1)
    keep = np.zeros(len(stamp_s), bool)
    last = -np.inf
    for i in np.flatnonzero(ok):
        if stamp_s[i] > last:
            keep[i] = True
            last = stamp_s[i]
    if (~keep).any():
        logger.warning("attitude: dropped %d of %d IMU rows (NaN or out-of-order stamps)", (~keep).sum(), len(keep))
    return keep


def static_gyro_bias(stamp_s, gyro, acc, cfg: AttitudeSection) -> tuple[np.ndarray, bool]:
    """Mean gyro [3] over the initial window if the vehicle is at rest there."""
    w = stamp_s <= stamp_s[0] + cfg.static_window_s
    if w.sum() < 10:
        return np.zeros(3), False
    g_std = gyro[w].std(0).max()
    a_dev = np.abs(np.linalg.norm(acc[w], axis=1) - G_MPS2).max()
    if g_std > cfg.static_gyro_std_max or a_dev > cfg.static_acc_dev_max:
        logger.warning("attitude: the first %.1f s are not static (gyro std %.4f rad/s, | |a|-g | up to %.3f m/s²); "
                       "gyro bias not removed", cfg.static_window_s, g_std, a_dev)
        return np.zeros(3), False
    b = gyro[w].mean(0)
    logger.info("attitude: static start, gyro bias %s rad/s", np.round(b, 5))
    return b, True


def level_quat(acc: np.ndarray, yaw: float = 0.0) -> np.ndarray:
    """R_odom_body [4] wxyz with roll/pitch from one specific-force sample [3] and the given yaw."""
    ax, ay, az = acc / np.linalg.norm(acc)
    roll = np.arctan2(ay, az)
    pitch = np.arctan2(-ax, np.hypot(ay, az))
    from stages.geometry import matrix_from_rpy

    return matrix_to_quat_wxyz(matrix_from_rpy(np.array([roll, pitch, yaw])))


def estimate_attitude(stamp_s: np.ndarray, gyro: np.ndarray, acc: np.ndarray, cfg: AttitudeSection,
                      T_body_imu: np.ndarray | None = None) -> AttitudeResult:
    """Orientation R_odom_body at every IMU sample.

    stamp_s [T] s (common clock, strictly increasing after :func:`clean_imu`);
    gyro [T, 3] rad/s; acc [T, 3] m/s² (specific force, IMU frame)."""
    if len(stamp_s) < 2:
        raise StageError(f"attitude: the IMU stream has {len(stamp_s)} usable rows; need at least 2")
    if T_body_imu is not None:
        gyro, acc = imu_to_body(gyro, acc, T_body_imu)
    bias = np.zeros(3)
    static = False
    if cfg.gyro_bias == "static":
        bias, static = static_gyro_bias(stamp_s, gyro, acc, cfg)
    w = gyro - bias
    dt = np.diff(stamp_s, prepend=stamp_s[0])
    gap = dt > cfg.max_gap_s
    if gap.any():
        logger.warning("attitude: %d IMU gap(s) over %.2f s (longest %.1f s): re-levelled from the accelerometer, "
                       "yaw held", gap.sum(), cfg.max_gap_s, dt.max())
    if cfg.filter == "aqua":
        q, b_end = _run_aqua(dt, w, acc, gap, cfg), bias
    else:
        q, b_series = _run_complementary(dt, w, acc, gap, cfg)
        w = w - b_series
        b_end = bias + b_series[-1]
    return AttitudeResult(np.asarray(stamp_s, np.float64), q, w, acc, gap, b_end, static)


def _yaw_of(q: np.ndarray) -> float:
    w, x, y, z = q
    return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def _run_aqua(dt, w, acc, gap, cfg: AttitudeSection) -> np.ndarray:
    from ahrs.filters import AQUA

    f = AQUA(alpha=cfg.aqua_gain, adaptive=cfg.aqua_adaptive)
    f.alpha = cfg.aqua_gain
    out = np.empty((len(dt), 4))
    q_ours = level_quat(acc[0])
    q_ahrs = q_ours * np.array([1, -1, -1, -1])           # AQUA works in the conjugate convention
    out[0] = q_ours
    for i in range(1, len(dt)):
        if gap[i]:
            q_ours = level_quat(acc[i], _yaw_of(out[i - 1]))
            q_ahrs = q_ours * np.array([1, -1, -1, -1])
        else:
            if cfg.aqua_adaptive:
                f.alpha = cfg.aqua_gain   # adaptive_gain() rescales alpha_bar = this each sample
            q_ahrs = f.updateIMU(q_ahrs, w[i], acc[i], dt=dt[i])
        q_ours = q_ahrs * np.array([1, -1, -1, -1])
        out[i] = q_ours if q_ours[0] >= 0 else -q_ours
    return out


def _run_complementary(dt, w, acc, gap, cfg: AttitudeSection) -> tuple[np.ndarray, np.ndarray]:
    """Mahony et al. 2008 explicit complementary filter: ω_c = ω − b̂ + kp e, ḃ = −ki e,
    e = a_meas × v̂, v̂ = R̂ᵀ e_z (gravity-up direction predicted in the body).

    Returns q_odom_body [T, 4] and the online bias estimate at every sample [T, 3]."""
    Rs = np.empty((len(dt), 3, 3))
    bs = np.zeros((len(dt), 3))
    R = quat_wxyz_to_matrix(level_quat(acc[0]))
    b = np.zeros(3)
    Rs[0] = R
    online = cfg.gyro_bias == "online"
    for i in range(1, len(dt)):
        if gap[i]:
            R = quat_wxyz_to_matrix(level_quat(acc[i], float(np.arctan2(R[1, 0], R[0, 0]))))
            Rs[i], bs[i] = R, b
            continue
        a = acc[i]
        na = np.linalg.norm(a)
        e = np.zeros(3)
        if na > 0 and abs(na - G_MPS2) < 0.2 * G_MPS2:
            e = np.cross(a / na, R[2])   # R[2] = R̂ᵀ e_z
        if online:
            b = b - cfg.ki * e * dt[i]
        wc = w[i] - b + cfg.kp * e
        R = R @ so3_exp(wc * dt[i])
        Rs[i], bs[i] = R, b
    return matrix_to_quat_wxyz(Rs), bs


