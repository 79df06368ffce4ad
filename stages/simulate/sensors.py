"""IMU, DVL and pressure measurements from the true motion.

Clock: every stream's file stamp = true time - clock_offset_s (+ stamp jitter), so the
product recovers true time by ADDING survey.yaml's clock_offsets_s to the stamps.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import DvlConfig, ImuConfig, PressureConfig
from .geometry import euler_zyx_to_matrix, quat_wxyz_to_matrix
from .render import cast
from .scene import Scene
from .trajectory import BodyState, Trajectory


@dataclass(frozen=True)
class ImuData:
    stamp_s: np.ndarray  # [N] file stamps (IMU clock)
    t_true: np.ndarray  # [N] s since survey start
    gyro: np.ndarray  # [N, 3] rad/s measured (IMU frame)
    acc: np.ndarray  # [N, 3] m/s² measured specific force (IMU frame)
    gyro_true: np.ndarray  # [N, 3] noise- and bias-free
    acc_true: np.ndarray  # [N, 3]
    gyro_bias: np.ndarray  # [N, 3] rad/s
    acc_bias: np.ndarray  # [N, 3] m/s²
    state: BodyState  # true body state at t_true


@dataclass(frozen=True)
class DvlData:
    stamp_s: np.ndarray  # [M] file stamps (DVL clock)
    t_true: np.ndarray  # [M]
    vel: np.ndarray  # [M, 3] m/s measured, DVL frame (0 where invalid)
    vel_true: np.ndarray  # [M, 3]
    valid: np.ndarray  # [M] bool
    in_lock: np.ndarray  # [M] bool: bottom lock (beam model; all True with bottom_lock_model off)
    outlier: np.ndarray  # [M] bool: valid pings carrying an outlier error
    altitude_m: np.ndarray  # [M] measured range to the seafloor along the DVL's -z axis
    altitude_true_m: np.ndarray  # [M]
    dropout_s: tuple[float, float] | None  # [s since start] interval with no pings
    water_track: np.ndarray | None = None  # [M] bool: valid pings reporting velocity through the water
    #                                        (dvl.water_track_fallback; None when off)


@dataclass(frozen=True)
class PressureData:
    stamp_s: np.ndarray  # [K]
    t_true: np.ndarray  # [K]
    depth_m: np.ndarray  # [K] measured depth of the body origin (positive down)
    depth_true_m: np.ndarray  # [K]


def _stamps(t_true: np.ndarray, epoch: float, offset: float, jitter: float, rng: np.random.Generator) -> np.ndarray:
    return epoch + t_true - offset + (rng.normal(0, jitter, len(t_true)) if jitter > 0 else 0.0)


def _sensor_point(st: BodyState, r_b: np.ndarray):
    """World velocity [T, 3] and acceleration [T, 3] of a point fixed at r_b in the body.

    Rigid-body kinematics: v_s = v + R (w x r), a_s = a + R (alpha x r + w x (w x r)).
    """
    wxr = np.cross(st.omega_b, r_b)
    v = st.v + np.einsum("tij,tj->ti", st.R_wb, wxr)
    acc_b = np.cross(st.alpha_b, r_b) + np.cross(st.omega_b, wxr)
    return v, st.a + np.einsum("tij,tj->ti", st.R_wb, acc_b)


def rpy_deg_matrix(rpy_deg) -> np.ndarray:
    """[3, 3] R = Rz(yaw) Ry(pitch) Rx(roll) of (roll, pitch, yaw) [deg] (a mount error)."""
    r, p, y = np.deg2rad(np.asarray(rpy_deg, np.float64))
    return euler_zyx_to_matrix(np.array([y]), np.array([p]), np.array([r]))[0]


def gauss_markov(n: int, dt: float, std: float, tau_s: float, rng: np.random.Generator) -> np.ndarray:
    """[n, 3] first-order Gauss-Markov process, stationary from the start (Maybeck 1979, §4.9):
    b_k = phi b_{k-1} + std sqrt(1 - phi^2) w_k, phi = exp(-dt / tau)."""
    phi = np.exp(-dt / tau_s)
    w = rng.standard_normal((n, 3))
    w[0] *= 1.0 / np.sqrt(1 - phi * phi)  # b_0 ~ N(0, std^2)
    from scipy.signal import lfilter

    return std * np.sqrt(1 - phi * phi) * lfilter([1.0], [1.0, -phi], w, axis=0)


def simulate_imu(traj: Trajectory, cfg: ImuConfig, epoch: float, rng: np.random.Generator,
                 err_rng: np.random.Generator | None = None) -> ImuData:
    """Gyro and specific force with white noise and random-walk bias, plus the systematic
    errors of ``cfg`` (gyro scale factor, Gauss-Markov bias instability; drawn from ``err_rng``
    so switching one off leaves every other draw unchanged).

    Noise model: Kalibr wiki "IMU Noise Model" (discrete white noise std = density / sqrt(dt);
    bias random walk b_k = b_{k-1} + sigma_b sqrt(dt) N(0, 1)); Allan-variance figures.
    """
    dt = 1.0 / cfg.rate_hz
    t = np.arange(0.0, traj.duration_s, dt)
    st = traj.sample(t)
    R_bi = quat_wxyz_to_matrix(cfg.extrinsic.rotation_wxyz)
    r_bi = np.asarray(cfg.extrinsic.translation)
    _, a_imu_w = _sensor_point(st, r_bi)
    f_w = a_imu_w + np.array([0.0, 0.0, cfg.gravity_mps2])  # specific force f = a - g, g = (0, 0, -9.81)
    f_b = np.einsum("tji,tj->ti", st.R_wb, f_w)  # R_body_world f
    acc_true = f_b @ R_bi  # R_imu_body f_b  (row-vector form of R_bi^T f)
    gyro_true = st.omega_b @ R_bi
    n = len(t)

    def bias(std0, rw):
        b0 = rng.normal(0, std0, 3)
        steps = rng.normal(0, rw * np.sqrt(dt), (n, 3))
        steps[0] = 0
        return b0 + np.cumsum(steps, axis=0)

    bg = bias(cfg.gyro_bias_std, cfg.gyro_random_walk)
    ba = bias(cfg.acc_bias_std, cfg.acc_random_walk)
    if cfg.gyro_bias_instability_radps > 0:
        bg = bg + gauss_markov(n, dt, cfg.gyro_bias_instability_radps, cfg.gyro_bias_corr_s,
                               err_rng if err_rng is not None else np.random.default_rng(0))
    scale = 1.0 + np.asarray(cfg.gyro_scale_error, np.float64)
    gyro = scale * gyro_true + bg + rng.normal(0, cfg.gyro_noise_density / np.sqrt(dt), (n, 3))
    acc = acc_true + ba + rng.normal(0, cfg.acc_noise_density / np.sqrt(dt), (n, 3))
    stamps = _stamps(t, epoch, cfg.clock_offset_s, cfg.stamp_jitter_s, rng)
    return ImuData(stamps, t, gyro, acc, gyro_true, acc_true, bg, ba, st)


def janus_beams(beam_angle_deg: float) -> np.ndarray:
    """[4, 3] unit beam directions in the DVL frame: tilted ``beam_angle_deg`` from -z at
    azimuths 45, 135, 225, 315 deg (the "X" Janus layout of e.g. Teledyne Pathfinder)."""
    a = np.deg2rad(beam_angle_deg)
    az = np.deg2rad([45.0, 135.0, 225.0, 315.0])
    return np.column_stack([np.sin(a) * np.cos(az), np.sin(a) * np.sin(az), -np.full(4, np.cos(a))])


def _cast_rows(scene: Scene, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Ranges [M] of M rays (origin [M, 3], unit dirs [M, 3], world), NaN = no hit."""
    m, w = len(origin), 1024
    rows = max(1, -(-m // w))
    o = np.zeros((rows * w, 3)); o[:m] = origin; o[m:] = origin[-1] if m else 0
    d = np.tile([0.0, 0.0, -1.0], (rows * w, 1)); d[:m] = dirs
    return cast(scene, o.reshape(rows, w, 3), d.reshape(rows, w, 3)).ravel()[:m].astype(np.float64)


def bottom_lock(scene: Scene, origin: np.ndarray, R_w_dvl: np.ndarray, t: np.ndarray, cfg: DvlConfig) -> np.ndarray:
    """[M] bool: the DVL is in bottom lock at each ping (origin [M, 3], R_world_dvl [M, 3, 3]).

    A beam has a bottom echo when it hits within [beam_min_range_m, 5 * altitude range] at an
    incidence angle (beam vs the heightfield normal (-h_x, -h_y, 1)) below beam_max_incidence_deg;
    lock needs 3 of 4 beams (the 3-beam solution) and, after a loss, ``reacquire_s`` of good pings.
    """
    from .scene import sample_height

    beams = janus_beams(cfg.beam_angle_deg)
    good = np.zeros((len(t), 4), bool)
    for b in range(4):
        d_w = np.einsum("tij,j->ti", R_w_dvl, beams[b])
        rng_m = _cast_rows(scene, origin, d_w)
        hit = origin + np.nan_to_num(rng_m)[:, None] * d_w
        e = scene.texel_m * 2  # central differences of the heightfield at the hit
        hx = (sample_height(scene, hit[:, 0] + e, hit[:, 1]) - sample_height(scene, hit[:, 0] - e, hit[:, 1])) / (2 * e)
        hy = (sample_height(scene, hit[:, 0], hit[:, 1] + e) - sample_height(scene, hit[:, 0], hit[:, 1] - e)) / (2 * e)
        nrm = np.column_stack([-hx, -hy, np.ones_like(hx)])
        cos_inc = -(nrm * d_w).sum(1) / np.linalg.norm(nrm, axis=1)
        good[:, b] = (np.isfinite(rng_m) & (rng_m >= cfg.beam_min_range_m)
                      & (cos_inc >= np.cos(np.deg2rad(cfg.beam_max_incidence_deg))))
    ok = good.sum(1) >= 3
    lock = ok.copy()
    last_bad = -np.inf
    for k in range(len(t)):  # hysteresis: report again only after reacquire_s of good pings
        if not ok[k]:
            last_bad = t[k]
        elif t[k] - last_bad < cfg.reacquire_s:
            lock[k] = False
    return lock


def simulate_dvl(traj: Trajectory, scene: Scene, cfg: DvlConfig, epoch: float, rng: np.random.Generator,
                 err_rng: np.random.Generator | None = None) -> DvlData:
    """Bottom-track velocity of the DVL point in the DVL frame, invalid pings, one dropout,
    altitude = range along the DVL's -z axis with near-zero glitches; plus the systematic
    errors of ``cfg``: the real mount is the nominal one rotated by ``misalignment_rpy_deg``,
    velocities scale by (1 + scale_error)(1 + sound_speed_error), bottom lock from the beam
    geometry, outlier pings (drawn from ``err_rng``), and with ``water_track_fallback`` the
    water-mass velocity (through ``traj.current``) on pings without bottom lock. ``vel_true`` is
    the error-free velocity over ground in the NOMINAL DVL frame (what survey.yaml's mount and an
    ideal bottom-tracking DVL would report)."""
    dt = 1.0 / cfg.rate_hz
    t = np.arange(rng.uniform(0, dt), traj.duration_s, dt)
    drop = None
    if cfg.dropout_at_fraction is not None and cfg.dropout_s > 0:
        d0 = cfg.dropout_at_fraction * traj.duration_s
        drop = (d0, min(d0 + cfg.dropout_s, traj.duration_s))
        t = t[(t < drop[0]) | (t >= drop[1])]
    st = traj.sample(t)
    R_bd = quat_wxyz_to_matrix(cfg.extrinsic.rotation_wxyz)
    r_bd = np.asarray(cfg.extrinsic.translation)
    v_w, _ = _sensor_point(st, r_bd)
    v_b = np.einsum("tji,tj->ti", st.R_wb, v_w)
    vel_true = v_b @ R_bd
    R_bd_real = R_bd @ rpy_deg_matrix(cfg.misalignment_rpy_deg)
    k_scale = (1.0 + cfg.scale_error) * (1.0 + cfg.sound_speed_error)
    vel_meas = k_scale * (v_b @ R_bd_real)  # what the real (misaligned, mis-scaled) DVL measures
    std = cfg.vel_noise_std_mps + cfg.vel_noise_rel * np.linalg.norm(vel_true, axis=1, keepdims=True)
    noise = rng.standard_normal(vel_true.shape)
    vel = vel_meas + std * noise
    valid = rng.random(len(t)) >= cfg.invalid_fraction
    erng = err_rng if err_rng is not None else np.random.default_rng(0)
    in_lock = np.ones(len(t), bool)
    water = np.zeros(len(t), bool)
    if cfg.bottom_lock_model:
        R_w_dvl = np.einsum("tij,jk->tik", st.R_wb, R_bd_real)
        in_lock = bottom_lock(scene, st.p + np.einsum("tij,j->ti", st.R_wb, r_bd), R_w_dvl, t, cfg)
        if cfg.water_track_fallback:
            water = valid & ~in_lock
        valid &= in_lock
    outlier = np.zeros(len(t), bool)
    if cfg.outlier_fraction > 0:
        outlier = valid & (erng.random(len(t)) < cfg.outlier_fraction)
        vel[outlier] += erng.normal(0, cfg.outlier_std_mps, (int(outlier.sum()), 3))
    if water.any():  # water-mass velocity: the DVL point's velocity through the (moving) water
        c_w = traj.current.velocity(t) if traj.current is not None else np.zeros_like(v_w)
        v_rel_b = np.einsum("tji,tj->ti", st.R_wb, v_w - c_w)
        vel[water] = (k_scale * (v_rel_b @ R_bd_real) + std * noise)[water]
        valid |= water
    vel[~valid] = 0.0
    origin = st.p + np.einsum("tij,j->ti", st.R_wb, r_bd)
    down_w = np.einsum("tij,j->ti", st.R_wb, R_bd @ np.array([0.0, 0.0, -1.0]))
    m = len(t)
    w = 1024
    rows = max(1, -(-m // w))
    o = np.zeros((rows * w, 3)); o[:m] = origin; o[m:] = origin[-1] if m else 0
    d = np.tile([0.0, 0.0, -1.0], (rows * w, 1)); d[:m] = down_w
    rng_m = cast(scene, o.reshape(rows, w, 3), d.reshape(rows, w, 3)).ravel()[:m].astype(np.float64)
    alt_true = np.where(np.isfinite(rng_m), rng_m, 0.0)
    alt = alt_true + rng.normal(0, cfg.altitude_noise_std_m, m)
    glitch = rng.random(m) < cfg.altitude_glitch_prob
    alt[glitch] = rng.uniform(0.0, 0.05, int(glitch.sum()))
    stamps = _stamps(t, epoch, cfg.clock_offset_s, cfg.stamp_jitter_s, rng)
    return DvlData(stamps, t, vel, vel_true, valid, in_lock, outlier, np.maximum(alt, 0.0), alt_true, drop,
                   water if cfg.water_track_fallback else None)


def simulate_pressure(traj: Trajectory, cfg: PressureConfig, site_depth_m: float, epoch: float,
                      rng: np.random.Generator) -> PressureData:
    """Depth of the body origin: site depth of the tag minus the body's height z."""
    t = np.arange(0.0, traj.duration_s, 1.0 / cfg.rate_hz)
    z = traj.sample(t).p[:, 2]
    depth_true = site_depth_m - z
    depth = depth_true + rng.normal(0, cfg.depth_noise_std_m, len(t))
    return PressureData(_stamps(t, epoch, cfg.clock_offset_s, cfg.stamp_jitter_s, rng), t, depth, depth_true)
