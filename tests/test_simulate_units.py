"""Unit tests of the simulator's parts: ray caster vs its slow reference, trajectory, water model."""
from __future__ import annotations

import numpy as np

from stages.simulate.config import DifficultyConfig, LandmarkConfig, SceneConfig, TrajectoryConfig, WaterConfig
from stages.simulate.render import Lighting, cast, cast_reference, shade
from stages.simulate.scene import make_scene
from stages.simulate.trajectory import Trajectory, rosette_polyline


def _scene(seed=0):
    cfg = SceneConfig(margin_m=1.0, texel_m=0.01, coral_density_per_m2=0.3, coral_max_height_m=0.8)
    return make_scene(cfg, LandmarkConfig(), DifficultyConfig(), 1.5, np.random.default_rng(seed))


def test_cast_matches_slow_reference():
    """Fast marcher vs 2 mm march + bisection on oblique rays over coral heads: the same first
    hit within 5 mm for 99 % of rays (differences: silhouette rays where the 2 mm reference
    itself can step over a grazing hit)."""
    scene = _scene()
    rng = np.random.default_rng(1)
    n = 64 * 64
    origin = np.array([0.3, -0.2, 1.8])
    ang = rng.uniform(0, np.deg2rad(65), n)
    az = rng.uniform(0, 2 * np.pi, n)
    dirs = np.stack([np.sin(ang) * np.cos(az), np.sin(ang) * np.sin(az), -np.cos(ang)], -1).reshape(64, 64, 3)
    fast = cast(scene, origin, dirs.astype(np.float32))
    slow = cast_reference(scene, origin, dirs)
    ok = np.isfinite(slow)
    assert ok.mean() > 0.99 and np.isfinite(fast[ok]).mean() > 0.99
    err = np.abs(fast - slow)[ok & np.isfinite(fast)]
    assert np.percentile(err, 99) < 0.005 and np.median(err) < 0.001, (np.median(err), np.percentile(err, 99))
    assert scene.h_max > 0.3  # the test really has relief


def test_rosette_geometry_and_smoothness():
    cfg = TrajectoryConfig(radius_m=5.0, lines=8, lines_flown=4, speed_mps=0.25)
    poly = rosette_polyline(cfg, 5.0)
    assert np.allclose(poly[0], 0) and np.allclose(poly[-1], 0)
    tips = np.linalg.norm(poly[1:-1], axis=1)
    assert np.allclose(tips, 5.0)
    traj = Trajectory(cfg, _scene(), np.random.default_rng(0))
    st = traj.sample(np.arange(0, traj.duration_s, 0.01))
    speed = np.linalg.norm(st.v[:, :2], axis=1)
    assert speed.max() <= cfg.speed_mps * 1.01
    assert np.abs(st.omega_b[:, 2]).max() <= cfg.max_yaw_rate_radps * 1.1
    # heading follows the path: body x axis parallel to the horizontal velocity
    fwd = st.R_wb[:, :2, 0]
    cosang = np.sum(fwd * st.v[:, :2], 1) / np.linalg.norm(fwd, axis=1) / speed
    assert cosang.min() > 0.999
    # twice differentiable: acceleration continuous (no jumps between 10 ms samples)
    assert np.abs(np.diff(st.a, axis=0)).max() < 0.01


def test_water_model_limits():
    """Zero range gives the lit albedo; long range tends to the veiling light B_inf."""
    scene = _scene()
    water = WaterConfig()
    d = np.zeros((1, 2, 3), np.float32)
    d[..., 2] = -1.0
    origin = np.array([1.0, 1.0, 0.0])
    light = Lighting(1.0, np.zeros((2, 3)), 0.0)
    near = shade(scene, water, DifficultyConfig(), light, origin, d, -d, np.array([[1e-6, 1e-6]], np.float32))
    far = shade(scene, water, DifficultyConfig(turbidity=5.0), light, origin, d, -d, np.array([[60.0, 60.0]], np.float32))
    np.testing.assert_allclose(far[0, 0], water.veiling_rgb, rtol=0.02)
    assert np.all(near[0, 0] > 0) and not np.allclose(near[0, 0], far[0, 0])
