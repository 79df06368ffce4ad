"""The one bridge between the renderer's pose increment and the pose graph's prior factor.

- Renderer (:func:`stages.render.render`): a left twist on the world-to-camera pose,
  ``T_cam_world' = Exp(delta) · T_cam_world``, ``delta = [rho, phi]`` (translation first,
  camera frame; Barfoot 2017 eq. 7.82).
- Graph (:mod:`stages.graph`, GTSAM Pose3): X = T_world_cam, a right perturbation in the
  tangent order [rot, trans], ``X' = X · Exp(xi)``, ``xi = [omega, v]``
  (GTSAM's Pose3::Expmap / retract; Forster et al. 2017 conventions).

Since T_world_cam' = (Exp(delta) T_cam_world)⁻¹ = T_world_cam · Exp(−delta), and both
exponentials are the same matrix exponential of the same hat,
``xi = −[phi, rho]``: the components swap and change sign. A covariance of delta maps to
the graph's order by the same permutation (the sign does not change a covariance).
A refined pose enters the graph as a PriorFactorPose3 on X(i) (paper Eq. 1-2) with the
fixed Σ_3DGS given in the graph's order [σ_rot ×3, σ_trans ×3], or (``splat.factors.sigma:
tracked``, beyond the paper) with a full covariance from what tracking measured:
:func:`tracked_prior_covariances`.

Tracking (gauss_newton) refines x, a world translation of the camera centre and a world
rotation about it (:func:`stages.splat.track._pose`): ``R' = Exp(w) R``, ``c' = c + t``.
In the graph's tangent at the refined pose X = (R, c), to first order,
``omega = Rᵀ w`` (Exp(w) R = R Exp(Rᵀ w)) and ``v = Rᵀ t`` (X·Exp(xi) moves the centre by R v),
so xi = A x with A's columns orthonormal (:func:`tracked_to_graph_jacobian`).
"""
from __future__ import annotations

import numpy as np

# rows of xi = P @ delta: xi = [omega, v] = -[phi, rho]
_P = np.zeros((6, 6))
_P[0:3, 3:6] = -np.eye(3)
_P[3:6, 0:3] = -np.eye(3)


def render_delta_to_graph_tangent(delta: np.ndarray) -> np.ndarray:
    """[6] renderer twist [rho, phi] (left, on T_cam_world) -> [6] GTSAM tangent [omega, v]
    (right, on T_world_cam) of the same pose change."""
    return _P @ np.asarray(delta, np.float64)


def graph_tangent_to_render_delta(xi: np.ndarray) -> np.ndarray:
    """Inverse of :func:`render_delta_to_graph_tangent`."""
    return _P.T @ np.asarray(xi, np.float64)


def render_cov_to_graph_cov(cov_delta: np.ndarray) -> np.ndarray:
    """[6, 6] covariance of delta -> covariance of xi (GTSAM order)."""
    return _P @ np.asarray(cov_delta, np.float64) @ _P.T


def sigma3dgs(sigma_rot_rad: float, sigma_trans_m: float) -> np.ndarray:
    """[6] the fixed Σ_3DGS standard deviations in the graph's tangent order [rot, trans]."""
    return np.array([sigma_rot_rad] * 3 + [sigma_trans_m] * 3, np.float64)


# the world axes that tracking's parameters x move along (stages.splat.track._pose), in x's order:
# (camera-centre translation axes, axes of the rotation about the centre; yaw is about the world vertical)
DOF_AXES = {"xy_yaw": ((0, 1), (2,)), "xyz_yaw": ((0, 1, 2), (2,)), "se3": ((0, 1, 2), (0, 1, 2))}
# the parameters x of each tracking dof (stages.splat.track._pose): translation and rotation rows
_DOF_T = {"xy_yaw": (0, 1), "xyz_yaw": (0, 1, 2), "se3": (0, 1, 2)}
_DOF_R = {"xy_yaw": (2,), "xyz_yaw": (3,), "se3": (3, 4, 5)}


def tracked_to_graph_jacobian(dof: str, R_world_cam: np.ndarray) -> np.ndarray:
    """[6, n] A with xi = A x: tracking's parameters x (world translation [m] of the centre, world
    rotation [rad] about it; ``dof`` as :class:`stages.splat.track.TrackParams`) -> the graph's
    tangent [omega, v] at the pose with rotation ``R_world_cam``."""
    if dof not in _DOF_T:
        raise ValueError(f"unknown tracking dof {dof!r} (xy_yaw | xyz_yaw | se3)")
    Rt = np.asarray(R_world_cam, np.float64).T
    t_axes, r_axes = DOF_AXES[dof]
    A = np.zeros((6, len(t_axes) + len(r_axes)))
    for j, a in enumerate(t_axes):
        A[3:6, j] = Rt[:, a]
    for j, a in enumerate(r_axes):
        A[0:3, len(t_axes) + j] = Rt[:, a]
    return A


def tracked_prior_covariances(cov_x: list, dof: str, R_world_cam: np.ndarray, sigma_rot_rad: float,
                              sigma_trans_m: float) -> np.ndarray:
    """[K, 6, 6] prior covariances (graph tangent order) of K refined poses of one ring.

    ``cov_x`` [K] tracking's Laplace covariances of its parameters (``None``: not measured),
    ``R_world_cam`` [K, 3, 3] the refined rotations. The Laplace covariance treats pixels as
    independent, so only its shape and its size relative to the ring's other frames are used:
    it is scaled per block (translation, rotation) so that the ring's median frame has the fixed
    Σ_3DGS σ's (``sigma_*``), and a frame tracked on less, or on less texture, weighs less. The
    directions tracking did not refine keep the fixed σ's, as with the fixed Σ_3DGS:
    Σ = A D Σ_x D Aᵀ + P Σ_fixed P, P = I − A Aᵀ the projector onto them (A orthonormal, Σ_fixed
    isotropic per block)."""
    K = len(cov_x)
    fixed = np.diag(sigma3dgs(sigma_rot_rad, sigma_trans_m) ** 2)
    out = np.broadcast_to(fixed, (K, 6, 6)).copy()
    ti, ri = list(_DOF_T[dof]), list(_DOF_R[dof])
    ok = [k for k in range(K) if cov_x[k] is not None and np.all(np.isfinite(cov_x[k]))
          and np.all(np.diag(cov_x[k]) > 0)]
    if not ok:
        return out
    tau_t = float(np.median([np.sqrt(np.mean(np.diag(cov_x[k])[ti])) for k in ok]))
    tau_r = float(np.median([np.sqrt(np.mean(np.diag(cov_x[k])[ri])) for k in ok]))
    d = np.ones(len(ti) + len(ri))
    d[ti], d[ri] = sigma_trans_m / tau_t, sigma_rot_rad / tau_r
    for k in ok:
        A = tracked_to_graph_jacobian(dof, R_world_cam[k])
        P = np.eye(6) - A @ A.T
        C = A @ (d[:, None] * np.asarray(cov_x[k], np.float64) * d[None, :]) @ A.T + P @ fixed @ P
        out[k] = 0.5 * (C + C.T)
    return out


def graph_cov_to_tracked(cov: np.ndarray, dof: str, R_world_cam: np.ndarray) -> np.ndarray:
    """[n, n] the covariance of tracking's parameters x (``dof``) of a graph marginal ``cov`` [6, 6] (GTSAM
    tangent order, at the pose with rotation ``R_world_cam``): x = Aᵀ xi with A of
    :func:`tracked_to_graph_jacobian` (orthonormal columns), so Σ_x = Aᵀ Σ A, the marginal along the
    refined directions."""
    A = tracked_to_graph_jacobian(dof, R_world_cam)
    C = A.T @ np.asarray(cov, np.float64) @ A
    return 0.5 * (C + C.T)


def floor_cov(dof: str, floor_m: float, floor_rad: float) -> np.ndarray:
    """[n, n] the floor added to each measured factor covariance of x: ``floor_m``² on the translation
    parameters, ``floor_rad``² on the rotation ones (an independent error, added in quadrature)."""
    n = len(_DOF_T[dof]) + len(_DOF_R[dof])
    d = np.zeros(n)
    d[list(_DOF_T[dof])], d[list(_DOF_R[dof])] = floor_m ** 2, floor_rad ** 2
    return np.diag(d)


def measured_prior_covariances(cov_x: list, dof: str, R_world_cam: np.ndarray, sigma_rot_rad: float,
                               sigma_trans_m: float) -> np.ndarray:
    """[K, 6, 6] prior covariances (graph tangent order) of K 3DGS factors whose covariances of x ``cov_x``
    [K] (n × n, ``dof``) were measured by MAP tracking (:func:`stages.splat.track.screen`): Σ = A Σ_x Aᵀ in
    the refined directions, unscaled, and the paper's fixed Σ_3DGS (``sigma_*``) in the others, as
    :func:`tracked_prior_covariances`. A missing ``cov_x`` keeps the fixed Σ_3DGS."""
    fixed = np.diag(sigma3dgs(sigma_rot_rad, sigma_trans_m) ** 2)
    out = np.broadcast_to(fixed, (len(cov_x), 6, 6)).copy()
    for k, C in enumerate(cov_x):
        if C is None:
            continue
        A = tracked_to_graph_jacobian(dof, R_world_cam[k])
        P = np.eye(6) - A @ A.T
        S = A @ np.asarray(C, np.float64) @ A.T + P @ fixed @ P
        out[k] = 0.5 * (S + S.T)
    return out
