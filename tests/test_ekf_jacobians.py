"""The EKF's hand-written Jacobians (stages/ekf.py) against central differences of the models
the filter runs: F against nominal_step, H against each measurement function.

Error state (stages/ekf.py): true R = Exp(δθ) R̂ (world-frame attitude error), p = p̂ + δp,
v = v̂ + δv, b = b̂ + δb; [δθ, δp, δv, δb, (acc-bias slot), clone]."""
from __future__ import annotations

import numpy as np
import pytest

from stages import ekf
from stages.geometry import so3_exp, so3_log

STEP = 1e-6  # central-difference step: truncation ~STEP², rounding ~1e-16 / STEP


def _state(seed: int):
    rng = np.random.default_rng(seed)
    R = so3_exp(rng.normal(size=3))
    p, v = rng.normal(size=3), 0.5 * rng.normal(size=3)
    w_m, b = 0.3 * rng.normal(size=3), 0.01 * rng.normal(size=3)
    return R, p, v, w_m, b


def _perturb(R, p, v, b, dx):
    return so3_exp(dx[0:3]) @ R, p + dx[3:6], v + dx[6:9], b + dx[9:12]


def _numerical(f, n_out: int) -> np.ndarray:
    """Central-difference Jacobian [n_out, 12] of f(dx [15]) at dx = 0 (first 12 error states)."""
    J = np.zeros((n_out, 12))
    for j in range(12):
        d = np.zeros(ekf.NX)
        d[j] = STEP
        J[:, j] = (f(d) - f(-d)) / (2 * STEP)
    return J


@pytest.mark.parametrize("dt, atol", [(1e-2, 5e-5), (1e-3, 5e-7)])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_error_transition_matches_the_nominal_propagation(seed, dt, atol):
    """F is first order in dt: the numerical Jacobian of one nominal step differs by O(|ω||v| dt²)
    (measured ≤ 3.9e-5 at 10 ms, 100x less at 1 ms), while F's coupling blocks are O(dt), over
    10x the tolerance: a wrong sign or block fails."""
    R, p, v, w_m, b = _state(seed)

    def err_after(dx):
        R1, p1 = ekf.nominal_step(R, p, v, w_m - b, dt)
        Rq, pq, vq, bq = _perturb(R, p, v, b, dx)
        R2, p2 = ekf.nominal_step(Rq, pq, vq, w_m - bq, dt)
        return np.concatenate([so3_log(R2 @ R1.T), p2 - p1, vq - v, bq - b])

    F = ekf.error_transition(R, v, dt)
    assert F.shape == (ekf.NA, ekf.NA)
    Jn = _numerical(err_after, 12)
    np.testing.assert_allclose(F[:12, :12], Jn, atol=atol)
    # the blocks the model couples are there (the check above can tell a wrong one)
    for rows, cols in ((slice(0, 3), slice(9, 12)), (slice(3, 6), slice(0, 3)), (slice(3, 6), slice(6, 9))):
        assert np.abs(F[rows, cols]).max() > 10 * atol
    # the clone (previous frame's pose error) and the spare slot are carried unchanged
    np.testing.assert_array_equal(F[ekf.NX:, :], np.eye(ekf.NA)[ekf.NX:, :])
    np.testing.assert_array_equal(F[:, ekf.NX:], np.eye(ekf.NA)[:, ekf.NX:])
    np.testing.assert_array_equal(F[12:15, :], np.eye(ekf.NA)[12:15, :])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_measurement_jacobians_match_central_differences(seed):
    R, p, v, w_m, b = _state(seed)
    rng = np.random.default_rng(10 + seed)
    R_bd = so3_exp(rng.normal(size=3))
    r_bd = rng.normal(size=3) * 0.2

    cases = {
        "attitude": (ekf.attitude_model(R), lambda dx: ekf.attitude_model(_perturb(R, p, v, b, dx)[0])[0]),
        "dvl": (ekf.dvl_model(v, w_m - b, R_bd, r_bd),
                lambda dx: ekf.dvl_model(_perturb(R, p, v, b, dx)[2], w_m - _perturb(R, p, v, b, dx)[3],
                                         R_bd, r_bd)[0]),
        "depth": (ekf.depth_model(p), lambda dx: ekf.depth_model(_perturb(R, p, v, b, dx)[1])[0]),
    }
    for name, ((h, H), f) in cases.items():
        np.testing.assert_allclose(f(np.zeros(ekf.NX)), h, atol=1e-15, err_msg=name)
        assert H.shape == (len(h), ekf.NA), name
        np.testing.assert_allclose(H[:, :12], _numerical(f, len(h)), atol=1e-8, err_msg=name)
        assert not H[:, 12:].any(), name    # nothing observes the spare slot or the clone
