"""attitude / ekf / graph / evaluate_trajectory on synthetic ground truth (tests/nav_synth.py)."""
from __future__ import annotations

import logging

import numpy as np
import pandas as pd
import pytest
from scipy.stats import chi2

from nav_synth import T_BODY_CAM, T_BODY_DVL, SynthConfig, make_nav_data
from stages.attitude import AttitudeSection, clean_imu, estimate_attitude
from stages.ekf import EkfInputs, EkfSection, run_ekf
from stages.evaluate_trajectory import Traj, ate, uncertainty_distance_spearman
from stages.geometry import T_from_xyz_quat, invert_T, matrix_to_quat_wxyz, quat_wxyz_to_matrix, rpy_from_matrix, se3_log
from stages.graph import GraphSection, PoseGraph, TagDetections
from storage.errors import StageError


# -- helpers ------------------------------------------------------------------------
def imu_arrays(d):
    st = d.imu["stamp_s"].to_numpy()
    return st, d.imu[["gyro_x", "gyro_y", "gyro_z"]].to_numpy(), d.imu[["acc_x", "acc_y", "acc_z"]].to_numpy()


def run_nav(d, att_cfg=AttitudeSection(), ekf_cfg=EkfSection(), imu_keep=None, T0=None):
    st, g, a = imu_arrays(d)
    keep = clean_imu(st, g, a) if imu_keep is None else imu_keep
    att = estimate_attitude(st[keep], g[keep], a[keep], att_cfg)
    inp = EkfInputs(att.stamp_s, att.q_odom_body, att.omega_body, att.gap, d.dvl["stamp_s"].to_numpy(),
                    d.dvl[["vel_x", "vel_y", "vel_z"]].to_numpy(), d.dvl["valid"].to_numpy(bool),
                    d.pressure["stamp_s"].to_numpy(), d.pressure["depth_m"].to_numpy(),
                    d.frames["stamp_s"].to_numpy(), T_BODY_DVL)
    return att, run_ekf(inp, ekf_cfg, T_odom_body0=T0)


def detections(d, det=None):
    det = d.detections if det is None else det
    fi = np.searchsorted(d.frames["stamp_s"].to_numpy(), det["stamp_s"].to_numpy() - 1e-9)
    T = T_from_xyz_quat(np.stack(det["t_cam_tag"].map(np.asarray)), np.stack(det["q_cam_tag_wxyz"].map(np.asarray)))
    cov = np.stack(det["cov_6x6"].map(lambda c: np.asarray(c).reshape(6, 6)))
    return TagDetections(fi, T, cov)


def rmse(T_est, T_ref):
    return float(np.sqrt(((T_est[:, :3, 3] - T_ref[:, :3, 3]) ** 2).sum(1).mean()))


def truth_traj(d):
    q = matrix_to_quat_wxyz(d.truth_T_world_cam[:, :3, :3])
    return Traj(d.frames["stamp_s"].to_numpy(), d.truth_T_world_cam[:, :3, 3], q)


def est_traj(d, T):
    return Traj(d.frames["stamp_s"].to_numpy(), T[:, :3, 3], matrix_to_quat_wxyz(T[:, :3, :3]))


@pytest.fixture(scope="module")
def nav():
    d = make_nav_data(SynthConfig(petals=4, seed=1))
    att, r = run_nav(d)
    return d, att, r


# -- attitude -------------------------------------------------------------------------
def _rp_rms_deg(R_est, R_true):
    e = rpy_from_matrix(R_est)[:, :2] - rpy_from_matrix(R_true)[:, :2]
    return np.rad2deg(np.sqrt((e**2).mean(0)))


@pytest.mark.parametrize("filt,bias", [("aqua", "static"), ("complementary", "static"), ("complementary", "online")])
def test_attitude_roll_pitch_under_1deg(nav, filt, bias):
    d = nav[0]
    st, g, a = imu_arrays(d)
    r = estimate_attitude(st, g, a, AttitudeSection(filter=filt, gyro_bias=bias))
    rms = _rp_rms_deg(quat_wxyz_to_matrix(r.q_odom_body), d.imu_truth_R)
    assert (rms < 1.0).all(), rms
    if bias == "static":
        assert r.static_start
        np.testing.assert_allclose(r.gyro_bias, d.cfg.gyro_bias, atol=3e-4)


def test_aqua_returns_the_conjugate_quaternion(nav):
    """ahrs' AQUA propagates q_body_world: our wrapper conjugates; the raw output is wrong."""
    from ahrs.filters import AQUA

    d = nav[0]
    st, g, a = imu_arrays(d)
    n = 3000
    raw = AQUA(gyr=g[:n], acc=a[:n], frequency=100.0).Q
    R_true = d.imu_truth_R[:n]
    # compare the tilt (yaw is arbitrary): the up direction in the body, R_world_bodyᵀ e_z = row 2
    up_true = R_true[:, 2, :]
    up_raw = quat_wxyz_to_matrix(raw)[:, 2, :]
    up_conj = quat_wxyz_to_matrix(raw * np.array([1, -1, -1, -1]))[:, 2, :]
    # at small tilts both are close to e_z; compare the tilt component, which flips sign
    err_raw = np.abs(up_raw[:, :2] - up_true[:, :2]).mean()
    err_conj = np.abs(up_conj[:, :2] - up_true[:, :2]).mean()
    assert err_conj < 0.3 * err_raw, (err_conj, err_raw)


def test_attitude_not_static_start_warns(caplog):
    d = make_nav_data(SynthConfig(petals=1, static_s=0.0, ramp_s=0.5, seed=2))
    st, g, a = imu_arrays(d)
    with caplog.at_level(logging.WARNING):
        r = estimate_attitude(st, g, a, AttitudeSection())
    assert not r.static_start and "not static" in caplog.text
    assert (_rp_rms_deg(quat_wxyz_to_matrix(r.q_odom_body), d.imu_truth_R) < 1.0).all()


# -- ekf ------------------------------------------------------------------------------
def test_ekf_dead_reckoning_close_to_truth(nav):
    d, _, r = nav
    A = d.truth_T_world_body[0] @ invert_T(r.T_odom_body[0])
    assert rmse(A @ r.T_odom_body, d.truth_T_world_body) < 0.3
    assert r.dvl_used > 0.95 * len(d.dvl) and r.depth_rejected == 0
    # depth is absolute: z error tiny
    z_err = (A @ r.T_odom_body)[:, 2, 3] - d.truth_T_world_body[:, 2, 3]
    assert np.abs(z_err).max() < 0.03
    assert len(r.track_stamp_s) == len(d.imu)


def test_ekf_nees_within_chi2_bounds():
    """Monte-Carlo NEES (Bar-Shalom et al. 2001 §5.4) of the 6-dof pose, filter started at truth,
    noise settings matched to the simulation. Average over runs at a set of frames."""
    runs, dof = 4, 6
    # attitude_sigma covers the tilt error of the attitude filter under the manoeuvre accelerations
    cfg = EkfSection(gyro_noise_density=6.98e-5, gyro_bias_sigma_radps=1e-6, gyro_bias_walk=1e-7,
                     velocity_random_walk=0.02, dvl_sigma_mps=0.004, depth_sigma_m=0.004, attitude_sigma_rad=0.01)
    nees = []
    for seed in range(runs):
        d = make_nav_data(SynthConfig(petals=1, seed=100 + seed, gyro_bias=(0.0, 0.0, 0.0), acc_bias=(0.0, 0.0, 0.0)))
        T_true = d.truth_T_world_body.copy()
        T_true[:, 2, 3] -= d.cfg.tag_depth_m                 # odom z = −depth
        _, r = run_nav(d, AttitudeSection(gyro_bias="none"), cfg, T0=T_true[0])
        e = np.stack([se3_log(invert_T(r.T_odom_body[i]) @ T_true[i]) for i in range(len(r.cov))])
        sel = np.arange(10, len(e), 10)
        nees.append([e[i] @ np.linalg.solve(r.cov[i], e[i]) for i in sel])
    avg = np.mean(nees, axis=0)                       # [K] average over runs
    lo, hi = chi2.ppf([0.025, 0.975], runs * dof) / runs
    inside = np.mean((avg > lo) & (avg < hi))
    # correlated filter errors and unmodelled manoeuvres: most, not all, samples inside
    assert np.mean(avg) < hi and np.mean(avg) > lo * 0.5, (np.mean(avg), lo, hi)
    assert inside > 0.6, (inside, np.round(avg, 2), lo, hi)


def test_ekf_dvl_dropout_invalid_and_garbage(nav):
    d = nav[0]
    d2 = make_nav_data(SynthConfig(petals=4, seed=1))
    dvl = d2.dvl.copy()
    t = dvl["stamp_s"].to_numpy()
    dvl = dvl[(t < t[0] + 60) | (t > t[0] + 70)].reset_index(drop=True)          # 10 s dropout
    rng = np.random.default_rng(0)
    bad = rng.choice(len(dvl), 60, replace=False)
    dvl.loc[bad[:40], "valid"] = False
    dvl.loc[bad[:40], ["vel_x", "vel_y", "vel_z"]] = 32.0                          # garbage, flagged invalid
    dvl.loc[bad[40:50], ["vel_x", "vel_y", "vel_z"]] = rng.normal(0, 1.0, (10, 3))  # garbage flagged valid
    dvl.loc[bad[50:], ["vel_x", "vel_y", "vel_z"]] = np.nan                        # NaN rows
    d2.dvl = dvl
    _, r = run_nav(d2)
    A = d2.truth_T_world_body[0] @ invert_T(r.T_odom_body[0])
    assert r.dvl_invalid == 50 and r.dvl_rejected >= 8
    assert rmse(A @ r.T_odom_body, d2.truth_T_world_body) < 0.4


def test_imu_gap_30s_and_nan_rows():
    d = make_nav_data(SynthConfig(petals=4, seed=3))
    imu = d.imu.copy()
    t = imu["stamp_s"].to_numpy()
    keep = (t < t[0] + 80) | (t > t[0] + 110)
    imu.loc[5000:5004, "gyro_x"] = np.nan
    d.imu = imu
    d.imu_truth_R = d.imu_truth_R
    st, g, a = imu_arrays(d)
    keep = keep & clean_imu(st, g, a)
    att, r = run_nav(d, imu_keep=keep)
    assert att.gap.sum() == 1
    rms = _rp_rms_deg(quat_wxyz_to_matrix(att.q_odom_body), d.imu_truth_R[keep])
    assert (rms < 1.0).all(), rms
    assert r.imu_segment.max() == 1 and (r.imu_segment < 0).sum() > 0
    pg = PoseGraph(GraphSection(), r.T_odom_body, r.rel_cov, T_BODY_CAM, detections(d),
                   stamp_s=d.frames["stamp_s"].to_numpy(), segment=r.imu_segment)
    sol = pg.solve()
    # heading anchored per IMU segment (issue 17): 0.29 m and 52 tag factors beyond χ² with one segment
    assert rmse(sol.T_world_cam, d.truth_T_world_cam) < 0.06
    assert sol.outliers.sum() == 0
    # uncertainty is largest during / after the gap
    ti = d.frames["stamp_s"].to_numpy() - t[0]
    assert sol.sigma_pos_m[(ti > 95) & (ti < 115)].max() > np.median(sol.sigma_pos_m)


def test_non_monotonic_stamps_rejected_at_ingest(tmp_path):
    from storage.errors import SurveyError
    from storage.survey import read_survey
    from survey_factory import make_survey

    root = make_survey(tmp_path / "s")
    p = root / "sensors" / "imu.csv"
    lines = p.read_text().splitlines()
    lines[10], lines[11] = lines[11], lines[10]
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(SurveyError, match="not strictly increasing"):
        read_survey(root)


# -- graph ------------------------------------------------------------------------------
def test_graph_beats_ekf_and_uncertainty_grows_away_from_tag(nav):
    d, _, r = nav
    pg = PoseGraph(GraphSection(), r.T_odom_body, r.rel_cov, T_BODY_CAM, detections(d))
    sol = pg.solve()
    ref = truth_traj(d)
    a_graph = ate(est_traj(d, sol.T_world_cam), ref, "se3")
    a_ekf = ate(est_traj(d, r.T_odom_body @ T_BODY_CAM), ref, "se3")
    assert a_graph.ate_rmse_m < a_ekf.ate_rmse_m
    assert a_graph.ate_rmse_m < 0.05
    # without alignment too: the tag anchors the world frame
    assert rmse(sol.T_world_cam, d.truth_T_world_cam) < 0.06
    rho = uncertainty_distance_spearman(sol.sigma_pos_m, sol.T_world_cam[:, :3, 3])
    assert rho > 0.5, rho
    assert abs(a_graph.path_length_m - a_graph.ref_path_length_m) / a_graph.ref_path_length_m < 0.03
    assert sol.outliers.sum() <= 2 and sol.anchored


def _with_outlier(d, offset_m=1.5):
    det = d.detections.copy()
    j = len(det) // 2
    t = np.array(det.at[j, "t_cam_tag"]) + np.array([offset_m, -offset_m, 0.3])
    det.at[j, "t_cam_tag"] = t.tolist()
    return det, j


@pytest.mark.parametrize("kern", ["huber", "geman_mcclure", "cauchy"])
def test_gross_tag_outlier(nav, kern):
    d, _, r = nav
    det, j = _with_outlier(d)
    td = detections(d, det)
    clean = PoseGraph(GraphSection(robust_kernel=kern), r.T_odom_body, r.rel_cov, T_BODY_CAM, detections(d)).solve()
    sol = PoseGraph(GraphSection(robust_kernel=kern), r.T_odom_body, r.rel_cov, T_BODY_CAM, td).solve()
    assert sol.outliers[j], "the outlier is flagged"
    i = td.frame_index[j]
    shift = np.linalg.norm(sol.T_world_cam[i, :3, 3] - clean.T_world_cam[i, :3, 3])
    if kern == "huber":
        assert shift < 0.1     # bounded influence (Huber does not remove it)
    else:
        assert shift < 0.01    # redescending: rejected
    assert rmse(sol.T_world_cam, d.truth_T_world_cam) < 0.06


def test_least_squares_is_hurt_by_the_outlier(nav):
    d, _, r = nav
    det, j = _with_outlier(d)
    td = detections(d, det)
    ls = PoseGraph(GraphSection(robust_kernel="none"), r.T_odom_body, r.rel_cov, T_BODY_CAM, td).solve()
    gm = PoseGraph(GraphSection(robust_kernel="geman_mcclure"), r.T_odom_body, r.rel_cov, T_BODY_CAM, td).solve()
    i = td.frame_index[j]
    assert np.linalg.norm(ls.T_world_cam[i, :3, 3] - d.truth_T_world_cam[i, :3, 3]) > \
        3 * np.linalg.norm(gm.T_world_cam[i, :3, 3] - d.truth_T_world_cam[i, :3, 3])


def test_no_tag_error_and_odometry_degrade(nav, caplog):
    d, _, r = nav
    empty = TagDetections(np.zeros(0, int), np.zeros((0, 4, 4)), np.zeros((0, 6, 6)))
    with pytest.raises(StageError, match="no tag detection"):
        PoseGraph(GraphSection(), r.T_odom_body, r.rel_cov, T_BODY_CAM, empty)
    with caplog.at_level(logging.WARNING):
        sol = PoseGraph(GraphSection(on_no_tag="odometry"), r.T_odom_body, r.rel_cov, T_BODY_CAM, empty).solve()
    assert "unanchored" in caplog.text and not sol.anchored and sol.tag_factors == 0
    np.testing.assert_allclose(sol.T_world_cam, r.T_odom_body @ T_BODY_CAM, atol=1e-3)
    # pure dead reckoning: uncertainty grows with the distance from the first pose (heading error)
    assert sol.sigma_pos_m.max() > 50 * sol.sigma_pos_m[0]


def test_first_detection_outlier_does_not_poison_the_anchor(nav):
    d, _, r = nav
    det = d.detections.copy()
    det.at[0, "t_cam_tag"] = (np.array(det.at[0, "t_cam_tag"]) + [2.0, 2.0, 0.0]).tolist()
    sol = PoseGraph(GraphSection(robust_kernel="geman_mcclure"), r.T_odom_body, r.rel_cov, T_BODY_CAM,
                    detections(d, det)).solve()
    assert sol.outliers[0]
    assert rmse(sol.T_world_cam, d.truth_T_world_cam) < 0.06


def test_pose_priors_and_warm_resolve(nav):
    d, _, r = nav
    pg = PoseGraph(GraphSection(), r.T_odom_body, r.rel_cov, T_BODY_CAM, detections(d))
    s0 = pg.solve()
    # priors at the truth on frames far from the tag pull the estimate there
    far = np.argsort(-np.linalg.norm(d.truth_T_world_cam[:, :2, 3], axis=1))[:20]
    n = pg.add_pose_priors(far, d.truth_T_world_cam[far], [0.002] * 3 + [0.005] * 3)
    assert n == 20
    s1 = pg.solve(warm_start=True)
    e0 = rmse(s0.T_world_cam[far], d.truth_T_world_cam[far])
    e1 = rmse(s1.T_world_cam[far], d.truth_T_world_cam[far])
    assert e1 < 0.5 * e0 + 0.002
    assert s1.sigma_pos_m[far].mean() < s0.sigma_pos_m[far].mean()
    assert s1.iterations <= s0.iterations
    with pytest.raises(StageError):
        pg.add_pose_priors([10**6], [np.eye(4)], [0.01] * 6)
    # the same priors as full covariances give the same solution, to LM's stopping tolerance (this solve
    # warm-starts from s1's: 2.4e-6 m apart when the whole suite ran)
    pg.clear_pose_priors()
    C = np.broadcast_to(np.diag(np.array([0.002] * 3 + [0.005] * 3) ** 2), (20, 6, 6))
    pg.add_pose_priors(far, d.truth_T_world_cam[far], covariances=C)
    s1c = pg.solve(warm_start=True)
    np.testing.assert_allclose(s1c.T_world_cam[:, :3, 3], s1.T_world_cam[:, :3, 3], atol=1e-4)
    with pytest.raises(ValueError, match="either sigma6 or covariances"):
        pg.add_pose_priors(far, d.truth_T_world_cam[far])
    with pytest.raises(ValueError, match=r"expected \(20, 6, 6\)"):
        pg.add_pose_priors(far, d.truth_T_world_cam[far], covariances=C[:3])
    pg.clear_pose_priors()
    s2 = pg.solve(warm_start=True)
    np.testing.assert_allclose(s2.T_world_cam[:, :3, 3], s0.T_world_cam[:, :3, 3], atol=5e-3)


def test_the_loop_resolve_estimates_the_odometry_scale_the_priors_imply(nav):
    """stages.splat.odom_scale.solve_scaled, the loop's re-solve with splat.resolve.odom_scale: an
    odometry 3 % long horizontally (a DVL left at the wrong sound speed), priors at the truth on
    a third of the frames: the profile finds a scale near 1/1.03, and the solution is nearer the
    truth than the one that drags each pose against the odometry; priors at the graph's own
    solution leave the scale at 1."""
    from stages.splat.odom_scale import scale_horizontal, solve_scaled

    d, _, r = nav
    T_long = scale_horizontal(r.T_odom_body, 1.03)
    build = lambda T: PoseGraph(GraphSection(), T, r.rel_cov, T_BODY_CAM, detections(d))
    est = build(T_long).solve().T_world_cam
    idx = np.arange(0, len(est), 3)
    sig = [0.005] * 3 + [0.01] * 3
    truth = lambda pg: pg.add_pose_priors(idx, d.truth_T_world_cam[idx], sig)
    sol, fit = solve_scaled(build, T_long, est, truth, True, 0.02, 0.06)
    assert abs(fit.scale - 1 / 1.03) < 0.005, fit
    assert fit.objective < fit.objective_at_1
    sol1, none = solve_scaled(build, T_long, est, truth, False, 0.02, 0.06)
    assert none is None
    assert rmse(sol.T_world_cam, d.truth_T_world_cam) < 0.7 * rmse(sol1.T_world_cam, d.truth_T_world_cam)
    assert np.isfinite(sol.sigma_pos_m).all()
    own = lambda pg: pg.add_pose_priors(idx, est[idx], sig)
    _, fit0 = solve_scaled(build, T_long, est, own, True, 0.02, 0.06, min_chi2=3.84)
    assert abs(fit0.minimum - 1.0) < 0.003 and fit0.scale == 1.0, fit0
    with pytest.raises(ValueError, match="the estimate 3"):
        solve_scaled(build, T_long, est[:3], truth, False, 0.02, 0.06)


def test_the_loop_resolve_estimates_the_odometry_heading_the_priors_imply(nav):
    """splat.resolve.odom_heading: an odometry whose displacements are turned by 2 deg (a DVL's yaw mount
    error) and 3 % long, priors at the truth on a third of the frames: the heading profile finds about
    -2 deg (the turn undone), the scale stays near 1/1.03, and the solution is nearer the truth than with
    the scale alone."""
    from stages.splat.odom_scale import scale_horizontal, solve_scaled

    d, _, r = nav
    T_bad = scale_horizontal(r.T_odom_body, 1.03, np.radians(2.0))
    build = lambda T: PoseGraph(GraphSection(), T, r.rel_cov, T_BODY_CAM, detections(d))
    est = build(T_bad).solve().T_world_cam
    idx = np.arange(0, len(est), 3)
    truth = lambda pg: pg.add_pose_priors(idx, d.truth_T_world_cam[idx], [0.005] * 3 + [0.01] * 3)
    sol, fit = solve_scaled(build, T_bad, est, truth, True, 0.02, 0.06, 3.84, np.radians(2.0), np.radians(5.0))
    assert abs(np.degrees(fit.heading_rad) + 2.0) < 0.4 and fit.heading_chi2 > 3.84, fit
    assert abs(fit.scale - 1 / 1.03) < 0.005, fit
    sol_s, fit_s = solve_scaled(build, T_bad, est, truth, True, 0.02, 0.06, 3.84)
    assert fit_s.heading_rad == 0.0 and fit_s.heading_chi2 == 0.0
    assert rmse(sol.T_world_cam, d.truth_T_world_cam) < rmse(sol_s.T_world_cam, d.truth_T_world_cam)


def test_the_consider_covariance_covers_an_unestimated_odometry_scale_and_heading(nav):
    """stages.splat.odom_scale.consider_covariance (graph.consider_*): an odometry 3 % long and turned by
    2 deg, which the graph models as white noise: its σ_pos understates the error (position NEES far above
    its dof 3); with the consider covariance of σ_s 2 %, σ_α 2 deg the NEES comes within [0.5, 2] x 3 (measured
    96 -> 3.0; an odometry without those errors: 0.68 -> 0.27, conservative), the mean is unchanged, the σ grows most far from the tag, and 0 / 0 adds nothing."""
    from stages.evaluate_trajectory import nees
    from stages.splat.odom_scale import consider_covariance, scale_horizontal

    d, _, r = nav
    T_bad = scale_horizontal(r.T_odom_body, 1.03, np.radians(2.0))
    build = lambda T: PoseGraph(GraphSection(), T, r.rel_cov, T_BODY_CAM, detections(d))
    sol = build(T_bad).solve()
    white = np.mean(nees(sol.T_world_cam, sol.cov, d.truth_T_world_cam).position)
    cov, sig = consider_covariance(build, T_bad, sol, 0.02, np.radians(2.0))
    wide = np.mean(nees(sol.T_world_cam, cov, d.truth_T_world_cam).position)
    assert white > 6.0 and 1.5 <= wide <= 6.0, (white, wide)
    assert np.all(sig >= sol.sigma_pos_m - 1e-12)
    far = np.linalg.norm(sol.T_world_cam[:, :2, 3], axis=1)
    grow = sig - sol.sigma_pos_m
    assert np.mean(grow[far > np.median(far)]) > np.mean(grow[far <= np.median(far)])
    same, sig0 = consider_covariance(build, T_bad, sol, 0.0, 0.0)
    np.testing.assert_array_equal(same, sol.cov)


def test_depth_and_gravity_factors_run_and_do_not_hurt(nav):
    d, att, r = nav
    base = PoseGraph(GraphSection(), r.T_odom_body, r.rel_cov, T_BODY_CAM, detections(d)).solve()
    depth = np.interp(d.frames["stamp_s"], d.pressure["stamp_s"], d.pressure["depth_m"])
    j = np.clip(np.searchsorted(att.stamp_s, d.frames["stamp_s"].to_numpy()), 0, len(att.stamp_s) - 1)
    up = quat_wxyz_to_matrix(att.q_odom_body[j])[:, 2, :]
    ext = PoseGraph(GraphSection(depth_factors=True, gravity_factors=True), r.T_odom_body, r.rel_cov, T_BODY_CAM,
                    detections(d), depth, up).solve()
    e_base, e_ext = rmse(base.T_world_cam, d.truth_T_world_cam), rmse(ext.T_world_cam, d.truth_T_world_cam)
    assert e_ext < 1.2 * e_base + 0.005, (e_base, e_ext)


# -- long survey, moving start (tektite-like): unremoved z-gyro bias ------------------------
@pytest.fixture(scope="module")
def drifting():
    """No static start, so the attitude stage removes no bias: the z-gyro bias makes the odometry
    heading drift by radians, and the EKF's yaw sigma reaches radians too. Without the fixes:
    EKF path +19 %, graph ATE 1.3 m with 62 % of the tag factors beyond χ²."""
    d = make_nav_data(SynthConfig(radius_m=10.0, petals=8, seed=2, static_s=0.0, gyro_bias=(0.002, -0.0015, 0.008),
                                  hfov_deg=60.0, vfov_deg=40.0))   # ~14 min, sparse tag sightings
    att, r = run_nav(d)
    return d, att, r


def test_ekf_path_length_not_inflated_by_yaw_uncertainty(drifting):
    """Regression (tektite: EKF path 611 m vs 333 m): updates must not kick the unobservable
    yaw / horizontal position through linearisation-artefact cross-covariances."""
    d, att, r = drifting
    assert not att.static_start
    assert np.sqrt(r.cov[-1, 2, 2]) > 1.0            # yaw sigma in radians: the hard case
    a = ate(est_traj(d, r.T_odom_body @ T_BODY_CAM), truth_traj(d), "se3")
    assert abs(a.path_length_m - a.ref_path_length_m) / a.ref_path_length_m < 0.03, (a.path_length_m,
                                                                                      a.ref_path_length_m)


def test_graph_removes_heading_drift(drifting):
    """Regression (tektite: all tag factors rejected): the graph fits the heading drift to the
    tag sightings, so the tag factors agree with the odometry and the solution is accurate."""
    d, _, r = drifting
    sol = PoseGraph(GraphSection(), r.T_odom_body, r.rel_cov, T_BODY_CAM, detections(d),
                    stamp_s=d.frames["stamp_s"].to_numpy()).solve()
    assert abs(sol.yaw_drift_radps + 0.008) < 0.001, sol.yaw_drift_radps
    ref = truth_traj(d)
    a_graph = ate(est_traj(d, sol.T_world_cam), ref, "se3")
    a_ekf = ate(est_traj(d, r.T_odom_body @ T_BODY_CAM), ref, "se3")
    assert a_graph.ate_rmse_m < a_ekf.ate_rmse_m and a_graph.ate_rmse_m < 0.1, (a_graph.ate_rmse_m, a_ekf.ate_rmse_m)
    assert abs(a_graph.path_length_m - a_graph.ref_path_length_m) / a_graph.ref_path_length_m < 0.03
    assert sol.outliers.mean() < 0.05
    assert uncertainty_distance_spearman(sol.sigma_pos_m, sol.T_world_cam[:, :3, 3]) > 0.5
