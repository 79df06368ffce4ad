"""The ReefMapGS loop's pure pieces: tracking, growth from depth, the pose bridge, the
re-solve rule, rings, the map state and the 3DGS PLY."""
from __future__ import annotations

import numpy as np
import pytest
import torch

import splat_synth as S
from stages.render import render
from stages.splat import bridge
from stages.splat.frames import camera_from_K, downscale_camera, downscale_image
from stages.splat.gaussians import GaussianMap, LearningRates, init_arrays, voxel_downsample
from stages.splat.losses import depth_tv, l1, map_loss
from stages.splat.mapping import MapParams, densify_and_prune, grow_from_depth, optimise, sample_frames
from stages.splat.ply import PLY_PROPERTIES, from_ply_fields, to_ply_fields
from stages.splat.rings import assign_rings, ring_table, rule_sigmas, should_resolve
from stages.splat.track import (TrackParams, _image_jacobian, _LocalMap, _pose, _subset, _track_gn, abort_bounds,
                                local_map, rejection_counts, rejection_kind, track_frame)
from storage import formats
from storage.errors import StageError

LR = LearningRates(1e-3, 5e-3, 5e-2, 2.5e-3)


@pytest.fixture(scope="module")
def scene():
    return S.tracking_scene()


def _errors(T_cam_world: np.ndarray, T_world_cam_true: np.ndarray) -> tuple[float, float]:
    Tw = np.linalg.inv(T_cam_world)
    R = Tw[:3, :3].T @ T_world_cam_true[:3, :3]
    return (float(np.linalg.norm(Tw[:3, 3] - T_world_cam_true[:3, 3])),
            float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))))


@pytest.mark.parametrize("jacobian", ["render", "image"])
@pytest.mark.parametrize("x0", [[0.03, -0.02, 0.01, 0.02], [0.15, -0.1, 0.0, 0.03]])
def test_tracking_recovers_a_perturbed_pose_against_a_known_map(scene, x0, jacobian):
    arr, T, f = scene
    T0 = _pose(T, np.array(x0), "xyz_yaw")            # the pose moved by x0 (m, rad of yaw)
    assert _errors(T0, T)[0] > 0.03
    r = track_frame(S.gaussians_of(arr), f.camera, T0, f.rgb, torch.zeros(3),
                    TrackParams(min_pixels=100, backend="cpu", dof="xyz_yaw", jacobian=jacobian))
    pos, deg = _errors(r.T_cam_world, T)
    assert r.accepted and r.reason == ""
    assert pos < 2e-3 and deg < 0.05                   # measured: < 1e-4 m, 1e-4 deg
    assert r.loss_final < 0.1 * r.loss_initial
    assert r.correction_m == pytest.approx(np.linalg.norm(x0[:3]), rel=0.05)


@pytest.mark.parametrize("dof", ["xy_yaw", "xyz_yaw"])
def test_image_jacobian_matches_forward_differences_of_renders(scene, dof):
    """The image-gradient Jacobian (one render) against forward differences of renders, column by
    column, on the pixels it is defined at (measured: correlation 0.981-0.993, scale 0.89-0.93: the
    central difference of the 0.3 px low-passed render is a little flatter)."""
    arr, T, f = scene
    g = S.gaussians_of(arr)
    T_wc0 = np.linalg.inv(T)
    n = 3 if dof == "xy_yaw" else 4
    out = render(g, f.camera, torch.as_tensor(T, dtype=torch.float32), torch.zeros(3), backend="cpu")
    J, inner = _image_jacobian(out.color, out.alpha, out.depth, f.camera, T_wc0, np.zeros(n), dof, 0.95)
    assert J.shape == (3 * int(inner.sum()), n)
    assert 0.8 * inner.numel() < int(inner.sum()) < int((out.alpha > 0.95).sum())   # interior of the covered pixels
    for k in range(n):
        e = np.zeros(n)
        e[k] = 1e-3
        o = render(g, f.camera, torch.as_tensor(_pose(T_wc0, e, dof), dtype=torch.float32), torch.zeros(3),
                   backend="cpu")
        fd = ((o.color - out.color).double() / 1e-3)[inner].reshape(-1)
        ji = J[:, k]
        assert float(torch.corrcoef(torch.stack([fd, ji]))[0, 1]) > 0.97
        assert 0.8 < float(ji @ fd / (fd @ fd)) < 1.1


def test_image_jacobian_excludes_uncovered_pixels_and_their_neighbours(scene):
    arr, T, f = scene
    out = render(S.gaussians_of(arr), f.camera, torch.as_tensor(T, dtype=torch.float32), torch.zeros(3),
                 backend="cpu")
    alpha = out.alpha.clone()
    alpha[10, 20] = 0.0                                      # one uncovered pixel inside the view
    _, inner = _image_jacobian(out.color, alpha, out.depth, f.camera, np.linalg.inv(T), np.zeros(3), "xy_yaw", 0.95)
    assert not inner[10, 20] and not inner[9, 20] and not inner[11, 20] and not inner[10, 19] and not inner[10, 21]
    assert inner[12, 22]
    assert not inner[0].any() and not inner[:, -1].any()     # no central difference at the border


def test_xy_yaw_tracking_keeps_z_and_recovers_x_y_yaw(scene):
    arr, T, f = scene
    T0 = _pose(T, np.array([0.05, -0.04, 0.03]), "xy_yaw")
    r = track_frame(S.gaussians_of(arr), f.camera, T0, f.rgb, torch.zeros(3),
                    TrackParams(min_pixels=100, backend="cpu", dof="xy_yaw"))
    pos, deg = _errors(r.T_cam_world, T)
    assert r.accepted and pos < 2e-3 and deg < 0.05
    assert np.linalg.inv(r.T_cam_world)[2, 3] == pytest.approx(T[2, 3], abs=1e-9)   # z is never touched


@pytest.mark.parametrize("dof,x0,max_step_m", [("xy_yaw", [0.06, -0.05, 0.03], 0.5),
                                               ("xyz_yaw", [0.04, 0.03, -0.02, -0.02], 0.5),
                                               ("xyz_yaw", [0.06, 0.0, 0.0, 0.0], 0.02)])  # LM leaves the limits
def test_tracking_on_the_local_map_gives_the_whole_map_result(dof, x0, max_step_m):
    """A site-sized map (8 m x 8 m, 40k Gaussians), a frame that sees ~1 m of it: tracking renders only the
    local map; renders within the local map's limits equal the whole map's to float rounding, and here the
    tracking result is bit-identical (elsewhere rounding can move LM's end point by < 1 mm)."""
    torch.set_num_threads(2)
    arr = S.floor(spacing=0.04, half=4.0, freq=6.0)
    T = S.T_world_cam(1.2, -0.7, 1.5)
    f = S.make_frame(arr, T, backend="cpu")
    g = S.gaussians_of(arr)
    T0 = _pose(T, np.array(x0), dof)
    idx = local_map(g, f.camera, T0, min(max_step_m, 0.25), 5.0)   # the limits _track_gn uses
    assert idx is not None and len(idx) < 0.35 * g.num
    p = TrackParams(min_pixels=100, backend="cpu", dof=dof, max_step_m=max_step_m)
    a = _track_gn(g, f.camera, T0, f.rgb, torch.zeros(3), p, cull=True)
    b = _track_gn(g, f.camera, T0, f.rgb, torch.zeros(3), p, cull=False)
    np.testing.assert_array_equal(a.T_cam_world, b.T_cam_world)
    assert (a.loss_initial, a.loss_final, a.iterations, a.pixels, a.accepted) == \
        (b.loss_initial, b.loss_final, b.iterations, b.pixels, b.accepted)
    assert a.accepted == (max_step_m > 0.1)
    # renders at random poses within the local map's limits (both levels) match the whole map's
    rng = np.random.default_rng(1)
    sub = _subset(g, idx)
    lim = min(max_step_m, 0.25)
    for _ in range(6):
        dx = np.array([*rng.uniform(-lim, lim, 2) / np.sqrt(2), np.radians(rng.uniform(-4.9, 4.9))])
        Tx = torch.as_tensor(_pose(np.linalg.inv(T0), dx, "xy_yaw"), dtype=torch.float32)
        for cam in (f.camera, downscale_camera(f.camera, 2)):
            full = render(g, cam, Tx, torch.zeros(3), backend="cpu")
            loc = render(sub, cam, Tx, torch.zeros(3), backend="cpu")
            assert float((full.color - loc.color).abs().max()) < 1e-6
            assert float((full.alpha - loc.alpha).abs().max()) < 1e-6
    # every Gaussian left out is invisible from the limits: rendered alone at the initial pose, nothing
    out = np.setdiff1d(np.arange(g.num), idx.numpy())
    rest = _subset(g, torch.as_tensor(out))
    assert float(render(rest, f.camera, torch.as_tensor(T0, dtype=torch.float32), torch.zeros(3),
                        backend="cpu").alpha.max()) == 0.0


def test_a_solve_that_leaves_the_local_map_rebuilds_it_where_it_is():
    """A 7 deg yaw error, beyond the local map's 5 deg: the solve rebuilds the local map around its
    current pose instead of rendering the whole map, the renders there equal the whole map's, and the
    tracked pose is the whole map's to well below a millimetre."""
    torch.set_num_threads(2)
    arr = S.floor(spacing=0.04, half=4.0, freq=6.0)
    T = S.T_world_cam(1.2, -0.7, 1.5)
    f = S.make_frame(arr, T, backend="cpu")
    g = S.gaussians_of(arr)
    T0 = _pose(T, np.array([0.02, -0.01, np.radians(7.0)]), "xy_yaw")
    lm = _LocalMap(g, f.camera, T0, "xy_yaw", 0.25, 5.0)
    first = lm.at(np.zeros(3))
    assert lm.builds == 1 and lm.at(np.array([0.1, -0.2, np.radians(4.9)])) is first   # within the limits
    x = np.array([-0.02, 0.01, np.radians(-6.0)])                  # beyond them: rebuilt there
    moved = lm.at(x)
    assert lm.builds == 2 and moved is not first and moved.num < 0.35 * g.num
    for dx in (np.zeros(3), np.array([0.15, 0.1, np.radians(-4.0)]), np.array([-0.2, 0.0, np.radians(4.5)])):
        assert lm.at(x + dx) is moved
        Tx = torch.as_tensor(_pose(np.linalg.inv(T0), x + dx, "xy_yaw"), dtype=torch.float32)
        full = render(g, f.camera, Tx, torch.zeros(3), backend="cpu")
        loc = render(moved, f.camera, Tx, torch.zeros(3), backend="cpu")
        assert float((full.color - loc.color).abs().max()) < 1e-6
        assert float((full.alpha - loc.alpha).abs().max()) < 1e-6
    p = TrackParams(min_pixels=100, backend="cpu", dof="xy_yaw")
    a = _track_gn(g, f.camera, T0, f.rgb, torch.zeros(3), p, cull=True)
    b = _track_gn(g, f.camera, T0, f.rgb, torch.zeros(3), p, cull=False)
    assert a.accepted and b.accepted and a.correction_deg > 5.0
    pos, deg = _errors(a.T_cam_world, np.linalg.inv(b.T_cam_world))
    assert pos < 1e-4 and deg < 1e-3
    assert _errors(a.T_cam_world, T)[0] < 2e-3


def test_tracking_rejects_a_frame_the_map_does_not_cover(scene):
    arr, T, f = scene
    far = S.T_world_cam(30.0, 0.0, 1.5)                # the floor is out of view
    r = track_frame(S.gaussians_of(arr), f.camera, np.linalg.inv(far), f.rgb, torch.zeros(3),
                    TrackParams(min_pixels=100, backend="cpu"))
    assert not r.accepted and "track_min_pixels" in r.reason
    assert rejection_kind(r.reason) == "coverage"
    np.testing.assert_array_equal(r.T_cam_world, np.linalg.inv(far))


def test_tracking_rejects_an_implausibly_large_correction(scene):
    arr, T, f = scene
    T0 = _pose(T, np.array([0.06, 0.0, 0.0, 0.0]), "xyz_yaw")
    r = track_frame(S.gaussians_of(arr), f.camera, T0, f.rgb, torch.zeros(3),
                    TrackParams(min_pixels=100, backend="cpu", max_step_m=0.02))
    assert not r.accepted and "track_max_step_m" in r.reason
    assert rejection_kind(r.reason) == "step"
    np.testing.assert_array_equal(r.T_cam_world, T0)   # the graph pose stands


def test_tracking_abandons_a_solve_that_passes_the_abort_limits(scene):
    """The solve heads for a 6 cm correction that max_step_m 2 cm rejects anyway: with the abort at
    2 x 2 cm it stops once past 4 cm, with fewer iterations, and the graph pose stands."""
    arr, T, f = scene
    T0 = _pose(T, np.array([0.06, 0.0, 0.0, 0.0]), "xyz_yaw")
    p = TrackParams(min_pixels=100, backend="cpu", dof="xyz_yaw", max_step_m=0.02)
    full = track_frame(S.gaussians_of(arr), f.camera, T0, f.rgb, torch.zeros(3), p)
    cut = track_frame(S.gaussians_of(arr), f.camera, T0, f.rgb, torch.zeros(3), abort_bounds(p, 2.0))
    assert not full.accepted and "track_max_step_m" in full.reason
    assert not cut.accepted and cut.reason.startswith("abandoned at iteration")
    assert "0.040 m / 20.0 deg" in cut.reason
    assert rejection_kind(cut.reason) == "abandoned" and rejection_kind(full.reason) == "step"
    assert cut.correction_m > 0.04                    # (the coarse level overshoots to 6.6 cm)
    assert cut.iterations < full.iterations
    np.testing.assert_array_equal(cut.T_cam_world, T0)


def test_the_abort_limits_leave_a_solve_within_them_unchanged(scene):
    arr, T, f = scene
    T0 = _pose(T, np.array([0.05, -0.04, 0.03]), "xy_yaw")
    p = TrackParams(min_pixels=100, backend="cpu", dof="xy_yaw")
    a = track_frame(S.gaussians_of(arr), f.camera, T0, f.rgb, torch.zeros(3), p)
    b = track_frame(S.gaussians_of(arr), f.camera, T0, f.rgb, torch.zeros(3), abort_bounds(p, 2.0, 0.03, 3.0))
    assert a.accepted and b.accepted
    np.testing.assert_array_equal(a.T_cam_world, b.T_cam_world)
    assert (a.iterations, a.loss_final) == (b.iterations, b.loss_final)


def test_abort_bounds_are_a_multiple_of_what_can_be_accepted():
    p = TrackParams(max_step_m=0.5, max_step_deg=10.0)
    b = abort_bounds(p, 2.0, 0.03, 3.0)               # the gate (3 x 0.03 m) is tighter than max_step_m
    assert (b.abort_m, b.abort_deg) == (pytest.approx(0.18), 20.0)
    b = abort_bounds(p, 2.0, 0.5, 3.0)                # max_step_m is tighter than the gate
    assert (b.abort_m, b.abort_deg) == (1.0, 20.0)
    for sig, k in [(float("nan"), 3.0), (0.03, 0.0)]:  # no σ, or the gate off: max_step_m alone
        assert abort_bounds(p, 2.0, sig, k).abort_m == 1.0
    off = abort_bounds(p, 0.0, 0.03, 3.0)
    assert off.abort_m == float("inf") and off.abort_deg == float("inf")


def test_an_abort_factor_below_one_is_refused():
    from stages.splat.config import SplatSection

    with pytest.raises(ValueError, match="abort_factor 0.5 would abandon solves that can still be accepted"):
        SplatSection(track={"abort_factor": 0.5})
    assert SplatSection(track={"abort_factor": 0}).track.abort_factor == 0
    assert SplatSection(track={"abort_factor": 1.5}).track.abort_factor == 1.5


def test_adam_tracking_reduces_the_loss(scene):
    arr, T, f = scene
    T0 = _pose(T, np.array([0.02, -0.01, 0.0, 0.0]), "xyz_yaw")
    r = track_frame(S.gaussians_of(arr), f.camera, T0, f.rgb, torch.zeros(3),
                    TrackParams(iterations=30, min_pixels=100, backend="cpu", optimizer="adam", downscale=1))
    assert r.loss_final < r.loss_initial and r.iterations > 1


def test_downscale_keeps_the_pixel_centre_convention():
    cam = camera_from_K(S.K, S.W, S.H)
    assert (cam.cx, cam.cy) == (S.K[0, 2] + 0.5, S.K[1, 2] + 0.5)
    c2 = downscale_camera(cam, 2)
    assert (c2.width, c2.height, c2.cx, c2.fx) == (S.W // 2, S.H // 2, cam.cx / 2, cam.fx / 2)
    img = torch.arange(4 * 6 * 3, dtype=torch.float32).reshape(4, 6, 3)
    lo = downscale_image(img, 2)
    assert lo.shape == (2, 3, 3) and lo[0, 0, 0] == img[:2, :2, 0].mean()


def test_grow_from_depth_adds_gaussians_only_where_alpha_is_low(scene):
    arr, T, f = scene
    half = {k: v[arr["means"][:, 0] < 0.1] for k, v in arr.items()}   # the map covers x < 0.1 m only
    g = GaussianMap(half, LR)
    n0 = g.num
    added = grow_from_depth(g, f, T, 0.5, 2, 0.02, 0.1, 3, torch.zeros(3), "cpu")
    assert added > 0
    new = g.arrays()["means"][n0:]
    assert (new[:, 0] > 0.05).all()                     # only in the empty half
    assert np.abs(new[:, 2]).max() < 0.01               # on the floor, from the metric depth
    full = GaussianMap(arr, LR)
    assert grow_from_depth(full, f, T, 0.5, 2, 0.02, 0.1, 3, torch.zeros(3), "cpu") == 0


def test_bridge_round_trips_and_matches_gtsam_retract():
    import gtsam

    from stages.render.se3 import se3_exp

    rng = np.random.default_rng(3)
    T_wc = S.T_world_cam(0.3, -0.2, 2.0)
    for _ in range(5):
        delta = rng.normal(0, 0.05, 6)
        xi = bridge.render_delta_to_graph_tangent(delta)
        np.testing.assert_allclose(bridge.graph_tangent_to_render_delta(xi), delta)
        # T_cam_world' = Exp(delta) T_cam_world  <=>  X' = X.retract(xi) on T_world_cam
        T_cw1 = se3_exp(torch.tensor(delta)).numpy() @ np.linalg.inv(T_wc)
        X1 = gtsam.Pose3(T_wc).expmap(xi) if hasattr(gtsam.Pose3, "expmap") else gtsam.Pose3(T_wc).retract(xi)
        np.testing.assert_allclose(X1.matrix(), np.linalg.inv(T_cw1), atol=1e-9)
    C = np.diag(np.arange(1.0, 7.0))
    Cg = bridge.render_cov_to_graph_cov(C)
    np.testing.assert_allclose(np.diag(Cg), [4, 5, 6, 1, 2, 3])
    np.testing.assert_allclose(bridge.sigma3dgs(0.01, 0.02), [0.01] * 3 + [0.02] * 3)


@pytest.mark.parametrize("dof", ["xy_yaw", "xyz_yaw", "se3"])
def test_tracked_parameters_map_to_the_graph_tangent(dof):
    """xi = A x to first order: tracking's world translation / rotation about the centre against
    GTSAM's Logmap(X0⁻¹ X1) of the same pose change; A's columns are orthonormal."""
    import gtsam

    rng = np.random.default_rng(5)
    R = S.T_world_cam(0.0, 0.0)[:3, :3] @ gtsam.Rot3.RzRyRx(0.2, -0.1, 0.7).matrix()
    T_wc0 = np.eye(4)
    T_wc0[:3, :3], T_wc0[:3, 3] = R, [0.4, -0.3, 1.8]
    n = {"xy_yaw": 3, "xyz_yaw": 4, "se3": 6}[dof]
    A = bridge.tracked_to_graph_jacobian(dof, R)
    assert A.shape == (6, n)
    np.testing.assert_allclose(A.T @ A, np.eye(n), atol=1e-12)
    for _ in range(3):
        x = rng.normal(0, 1e-4, n)
        X1 = np.linalg.inv(_pose(T_wc0, x, dof))
        xi = gtsam.Pose3.Logmap(gtsam.Pose3(T_wc0).between(gtsam.Pose3(X1)))
        np.testing.assert_allclose(xi, A @ x, atol=1e-7)         # second-order terms: |x|² ~ 1e-8
    with pytest.raises(ValueError, match="unknown tracking dof"):
        bridge.tracked_to_graph_jacobian("xyz", R)


def test_tracked_prior_covariances_scale_to_the_ring_median_and_keep_the_rest_fixed():
    """Three frames whose Laplace variances are 1x, 4x and 16x: the median one gets the fixed
    σ's in the refined directions (world x, y, yaw), the others 0.5x and 2x; the correlation of
    x and yaw is kept; z, roll and pitch keep the fixed σ's; a frame with no covariance gets the
    fixed diagonal."""
    R = S.T_world_cam(0.0, 0.0)[:3, :3]
    c = np.array([[4e-8, 0.0, 1e-8], [0.0, 4e-8, 0.0], [1e-8, 0.0, 1e-8]])   # corr(x, yaw) = 0.5
    covs = bridge.tracked_prior_covariances([c, 4 * c, 16 * c, None], "xy_yaw", np.stack([R] * 4), 0.01, 0.02)
    assert covs.shape == (4, 6, 6)
    for k, f in enumerate([0.5, 1.0, 2.0]):
        C = covs[k]
        assert np.all(np.linalg.eigvalsh(C) > 0)
        Ct, Cr = R @ C[3:, 3:] @ R.T, R @ C[:3, :3] @ R.T                  # world frame
        np.testing.assert_allclose(np.sqrt(np.diag(Ct)), [0.02 * f, 0.02 * f, 0.02], rtol=1e-9)
        np.testing.assert_allclose(np.sqrt(np.diag(Cr)), [0.01, 0.01, 0.01 * f], rtol=1e-9)
        Cx_yaw = (R @ C[3:, :3] @ R.T)[0, 2]                               # world x with world yaw
        assert Cx_yaw / np.sqrt(Ct[0, 0] * Cr[2, 2]) == pytest.approx(0.5, rel=1e-9)
    np.testing.assert_allclose(covs[3], np.diag(bridge.sigma3dgs(0.01, 0.02) ** 2))
    none = bridge.tracked_prior_covariances([None], "xy_yaw", np.stack([R]), 0.01, 0.02)
    np.testing.assert_allclose(none[0], np.diag(bridge.sigma3dgs(0.01, 0.02) ** 2))


def test_gauss_newton_tracking_reports_a_covariance_that_grows_with_less_view(scene):
    """The Laplace covariance of an accepted refinement is positive definite, in the dof's
    parameters, and larger when the map covers a strip of the view than the whole of it."""
    arr, T, f = scene
    T0 = _pose(T, np.array([0.02, -0.01, 0.0]), "xy_yaw")
    full = track_frame(S.gaussians_of(arr), f.camera, T0, f.rgb, torch.zeros(3),
                       TrackParams(min_pixels=100, backend="cpu"))
    part = {k: v[arr["means"][:, 0] > 0.45] for k, v in arr.items()}
    strip = track_frame(S.gaussians_of(part), f.camera, T0, f.rgb, torch.zeros(3),
                        TrackParams(min_pixels=100, backend="cpu", min_coverage=0.1))
    assert full.accepted and strip.accepted and full.dof == "xy_yaw"
    for r in (full, strip):
        assert r.cov_x.shape == (3, 3) and np.all(np.linalg.eigvalsh(r.cov_x) > 0)
    assert np.trace(strip.cov_x[:2, :2]) > 2 * np.trace(full.cov_x[:2, :2])
    assert strip.cov_x[2, 2] > full.cov_x[2, 2]
    adam = track_frame(S.gaussians_of(arr), f.camera, T0, f.rgb, torch.zeros(3),
                       TrackParams(min_pixels=100, backend="cpu", optimizer="adam", iterations=5))
    assert adam.cov_x is None and adam.dof == ""


def test_image_jacobian_needs_gauss_newton():
    from pydantic import ValidationError

    from stages.splat.config import SplatSection

    with pytest.raises(ValidationError, match="jacobian=image is gauss_newton's linearisation"):
        SplatSection(track={"jacobian": "image", "optimizer": "adam", "prior": "none"}, factors={"sigma": "fixed"})
    with pytest.raises(ValidationError):
        SplatSection(track={"jacobian": "analytic"})
    assert SplatSection(track={"jacobian": "image"}).track.jacobian == "image"


def test_tracked_sigma_needs_gauss_newton():
    from pydantic import ValidationError

    from stages.splat.config import SplatSection

    assert SplatSection().factors.sigma == "tracked"                      # the default
    assert SplatSection(factors={"sigma": "fixed"}, track={"optimizer": "adam", "prior": "none"}).track.optimizer == "adam"
    for sigma in ("tracked", "measured"):
        with pytest.raises(ValidationError, match=f"factors.sigma={sigma} needs track.optimizer=gauss_newton"):
            SplatSection(factors={"sigma": sigma}, track={"optimizer": "adam", "prior": "none"})
    with pytest.raises(ValidationError, match="track.prior=graph is gauss_newton's MAP solve"):
        SplatSection(factors={"sigma": "fixed"}, track={"optimizer": "adam", "prior": "graph"})


def test_resolve_rule_fires_only_within_the_factor():
    assert should_resolve(0.05, 0.03, 2.0)            # 0.05 <= 0.06
    assert should_resolve(0.06, 0.03, 2.0)
    assert not should_resolve(0.07, 0.03, 2.0)
    assert not should_resolve(float("nan"), 0.03, 2.0)  # marginals off: never
    assert should_resolve(0.07, 0.03, 3.0)


def test_resolve_rule_reads_the_current_or_the_initial_marginals():
    # the priors of two re-solves shrank the seed's σ from 0.04 to 0.015 and ring 3's from 0.07 to 0.035
    ring_of = np.array([0, 0, 1, 2, 3, 3])
    initial = np.array([0.04, 0.04, 0.05, 0.06, 0.07, 0.07])
    current = np.array([0.015, 0.015, 0.02, 0.03, 0.035, np.nan])   # a NaN marginal is left out
    seed, front = rule_sigmas(current, initial, ring_of, 3, "current")
    assert (seed, front) == pytest.approx((0.015, 0.035))
    assert not should_resolve(front, seed, 2.0)                      # 0.035 > 0.03: the paper's rule stops
    seed, front = rule_sigmas(current, initial, ring_of, 3, "initial")
    assert (seed, front) == pytest.approx((0.04, 0.07))
    assert should_resolve(front, seed, 2.0)                          # 0.07 <= 0.08
    assert np.isnan(rule_sigmas(current, initial, ring_of, 5)[1])   # an empty ring: never fires
    with pytest.raises(ValueError, match="reopt_sigma"):
        rule_sigmas(current, initial, ring_of, 3, "latest")


def test_rings_by_distance_merge_small_rings_and_hold_out_frames():
    d = np.array([0.1, 0.2, 0.3, 0.5, 1.2, 1.4, 2.5, 3.1, 3.3, 3.5, 3.6, 3.9])
    T = np.stack([S.T_world_cam(x, 0.0) for x in d])
    usable = np.ones(len(d), bool)
    usable[1] = False
    r = assign_rings(T, usable, 1.0, min_ring_frames=2, seed_min_frames=3, heldout_every=4)
    assert r.ring[1] == -1
    np.testing.assert_array_equal(r.ring[[0, 2, 3]], 0)       # seed: the three usable frames < 1 m
    assert r.ring[4] == r.ring[5] == 1
    assert r.ring[6] == 2 and r.ring[7] == 2                  # ring 2 (one frame) joined ring 3
    assert r.count == 3
    assert r.heldout.sum() == 2 and not r.heldout[~usable].any()
    tab = ring_table(r, np.linspace(0.01, 0.05, len(d)))
    assert [t["frames"] for t in tab] == [3, 2, 6]
    assert tab[0]["d_min_m"] == 0.1 and tab[2]["d_max_m"] == 3.9


def test_balanced_sampling_sees_every_ring_equally():
    rings = np.array([0] * 90 + [1] * 10)
    idx = sample_frames(rings, 4000, np.random.default_rng(0))
    frac = (rings[idx] == 1).mean()
    assert 0.45 < frac < 0.55


def test_the_new_ring_gets_its_share_and_the_rest_stays_balanced():
    rings = np.array([0] * 50 + [1] * 30 + [2] * 20)
    idx = sample_frames(rings, 8000, np.random.default_rng(0), new_ring=2, new_share=0.5)
    frac = np.array([(rings[idx] == r).mean() for r in (0, 1, 2)])
    np.testing.assert_allclose(frac, [0.5 / 3, 0.5 / 3, 0.5 + 0.5 / 3], atol=0.02)
    same = sample_frames(rings, 100, np.random.default_rng(0), new_ring=2, new_share=0.0)
    np.testing.assert_array_equal(same, sample_frames(rings, 100, np.random.default_rng(0)))


def test_map_state_round_trips_with_adam_rows_in_step(tmp_path):
    rng = np.random.default_rng(0)
    g = GaussianMap(init_arrays(rng.normal(size=(50, 3)), rng.uniform(size=(50, 3)), 0.1, 3), LR)
    cam = camera_from_K(S.K, S.W, S.H)
    out = render(g.gaussians(), cam, torch.as_tensor(np.linalg.inv(S.T_world_cam(0, 0, 3.0)), dtype=torch.float32),
                 torch.zeros(3), backend="reference")
    out.color.sum().backward()
    g.opt.step()
    g.append(init_arrays(rng.normal(size=(5, 3)), rng.uniform(size=(5, 3)), 0.1, 3))
    keep = torch.ones(55, dtype=torch.bool)
    keep[[0, 7, 54]] = False
    assert g.keep(keep) == 3
    adam, step = g.adam_state()
    assert step == 1 and all(v["exp_avg"].shape[0] == 52 for v in adam.values())
    b1 = g.to_npz_bytes({"step": np.asarray(7)})
    (tmp_path / "m.npz").write_bytes(b1)
    g2, extra = GaussianMap.from_npz(tmp_path / "m.npz")
    assert int(extra["step"]) == 7 and g2.to_npz_bytes({"step": np.asarray(7)}) == b1   # identical bytes


def test_ply_has_the_standard_3dgs_names_and_round_trips(tmp_path):
    from plyfile import PlyData

    rng = np.random.default_rng(1)
    arr = init_arrays(rng.normal(size=(20, 3)), rng.uniform(size=(20, 3)), 0.1, 3)
    formats.write_ply(tmp_path / "map.ply", to_ply_fields(arr))
    v = PlyData.read(str(tmp_path / "map.ply"))["vertex"]
    assert tuple(p.name for p in v.properties) == PLY_PROPERTIES
    np.testing.assert_allclose(v["scale_0"], v["scale_2"])
    np.testing.assert_allclose(v["rot_0"], 1.0)
    back = from_ply_fields(formats.read_ply(tmp_path / "map.ply"))
    for k in arr:
        np.testing.assert_allclose(back[k], np.asarray(arr[k], np.float32), rtol=1e-6)
    with pytest.raises(StageError, match="f_dc_0"):
        from_ply_fields({"x": np.zeros(2), "y": np.zeros(2), "z": np.zeros(2)})


def test_losses():
    a = torch.rand(20, 30, 3)
    b = torch.rand(20, 30, 3)
    assert float(l1(a, b, torch.ones(20, 30))) == pytest.approx(float(l1(a, b)))
    w = torch.zeros(20, 30)
    w[:, :15] = 1
    assert float(l1(a, b, w)) == pytest.approx(float((a - b)[:, :15].abs().mean()))
    flat = torch.full((20, 30), 2.0)
    assert float(depth_tv(flat, torch.ones(20, 30), a)) == 0.0
    ramp = torch.linspace(1, 3, 30).expand(20, 30).clone()
    assert float(depth_tv(ramp, torch.ones(20, 30), a)) > 0
    m = map_loss(a, flat, torch.ones(20, 30), a, 0.2, 0.1)
    assert float(m.total) == pytest.approx(0.0, abs=1e-6) and m.ssim == pytest.approx(1.0)
    # the optional depth term: relative L1 of the alpha-normalised render on opaque pixels with depth
    from stages.splat.losses import depth_l1

    alpha = torch.full((20, 30), 0.8)
    target = torch.full((20, 30), 2.0)
    target[:, :10] = 0.0                                     # no depth there: not counted
    rendered = alpha * 2.2                                   # 10 % too far where opaque
    assert float(depth_l1(rendered, alpha, target)) == pytest.approx(0.1, rel=1e-5)
    alpha_thin = alpha.clone()
    alpha_thin[:, 10:] = 0.3                                 # transparent everywhere with depth: nothing
    assert float(depth_l1(rendered, alpha_thin, target)) == 0.0
    off = map_loss(a, flat, torch.ones(20, 30), a, 0.2, 0.1, target_depth=target, lambda_depth=0.0)
    on = map_loss(a, rendered, alpha, a, 0.2, 0.0, target_depth=target, lambda_depth=2.0)
    assert off.depth == 0.0 and on.depth == pytest.approx(0.1, rel=1e-5)
    assert float(on.total) == pytest.approx(0.2, rel=1e-4)


def test_mapping_lowers_the_loss_and_densify_keeps_rows_consistent(scene):
    arr, T, f = scene
    rng = np.random.default_rng(0)
    noisy = {k: v.copy() for k, v in arr.items()}
    noisy["sh_dc"] = noisy["sh_dc"] + rng.normal(0, 0.5, noisy["sh_dc"].shape)
    sub = {k: v[::3] for k, v in noisy.items()}
    g = GaussianMap(sub, LR)
    p = MapParams(densify_every=20, extent=2.0, backend="cpu")
    cam = f.camera
    T_cw = np.linalg.inv(T)
    before = float(l1(render(g.detached(), cam, torch.as_tensor(T_cw, dtype=torch.float32), torch.zeros(3),
                             backend="cpu").color, f.rgb))
    step, rep = optimise(g, [f], {f.name: T_cw}, 60, p, np.random.default_rng(0), 0, torch.zeros(3))
    after = float(l1(render(g.detached(), cam, torch.as_tensor(T_cw, dtype=torch.float32), torch.zeros(3),
                            backend="cpu").color, f.rgb))
    assert step == 60 and rep.steps == 60 and after < 0.8 * before   # measured 0.72x
    adam, _ = g.adam_state()
    assert all(v["exp_avg"].shape[0] == g.num for v in adam.values())
    assert rep.cloned + rep.split + rep.pruned > 0


def test_voxel_downsample_is_the_mean_per_voxel():
    p = np.array([[0.001, 0, 0], [0.009, 0, 0], [0.5, 0, 0]])
    c = np.array([[1.0, 0, 0], [0.0, 0, 0], [0, 1, 0]])
    q, cc = voxel_downsample(p, c, 0.01)
    assert len(q) == 2
    np.testing.assert_allclose(q[0], [0.005, 0, 0])
    np.testing.assert_allclose(cc[0], [0.5, 0, 0])


def test_reference_poses_without_a_reference_trajectory_say_what_to_do(tmp_path):
    from flows.nodes.splat_io import reference_T_world_cam
    from storage.survey import IngestedSurvey, SurveyMeta
    from survey_factory import SURVEY_YAML

    survey = IngestedSurvey(SurveyMeta.model_validate(SURVEY_YAML), tmp_path)
    with pytest.raises(StageError, match="splat.poses=graph"):
        reference_T_world_cam(survey, np.array(["a.png"]), np.array([0.0]), np.eye(4)[None], 0.02)


def test_rings_need_a_usable_frame():
    r = assign_rings(np.stack([S.T_world_cam(0.5, 0.0)] * 3), np.zeros(3, bool), 1.0, 1, 1)
    assert r.count == 0 and (r.ring == -1).all()


def test_mapping_on_the_view_cone_matches_mapping_on_the_whole_map():
    """A site-sized map, two frames that each see ~1 m of it: each step renders only the frame's view
    cone; the parameters after 30 steps (with a densification in between) equal the unculled run's to
    float rounding, and the Gaussians out of every view are untouched."""
    torch.set_num_threads(2)
    arr = S.floor(spacing=0.04, half=4.0, freq=6.0)
    rng = np.random.default_rng(3)
    noisy = {k: v.copy() for k, v in arr.items()}
    noisy["sh_dc"] = noisy["sh_dc"] + rng.normal(0, 0.3, noisy["sh_dc"].shape)
    frames = [S.make_frame(arr, S.T_world_cam(1.2, -0.7, 1.5), index=0, ring=0),
              S.make_frame(arr, S.T_world_cam(1.5, -0.5, 1.5), index=1, ring=1)]
    poses = {f.name: np.linalg.inv(S.T_world_cam(*xy, 1.5)) for f, xy in zip(frames, [(1.2, -0.7), (1.5, -0.5)])}
    p = MapParams(densify_every=15, extent=2.0, backend="cpu")
    runs = []
    for cull in (True, False):
        g = GaussianMap(noisy, LR)
        step, rep = optimise(g, frames, poses, 30, p, np.random.default_rng(0), 0, torch.zeros(3), cull=cull)
        runs.append((g, rep))
    (a, ra), (b, rb) = runs
    assert a.num == b.num and (ra.cloned, ra.split, ra.pruned) == (rb.cloned, rb.split, rb.pruned)
    for k in a.params:
        np.testing.assert_allclose(a.params[k].detach().numpy(), b.params[k].detach().numpy(), atol=2e-5)
    assert ra.mean_l1 == pytest.approx(rb.mean_l1, rel=1e-5)
    seen = torch.zeros(a.num, dtype=torch.bool)
    for f in frames:
        idx = local_map(a.geometry(), f.camera, poses[f.name], 0.0, 0.0)
        assert idx is not None and len(idx) < 0.3 * a.num
        seen[idx] = True
    if ra.cloned + ra.split + ra.pruned == 0:          # same rows as the start: the unseen ones never moved
        np.testing.assert_array_equal(a.params["means"].detach().numpy()[~seen.numpy()],
                                      noisy["means"].astype(np.float32)[~seen.numpy()])


def test_grad_stats_of_a_culled_render_land_on_its_rows(scene):
    from stages.render import GradStats

    arr, T, f = scene
    g = GaussianMap(arr, LR)
    idx = torch.arange(0, g.num, 2)
    out = render(g.gaussians(idx), f.camera, torch.as_tensor(np.linalg.inv(T), dtype=torch.float32), torch.zeros(3),
                 backend="cpu")
    l1(out.color, f.rgb).backward()
    s = GradStats(g.num)
    s.update(out, f.camera, idx)
    ref = GradStats(len(idx))
    ref.update(out, f.camera)
    np.testing.assert_array_equal(s.grad2d[idx].numpy(), ref.grad2d.numpy())
    assert float(s.count[1::2].sum()) == 0 and float(s.count[idx].sum()) > 0
    assert g.params["sh_dc"].grad[1::2].abs().sum() == 0 and g.params["sh_dc"].grad[idx].abs().sum() > 0


@pytest.mark.parametrize("frames_n,expect_reset", [(2, True), (40, False)])
def test_opacity_reset_only_when_every_frame_can_recover(scene, frames_n, expect_reset):
    """60 steps with a reset due at step 20: over 2 frames each is still seen ~20 times after it (reset);
    over 40 frames about once (no reset: it would leave the next ring a transparent map)."""
    import dataclasses

    arr, T, f = scene
    fr = [dataclasses.replace(f, index=i, name=f"f{i}", ring=i % 3) for i in range(frames_n)]  # one image, many names
    g = GaussianMap({k: v[::4] for k, v in arr.items()}, LR)
    p = MapParams(densify_every=5, opacity_reset_every=20, opacity_reset_min_visits=10.0, extent=2.0,
                  backend="cpu")
    T_cw = np.linalg.inv(T)
    _, rep = optimise(g, fr, {x.name: T_cw for x in fr}, 60, p, np.random.default_rng(0), 0, torch.zeros(3))
    assert (rep.opacity_resets > 0) == expect_reset


def test_tracking_rejects_a_frame_the_map_covers_only_in_part(scene):
    """The map is a strip of the floor covering 20-50 % of this view: below track_min_coverage 0.5
    the refinement is not tried (the reason says how much was covered); at 0.1 it is."""
    arr, T, f = scene
    T0 = _pose(T, np.array([0.02, -0.01, 0.0]), "xy_yaw")
    part = {k: v[arr["means"][:, 0] > 0.45] for k, v in arr.items()}
    g = S.gaussians_of(part)
    cover = float((render(g, f.camera, torch.as_tensor(T0, dtype=torch.float32), torch.zeros(3),
                          backend="cpu").alpha > 0.95).float().mean())
    assert 0.2 < cover < 0.5
    r = track_frame(g, f.camera, T0, f.rgb, torch.zeros(3), TrackParams(min_pixels=100, backend="cpu",
                                                                        min_coverage=0.5))
    assert not r.accepted and "track_min_coverage 0.5" in r.reason
    assert rejection_kind(r.reason) == "coverage"
    import re
    assert abs(int(re.search(r"\((\d+) % of the frame\)", r.reason).group(1)) - 100 * cover) < 3   # (counted at 2x)
    np.testing.assert_array_equal(r.T_cam_world, T0)
    r2 = track_frame(g, f.camera, T0, f.rgb, torch.zeros(3), TrackParams(min_pixels=100, backend="cpu",
                                                                         min_coverage=0.1))
    assert r2.iterations > 0 and "track_min_coverage" not in r2.reason


def test_rejections_are_counted_by_kind():
    """The splat figures' ``rejected_by``: each reason tracking writes, by kind (the producers'
    own messages are checked in the tracking tests above)."""
    assert rejection_kind("") == ""
    assert rejection_kind("final loss 0.05000 not below initial 0.04000") == "loss"
    assert rejection_kind("abandoned at iteration 3: correction 0.300 m / 1.00 deg passed the abort limits") == "abandoned"
    assert rejection_kind("something new") == "other"
    assert rejection_counts(["map covers 10 px < track_min_pixels 500", "final loss 1 not below initial 1",
                             "map covers 0 px (0 % of the frame) < track_min_pixels 500 or track_min_coverage 0.5"]) \
        == {"coverage": 2, "loss": 1}
    assert rejection_counts([]) == {}


def test_the_gate_rejects_corrections_beyond_k_graph_sigmas():
    from stages.splat.track import TrackResult, gate

    T0 = np.linalg.inv(S.T_world_cam(0.0, 0.0, 1.5))
    T1 = np.linalg.inv(S.T_world_cam(0.12, 0.0, 1.5))
    r = TrackResult(T1, np.zeros(6), True, "", 0.05, 0.04, 10, 5000, 0.12, 0.0)
    g = gate(r, T0, 0.05, 3.0)                     # 0.12 m <= 3 x 0.05 m: kept
    assert g is r
    g = gate(r, T0, 0.03, 3.0)                     # 0.12 m > 0.09 m: the graph pose stands
    assert not g.accepted and "track_gate_sigmas 3 x the graph's sigma_pos 0.030 m" in g.reason
    assert rejection_kind(g.reason) == "gate"
    np.testing.assert_array_equal(g.T_cam_world, T0)
    assert g.correction_m == 0.12 and g.loss_final == 0.04   # the figures of the attempt are kept
    assert gate(r, T0, 0.03, 0.0) is r and gate(r, T0, float("nan"), 3.0) is r   # off / no σ


def test_a_ring_is_mapped_at_the_poses_its_resolve_returns(scene):
    """ring_iteration calls ``resolve`` with the tracking results before growing the map; poses it
    returns are the ones the ring's and the earlier rings' frames are grown and mapped at."""
    import dataclasses

    from stages.splat.config import SplatSection
    from stages.splat.loop import ring_iteration

    arr, T, f = scene
    old = dataclasses.replace(f, index=0, name="old", ring=0)
    new = dataclasses.replace(f, index=1, name="new", ring=1)
    sp = SplatSection(map={"min_iterations": 5, "iterations_per_frame": 1}, track={"min_pixels": 100, "iterations": 3},
                      backend="cpu")
    T0 = _pose(T, np.array([0.01, 0.0, 0.0]), "xy_yaw")
    shifted = {n: np.linalg.inv(_pose(T, np.array([0.002 * (k + 1), 0.0, 0.0]), "xy_yaw"))
               for k, n in enumerate(("old", "new"))}
    seen = {}

    def resolve(tracks):
        seen.update(tracks)
        return shifted

    for hook, expect in ((resolve, shifted), (None, None)):
        g = GaussianMap({k: v[::3] for k, v in arr.items()}, LR)
        out = ring_iteration(g, 0, 1, [new], [old], {"new": np.linalg.inv(T0)}, {"old": np.linalg.inv(T)}, sp, 2.0,
                             "cpu", resolve=hook)
        if expect is None:     # no hook: the refined pose, and the old frame where it was
            np.testing.assert_allclose(out.T_world_cam["new"], np.linalg.inv(out.tracks["new"].T_cam_world))
            np.testing.assert_array_equal(out.T_world_cam_mapped["old"], np.linalg.inv(T))
        else:
            assert set(seen) == {"new"}
            np.testing.assert_array_equal(out.T_world_cam["new"], shifted["new"])
            np.testing.assert_array_equal(out.T_world_cam_mapped["old"], shifted["old"])
        assert out.report.steps == 5 and "resolve_s" in out.seconds


def test_evaluate_render_samples_training_frames_and_keeps_every_heldout_one():
    import pandas as pd
    from stages.splat.evaluate import evaluation_rows

    ring = np.array([-1, 0, 0, 0, 1, 1, 1, 1, 1, 2, 2, -1])
    held = np.array([0, 0, 1, 0, 0, 0, 1, 0, 0, 0, 1, 0], bool)
    rdf = pd.DataFrame({"ring": ring, "heldout": held})
    everything = evaluation_rows(rdf, 1)
    assert everything.tolist() == [1, 2, 3, 4, 5, 6, 7, 8, 9, 10]          # all in the loop, none outside
    sampled = evaluation_rows(rdf, 3)
    assert set(np.flatnonzero(held)) <= set(sampled.tolist())                 # every held-out frame
    assert sampled.tolist() == [1, 2, 5, 6, 9, 10]                            # training rows 1 3 4 5 7 8 9: 1, 5, 9
    assert (np.diff(sampled) > 0).all() and evaluation_rows(rdf, 3).tolist() == sampled.tolist()


@pytest.mark.parametrize("shape", [(180, 320), (98, 168), (11, 40), (23, 11)])
def test_ssim_matches_pytorch_msssim_in_value_and_gradient(shape):
    """The fused kernel (stages/render/csrc/ssim_cpu.cpp) against pytorch-msssim's ssim, the
    definition it replaces on float32 CPU images: value to 1e-6, gradient to 1e-5 of its size."""
    from pytorch_msssim import ssim as reference

    from stages.render.cpu import load_extension
    from stages.splat.losses import ssim

    load_extension()
    gen = torch.Generator().manual_seed(shape[0])
    x = torch.rand((*shape, 3), generator=gen, requires_grad=True)
    y = x.detach() * 0.6 + 0.4 * torch.rand((*shape, 3), generator=gen)
    a = ssim(x, y)
    (ga,) = torch.autograd.grad(a, x)
    b = reference(x.permute(2, 0, 1)[None], y.permute(2, 0, 1)[None], data_range=1.0, size_average=True)
    (gb,) = torch.autograd.grad(b, x)
    assert abs(float(a.detach()) - float(b.detach())) < 1e-6
    assert float((ga - gb).abs().max()) < 1e-5 * float(gb.abs().max())
    assert float(ssim(y, y)) == pytest.approx(1.0, abs=1e-6)


def test_ssim_without_the_kernel_is_pytorch_msssim():
    """float64 (or an image smaller than the window) takes pytorch-msssim itself."""
    from pytorch_msssim import ssim as reference

    from stages.splat.losses import ssim

    gen = torch.Generator().manual_seed(1)
    x, y = torch.rand((30, 40, 3), generator=gen, dtype=torch.float64), torch.rand((30, 40, 3), generator=gen,
                                                                                  dtype=torch.float64)
    assert float(ssim(x, y)) == float(reference(x.permute(2, 0, 1)[None], y.permute(2, 0, 1)[None], data_range=1.0,
                                                size_average=True))


@pytest.mark.parametrize("max_step_m,max_step_deg", [(0.0, 0.0), (0.3, 8.0)])
def test_the_view_cone_cull_in_cpp_keeps_what_the_torch_expressions_keep(monkeypatch, max_step_m, max_step_deg):
    """local_map's one-pass C++ cull (stages/render/csrc/cull_cpu.cpp) against its torch
    expressions on 60k Gaussians around, behind and beside the camera, large and small."""
    import stages.splat.track as track
    from stages.render.cpu import load_extension
    from stages.render.types import Gaussians

    load_extension()
    gen = torch.Generator().manual_seed(3)
    n = 60_000
    g = Gaussians(torch.randn((n, 3), generator=gen) * torch.tensor([4.0, 4.0, 2.0]),
                  torch.rand((n, 1), generator=gen) * 5 - 6, None, None)
    cam = camera_from_K(np.array([[250.0, 0, 160], [0, 250.0, 90], [0, 0, 1]]), 320, 180)
    for k in range(4):
        T = np.eye(4)
        T[:3, 3] = [0.3 * k, -0.2 * k, 1.5 + k]
        fast = track.local_map(g, cam, T, max_step_m, max_step_deg)
        with monkeypatch.context() as m:
            m.setattr(track, "_cull_extension", lambda _g: None)
            slow = track.local_map(g, cam, T, max_step_m, max_step_deg)
        assert slow is not None and 0 < len(slow) < n
        assert torch.equal(fast, slow)
