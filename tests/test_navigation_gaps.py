"""Navigation across one IMU gap with a moving start (issue 17), on synthetic ground truth.

The survey: an FRD-mounted IMU (R_body_imu = Rx(180°)), a DVL yawed 45° on its mount, no static
window (so no static gyro bias), a MEMS turn-on gyro bias of 0.003 rad/s per axis, and one 30 s
IMU gap at 55 % of a ~200 s, 3-petal, 8 m rose with the tag at the centre (tests/nav_synth.py).
Before the per-segment heading model the graph ATE was 0.198 m with the gap against 0.020 m
without it (one drift fitted across the gap, one anchor for the whole survey).
"""
from __future__ import annotations

import numpy as np
import pytest

from nav_synth import T_BODY_CAM, SynthConfig, make_nav_data
from stages.attitude import AttitudeSection, estimate_attitude
from stages.ekf import EkfInputs, EkfSection, imu_segments, run_ekf
from stages.evaluate_trajectory import Traj, ate
from stages.geometry import T_from_xyz_quat, invert_T, make_T, matrix_to_quat_wxyz, yaw_rotation
from stages.graph import (GraphSection, PoseGraph, TagDetections, fit_segment_drifts, fit_yaw_drift,
                          remove_yaw_drift, turn_rate_factor)

GAP_S = 30.0
BIAS_IMU = (0.003, -0.003, 0.003)      # [rad/s] turn-on bias in the IMU frame


def survey(gap: bool, gyro_noise: float = 6.98e-5, seed: int = 1) -> SynthConfig:
    return SynthConfig(radius_m=8.0, petals=3, speed_mps=0.38, static_s=0.0, gyro_bias=BIAS_IMU,
                       gyro_noise=gyro_noise, imu_rpy_deg=(180.0, 0.0, 0.0), dvl_yaw_deg=45.0,
                       imu_gap=(0.55, GAP_S) if gap else None, seed=seed)


def detections(d) -> TagDetections:
    det = d.detections
    fi = np.searchsorted(d.frames["stamp_s"].to_numpy(), det["stamp_s"].to_numpy() - 1e-9)
    T = T_from_xyz_quat(np.stack(det["t_cam_tag"].map(np.asarray)), np.stack(det["q_cam_tag_wxyz"].map(np.asarray)))
    return TagDetections(fi, T, np.stack(det["cov_6x6"].map(lambda c: np.asarray(c).reshape(6, 6))))


def chain(c: SynthConfig):
    """attitude (with the IMU extrinsic) -> EKF (with the DVL extrinsic), default configs."""
    d = make_nav_data(c)
    st = d.imu["stamp_s"].to_numpy()
    att = estimate_attitude(st, d.imu[["gyro_x", "gyro_y", "gyro_z"]].to_numpy(),
                            d.imu[["acc_x", "acc_y", "acc_z"]].to_numpy(), AttitudeSection(), c.T_body_imu)
    inp = EkfInputs(att.stamp_s, att.q_odom_body, att.omega_body, att.gap, d.dvl["stamp_s"].to_numpy(),
                    d.dvl[["vel_x", "vel_y", "vel_z"]].to_numpy(), d.dvl["valid"].to_numpy(bool),
                    d.pressure["stamp_s"].to_numpy(), d.pressure["depth_m"].to_numpy(),
                    d.frames["stamp_s"].to_numpy(), c.T_body_dvl)
    return d, att, run_ekf(inp, EkfSection())


def graph_ate(d, T_world_cam) -> float:
    ts = d.frames["stamp_s"].to_numpy()
    ref = Traj(ts, d.truth_T_world_cam[:, :3, 3], matrix_to_quat_wxyz(d.truth_T_world_cam[:, :3, :3]))
    return ate(Traj(ts, T_world_cam[:, :3, 3], matrix_to_quat_wxyz(T_world_cam[:, :3, :3])), ref, "se3").ate_rmse_m


def solve(d, r, segment="ekf"):
    seg = r.imu_segment if segment == "ekf" else segment
    return PoseGraph(GraphSection(), r.T_odom_body, r.rel_cov, T_BODY_CAM, detections(d),
                     stamp_s=d.frames["stamp_s"].to_numpy(), segment=seg).solve()


@pytest.fixture(scope="module")
def runs():
    return {gap: chain(survey(gap)) for gap in (False, True)}


# -- units ------------------------------------------------------------------------------
def test_imu_segments_label_frames():
    ts = np.array([0.0, 0.1, 0.2, 5.2, 5.3, 9.0, 9.1])
    gap = np.array([False, False, False, True, False, True, False])
    frames = np.array([-1.0, 0.15, 0.2, 1.0, 5.2, 5.25, 7.0, 9.05, 20.0])
    np.testing.assert_array_equal(imu_segments(ts, gap, frames), [0, 0, 0, -1, 1, 1, -1, 2, 2])


def test_turn_rate_factor_zero_at_constant_rate_and_jacobians():
    import gtsam
    from gtsam.symbol_shorthand import X

    w = np.array([0.02, -0.01, 0.15])                       # constant body rate [rad/s]
    dt = (0.3, 0.4)
    R0 = gtsam.Rot3.RzRyRx(0.1, -0.2, 0.3)
    R1 = R0.compose(gtsam.Rot3.Expmap(w * dt[0]))
    R2 = R1.compose(gtsam.Rot3.Expmap(w * dt[1]))
    v = gtsam.Values()
    for i, R in enumerate((R0, R1, R2)):
        v.insert(X(i), gtsam.Pose3(R, np.array([i, 0.5 * i, 0.0])))
    f = turn_rate_factor([X(0), X(1), X(2)], *dt, 0.01)
    assert np.abs(f.unwhitenedError(v)).max() < 1e-9
    # Jacobians of the linearised factor vs central differences of the error (rotation and translation)
    v2 = gtsam.Values()
    for i in range(3):
        v2.insert(X(i), v.atPose3(X(i)).retract(np.array([0.05, -0.03, 0.2 * i, 0.1, 0.0, 0.0])))
    A, _ = f.linearize(v2).jacobian()
    eps = 1e-5
    for j in range(3):
        for a in range(6):
            d = np.zeros(6)
            d[a] = eps
            vp, vm = gtsam.Values(v2), gtsam.Values(v2)
            vp.update(X(j), v2.atPose3(X(j)).retract(d))
            vm.update(X(j), v2.atPose3(X(j)).retract(-d))
            num = (f.unwhitenedError(vp) - f.unwhitenedError(vm)) / (2 * eps) / 0.01   # whitened by σ
            np.testing.assert_allclose(A[:, 6 * j + a], num, rtol=1e-4, atol=1e-6)


def _two_segment_odometry(b0: float, b1: float, step: float):
    """Truth poses of a synthetic survey and odometry whose heading drifts at −b0 before a gap,
    steps by ``step`` across it and drifts at −b1 after it; frames 200-229 lie inside the gap."""
    d = make_nav_data(SynthConfig(petals=3, seed=5))
    ts = d.frames["stamp_s"].to_numpy()
    seg = np.where(np.arange(len(ts)) < 200, 0, 1)
    seg[200:230] = -1
    T = remove_yaw_drift(d.truth_T_world_body, ts, np.array([-b0, -b1]), seg)
    # the unseen turn: rotate everything from the first post-gap frame about that frame
    k = 230
    S = make_T(yaw_rotation(step), np.zeros(3))
    pivot = make_T(np.eye(3), T[k, :3, 3])
    T[k:] = pivot @ S @ invert_T(pivot) @ T[k:]
    return d, ts, seg, T


def test_gap_in_the_middle_of_a_drift_fit_two_biases_recovered():
    b0, b1 = 0.004, -0.002
    d, ts, seg, T = _two_segment_odometry(b0, b1, step=1.1)
    det = detections(d)
    fits = fit_segment_drifts(T, T_BODY_CAM, det, ts, seg, min_span_s=30.0)
    got = {f.segment: f for f in fits}
    assert got[0].source == got[1].source == "fit" and got[-1].source == "gap"
    assert abs(got[0].yaw_drift_radps - b0) < 1e-4, got[0]
    assert abs(got[1].yaw_drift_radps - b1) < 1e-4, got[1]
    assert got[0].anchoring >= 0.9 * got[0].sightings and got[1].anchoring >= 0.9 * got[1].sightings
    # one drift across the gap (the old model) is bent by the step: neither rate is recovered
    s_one = fit_yaw_drift(T, T_BODY_CAM, det, ts, 30.0)
    assert min(abs(s_one - b0), abs(s_one - b1)) > 5e-4, s_one


# -- the survey ---------------------------------------------------------------------
def test_ekf_gap_carries_the_unseen_turn(runs):
    """Across the gap the heading variance summed over the frame intervals is (σ_ω L)²."""
    _, att, r = runs[True]
    assert att.gap.sum() == 1 and not att.static_start
    seg = r.imu_segment
    assert seg.max() == 1 and (seg < 0).sum() > 0
    blind = np.flatnonzero((seg[1:] != seg[:-1]) | (seg[1:] < 0)) + 1
    var = r.rel_cov[blind, 2, 2].sum()
    expect = (EkfSection().gap_yaw_rate_sigma_radps * GAP_S) ** 2
    assert 0.8 * expect < var < 1.25 * expect, (var, expect)
    # outside the gap the odometry stays tight
    assert np.sqrt(np.median(r.rel_cov[1:, 2, 2])) < 0.01


def test_graph_survives_the_gap_and_rejects_no_correct_sighting(runs):
    d0, _, r0 = runs[False]
    d1, _, r1 = runs[True]
    s0, s1 = solve(d0, r0), solve(d1, r1)
    a0, a1 = graph_ate(d0, s0.T_world_cam), graph_ate(d1, s1.T_world_cam)
    assert a1 < 2 * a0 and a0 < 0.04, (a0, a1)          # measured 0.024 vs 0.020 m
    assert s0.outliers.sum() == 0 and s1.outliers.sum() == 0   # every simulated sighting is correct
    # per-segment report: the drift, the sightings that anchor it, the rejected ones
    rep = {s.drift.segment: s for s in s1.segments}
    assert set(rep) == {0, 1, -1}
    assert rep[0].drift.anchoring > 10 and rep[0].drift.source == "fit"
    assert rep[1].drift.sightings > 0 and all(len(s.rejected_frames) == 0 for s in s1.segments)
    assert rep[0].as_dict()["rejected_mahalanobis2"] == []
    # one segment over the whole survey (the old heading model) fails the 2x criterion
    old = solve(d1, r1, segment=None)
    assert graph_ate(d1, old.T_world_cam) > 2 * a0


def test_moving_start_gyro_bias_estimated_online(runs):
    """No static window: the attitude removes no bias, the graph's per-segment heading drift is
    the z-gyro bias estimate. FRD mount: body z = −IMU z, so the heading drifts at −b_z(imu) and the
    fitted correction is +b_z(imu). Tolerance 2e-4 rad/s (7 % of the bias)."""
    for gap in (False, True):
        d, att, r = runs[gap]
        assert not att.static_start and np.allclose(att.gyro_bias, 0.0)
        sol = solve(d, r)
        for s in sol.segments:
            if s.drift.segment >= 0:
                assert abs(s.drift.yaw_drift_radps - BIAS_IMU[2]) < 2e-4, (gap, s.drift)


def test_graph_build_is_deterministic(runs):
    d, _, r = runs[True]
    a, b = solve(d, r), solve(d, r)
    np.testing.assert_array_equal(a.T_world_cam, b.T_world_cam)


@pytest.mark.slow
def test_gap_survey_with_10x_gyro_noise():
    (d0, _, r0), (d1, _, r1) = chain(survey(False, 6.98e-4)), chain(survey(True, 6.98e-4))
    s0, s1 = solve(d0, r0), solve(d1, r1)
    a0, a1 = graph_ate(d0, s0.T_world_cam), graph_ate(d1, s1.T_world_cam)
    assert a1 < 2 * a0, (a0, a1)
    assert s0.outliers.sum() == 0 and s1.outliers.sum() == 0
