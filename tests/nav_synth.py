"""Synthetic navigation data with exact truth, for the navigation tests.

A rose curve r = R sin(k s) around the tag (world = tag frame, z up), flown at constant
altitude with a slow roll / pitch oscillation, heading along the path, optionally after
a static start. Every derivative is analytic, so IMU specific force, gyro and DVL
velocity are exact before noise:

    gyro  = R_biᵀ ω_body                      (+ bias + white noise, IMU frame)
    acc   = R_biᵀ R_wbᵀ (p̈ − g),  g = (0, 0, −9.80665)   (specific force; Solà 2017 §4.1)
    dvl   = R_bdᵀ (v_b + ω × r_bd),  v_b = R_wbᵀ ṗ   (velocity of the DVL point)
    depth = D_tag − z_body
    tag   = T_cam_tag · Exp(ξ), ξ ~ N(0, Σ_tag)  when the tag is in the camera's view

R_bi = R_body_imu (``imu_rpy_deg``; an FRD-mounted IMU is Rx(180°)), R_bd = R_body_dvl
(``dvl_yaw_deg``). ``imu_gap`` = (start as a fraction of the duration, length [s]) removes the
IMU rows of that window (a logger dropout).

The tables have the columns of the ingest / landmark artifacts
(docs/CONTRIBUTING-stages.md).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from stages.geometry import (invert_T, make_T, matrix_from_rpy, matrix_to_quat_wxyz, quat_wxyz_to_matrix,
                             se3_exp)

G = 9.80665
T_BODY_CAM = make_T(quat_wxyz_to_matrix([0.0, 0.70710678, -0.70710678, 0.0]), [0.113, 0.060, -0.192])
T_BODY_DVL = make_T(np.eye(3), [0.0, 0.0, 0.1])
TAG_COV = np.diag([0.01, 0.01, 0.005, 0.01, 0.01, 0.02]) ** 2   # [rot rad², trans m²]


@dataclass
class SynthConfig:
    radius_m: float = 5.0
    k: int = 4                      # 2k petals
    speed_mps: float = 0.25         # speed through the centre
    petals: float = 2.0             # how many petals are flown (2k = whole rose)
    static_s: float = 5.0           # vehicle at rest for this long before moving
    ramp_s: float = 4.0             # smooth acceleration from rest
    altitude_m: float = 2.0         # body height above the tag [m]
    tag_depth_m: float = 12.0       # water depth of the tag [m]
    roll_pitch_deg: float = 1.5
    imu_hz: float = 100.0
    dvl_hz: float = 10.0
    pressure_hz: float = 22.0
    camera_hz: float = 3.0
    gyro_noise: float = 6.98e-5     # [rad/s/√Hz]
    gyro_bias: tuple = (0.002, -0.0015, 0.0)   # [rad/s]
    acc_noise: float = 9.8e-4       # [m/s²/√Hz]
    acc_bias: tuple = (0.02, -0.01, 0.03)
    dvl_noise: float = 0.004        # [m/s]
    depth_noise: float = 0.004      # [m]
    tag_cov_scale: float = 1.0
    hfov_deg: float = 105.0
    vfov_deg: float = 60.0
    imu_rpy_deg: tuple = (0.0, 0.0, 0.0)   # R_body_imu as roll, pitch, yaw [deg]; FRD mount: (180, 0, 0)
    dvl_yaw_deg: float = 0.0        # [deg] yaw of the DVL on its mount (R_body_dvl = Rz)
    imu_gap: tuple | None = None    # (start as a fraction of the duration, length [s]): IMU rows removed
    seed: int = 0

    @property
    def T_body_imu(self) -> np.ndarray:
        return make_T(matrix_from_rpy(np.deg2rad(np.asarray(self.imu_rpy_deg, float))), np.zeros(3))

    @property
    def T_body_dvl(self) -> np.ndarray:
        return make_T(matrix_from_rpy(np.array([0.0, 0.0, np.deg2rad(self.dvl_yaw_deg)])), T_BODY_DVL[:3, 3])


@dataclass
class SynthData:
    cfg: SynthConfig
    imu: pd.DataFrame
    dvl: pd.DataFrame
    pressure: pd.DataFrame
    frames: pd.DataFrame
    detections: pd.DataFrame
    truth_T_world_body: np.ndarray      # [N, 4, 4] at frame stamps
    truth_T_world_cam: np.ndarray       # [N, 4, 4]
    imu_truth_R: np.ndarray             # [T, 3, 3] R_world_body at IMU stamps (rows kept in ``imu``)
    extra: dict = field(default_factory=dict)

    def truth_table(self) -> pd.DataFrame:
        """truth/trajectory.csv-like table of T_world_cam at frame stamps."""
        q = matrix_to_quat_wxyz(self.truth_T_world_cam[:, :3, :3])
        t = self.truth_T_world_cam[:, :3, 3]
        return pd.DataFrame({"stamp_s": self.frames["stamp_s"], "x": t[:, 0], "y": t[:, 1], "z": t[:, 2],
                             "qw": q[:, 0], "qx": q[:, 1], "qy": q[:, 2], "qz": q[:, 3]})


def duration_s(cfg: SynthConfig) -> float:
    w = cfg.speed_mps / (cfg.radius_m * cfg.k)        # centre speed = R k ω
    s_end = cfg.petals * np.pi / (cfg.k * w)          # one petal spans Δ(ks) = π
    return cfg.static_s + cfg.ramp_s / 2 + s_end


def kinematics(cfg: SynthConfig, t: np.ndarray):
    """Position, velocity, acceleration [T, 3] (world), R_world_body [T, 3, 3], ω_body [T, 3]."""
    w = cfg.speed_mps / (cfg.radius_m * cfg.k)
    a, b, R0 = cfg.k * w, w, cfg.radius_m
    # time warp s(t): rest, smoothstep ramp of the path parameter rate, then s' = 1
    u = np.clip((t - cfg.static_s) / cfg.ramp_s, 0.0, 1.0)
    sd = 3 * u**2 - 2 * u**3
    sdd = np.where((u > 0) & (u < 1), 6 * u * (1 - u) / cfg.ramp_s, 0.0)
    s = np.where(u < 1, cfg.ramp_s * (u**3 - u**4 / 2), cfg.ramp_s / 2 + (t - cfg.static_s - cfg.ramp_s))
    sa, ca, sb, cb = np.sin(a * s), np.cos(a * s), np.sin(b * s), np.cos(b * s)
    x, y = R0 * sa * cb, R0 * sa * sb
    x1 = R0 * (a * ca * cb - b * sa * sb)
    y1 = R0 * (a * ca * sb + b * sa * cb)
    x2 = R0 * (-(a * a + b * b) * sa * cb - 2 * a * b * ca * sb)
    y2 = R0 * (-(a * a + b * b) * sa * sb + 2 * a * b * ca * cb)
    zc = cfg.altitude_m + 0.1 * np.sin(2 * np.pi * t / 40.0)
    z1 = 0.1 * 2 * np.pi / 40.0 * np.cos(2 * np.pi * t / 40.0)
    z2 = -0.1 * (2 * np.pi / 40.0) ** 2 * np.sin(2 * np.pi * t / 40.0)
    p = np.stack([x, y, zc], -1)
    v = np.stack([x1 * sd, y1 * sd, z1], -1)
    acc = np.stack([x2 * sd**2 + x1 * sdd, y2 * sd**2 + y1 * sdd, z2], -1)
    yaw = np.unwrap(np.arctan2(y1, x1))
    yaw_rate = sd * (x1 * y2 - y1 * x2) / (x1**2 + y1**2)
    A = np.deg2rad(cfg.roll_pitch_deg)
    wr, wp = 2 * np.pi / 9.0, 2 * np.pi / 11.0
    # rocking grows with the path rate (none while at rest): amplitude A·ṡ
    roll, roll_d = A * sd * np.sin(wr * t), A * (sdd * np.sin(wr * t) + sd * wr * np.cos(wr * t))
    pitch = A * sd * np.sin(wp * t + 1.0)
    pitch_d = A * (sdd * np.sin(wp * t + 1.0) + sd * wp * np.cos(wp * t + 1.0))
    R = matrix_from_rpy(np.stack([roll, pitch, yaw], -1))
    sp, cp, sr, cr = np.sin(pitch), np.cos(pitch), np.sin(roll), np.cos(roll)
    # body rates from Z-Y-X Euler rates (Siciliano et al., Robotics, eq. 3.64)
    omega = np.stack([roll_d - yaw_rate * sp,
                      pitch_d * cr + yaw_rate * cp * sr,
                      -pitch_d * sr + yaw_rate * cp * cr], -1)
    return p, v, acc, R, omega


def make_nav_data(cfg: SynthConfig | None = None, **kw) -> SynthData:
    cfg = cfg or SynthConfig(**kw)
    rng = np.random.default_rng(cfg.seed)
    T = duration_s(cfg)
    t0 = 100.0  # stamps do not start at zero
    # IMU
    ti = np.arange(0.0, T, 1.0 / cfg.imu_hz)
    p, v, a, R, om = kinematics(cfg, ti)
    f = np.einsum("tji,tj->ti", R, a - np.array([0.0, 0.0, -G]))
    R_bi = cfg.T_body_imu[:3, :3]
    om, f = om @ R_bi, f @ R_bi                     # body -> IMU frame: R_biᵀ x (row vectors)
    gyro = om + np.array(cfg.gyro_bias) + rng.normal(0, cfg.gyro_noise * np.sqrt(cfg.imu_hz), om.shape)
    acc = f + np.array(cfg.acc_bias) + rng.normal(0, cfg.acc_noise * np.sqrt(cfg.imu_hz), f.shape)
    imu = pd.DataFrame({"stamp_s": ti + t0, "stamp_raw_s": ti + t0,
                        "gyro_x": gyro[:, 0], "gyro_y": gyro[:, 1], "gyro_z": gyro[:, 2],
                        "acc_x": acc[:, 0], "acc_y": acc[:, 1], "acc_z": acc[:, 2]})
    if cfg.imu_gap is not None:
        g0 = cfg.imu_gap[0] * T
        keep = (ti < g0) | (ti >= g0 + cfg.imu_gap[1])
        imu, R = imu[keep].reset_index(drop=True), R[keep]
    # DVL
    td = np.arange(0.013, T, 1.0 / cfg.dvl_hz)
    p_d, v_d, _, R_d, om_d = kinematics(cfg, td)
    T_bd = cfg.T_body_dvl
    vb = np.einsum("tji,tj->ti", R_d, v_d) + np.cross(om_d, T_bd[:3, 3])
    vd = vb @ T_bd[:3, :3] + rng.normal(0, cfg.dvl_noise, vb.shape)
    dvl = pd.DataFrame({"stamp_s": td + t0, "stamp_raw_s": td + t0, "vel_x": vd[:, 0], "vel_y": vd[:, 1],
                        "vel_z": vd[:, 2], "valid": np.ones(len(td), bool),
                        "altitude_m": p_d[:, 2] - T_bd[2, 3]})
    # pressure
    tp = np.arange(0.021, T, 1.0 / cfg.pressure_hz)
    p_p = kinematics(cfg, tp)[0]
    pressure = pd.DataFrame({"stamp_s": tp + t0, "stamp_raw_s": tp + t0,
                             "depth_m": cfg.tag_depth_m - p_p[:, 2] + rng.normal(0, cfg.depth_noise, len(tp))})
    # frames
    tc = np.arange(0.5, T - 0.2, 1.0 / cfg.camera_hz)
    p_c, _, _, R_c, _ = kinematics(cfg, tc)
    T_wb = make_T(R_c, p_c)
    T_wc = T_wb @ T_BODY_CAM
    names = [f"{int((t + t0) * 1e9)}.png" for t in tc]
    frames = pd.DataFrame({"stamp_s": tc + t0, "stamp_raw_s": tc + t0, "name": names,
                           "file": [f"/nonexistent/{n}" for n in names], "digest": ["" for _ in names]})
    # tag detections (tag at the world origin)
    rows = []
    cov = TAG_COV * cfg.tag_cov_scale
    Lc = np.linalg.cholesky(cov)
    th, tv = np.tan(np.deg2rad(cfg.hfov_deg / 2)), np.tan(np.deg2rad(cfg.vfov_deg / 2))
    for i, Twc in enumerate(T_wc):
        T_ct = invert_T(Twc)
        pc = T_ct[:3, 3]
        if pc[2] <= 0.3 or abs(pc[0] / pc[2]) > 0.8 * th or abs(pc[1] / pc[2]) > 0.8 * tv:
            continue
        Tm = T_ct @ se3_exp(Lc @ rng.normal(size=6))
        rows.append({"stamp_s": tc[i] + t0, "name": names[i], "t_cam_tag": Tm[:3, 3].tolist(),
                     "q_cam_tag_wxyz": matrix_to_quat_wxyz(Tm[:3, :3]).tolist(), "reproj_error_px": 0.3,
                     "tag_size_px": 100.0, "range_m": float(np.linalg.norm(pc)), "cov_6x6": cov.ravel().tolist()})
    det = pd.DataFrame(rows, columns=["stamp_s", "name", "t_cam_tag", "q_cam_tag_wxyz", "reproj_error_px",
                                      "tag_size_px", "range_m", "cov_6x6"])
    return SynthData(cfg, imu, dvl, pressure, frames, det, T_wb, T_wc, R)


def survey_json(extr_cam=T_BODY_CAM, extr_dvl=T_BODY_DVL, extr_imu=None) -> dict:
    """A survey.json (storage.survey.IngestedSurvey's fields) with this synthetic mount."""
    def ex(T):
        return {"translation": T[:3, 3].tolist(), "rotation_wxyz": matrix_to_quat_wxyz(T[:3, :3]).tolist()}

    return {"name": "nav-synth",
            "camera": {"model": "pinhole", "width": 640, "height": 480, "fx": 500.0, "fy": 500.0, "cx": 320.0,
                       "cy": 240.0, "distortion": []},
            "ros": None, "digests": {"reference_trajectory": None, "reference_sparse": None, "truth": None},
            "extrinsics": {"camera": ex(extr_cam), "imu": ex(np.eye(4) if extr_imu is None else extr_imu), "dvl": ex(extr_dvl)},
            "clock_offsets_s": {"camera": 0.0, "imu": 0.0, "dvl": 0.0, "pressure": 0.0},
            "landmark": {"family": "tag36h11", "id": 0, "size_m": 0.3},
            "water": {"density_kg_m3": 1025.0, "surface_pressure_pa": 101325.0},
            "reference_trajectory": None, "reference_sparse": None, "root": "/nonexistent"}
