"""stages/geometry.py against GTSAM and numerical references."""
from __future__ import annotations

import gtsam
import numpy as np
import pytest

from stages import geometry as g


def _rand_T(rng):
    return g.se3_exp(rng.normal(size=6))


def test_quat_round_trip_and_convention():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(20, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[:, 0] = np.abs(q[:, 0])
    np.testing.assert_allclose(g.matrix_to_quat_wxyz(g.quat_wxyz_to_matrix(q)), q, atol=1e-12)
    # wxyz: 90° about z
    R = g.quat_wxyz_to_matrix([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)


@pytest.mark.parametrize("scale", [1e-9, 1e-3, 1.0, 3.0])
def test_se3_exp_log_match_gtsam(scale):
    rng = np.random.default_rng(1)
    for _ in range(5):
        xi = rng.normal(size=6) * scale
        n = np.linalg.norm(xi[:3])
        if n > 2.5:                      # stay inside the log's principal branch (|φ| < π)
            xi[:3] *= 2.5 / n
        np.testing.assert_allclose(g.se3_exp(xi), gtsam.Pose3.Expmap(xi).matrix(), atol=1e-10)
        np.testing.assert_allclose(g.se3_log(g.se3_exp(xi)), xi, atol=1e-9)


def test_adjoint_matches_gtsam_and_definition():
    rng = np.random.default_rng(2)
    T = _rand_T(rng)
    np.testing.assert_allclose(g.adjoint(T), gtsam.Pose3(T).AdjointMap(), atol=1e-12)
    xi = rng.normal(size=6) * 0.1
    np.testing.assert_allclose(g.se3_exp(g.adjoint(T) @ xi), T @ g.se3_exp(xi) @ g.invert_T(T), atol=1e-12)


def test_relative_covariance_monte_carlo():
    """Σ_rel from the joint covariance vs sampling (right perturbations, GTSAM convention)."""
    rng = np.random.default_rng(3)
    Ta, Tb = _rand_T(rng), _rand_T(rng)
    A = rng.normal(size=(12, 12)) * 0.01
    C = A @ A.T
    S = g.relative_covariance(Ta, Tb, C)
    L = np.linalg.cholesky(C)
    T_rel = g.invert_T(Ta) @ Tb
    xs = []
    for _ in range(4000):
        e = L @ rng.normal(size=12)
        Ra, Rb = Ta @ g.se3_exp(e[:6]), Tb @ g.se3_exp(e[6:])
        xs.append(gtsam.Pose3(T_rel).localCoordinates(gtsam.Pose3(g.invert_T(Ra) @ Rb)))
    emp = np.cov(np.array(xs).T)
    np.testing.assert_allclose(emp, S, atol=0.1 * np.abs(S).max())


def test_transform_covariance_monte_carlo():
    rng = np.random.default_rng(4)
    T_wa, T_ab = _rand_T(rng), _rand_T(rng)
    A = rng.normal(size=(6, 6)) * 0.01
    C = A @ A.T
    S = g.transform_covariance(g.invert_T(T_ab), C)
    L = np.linalg.cholesky(C)
    T_wb = gtsam.Pose3(T_wa @ T_ab)
    xs = [T_wb.localCoordinates(gtsam.Pose3(T_wa @ g.se3_exp(L @ rng.normal(size=6)) @ T_ab)) for _ in range(4000)]
    np.testing.assert_allclose(np.cov(np.array(xs).T), S, atol=0.1 * np.abs(S).max())


def test_between_factor_residual_and_jacobians_numerical():
    """BetweenFactorPose3: error = Log(meas⁻¹ Xa⁻¹ Xb) in GTSAM's local chart; Jacobians vs
    central differences through Pose3.retract (the perturbation our covariances assume)."""
    from gtsam.symbol_shorthand import X

    rng = np.random.default_rng(5)
    Ta, Tb = _rand_T(rng), _rand_T(rng)
    meas = gtsam.Pose3(g.invert_T(Ta) @ Tb @ g.se3_exp(rng.normal(size=6) * 0.05))
    f = gtsam.BetweenFactorPose3(X(0), X(1), meas, gtsam.noiseModel.Unit.Create(6))
    v = gtsam.Values()
    v.insert(X(0), gtsam.Pose3(Ta))
    v.insert(X(1), gtsam.Pose3(Tb))
    e = f.unwhitenedError(v)
    np.testing.assert_allclose(e, g.se3_log(np.linalg.inv(meas.matrix()) @ g.invert_T(Ta) @ Tb), atol=1e-6)
    lin = f.linearize(v)
    A, _b = lin.jacobian()
    h = 1e-6
    for k, key in enumerate((X(0), X(1))):
        Jn = np.zeros((6, 6))
        for j in range(6):
            d = np.zeros(6)
            d[j] = h
            vp, vm = gtsam.Values(v), gtsam.Values(v)
            vp.update(key, v.atPose3(key).retract(d))
            vm.update(key, v.atPose3(key).retract(-d))
            Jn[:, j] = (f.unwhitenedError(vp) - f.unwhitenedError(vm)) / (2 * h)
        np.testing.assert_allclose(A[:, 6 * k:6 * k + 6], Jn, rtol=1e-5, atol=1e-6)


def test_attitude_factor_jacobian_numerical():
    """AttitudeFactorPose3 (gravity factor) Jacobian vs central differences."""
    from gtsam.symbol_shorthand import X

    rng = np.random.default_rng(6)
    T = _rand_T(rng)
    up_b = g.invert_T(T)[:3, :3] @ np.array([0, 0, 1.0]) + rng.normal(size=3) * 0.01
    f = gtsam.AttitudeFactorPose3(X(0), gtsam.Unit3(np.array([0, 0, 1.0])), gtsam.noiseModel.Unit.Create(2),
                                  gtsam.Unit3(up_b))
    v = gtsam.Values()
    v.insert(X(0), gtsam.Pose3(T))
    A, _ = f.linearize(v).jacobian()
    h = 1e-6
    Jn = np.zeros((2, 6))
    for j in range(6):
        d = np.zeros(6)
        d[j] = h
        vp, vm = gtsam.Values(), gtsam.Values()
        vp.insert(X(0), gtsam.Pose3(T).retract(d))
        vm.insert(X(0), gtsam.Pose3(T).retract(-d))
        Jn[:, j] = (f.unwhitenedError(vp) - f.unwhitenedError(vm)) / (2 * h)
    np.testing.assert_allclose(A, Jn, rtol=1e-5, atol=1e-6)
    # the residual vanishes at the consistent pose
    f0 = gtsam.AttitudeFactorPose3(X(0), gtsam.Unit3(np.array([0, 0, 1.0])), gtsam.noiseModel.Unit.Create(2),
                                   gtsam.Unit3(g.invert_T(T)[:3, :3] @ np.array([0, 0, 1.0])))
    assert np.abs(f0.unwhitenedError(v)).max() < 1e-9


@pytest.mark.parametrize("scale", [0.0, 1e-9, 1e-5, 1e-3, 1.0, 3.0])
def test_so3_exp_matches_gtsam_scalar_and_batched(scale):
    """One Rodrigues for the attitude filter, the EKF and the batch callers (it replaced three
    copies): the scalar [3] path and the batched [..., 3] path agree with GTSAM's Rot3.Expmap."""
    rng = np.random.default_rng(7)
    phi = rng.normal(size=(4, 2, 3)) * scale
    want = np.array([[gtsam.Rot3.Expmap(p).matrix() for p in row] for row in phi])
    np.testing.assert_allclose(g.so3_exp(phi), want, atol=1e-14)
    for p, w in zip(phi.reshape(-1, 3), want.reshape(-1, 3, 3)):
        np.testing.assert_allclose(g.so3_exp(p), w, atol=1e-14)
    assert g.so3_exp(np.zeros((0, 3))).shape == (0, 3, 3)
    inside = phi.reshape(-1, 3)[np.linalg.norm(phi.reshape(-1, 3), axis=1) < 3.0]  # the log's principal branch
    np.testing.assert_allclose(g.so3_log(g.so3_exp(inside)), inside, atol=1e-12)


def test_quat_matrix_matches_hamilton_closed_form():
    """quat_wxyz_to_matrix is the Hamilton w x y z rotation (Solà 2017 eq. 115), written out."""
    rng = np.random.default_rng(8)
    q = rng.normal(size=(10, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    for (w, x, y, z), R in zip(q, g.quat_wxyz_to_matrix(q)):
        want = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                         [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                         [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
        np.testing.assert_allclose(R, want, atol=1e-12)
    # one rotation: [4] -> [3, 3], w >= 0 on the way back
    R = g.so3_exp(np.array([0.0, 0.0, 0.5]))
    np.testing.assert_allclose(g.matrix_to_quat_wxyz(R), [np.cos(0.25), 0, 0, np.sin(0.25)], atol=1e-12)
    np.testing.assert_allclose(g.matrix_to_quat_wxyz(R.T), [np.cos(0.25), 0, 0, -np.sin(0.25)], atol=1e-12)


def test_match_stamps():
    b = np.array([0.0, 1.0, 2.0])
    assert g.match_stamps(np.array([0.0004, 1.6, 2.0, 5.0]), b, 1e-3).tolist() == [0, -1, 2, -1]
    # nearest either side, any order of b, ties to the earlier stamp, empty b
    assert g.match_stamps(np.array([0.4, 0.6, 0.5, -3.0]), b[::-1], 0.6).tolist() == [2, 1, 2, -1]
    assert g.match_stamps(np.array([1.0]), np.zeros(0), 1.0).tolist() == [-1]
