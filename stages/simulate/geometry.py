"""Rotations and rigid transforms (quaternions w x y z, as everywhere in the project)."""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def quat_wxyz_to_matrix(q_wxyz) -> np.ndarray:  # [..., 4] -> [..., 3, 3]
    q = np.asarray(q_wxyz, dtype=np.float64)
    return Rotation.from_quat(q[..., [1, 2, 3, 0]]).as_matrix()


def matrix_to_quat_wxyz(R: np.ndarray) -> np.ndarray:  # [..., 3, 3] -> [..., 4], w >= 0
    q = Rotation.from_matrix(R).as_quat()[..., [3, 0, 1, 2]]
    return q * np.where(q[..., :1] < 0, -1.0, 1.0)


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


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:  # [...,3,3], [...,3] -> [...,4,4]
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert_T(T: np.ndarray) -> np.ndarray:  # [..., 4, 4]
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    return make_T(Rt, -np.einsum("...ij,...j->...i", Rt, t))


def small_rotation_noise(rng: np.random.Generator, n: int, std_rad: float) -> np.ndarray:
    """[n, 3, 3] rotations exp(w^) with w ~ N(0, std² I)."""
    return Rotation.from_rotvec(rng.normal(0.0, std_rad, size=(n, 3))).as_matrix()
