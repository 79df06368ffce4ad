"""SO(3) / SE(3) helpers shared by the navigation stages (numpy, float64).

Conventions (docs/ARCHITECTURE.md "Conventions"): quaternions are w, x, y, z; ``T_a_b`` is a 4x4
homogeneous matrix mapping points in frame b to frame a. Pose tangent vectors and
covariances are in GTSAM's order ``[rot (3), trans (3)]`` with the *right* perturbation
``T = T_hat · Exp(xi)`` (GTSAM Pose3 local coordinates).

Sources: Solà, Deray, Atchuthan 2018 "A micro Lie theory" (exp/log, adjoints);
Solà 2017 "Quaternion kinematics for the error-state Kalman filter" (quaternions);
Barfoot 2017 "State Estimation for Robotics" §7.1.8 / Forster et al. 2017 (covariance
transport through adjoints).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


# -- quaternions (w, x, y, z) -----------------------------------------------------
def quat_wxyz_to_matrix(q_wxyz: np.ndarray) -> np.ndarray:  # [..., 4] -> [..., 3, 3]
    q = np.asarray(q_wxyz, dtype=np.float64)
    return Rotation.from_quat(q[..., [1, 2, 3, 0]]).as_matrix()


def matrix_to_quat_wxyz(R: np.ndarray) -> np.ndarray:  # [..., 3, 3] -> [..., 4], w >= 0
    q = Rotation.from_matrix(np.asarray(R, np.float64)).as_quat()[..., [3, 0, 1, 2]]
    return q * np.where(q[..., :1] < 0, -1.0, 1.0)


def quat_conjugate(q_wxyz: np.ndarray) -> np.ndarray:  # [..., 4]
    q = np.array(q_wxyz, dtype=np.float64)
    q[..., 1:] *= -1.0
    return q


# -- SO(3) ---------------------------------------------------------------------
def skew(v: np.ndarray) -> np.ndarray:  # [3] -> [3, 3], skew(a) @ b = a × b
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def so3_exp(phi: np.ndarray) -> np.ndarray:  # [..., 3] rad -> [..., 3, 3]
    """The SO(3) exponential, Rodrigues' formula R = I + (sin θ / θ) K + ((1 − cos θ) / θ²) K²,
    K = phi^, θ = |phi| (Solà et al. 2018 eq. 77; Barfoot 2017 eq. 7.14). Below θ = 1e-4 both
    coefficients are their Taylor series to θ² (error < θ⁴/120). A single [3] vector takes a
    scalar path (no array broadcasting): the attitude filter and the EKF call it per IMU sample."""
    phi = np.asarray(phi, np.float64)
    if phi.shape == (3,):
        x, y, z = phi
        th2 = x * x + y * y + z * z
        K = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
        if th2 < 1e-8:
            a, b = 1.0 - th2 / 6.0, 0.5 - th2 / 24.0
        else:
            th = np.sqrt(th2)
            a, b = np.sin(th) / th, (1.0 - np.cos(th)) / th2
        return np.eye(3) + a * K + b * (K @ K)
    th2 = np.einsum("...i,...i->...", phi, phi)[..., None, None]
    small = th2 < 1e-8
    th = np.sqrt(np.where(small, 1.0, th2))
    a = np.where(small, 1.0 - th2 / 6.0, np.sin(th) / th)
    b = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(th)) / np.where(small, 1.0, th2))
    K = np.zeros(phi.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -phi[..., 2], phi[..., 1], -phi[..., 0]
    K = K - np.swapaxes(K, -1, -2)
    return np.eye(3) + a * K + b * (K @ K)


def so3_log(R: np.ndarray) -> np.ndarray:  # [..., 3, 3] -> [..., 3] rad
    return Rotation.from_matrix(np.asarray(R, np.float64)).as_rotvec()


def rpy_from_matrix(R: np.ndarray) -> np.ndarray:
    """[..., 3, 3] R_world_body -> [..., 3] (roll, pitch, yaw) rad, R = Rz(yaw) Ry(pitch) Rx(roll)."""
    return Rotation.from_matrix(np.asarray(R, np.float64)).as_euler("ZYX")[..., ::-1]


def matrix_from_rpy(rpy: np.ndarray) -> np.ndarray:  # [..., 3] rad -> [..., 3, 3]
    rpy = np.asarray(rpy, np.float64)
    return Rotation.from_euler("ZYX", rpy[..., ::-1]).as_matrix()


def yaw_rotation(yaw: float) -> np.ndarray:  # rad -> [3, 3] rotation about z
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# -- SE(3) ---------------------------------------------------------------------
def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:  # [..., 3, 3], [..., 3] -> [..., 4, 4]
    R = np.asarray(R, np.float64)
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert_T(T: np.ndarray) -> np.ndarray:  # [..., 4, 4]
    R = T[..., :3, :3]
    Rt = np.swapaxes(R, -1, -2)
    return make_T(Rt, -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3]))


def T_from_xyz_quat(xyz: np.ndarray, q_wxyz: np.ndarray) -> np.ndarray:  # [..., 3], [..., 4] -> [..., 4, 4]
    return make_T(quat_wxyz_to_matrix(q_wxyz), xyz)


def poses_of(df) -> np.ndarray:  # a table with x, y, z, qw, qx, qy, qz columns -> [N, 4, 4]
    """The poses of a trajectory table (the project's pose columns: position, then quaternion wxyz)."""
    return T_from_xyz_quat(df[["x", "y", "z"]].to_numpy(float), df[["qw", "qx", "qy", "qz"]].to_numpy(float))


def xyz_quat_from_T(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # [..., 4, 4] -> [..., 3], [..., 4]
    return np.array(T[..., :3, 3]), matrix_to_quat_wxyz(T[..., :3, :3])


def adjoint(T: np.ndarray) -> np.ndarray:
    """[4, 4] -> [6, 6] adjoint in GTSAM order [rot, trans]: Ad = [[R, 0], [t^ R, R]].

    Exp(Ad_T xi) = T Exp(xi) T^-1 (Solà et al. 2018 eq. 173, reordered for [rot, trans])."""
    R, t = T[:3, :3], T[:3, 3]
    A = np.zeros((6, 6))
    A[:3, :3] = R
    A[3:, 3:] = R
    A[3:, :3] = skew(t) @ R
    return A


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """[6] tangent [rot, trans] -> [4, 4], the exact SE(3) exponential (Barfoot eq. 7.85)."""
    phi, rho = np.asarray(xi[:3], np.float64), np.asarray(xi[3:], np.float64)
    return make_T(so3_exp(phi), so3_left_jacobian(phi) @ rho)


def se3_log(T: np.ndarray) -> np.ndarray:  # [4, 4] -> [6] [rot, trans]
    phi = so3_log(T[:3, :3])
    rho = np.linalg.solve(so3_left_jacobian(phi), T[:3, 3])
    return np.concatenate([phi, rho])


def so3_left_jacobian(phi: np.ndarray) -> np.ndarray:  # [3] -> [3, 3] (Barfoot eq. 7.77)
    th = float(np.linalg.norm(phi))
    K = skew(phi)
    if th < 1e-7:
        return np.eye(3) + 0.5 * K
    return (np.eye(3) + (1 - np.cos(th)) / th**2 * K + (th - np.sin(th)) / th**3 * K @ K)


def relative_covariance(T_a: np.ndarray, T_b: np.ndarray, cov_joint: np.ndarray) -> np.ndarray:
    """Covariance [6, 6] of T_a^-1 T_b from the joint covariance [12, 12] of (xi_a, xi_b).

    Right perturbations T = T_hat Exp(xi): xi_rel ≈ -Ad(T_rel^-1) xi_a + xi_b
    (first order; Barfoot 2017 §7.3.3, Mangelson et al. 2020 "Characterizing the
    uncertainty of jointly distributed poses")."""
    T_rel = invert_T(T_a) @ T_b
    J = np.hstack([-adjoint(invert_T(T_rel)), np.eye(6)])
    C = J @ cov_joint @ J.T
    return 0.5 * (C + C.T)


def transform_covariance(T_b_a: np.ndarray, cov_a: np.ndarray) -> np.ndarray:
    """Covariance of the pose T_w_b = T_w_a T_a_b given cov of T_w_a (right perturbations).

    T_w_a Exp(xi) T_a_b = T_w_b Exp(Ad(T_b_a) xi), so cov_b = Ad(T_b_a) cov_a Ad(T_b_a)^T."""
    A = adjoint(T_b_a)
    C = A @ cov_a @ A.T
    return 0.5 * (C + C.T)


# -- time ----------------------------------------------------------------------
def match_stamps(a_s: np.ndarray, b_s: np.ndarray, tol_s: float) -> np.ndarray:
    """[A] stamps, [B] stamps (any order), s -> [A] index into ``b_s`` of the nearest stamp,
    or -1 where the nearest is more than ``tol_s`` away (or ``b_s`` is empty). Ties go to the
    earlier stamp. Both arrays must be on the same clock."""
    a = np.asarray(a_s, np.float64)
    b = np.asarray(b_s, np.float64)
    if len(b) == 0:
        return np.full(a.shape, -1, np.int64)
    order = np.argsort(b, kind="stable")
    bs = b[order]
    hi = np.clip(np.searchsorted(bs, a), 0, len(bs) - 1)
    lo = np.clip(hi - 1, 0, len(bs) - 1)
    pick = np.where(np.abs(bs[lo] - a) <= np.abs(bs[hi] - a), lo, hi)
    return np.where(np.abs(bs[pick] - a) <= tol_s, order[pick], -1).astype(np.int64)


def nearest_psd(C: np.ndarray, floor: float = 1e-12) -> np.ndarray:
    """Symmetrise and clip eigenvalues at ``floor`` (numerical hygiene for noise models)."""
    C = 0.5 * (C + C.T)
    w, V = np.linalg.eigh(C)
    return (V * np.maximum(w, floor)) @ V.T
