"""stages.splat.odom_scale: the odometry's horizontal scale and its profile search."""
import numpy as np
import pytest

from stages.geometry import T_from_xyz_quat
from stages.splat.odom_scale import profile_scale, scale_horizontal


def _track(n=20, seed=0):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return T_from_xyz_quat(rng.normal(size=(n, 3)) * 3, q)


def test_scale_horizontal_scales_only_horizontal_displacements():
    T = _track()
    S = scale_horizontal(T, 0.97)
    np.testing.assert_allclose(S[:, :3, :3], T[:, :3, :3])        # rotations kept
    np.testing.assert_allclose(S[:, 2, 3], T[:, 2, 3])            # z (pressure) kept
    np.testing.assert_allclose(S[:, :2, 3] - S[0, :2, 3], 0.97 * (T[:, :2, 3] - T[0, :2, 3]))
    np.testing.assert_allclose(S[0], T[0])
    np.testing.assert_allclose(scale_horizontal(T, 1.0), T)
    assert scale_horizontal(T[:0], 0.9).shape == (0, 4, 4)
    assert not np.shares_memory(S, T)


def test_profile_finds_the_minimum_and_weighs_the_prior():
    # error ½((s − 0.975)/a)²; with the prior ½((s − 1)/σ)² the minimum is the precision-weighted mean
    a, sigma = 0.004, 0.02
    fit = profile_scale(lambda s: 0.5 * ((s - 0.975) / a) ** 2, sigma, 0.06, xatol=1e-6)
    w = 1 / a**2, 1 / sigma**2
    np.testing.assert_allclose(fit.scale, (0.975 * w[0] + 1.0 * w[1]) / sum(w), atol=1e-5)
    assert fit.objective < fit.objective_at_1 and fit.evaluations <= 30
    # no evidence (flat error): the prior keeps s at 1
    flat = profile_scale(lambda s: 7.0, sigma, 0.06)
    assert flat.scale == pytest.approx(1.0, abs=1e-3)
    # a minimum whose likelihood-ratio statistic is below min_chi2 is reported, not taken
    weak = profile_scale(lambda s: 0.5 * ((s - 0.995) / 0.01) ** 2, sigma, 0.06, min_chi2=3.84)
    assert weak.scale == 1.0 and weak.minimum < 0.998 and 0 < weak.chi2 < 3.84
    strong = profile_scale(lambda s: 0.5 * ((s - 0.975) / a) ** 2, sigma, 0.06, min_chi2=3.84)
    assert strong.scale == strong.minimum and strong.chi2 > 3.84
    # a minimum past the range ends at its bound
    edge = profile_scale(lambda s: 0.5 * ((s - 0.8) / a) ** 2, sigma, 0.06)
    assert edge.scale == pytest.approx(0.94, abs=1e-3)


def test_profile_rejects_bad_settings():
    with pytest.raises(ValueError, match="sigma"):
        profile_scale(lambda s: 0.0, 0.0, 0.06)
    with pytest.raises(ValueError, match="half_range"):
        profile_scale(lambda s: 0.0, 0.02, 1.5)


def test_scale_horizontal_turns_the_displacements_by_the_heading():
    T = _track()
    a = np.radians(2.0)
    S = scale_horizontal(T, 0.97, a)
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    np.testing.assert_allclose(S[:, :2, 3] - S[0, :2, 3], 0.97 * (T[:, :2, 3] - T[0, :2, 3]) @ R.T, atol=1e-12)
    np.testing.assert_allclose(S[:, :3, :3], T[:, :3, :3])        # the attitude (AHRS) is not turned
    np.testing.assert_allclose(S[:, 2, 3], T[:, 2, 3])


def test_the_heading_profile_finds_a_misalignment_and_keeps_0_without_evidence():
    from stages.splat.odom_scale import _with_heading

    sig_s, sig_a, rng_a = 0.02, np.radians(2.0), np.radians(5.0)

    def error(s, a, a_true=np.radians(2.0), b=np.radians(0.3)):
        return 0.5 * ((s - 0.975) / 0.004) ** 2 + 0.5 * ((a - a_true) / b) ** 2

    base = profile_scale(lambda s: error(s, 0.0), sig_s, 0.06, 3.84)
    fit = _with_heading(base, error, sig_s, 0.06, 3.84, sig_a, rng_a)
    # the precision-weighted mean of the evidence (2 deg ± 0.3) and the prior (0 ± 2 deg)
    w = 1 / np.radians(0.3) ** 2, 1 / sig_a ** 2
    np.testing.assert_allclose(fit.heading_rad, np.radians(2.0) * w[0] / sum(w), atol=np.radians(0.02))
    assert fit.heading_rad == fit.heading_minimum_rad and fit.heading_chi2 > 3.84
    # the scale is searched again at the heading taken (here the same: the error is separable)
    np.testing.assert_allclose(fit.scale, base.scale, atol=1e-4)
    assert fit.evaluations > 2 * base.evaluations
    # no evidence for a heading: its statistic stays below the test, the heading 0, the scale as before
    flat = lambda s, a: 0.5 * ((s - 0.975) / 0.004) ** 2                                    # noqa: E731
    kept = _with_heading(base, flat, sig_s, 0.06, 3.84, sig_a, rng_a)
    assert kept.heading_rad == 0.0 and kept.heading_chi2 < 3.84 and kept.scale == base.scale
