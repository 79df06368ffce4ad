"""stages/splat/prior_variance.py: the 3DGS priors' variance factor (Förstner's VCE) on a linear
model whose answer is known: three independent random walks (world x, y and yaw), odometry
steps of known σ, and position / yaw priors whose real noise is a multiple of the configured σ."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from stages.geometry import T_from_xyz_quat
from stages.splat.bridge import sigma3dgs
from stages.splat.prior_variance import (block, estimate_prior_variance, prior_residuals, refined_directions,
                                         scaled_covariances, variance_statistics)

N, SIG_ODO, SIG_T, SIG_R = 400, 0.01, 0.02, 0.01


def _pose(x, y, yaw):
    return T_from_xyz_quat([x, y, 0.0], [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def _model(noise_factor: float, every: int = 2, seed: int = 0):
    """Truth, odometry and priors; solve_at(C) solves the three chains by weighted least squares
    (GN's answer for this linear model) with the priors' variances read from C."""
    rng = np.random.default_rng(seed)
    truth = np.cumsum(rng.normal(0, SIG_ODO, (N, 3)), axis=0)
    odo = np.diff(truth, axis=0) + rng.normal(0, SIG_ODO, (N - 1, 3))
    idx = np.arange(0, N, every)
    sig_cfg = np.array([SIG_T, SIG_T, SIG_R])
    z = truth[idx] + rng.normal(0, 1, (len(idx), 3)) * noise_factor * sig_cfg
    prior_T = np.stack([_pose(*p) for p in z])
    D = np.zeros((N - 1, N))
    D[np.arange(N - 1), np.arange(N - 1)], D[np.arange(N - 1), np.arange(1, N)] = -1.0, 1.0

    def solve_at(C):
        A = refined_directions("xy_yaw", prior_T[:, :3, :3])
        var = np.stack([np.diag(S) for S in block(C, A)])       # [K, 3] x, y, yaw
        x = np.zeros((N, 3))
        cov = np.zeros((N, 6, 6))
        cov[:, [0, 1, 5], [0, 1, 5]] = 1e-12                     # the other directions: certain
        for j, tang in enumerate((3, 4, 2)):                     # world x, y, yaw: the tangent rows at R = I
            H = D.T @ D / SIG_ODO ** 2
            b = D.T @ odo[:, j] / SIG_ODO ** 2
            H[idx, idx] += 1.0 / var[:, j]
            b[idx] += z[:, j] / var[:, j]
            H[0, 0] += 1e-6                                      # the walk's start: a weak anchor
            Hi = np.linalg.inv(H)
            x[:, j] = Hi @ b
            cov[:, tang, tang] = np.diag(Hi)
        return SimpleNamespace(T_world_cam=np.stack([_pose(*p) for p in x]), cov=cov)

    C = np.broadcast_to(np.diag(sigma3dgs(SIG_R, SIG_T) ** 2), (len(idx), 6, 6)).copy()
    A = refined_directions("xy_yaw", prior_T[:, :3, :3])
    return idx, prior_T, C, A, solve_at


@pytest.mark.parametrize("factor", [1.0, 3.0, 0.5])
def test_the_estimate_finds_the_priors_real_noise(factor):
    idx, prior_T, C, A, solve_at = _model(factor)
    sol, fit = estimate_prior_variance(solve_at, idx, prior_T, C, A, bound=4.0, min_redundancy=5.0,
                                       max_iterations=20)
    assert fit.converged and fit.why == "", fit
    assert abs(fit.factor / factor - 1.0) < 0.12, fit      # 600 prior rows: κ to ~5 %
    assert abs(fit.chi2 / fit.redundancy - 1.0) < 0.05     # the fixed point: Ω = r
    # the naive estimate (Ω over all prior rows, no redundancy) is biased low: the reason for r
    naive = np.sqrt(fit.factor ** 2 * fit.chi2 / (3 * len(idx)))
    assert naive < 0.93 * fit.factor


def test_bounds_and_too_few_priors_keep_kappa_put():
    idx, prior_T, C, A, solve_at = _model(10.0)
    _, fit = estimate_prior_variance(solve_at, idx, prior_T, C, A, bound=4.0, min_redundancy=5.0, max_iterations=20)
    assert fit.factor == 4.0 and "at the bound" in fit.why and fit.converged, fit
    idx, prior_T, C, A, solve_at = _model(3.0, every=200)                 # 2 priors: r < 5
    _, fit = estimate_prior_variance(solve_at, idx, prior_T, C, A, bound=4.0, min_redundancy=5.0, max_iterations=20)
    assert fit.factor == 1.0 and "too few priors" in fit.why and fit.iterations == 1, fit
    idx, prior_T, C, A, solve_at = _model(3.0)                           # one solve only: κ unmoved
    _, fit = estimate_prior_variance(solve_at, idx, prior_T, C, A, bound=4.0, min_redundancy=5.0, max_iterations=1)
    assert fit.factor == 1.0 and not fit.converged and fit.iterations == 1
    with pytest.raises(ValueError, match="bound"):
        estimate_prior_variance(solve_at, idx, prior_T, C, A, bound=1.0, min_redundancy=5.0, max_iterations=3)


def test_scaled_covariances_scale_only_the_refined_directions():
    """κ² multiplies x, y and yaw of a camera looking down at any heading; z, roll and pitch
    keep the fixed σ's, and the result is the same whether built from the block or the full C."""
    R = np.stack([_pose(0, 0, a)[:3, :3] @ np.diag([1.0, -1.0, -1.0]) for a in (0.0, 0.7, -2.0)])
    C = np.broadcast_to(np.diag(sigma3dgs(SIG_R, SIG_T) ** 2), (3, 6, 6)).copy()
    A = refined_directions("xy_yaw", R)
    Ck = scaled_covariances(C, A, 3.0)
    np.testing.assert_allclose(block(Ck, A), 9.0 * block(C, A), rtol=1e-12, atol=1e-15)
    P = np.eye(6)[None] - np.einsum("kij,klj->kil", A, A)
    np.testing.assert_allclose(P @ Ck @ P, P @ C @ P, atol=1e-15)
    np.testing.assert_allclose(scaled_covariances(C, A, 1.0), C, atol=1e-18)
    assert np.all(np.linalg.eigvalsh(Ck) > 0)


def test_statistics_and_residuals():
    """Ω and r of two priors by hand; GTSAM's residual of a pose 3 cm east and 0.02 rad left
    of its prior is that offset in the prior's frame."""
    S = np.stack([np.eye(2) * 4.0, np.eye(2)])
    v = np.array([[2.0, 0.0], [0.0, 1.0]])
    P = np.stack([np.eye(2), np.eye(2) * 0.5])
    omega, r = variance_statistics(v, S, P)
    assert omega == pytest.approx(1.0 + 1.0)
    assert r == pytest.approx(4 - (0.25 * 2 + 0.5 * 2))
    e = prior_residuals(np.stack([_pose(1.0, 2.0, 0.0)]), np.stack([_pose(1.03, 2.0, 0.02)]))[0]
    np.testing.assert_allclose(e[:3], [0, 0, 0.02], atol=1e-12)
    np.testing.assert_allclose(e[3:], [0.03, 0.0, 0.0], atol=4e-4)
