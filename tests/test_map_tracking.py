"""MAP tracking (the graph's marginal as the prior of the photometric solve), the measured covariance of
its 3DGS factor (correlated-pixel sandwich), its screen, and the NEES of marginals against the truth."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import splat_synth as S
from stages.evaluate_trajectory import nees
from stages.geometry import make_T, so3_exp
from stages.splat import bridge
from stages.splat.track import (TrackParams, _meat, _pose, photometric_estimate, rejection_kind, screen,
                                track_frame)


@pytest.fixture(scope="module")
def scene():
    return S.tracking_scene()


def _noisy(rgb: torch.Tensor, sigma: float, smooth: int = 0, seed: int = 0) -> torch.Tensor:
    """``rgb`` plus Gaussian noise of std ``sigma``; ``smooth`` > 0: the noise box-filtered over that many
    pixels (then rescaled to ``sigma``), a correlated field like a blurred map's residuals."""
    g = torch.Generator().manual_seed(seed)
    n = torch.randn(rgb.shape, generator=g)
    if smooth > 0:
        n = torch.nn.functional.avg_pool2d(n.permute(2, 0, 1)[None], smooth, 1, smooth // 2,
                                           count_include_pad=False)[0].permute(1, 2, 0)[:rgb.shape[0], :rgb.shape[1]]
        n = n / n.std()
    return rgb + sigma * n


def _centre_error(T_cam_world: np.ndarray, T_world_cam: np.ndarray) -> float:
    return float(np.linalg.norm(np.linalg.inv(T_cam_world)[:3, 3] - T_world_cam[:3, 3]))


def test_meat_is_the_outer_product_sum_for_independent_pixels_and_inflates_for_correlated_ones():
    rng = np.random.default_rng(0)
    H, W, n = 40, 60, 3
    mask = torch.ones((H, W), dtype=torch.bool)
    mask[:5] = False
    yy, xx = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    # smooth regressors (as image gradients of a smooth texture), 3 channels a pixel
    J = torch.stack([torch.sin(xx / 7.0), torch.cos(yy / 5.0), torch.sin((xx + yy) / 9.0)], -1)[mask]
    J = J[:, None, :].expand(-1, 3, -1).reshape(-1, n)
    white = torch.as_tensor(rng.normal(0, 0.1, (int(mask.sum()) * 3,)))
    g = (J * white[:, None]).reshape(-1, 3, n).sum(1)
    torch.testing.assert_close(_meat(J, white, mask, 0.0), g.T @ g)
    Hm = J.T @ J

    def inflation(r: torch.Tensor, bw: float) -> float:
        return float(torch.trace(_meat(J, r, mask, bw) @ torch.linalg.inv(Hm))) / n / float((r * r).mean())

    assert 0.6 < inflation(white, 8.0) < 1.4          # measured 0.92: independent pixels stay ~1
    field = torch.as_tensor(rng.normal(0, 1.0, (H, W)))
    field = torch.nn.functional.avg_pool2d(field[None, None], 7, 1, 3, count_include_pad=False)[0, 0]
    corr = (0.1 * field / field.std())[mask][:, None].expand(-1, 3).reshape(-1)
    assert inflation(corr, 8.0) > 8.0                 # measured 24: a 7-px correlated field counts ~ its area
    M = _meat(J, corr, mask, 8.0)
    torch.testing.assert_close(M, M.T)
    assert float(torch.linalg.eigvalsh(M).min()) >= -1e-9 * float(torch.linalg.eigvalsh(M).max())


def test_the_photometric_estimate_is_the_likelihood_mean_of_a_linear_gaussian_problem():
    rng = np.random.default_rng(1)
    A = rng.normal(size=(3, 3))
    Hm = A @ A.T + 3 * np.eye(3)                      # photometric information
    B = rng.normal(size=(3, 3))
    Lp = B @ B.T + np.eye(3)                          # prior information, prior mean 0
    m = np.array([0.05, -0.02, 0.01])                 # the photometric optimum
    x = np.linalg.solve(Hm + Lp, Hm @ m)              # the MAP estimate
    np.testing.assert_allclose(photometric_estimate(x, Hm, Lp), m, rtol=1e-10, atol=1e-12)


def test_map_tracking_moves_as_far_as_the_evidence_supports(scene):
    """With a weak prior MAP tracking ends where maximum likelihood does; with a prior much tighter than
    the photometric evidence it stays near the graph pose, while its photometric estimate (the factor's
    mean) still lies near the photometric optimum: the prior's pull is not handed to the graph again."""
    arr, T, f = scene
    g = S.gaussians_of(arr)
    tgt = _noisy(f.rgb, 0.03)
    T0 = _pose(T, np.array([0.03, -0.02, 0.0]), "xy_yaw")
    p = TrackParams(min_pixels=100, backend="cpu", hac_bandwidth_px=4.0)
    ml = track_frame(g, f.camera, T0, tgt, torch.zeros(3), p)
    weak = track_frame(g, f.camera, T0, tgt, torch.zeros(3),
                       TrackParams(**{**p.__dict__, "prior_cov": np.diag([1.0, 1.0, 0.1])}))
    tight = track_frame(g, f.camera, T0, tgt, torch.zeros(3),
                        TrackParams(**{**p.__dict__, "prior_cov": np.diag([1e-5 ** 2, 1e-5 ** 2, 1e-6 ** 2])}))
    assert ml.accepted and weak.accepted and tight.accepted
    assert _centre_error(ml.T_cam_world, T) < 2e-3
    assert _centre_error(weak.T_cam_world, T) < 2e-3                       # the evidence wins
    assert np.all(np.sqrt(np.diag(ml.cov_x)) > 5e-5)                       # measured 0.08-0.13 mm: far looser than ...
    assert tight.correction_m < 0.2 * ml.correction_m                      # ... the prior (0.01 mm), which wins ...
    mu = _pose(np.linalg.inv(T0), tight.x_photo, "xy_yaw")
    # ... but the factor's mean is the evidence's, linearised where the prior held the pose (measured 1.0 cm
    # off after a 3.6 cm error: the texture is not linear over 3.6 cm) ...
    assert _centre_error(mu, T) < 0.35 * _centre_error(T0, T)
    np.testing.assert_allclose(tight.factor_pose(T0), mu)
    # a prior as wide as the graph's error (3 cm) against evidence of 0.1 mm: the evidence wins, and the
    # factor's mean is where the pose went
    honest = track_frame(g, f.camera, T0, tgt, torch.zeros(3),
                         TrackParams(**{**p.__dict__, "prior_cov": np.diag([0.03 ** 2, 0.03 ** 2, 0.01 ** 2])}))
    assert _centre_error(honest.T_cam_world, T) < 2e-3
    assert _centre_error(honest.factor_pose(T0), np.linalg.inv(honest.T_cam_world)) < 1e-4
    assert ml.x_photo is None and np.array_equal(ml.factor_pose(T0), ml.T_cam_world)
    assert 0.3 < honest.inflation < 3.0                                    # white noise at the optimum: ~independent
    assert tight.inflation > 5.0                 # held 3.6 cm off, the residual is the misalignment: correlated
    assert math.isclose(weak.coverage, 1.0, abs_tol=0.02)


def test_correlated_residuals_widen_the_measured_covariance(scene):
    arr, T, f = scene
    g = S.gaussians_of(arr)
    T0 = _pose(T, np.array([0.02, 0.01, 0.0]), "xy_yaw")
    prior = np.diag([0.05 ** 2, 0.05 ** 2, 0.02 ** 2])
    out = {}
    for smooth in (0, 9):
        tgt = _noisy(f.rgb, 0.03, smooth=smooth, seed=2)
        out[smooth] = track_frame(g, f.camera, T0, tgt, torch.zeros(3),
                                  TrackParams(min_pixels=100, backend="cpu", hac_bandwidth_px=16.0, prior_cov=prior))
    assert out[0].accepted and out[9].accepted
    assert out[9].inflation > 5 * out[0].inflation                         # measured: 1.2 vs 27
    assert np.trace(out[9].cov_x[:2, :2]) > 5 * np.trace(out[0].cov_x[:2, :2])


def test_map_tracking_keeps_a_sparse_view_that_maximum_likelihood_rejects(scene):
    """A map covering a strip of the view: the old limits (coverage 0.25) reject the frame; MAP tracking
    refines it, with a wider covariance than the full view's."""
    arr, T, f = scene
    part = {k: v[arr["means"][:, 0] > 0.7] for k, v in arr.items()}
    T0 = _pose(T, np.array([0.02, -0.01, 0.0]), "xy_yaw")
    prior = np.diag([0.05 ** 2, 0.05 ** 2, 0.02 ** 2])
    tgt = _noisy(f.rgb, 0.02)
    old = track_frame(S.gaussians_of(part), f.camera, T0, tgt, torch.zeros(3),
                      TrackParams(min_pixels=100, backend="cpu", min_coverage=0.25))
    strip = track_frame(S.gaussians_of(part), f.camera, T0, tgt, torch.zeros(3),
                        TrackParams(min_pixels=100, backend="cpu", hac_bandwidth_px=16.0, prior_cov=prior))
    full = track_frame(S.gaussians_of(arr), f.camera, T0, tgt, torch.zeros(3),
                       TrackParams(min_pixels=100, backend="cpu", hac_bandwidth_px=16.0, prior_cov=prior))
    assert not old.accepted and rejection_kind(old.reason) == "coverage"
    assert strip.accepted and strip.coverage < 0.25
    assert _centre_error(strip.T_cam_world, T) < 0.5 * _centre_error(T0, T)
    assert np.trace(strip.cov_x[:2, :2]) > 2 * np.trace(full.cov_x[:2, :2])


def _accepted(x_photo, cov_x, dof="xy_yaw"):
    from stages.splat.track import TrackResult

    return TrackResult(np.eye(4), np.zeros(6), True, "", 0.1, 0.05, 5, 10000, 0.01, 0.1, cov_x=np.asarray(cov_x),
                       dof=dof, x_photo=np.asarray(x_photo, float))


def test_screen_rejects_gross_outliers_and_empty_factors_and_floors_the_rest():
    T0 = np.diag([1.0, -1.0, -1.0, 1.0])
    prior = np.diag([0.02 ** 2, 0.02 ** 2, 0.01 ** 2])
    floor = bridge.floor_cov("xy_yaw", 0.005, 0.002)
    ok = screen(_accepted([0.01, 0.0, 0.0], np.diag([1e-4, 1e-4, 1e-5])), T0, prior, floor, 16.27, 0.25, 5.0)
    assert ok.accepted
    np.testing.assert_allclose(ok.factor_cov_x, np.diag([1e-4 + 2.5e-5, 1e-4 + 2.5e-5, 1e-5 + 4e-6]))
    assert ok.outlier_d2 == pytest.approx(0.01 ** 2 / (1e-4 + 2.5e-5 + 4e-4))
    far = screen(_accepted([0.3, 0.0, 0.0], np.diag([1e-4, 1e-4, 1e-5])), T0, prior, floor, 16.27, 0.25, 5.0)
    assert not far.accepted and rejection_kind(far.reason) == "outlier" and far.outlier_d2 > 16.27
    np.testing.assert_array_equal(far.T_cam_world, T0)
    weak = screen(_accepted([0.0, 0.0, 0.0], np.diag([0.3 ** 2, 1e-4, 1e-5])), T0, prior, floor, 16.27, 0.25, 5.0)
    assert not weak.accepted and rejection_kind(weak.reason) == "weak"
    nan = screen(_accepted([0.0, 0.0, 0.0], np.full((3, 3), np.nan)), T0, prior, floor, 16.27, 0.25, 5.0)
    assert not nan.accepted


@pytest.mark.parametrize("dof", ["xy_yaw", "xyz_yaw", "se3"])
def test_graph_marginals_map_to_tracking_parameters_and_back(dof):
    rng = np.random.default_rng(3)
    R = so3_exp(rng.normal(size=3))
    B = rng.normal(size=(6, 6))
    C6 = B @ B.T * 1e-4 + np.eye(6) * 1e-6
    Cx = bridge.graph_cov_to_tracked(C6, dof, R)
    A = bridge.tracked_to_graph_jacobian(dof, R)
    np.testing.assert_allclose(Cx, A.T @ C6 @ A)
    back = bridge.measured_prior_covariances([Cx], dof, R[None], 0.01, 0.02)[0]
    np.testing.assert_allclose(A.T @ back @ A, Cx, atol=1e-15)           # the refined directions: as measured
    assert np.all(np.linalg.eigvalsh(back) > 0)
    none = bridge.measured_prior_covariances([None], dof, R[None], 0.01, 0.02)[0]
    np.testing.assert_allclose(none, np.diag(bridge.sigma3dgs(0.01, 0.02) ** 2))


def test_nees_of_consistent_errors_averages_its_dof():
    from stages.geometry import se3_exp

    rng = np.random.default_rng(4)
    K = 3000
    B = rng.normal(size=(6, 6))
    C = B @ B.T * 1e-4 + np.eye(6) * 1e-5
    L = np.linalg.cholesky(C)
    T_est = np.stack([make_T(so3_exp(rng.normal(size=3)), rng.normal(size=3)) for _ in range(K)])
    T_true = np.stack([T_est[k] @ se3_exp(L @ rng.normal(size=6)) for k in range(K)])
    r = nees(T_est, np.broadcast_to(C, (K, 6, 6)), T_true)
    assert np.mean(r.pose) == pytest.approx(6.0, rel=0.06)
    assert np.mean(r.position) == pytest.approx(3.0, rel=0.1)
    assert np.mean(nees(T_est, np.broadcast_to(C / 9, (K, 6, 6)), T_true).pose) == pytest.approx(54.0, rel=0.06)
    f = r.figures("graph.")
    assert f["graph.nees_pos_dof"] == 3 and f["graph.nees_pose_dof"] == 6 and f["graph.nees_frames"] == K
    bad = nees(T_est[:2], np.full((2, 6, 6), np.nan), T_true[:2]).figures("")
    assert bad["nees_pos"].startswith("n/a")


def test_the_chi2_resolve_rule_fires_when_the_factors_disagree_with_the_graph():
    from stages.splat.config import SplatSection
    from stages.splat.ring_step import _resolve_reason
    from stages.splat.rings import factors_disagree

    rng = np.random.default_rng(5)
    agree = rng.chisquare(3, 40)                      # innovations as the graph's marginals predict
    assert not factors_disagree(agree, 3, 0.95)[0]
    assert factors_disagree(4.0 * agree, 3, 0.95)[0]  # σ 2x too small
    assert factors_disagree(np.array([np.nan]), 3, 0.95) == (False, pytest.approx(np.nan, nan_ok=True))
    sp = SplatSection(resolve={"rule": "chi2"})
    assert _resolve_reason(sp, 0.1, 0.01, list(4.0 * agree)).startswith("yes: the ring's factors")
    assert _resolve_reason(sp, 0.1, 0.01, list(agree)).startswith("no:")
    assert _resolve_reason(SplatSection(resolve={"rule": "every"}), 0.1, 0.01, []).startswith("yes: every ring")
    paper = SplatSection(resolve={"rule": "sigma"})
    assert _resolve_reason(paper, 0.019, 0.01, []).startswith("yes: frontier")
    assert _resolve_reason(paper, 0.021, 0.01, []).startswith("no: frontier")
