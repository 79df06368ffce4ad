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
fixed Σ_3DGS given in the graph's order [σ_rot ×3, σ_trans ×3].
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
