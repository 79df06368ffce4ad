"""Rotations and rigid transforms (quaternions w x y z, as everywhere in the project)."""
from __future__ import annotations

import numpy as np

# One implementation of the shared SO(3)/SE(3) conversions, re-exported for the simulator.
from stages.geometry import invert_T, make_T, matrix_to_quat_wxyz, quat_wxyz_to_matrix  # noqa: F401
from scipy.spatial.transform import Rotation


def euler_zyx_to_matrix(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """R_world_body = Rz(yaw) Ry(pitch) Rx(roll); inputs [T] rad -> [T, 3, 3]."""
    return Rotation.from_euler("ZYX", np.stack([yaw, pitch, roll], axis=-1)).as_matrix()


def euler_zyx_rates_to_body_omega(pitch, roll, yaw_dot, pitch_dot, roll_dot) -> np.ndarray:
    """Body angular velocity [T, 3] rad/s from ZYX Euler rates.

    Standard kinematics of Z-Y-X Euler angles (e.g. Siciliano et al., Robotics, eq. 3.64;
    Fossen, Handbook of Marine Craft Hydrodynamics, eq. 2.28 inverted).
    """
    sp, cp = np.sin(pitch), np.cos(pitch)
    sr, cr = np.sin(roll), np.cos(roll)
    return np.stack(
        [
            roll_dot - yaw_dot * sp,
            pitch_dot * cr + yaw_dot * cp * sr,
            -pitch_dot * sr + yaw_dot * cp * cr,
        ],
        axis=-1,
    )


def small_rotation_noise(rng: np.random.Generator, n: int, std_rad: float) -> np.ndarray:
    """[n, 3, 3] rotations exp(w^) with w ~ N(0, std² I)."""
    return Rotation.from_rotvec(rng.normal(0.0, std_rad, size=(n, 3))).as_matrix()
