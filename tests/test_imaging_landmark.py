"""landmark: tag detection, sub-pixel corners, IPPE pose, ambiguity / facing checks, covariance."""
from __future__ import annotations

import numpy as np
import pytest

from stages import landmark as lm
from test_imaging_synth import look_down_pose, render_tag_view, tag_corners_truth

W, H, F = 960, 540, 330.0       # a 30 cm tag at 2 m is ~50 px across
K = np.array([[F, 0, W / 2 - 0.5], [0, F, H / 2 - 0.5], [0, 0, 1.0]])


def _views(n: int, seed: int = 1):
    """Random downward views at ~2 m with the whole tag in the frame: (img, R, t, corners)."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        R, t = look_down_pose(rng.uniform(-0.7, 0.7), rng.uniform(-0.4, 0.4), rng.uniform(1.8, 2.2),
                              rng.uniform(-np.pi, np.pi), *np.radians(rng.uniform(-5, 5, 2)))
        c = tag_corners_truth(K, R, t)
        if c.min() < 2 or c[:, 0].max() > W - 3 or c[:, 1].max() > H - 3:
            continue
        out.append((render_tag_view(K, W, H, R, t, seed=len(out)), R, t, c))
    return out


@pytest.fixture(scope="module")
def views():
    return _views(30)


def _evaluate(views, refine: str):
    cfg = lm.LandmarkSection(corner_refine=refine)
    pos, rot, bias, found = [], [], [], 0
    for img, R, t, c in views:
        d = lm.detect_tag(img, K, "tag36h11", 0, 0.30, cfg)
        if d.pose is None:
            continue
        found += 1
        pos.append(np.linalg.norm(d.pose.t_cam_tag - t))
        rot.append(lm.rotation_angle_deg(d.pose.R_cam_tag, R))
        cen = c.mean(0)
        bias.append(np.mean(np.sum((d.pose.corners_px - c) * (c - cen) / np.linalg.norm(c - cen, axis=1)[:, None], 1)))
    return found / len(views), np.median(pos), np.median(rot), np.mean(bias)


def test_tag_pose_accuracy_and_recall_at_2m(views):
    """All views show the whole tag at >= 40 px: recall >= 95 %, median error < 2 cm and < 1 deg."""
    sizes = [np.mean(np.linalg.norm(c - np.roll(c, -1, 0), axis=1)) for _, _, _, c in views]
    assert min(sizes) >= 40
    recall, pos, rot, bias = _evaluate(views, "edges")
    print(f"edges: recall {recall:.3f}, median position error {100 * pos:.2f} cm, rotation {rot:.2f} deg, "
          f"corner radial bias {bias:+.3f} px")
    assert recall >= 0.95
    assert pos < 0.02 and rot < 1.0
    assert abs(bias) < 0.1


def test_edge_refinement_removes_opencv_inward_bias(views):
    """OpenCV's unrefined corners sit ~0.5 px inside the black square (a ~3 cm range bias at 2 m)."""
    _, pos_none, _, bias_none = _evaluate(views[:12], "none")
    _, pos_edges, _, bias_edges = _evaluate(views[:12], "edges")
    print(f"none: bias {bias_none:+.3f} px, {100 * pos_none:.2f} cm; edges: {bias_edges:+.3f} px, {100 * pos_edges:.2f} cm")
    assert bias_none < -0.25 and abs(bias_edges) < 0.1
    assert pos_edges < 0.5 * pos_none


def test_compare_with_pupil_apriltags(views):
    """Optional comparison with the AprilTag 3 C library's corners (pip install pupil-apriltags)."""
    pa = pytest.importorskip("pupil_apriltags", reason="pupil-apriltags not installed (optional comparison)")
    det = pa.Detector(families="tag36h11", quad_decimate=1.0, refine_edges=True)
    cfg = lm.LandmarkSection()
    err_pa, err_edges = [], []
    for img, R, t, c in views[:12]:
        ds = [d for d in det.detect(img) if d.tag_id == 0]
        if ds:
            # pupil-apriltags orders corners counter-clockwise from the bitmap's bottom-left
            cands = [np.roll(ds[0].corners[::s], k, 0) for s in (1, -1) for k in range(4)]
            cc = min(cands, key=lambda q: np.abs(q - c).max())
            p = lm.estimate_pose(cc, K, 0.30, cfg).pose
            if p is not None:
                err_pa.append(np.linalg.norm(p.t_cam_tag - t))
        p = lm.detect_tag(img, K, "tag36h11", 0, 0.30, cfg).pose
        if p is not None:
            err_edges.append(np.linalg.norm(p.t_cam_tag - t))
    print(f"median position error: pupil-apriltags {100 * np.median(err_pa):.2f} cm, edges {100 * np.median(err_edges):.2f} cm")
    assert np.median(err_edges) <= np.median(err_pa) * 1.5


def test_covariance_matches_monte_carlo():
    """Σ = σ²(JᵀJ)⁻¹ predicts the spread of poses from corners with σ px noise (first order)."""
    from scipy.spatial.transform import Rotation

    R, t = look_down_pose(0.4, 0.2, 2.0, 0.7, 0.05, -0.03)
    c = tag_corners_truth(K, R, t)
    sigma = 0.2
    cfg = lm.LandmarkSection(pixel_sigma_px=sigma, ambiguity_chi2=0.0)
    rng = np.random.default_rng(0)
    xs = []
    for _ in range(400):
        p = lm.estimate_pose(c + rng.normal(0, sigma, c.shape), K, 0.30, cfg).pose
        # tangent of T_true⁻¹ T_est (right perturbation), [rx ry rz tx ty tz]
        dR = R.T @ p.R_cam_tag
        xs.append(np.r_[Rotation.from_matrix(dR).as_rotvec(), R.T @ (p.t_cam_tag - t)])
    emp = np.cov(np.array(xs).T)
    pred = lm.pose_covariance(R, t, K, lm.object_points(0.30), sigma)
    ratio = np.diag(emp) / np.diag(pred)
    print("empirical / predicted variance:", np.round(ratio, 2))
    assert np.all(ratio > 0.6) and np.all(ratio < 1.6)


def test_covariance_grows_with_range_and_error():
    X = lm.object_points(0.30)
    covs = []
    for z in (1.5, 3.0, 6.0):
        R, t = look_down_pose(0.1, 0.1, z, 0.2)
        covs.append(lm.pose_covariance(R, t, K, X, 0.3))
    sig_t = [np.sqrt(np.trace(c[3:, 3:])) for c in covs]
    assert sig_t[0] < sig_t[1] < sig_t[2]
    assert sig_t[2] / sig_t[1] > 3.0          # ~ range²
    R, t = look_down_pose(0.1, 0.1, 2.0, 0.2)
    c = tag_corners_truth(K, R, t)
    cfg = lm.LandmarkSection(ambiguity_chi2=0.0)
    lo = lm.estimate_pose(c, K, 0.30, cfg).pose
    noisy = c + np.array([[0.6, 0.3], [-0.2, 0.5], [0.4, -0.6], [-0.5, -0.1]])
    hi = lm.estimate_pose(noisy, K, 0.30, cfg).pose
    assert hi.reproj_error_px > lo.reproj_error_px
    base = lm.pose_covariance(hi.R_cam_tag, hi.t_cam_tag, K, X, cfg.pixel_sigma_px)
    inflation = 1 + (hi.reproj_error_px / cfg.pixel_sigma_px) ** 2       # σ² = σ_px² + e_rms²
    assert inflation > 1.5
    assert np.allclose(hi.cov_6x6, base * inflation, rtol=1e-6)
    assert np.all(np.linalg.eigvalsh(hi.cov_6x6) > 0)


def test_mirrored_corners_face_away_and_are_rejected():
    R, t = look_down_pose(0.3, 0.2, 2.0, 0.5)
    c = tag_corners_truth(K, R, t)
    assert lm.estimate_pose(c, K, 0.3, lm.LandmarkSection()).status == "detected"
    d = lm.estimate_pose(c[[0, 3, 2, 1]], K, 0.3, lm.LandmarkSection())
    assert d.status == "faces_away" and d.pose is None


def test_ambiguous_solutions_are_rejected():
    """Near-frontal small tag with noisy corners: both IPPE solutions fit; flagged, not guessed."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(0)
    statuses = []
    for i in range(60):
        R = Rotation.from_euler("xyz", [np.pi + np.radians(25), 0, rng.uniform(0, 6)]).as_matrix()
        t = np.array([rng.uniform(-1, 1), rng.uniform(-0.6, 0.6), 6.0])
        c = tag_corners_truth(K, R, t) + rng.normal(0, 0.3, (4, 2))
        statuses.append(lm.estimate_pose(c, K, 0.30, lm.LandmarkSection()).status)
    assert statuses.count("ambiguous") >= 10


def test_no_tag_and_wrong_id():
    img = render_tag_view(K, W, H, *look_down_pose(0.0, 0.0, 2.0, 0.0))
    assert lm.detect_tag(img, K, "tag36h11", 5, 0.3, lm.LandmarkSection()).status == "not_found"
    blank = np.full((H, W), 128, np.uint8)
    assert lm.detect_tag(blank, K, "tag36h11", 0, 0.3, lm.LandmarkSection()).status == "not_found"
