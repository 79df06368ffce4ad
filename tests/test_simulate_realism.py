"""Systematic navigation / calibration errors of the simulator (issue 12), each measured back
from the files a survey folder holds: survey.yaml keeps the nominal calibration, the sensor
files and images carry the real (erroneous) one, truth/ the error-free values.

One small survey with exaggerated error sizes (so each is measured well above the noise) is
simulated once per module; tolerances are justified next to each check.
"""
from __future__ import annotations

import hashlib
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
import rawpy
import yaml
from scipy.spatial.transform import Rotation, Slerp

from stages.simulate import load_preset, simulate
from stages.simulate.geometry import quat_wxyz_to_matrix
from stages.simulate.raw import colour_model, develop_reference, srgb_encode
from stages.simulate.sensors import rpy_deg_matrix

ERRORS = {
    "dvl.scale_error": 0.02, "dvl.sound_speed_error": 0.01, "dvl.misalignment_rpy_deg": [1.0, -2.0, 3.0],
    "dvl.outlier_fraction": 0.02, "dvl.outlier_std_mps": 0.3,
    "imu.gyro_scale_error": [0.01, -0.02, 0.03], "imu.gyro_bias_instability_radps": 2e-3,
    "imu.gyro_bias_corr_s": 5.0, "imu.gyro_random_walk": 0.0,
    "camera.extrinsic_error_rpy_deg": [1.0, -1.5, 2.0], "camera.extrinsic_error_m": [0.02, -0.03, 0.04],
    "camera.focal_error": 0.03, "camera.principal_point_error_px": [6.0, -5.0],
    "camera.clock_offset_s": 0.12, "camera.clock_offset_error_s": 0.05, "camera.stamp_jitter_s": 0.004,
}
SMALL = {"camera.width": 480, "camera.height": 270, "max_frames": 6, "reference.points": 500,
         "trajectory.radius_m": 2.0, "trajectory.lines": 2, "scene.margin_m": 1.5, "camera.rate_hz": 2.0}


@pytest.fixture(scope="module")
def survey(tmp_path_factory):
    cfg = load_preset("demo", {**SMALL, **ERRORS})
    out = tmp_path_factory.mktemp("sim") / "err"
    simulate(cfg, out, seed=3)
    return out, cfg


def _nominal(root: Path) -> dict:
    return yaml.safe_load((root / "survey.yaml").read_text())


def test_survey_yaml_keeps_the_nominal_calibration(survey):
    root, cfg = survey
    meta = _nominal(root)
    nominal = load_preset("demo", SMALL)
    from stages.simulate.camera import intrinsics_from_config

    K = intrinsics_from_config(nominal.camera).K
    assert (meta["camera"]["fx"], meta["camera"]["cx"], meta["camera"]["cy"]) == (K[0, 0], K[0, 2], K[1, 2])
    assert meta["extrinsics"]["camera"]["rotation_wxyz"] == list(nominal.camera.extrinsic.rotation_wxyz)
    assert meta["extrinsics"]["dvl"]["rotation_wxyz"] == list(nominal.dvl.extrinsic.rotation_wxyz)
    assert meta["clock_offsets_s"]["camera"] == 0.12  # the nominal offset, not nominal + residual


def _dvl(root: Path):
    m = pd.read_csv(root / "sensors" / "dvl.csv")
    t = pd.read_csv(root / "truth" / "dvl.csv")
    ok = (m.valid == 1) & (t.outlier == 0)
    return m[ok][["vel_x", "vel_y", "vel_z"]].to_numpy(), t[ok][["vel_x", "vel_y", "vel_z"]].to_numpy(), m, t


def test_dvl_scale_factor_from_speed_ratio(survey):
    root, cfg = survey
    meas, true, _, _ = _dvl(root)
    fast = np.linalg.norm(true, axis=1) > 0.1
    k = np.median(np.linalg.norm(meas[fast], axis=1) / np.linalg.norm(true[fast], axis=1))
    # noise 0.4 cm/s + 1 % per ping, ~1000 pings: the median ratio is good to ~0.1 %
    assert k == pytest.approx(1.02 * 1.01, abs=2e-3)


def test_dvl_misalignment_from_velocity_direction(survey):
    root, cfg = survey
    meas, true, _, _ = _dvl(root)
    # Kabsch: meas = k R true  (R = R_err^T: the real DVL frame is the nominal one rotated by R_err)
    U, _, Vt = np.linalg.svd(meas.T @ true)
    R = U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt
    R_err = R.T
    want = rpy_deg_matrix([1.0, -2.0, 3.0])
    # the forward axis is the direction the DVL sees most: its pitch / yaw tilt is measured to ~0.05 deg
    x_est, x_want = R_err[:, 0], want[:, 0]
    assert np.degrees(np.arccos(np.clip(x_est @ x_want, -1, 1))) < 0.1
    # roll (about the forward axis) only from the small lateral / vertical velocities: ~0.5 deg
    assert np.degrees(Rotation.from_matrix(R_err.T @ want).magnitude()) < 1.0


def test_dvl_outliers_flagged_valid_and_counted(survey):
    root, cfg = survey
    _, _, m, t = _dvl(root)
    out = t.outlier.to_numpy() == 1
    assert out.sum() > 10 and (m.valid.to_numpy()[out] == 1).all()
    dev = np.abs(m[["vel_x", "vel_y", "vel_z"]].to_numpy()[out] - 1.03 * t[["vel_x", "vel_y", "vel_z"]].to_numpy()[out])
    assert np.median(dev) > 0.1  # 0.3 m/s std outliers vs 1 cm/s noise


def test_gyro_scale_and_bias_instability(survey):
    root, cfg = survey
    m = pd.read_csv(root / "sensors" / "imu.csv")
    t = pd.read_csv(root / "truth" / "imu.csv")
    for i, (ax, s) in enumerate(zip("xyz", (0.01, -0.02, 0.03))):
        g = m[f"gyro_{ax}"].to_numpy() - t[f"bg_{ax}"].to_numpy()
        w = t[f"gyro_{ax}"].to_numpy()
        k = (g @ w) / (w @ w)
        # white noise 7e-4 rad/s per sample over ~10^4 samples; x/y rates are small (~0.02 rad/s)
        assert k == pytest.approx(1 + s, abs=3e-3 if ax == "z" else 6e-3), ax
    b = t[["bg_x", "bg_y", "bg_z"]].to_numpy()  # random walk off: turn-on bias + Gauss-Markov part
    gm = b - b.mean(0)
    # stationary GM with std 2e-3 rad/s, tau 5 s over ~100 s: sample std within ~30 %
    assert np.std(gm) == pytest.approx(2e-3, rel=0.35)
    lag = int(5.0 * cfg.imu.rate_hz)
    rho = np.mean([np.corrcoef(gm[:-lag, i], gm[lag:, i])[0, 1] for i in range(3)])
    assert rho == pytest.approx(np.exp(-1), abs=0.2)  # autocorrelation at lag tau = e^-1


def test_camera_extrinsic_error_from_truth_poses(survey):
    root, cfg = survey
    body = pd.read_csv(root / "truth" / "body.csv")
    cam = pd.read_csv(root / "truth" / "trajectory.csv")
    q = body[["qw", "qx", "qy", "qz"]].to_numpy()
    slerp = Slerp(body.stamp_s.to_numpy(), Rotation.from_quat(q[:, [1, 2, 3, 0]]))
    nominal = cfg.camera.extrinsic
    R_bc_nom = quat_wxyz_to_matrix(nominal.rotation_wxyz)
    for _, r in cam.iterrows():
        R_wb = slerp([r.stamp_s]).as_matrix()[0]
        p_wb = np.array([np.interp(r.stamp_s, body.stamp_s, body[c]) for c in "xyz"])
        R_wc = quat_wxyz_to_matrix(r[["qw", "qx", "qy", "qz"]].to_numpy(float))
        R_bc = R_wb.T @ R_wc
        t_bc = R_wb.T @ (r[["x", "y", "z"]].to_numpy(float) - p_wb)
        err = Rotation.from_matrix(R_bc_nom.T @ R_bc)
        want = Rotation.from_matrix(rpy_deg_matrix([1.0, -1.5, 2.0]))
        assert np.degrees((want.inv() * err).magnitude()) < 0.01  # 100 Hz interpolation of a slow motion
        np.testing.assert_allclose(t_bc - np.asarray(nominal.translation), [0.02, -0.03, 0.04], atol=1e-3)


def test_camera_clock_offset_and_reference_on_camera_clock(survey):
    root, cfg = survey
    fr = pd.read_csv(root / "truth" / "frames.csv", dtype={"stamp_ns": np.int64})
    names = sorted(int(p.stem) for p in (root / "images").glob("*.dng"))
    assert names == fr.stamp_ns.tolist()
    d = fr.stamp_s.to_numpy() - fr.stamp_ns.to_numpy() / 1e9  # true - camera clock
    # 6 frames, 4 ms jitter: the mean is good to ~4 ms
    assert np.mean(d) == pytest.approx(0.12 + 0.05, abs=0.008)
    assert 0.0005 < np.std(d) < 0.012
    ref = pd.read_csv(root / "reference" / "trajectory.csv", dtype={"stamp_s": str})
    assert ref.stamp_s.tolist() == [f"{s // 10**9}.{s % 10**9:09d}" for s in fr.stamp_ns]  # the names' stamps exactly
    truth = pd.read_csv(root / "truth" / "trajectory.csv")
    np.testing.assert_allclose(truth.stamp_s, fr.stamp_s, atol=1e-6)  # truth on the common clock
    assert truth.image.tolist() == [f"{s}.dng" for s in fr.stamp_ns]  # and names its frame


def test_images_follow_the_real_intrinsics(survey):
    """The tag corners detected in the RAW frames lie where the REAL K projects them, not survey.yaml's."""
    root, cfg = survey
    from stages.simulate.camera import intrinsics_from_config, perturbed_intrinsics, project

    nom = intrinsics_from_config(cfg.camera)
    real = perturbed_intrinsics(nom, cfg.camera.focal_error, cfg.camera.principal_point_error_px)
    col = colour_model(cfg.water)
    fr = pd.read_csv(root / "truth" / "frames.csv", dtype={"stamp_ns": np.int64})
    tr = pd.read_csv(root / "truth" / "trajectory.csv")
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11))
    s = cfg.landmark.size_m / 2
    corners_w = np.array([[-s, s, 0], [s, s, 0], [s, -s, 0], [-s, -s, 0]])
    e_real, e_nom = [], []
    for i in fr.index[fr.tag_visible == 1]:
        with rawpy.imread(str(root / "images" / f"{fr.stamp_ns[i]}.dng")) as r:
            lin = develop_reference(r.raw_image_visible.copy(), cfg.camera.black_level_dn,
                                    (1 << cfg.camera.bit_depth) - 1, col)
        grey = cv2.cvtColor((srgb_encode(lin) * 255).astype(np.uint8), cv2.COLOR_RGB2GRAY)
        c, ids, _ = det.detectMarkers(grey)
        if ids is None:
            continue
        R_wc = quat_wxyz_to_matrix(tr.loc[i, ["qw", "qx", "qy", "qz"]].to_numpy(float))
        pc = (corners_w - tr.loc[i, ["x", "y", "z"]].to_numpy(float)) @ R_wc
        uv = c[0].reshape(4, 2)
        e_real.append(np.abs(project(real, pc) - uv).max())
        e_nom.append(np.abs(project(nom, pc) - uv).max())
    assert len(e_real) >= 2
    # 3 % focal + 6 px principal point move the corners by > 5 px; detection is good to ~1 px
    assert np.median(e_real) < 1.5 and max(e_real) < 2.5 and min(e_nom) > 4.0


def _digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_identical_and_sources_independent(tmp_path):
    """Same seed -> identical files; switching one error source off changes no other stream."""
    tiny = {**SMALL, **ERRORS, "max_frames": 2, "camera.width": 96, "camera.height": 54, "reference.points": 50}
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    simulate(load_preset("demo", tiny), a, seed=5)
    simulate(load_preset("demo", tiny), b, seed=5)
    assert _digest(a) == _digest(b)
    simulate(load_preset("demo", {**tiny, "dvl.outlier_fraction": 0.0}), c, seed=5)
    da, dc = _digest(a), _digest(c)
    assert da["sensors/dvl.csv"] != dc["sensors/dvl.csv"]
    for f in ("sensors/imu.csv", "sensors/pressure.csv", "truth/imu.csv", "truth/trajectory.csv"):
        assert da[f] == dc[f], f
    assert [k for k in da if k.startswith("images/")] == [k for k in dc if k.startswith("images/")]


def test_bottom_lock_from_beam_geometry(tmp_path):
    """Beams shorter than beam_min_range_m lose the echo: at 2 m altitude the 30 deg beams' slant
    range is ~2.3 m, so a 3 m minimum loses lock everywhere, a 0.3 m one nowhere on gentle relief."""
    from stages.simulate.scene import make_scene
    from stages.simulate.sensors import simulate_dvl
    from stages.simulate.simulate import _STREAMS
    from stages.simulate.trajectory import Trajectory

    def lock(**kw):
        cfg = load_preset("demo", {**SMALL, "dvl.bottom_lock_model": True,
                                   "scene.coral_density_per_m2": 0.0, **kw})
        r = [np.random.default_rng(s) for s in np.random.SeedSequence(0).spawn(len(_STREAMS))]
        scene = make_scene(cfg.scene, cfg.landmark, cfg.difficulty, cfg.trajectory.radius_m, r[0], tag_px_per_cell=4)
        traj = Trajectory(cfg.trajectory, scene, r[1])
        d = simulate_dvl(traj, scene, cfg.dvl, 0.0, r[3], np.random.default_rng(1))
        return d

    ok = lock()
    assert ok.in_lock.all() and ok.valid.mean() > 0.95
    lost = lock(**{"dvl.beam_min_range_m": 3.0})
    assert not lost.in_lock.any() and not lost.valid.any() and not lost.vel.any()


CURRENT = {"water.current_mps": [0.12, -0.06], "water.current_variation_mps": 0.03, "water.current_period_s": 40.0}


def _yaw(q_wxyz: np.ndarray) -> np.ndarray:
    R = Rotation.from_quat(q_wxyz[:, [1, 2, 3, 0]]).as_matrix()
    return np.arctan2(R[:, 1, 0], R[:, 0, 0])  # body x (forward) in the world


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def test_water_current_crab_angle_from_the_files(tmp_path):
    """With a current the heading follows the velocity through the water (v - c), not the course over
    ground; the bottom-track DVL still reports the velocity over ground, now with a sideslip."""
    tiny = {**SMALL, "max_frames": 2, "camera.width": 96, "camera.height": 54, "reference.points": 50}
    still, wet = tmp_path / "still", tmp_path / "wet"
    simulate(load_preset("demo", tiny), still, seed=2)
    simulate(load_preset("demo", {**tiny, **CURRENT}), wet, seed=2)
    assert not (still / "truth" / "water_current.csv").exists()
    body, cur = pd.read_csv(wet / "truth" / "body.csv"), pd.read_csv(wet / "truth" / "water_current.csv")
    np.testing.assert_allclose(cur.stamp_s, body.stamp_s, atol=1e-6)   # both at the IMU instants
    c = cur[["current_x", "current_y"]].to_numpy()
    dev = c - [0.12, -0.06]
    assert np.abs(dev).max() <= 0.03 + 1e-6 and np.abs(dev).max() > 0.01   # mean + amplitude 3 cm/s
    v = body[["vx", "vy"]].to_numpy()
    fast = np.linalg.norm(v, axis=1) > 0.15
    q = body[["qw", "qx", "qy", "qz"]].to_numpy()
    yaw = _yaw(q)
    # nose into the relative flow, u = v - w c; w = s^4 / (s^4 + s0^4), s0 = 0.7 |c|max (course when slow)
    s2, s04 = (v ** 2).sum(1), (0.7 * np.hypot(0.12 + 0.03, 0.06 + 0.03)) ** 4
    u = v - (s2 * s2 / (s2 * s2 + s04))[:, None] * c
    assert np.abs(_wrap(yaw - np.arctan2(u[:, 1], u[:, 0]))).max() < 1e-3
    cruise = np.linalg.norm(v, axis=1) > 0.24
    assert np.abs(_wrap(yaw - np.arctan2(*(v - c)[:, ::-1].T)))[cruise].max() < np.radians(4)  # ~through the water
    # the body rates (what the gyro integrates) are the derivative of that attitude: 100 Hz differences
    R = Rotation.from_quat(q[:, [1, 2, 3, 0]])
    w_fd = (R[:-1].inv() * R[1:]).as_rotvec() / np.diff(body.stamp_s.to_numpy())[:, None]
    w_mid = 0.5 * (body[["wx", "wy", "wz"]].to_numpy()[1:] + body[["wx", "wy", "wz"]].to_numpy()[:-1])
    print(f"body-rate error {np.abs(w_fd - w_mid).max():.2e} rad/s")
    assert np.abs(w_fd - w_mid).max() < 2e-3
    crab = np.abs(_wrap(yaw - np.arctan2(v[:, 1], v[:, 0])))[fast]
    # |c| ~0.13 m/s against a ground speed of 0.15-0.25 m/s: crab angles of tens of degrees
    assert np.degrees(np.median(crab)) > 5
    still_body = pd.read_csv(still / "truth" / "body.csv")
    crab0 = np.abs(_wrap(_yaw(still_body[["qw", "qx", "qy", "qz"]].to_numpy())
                         - np.arctan2(still_body.vy, still_body.vx)))[np.hypot(still_body.vx, still_body.vy) > 0.15]
    assert np.degrees(crab0.max()) < 0.1                                   # still water: no crab
    # bottom track: measured = velocity over ground (demo: 0.4 cm/s + 1 % noise), sideslip in body y
    m, t = pd.read_csv(wet / "sensors" / "dvl.csv"), pd.read_csv(wet / "truth" / "dvl.csv")
    ok = m.valid == 1
    assert np.median(np.abs(m.vel_y[ok] - t.vel_y[ok])) < 0.01
    assert np.median(np.abs(t.vel_y[ok])) > 0.03 and np.median(np.abs(pd.read_csv(still / "truth" / "dvl.csv").vel_y)) < 0.01


def test_dvl_water_track_fallback_reports_velocity_through_the_water():
    """Bottom lock lost everywhere (3 m minimum beam range at 2 m altitude): with the fallback every
    ping reports the DVL's velocity through the water, (v_ground - current) in the DVL frame."""
    from stages.simulate.scene import make_scene
    from stages.simulate.sensors import simulate_dvl
    from stages.simulate.simulate import _STREAMS, error_rngs
    from stages.simulate.trajectory import Trajectory, WaterCurrent

    cfg = load_preset("demo", {**SMALL, **CURRENT, "dvl.bottom_lock_model": True, "dvl.beam_min_range_m": 3.0,
                               "dvl.invalid_fraction": 0.0, "scene.coral_density_per_m2": 0.0})
    r = [np.random.default_rng(s) for s in np.random.SeedSequence(0).spawn(len(_STREAMS))]
    scene = make_scene(cfg.scene, cfg.landmark, cfg.difficulty, cfg.trajectory.radius_m, r[0], tag_px_per_cell=4)
    traj = Trajectory(cfg.trajectory, scene, r[1], WaterCurrent.from_config(cfg.water, error_rngs(0)["current"]))
    off = simulate_dvl(traj, scene, cfg.dvl, 0.0, np.random.default_rng(4), np.random.default_rng(1))
    assert not off.valid.any() and off.water_track is None
    on = simulate_dvl(traj, scene, cfg.dvl.model_copy(update={"water_track_fallback": True}), 0.0,
                      np.random.default_rng(4), np.random.default_rng(1))
    assert on.valid.all() and on.water_track.all() and not on.in_lock.any()
    st = traj.sample(on.t_true)
    r_bd = np.asarray(cfg.dvl.extrinsic.translation)
    v_w = st.v + np.einsum("tij,tj->ti", st.R_wb, np.cross(st.omega_b, r_bd))
    want = np.einsum("tji,tj->ti", st.R_wb, v_w - traj.current.velocity(on.t_true))  # DVL = body axes here
    err = np.linalg.norm(on.vel - want, axis=1)
    assert np.median(err) < 0.012                        # noise: 0.4 cm/s + 1 % of |v| per axis
    assert np.median(np.linalg.norm(on.vel - on.vel_true, axis=1)) > 0.08   # |current| ~0.13 m/s off the ground velocity
