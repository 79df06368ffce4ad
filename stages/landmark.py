"""landmark: the survey's AprilTag in a rectified (pinhole) frame -> T_cam_tag + covariance.

1. Detection: OpenCV's ArUco detector with the AprilTag dictionary of the survey's family
   (``cv2.aruco.DICT_APRILTAG_36h11`` …), only the survey's tag id kept.
2. Corner refinement (``corner_refine=edges``, default): OpenCV's corners of a small tag sit
   0.3–0.5 px inside the true black-square edges (a ~1.5 % range bias). Each of the four
   outer edges is re-measured: along the edge, the dark->bright step across it is located
   to sub-pixel by the peak of the intensity derivative (parabolic interpolation), a line
   is fitted to those points (total least squares), and neighbouring lines are intersected
   (the same idea as the AprilTag 2 edge refinement, Wang & Olson 2016, IROS).
3. Pose: ``cv2.solvePnPGeneric(..., SOLVEPNP_IPPE_SQUARE)`` (Collins & Bartoli 2014, "Infinitesimal
   Plane-based Pose Estimation", IJCV 109) returns both solutions of the planar ambiguity;
   the better one is refined by Levenberg–Marquardt (``solvePnPRefineLM``). A detection is
   rejected when the two solutions reproject almost equally well — the likelihood-ratio
   statistic Δχ² = Σ(r₂²) − Σ(r₁²) over the 8 corner coordinates, in units of σ_px², is below
   ``ambiguity_chi2`` (an error ratio alone says nothing when both errors are at the noise
   level) — but disagree by a large rotation (the flip cannot be resolved), or when the
   tag's normal faces away from the camera.
4. Covariance (6x6, GTSAM Pose3 tangent order [rx ry rz tx ty tz], right perturbation
   T_cam_tag · Exp(ξ)): first-order propagation of pixel noise, Σ = σ² (JᵀJ)⁻¹ with J the
   8x6 Jacobian of the projected corners (Hartley & Zisserman 2004, Result 5.10), and
   σ² = σ_px² + e_rms² so it grows with the observed reprojection error; J shrinks with the
   tag's image size, so Σ grows with range (σ_t ∝ range²).

Tag frame (OpenCV ArUco / IPPE_SQUARE object points): origin at the centre, x to the
right of the bitmap, y towards its top row, z out of the tag's face.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Literal, NamedTuple

import numpy as np
from pydantic import Field

from storage.config_base import Section

logger = logging.getLogger(__name__)

# family -> (OpenCV dictionary name, cells across the black square = data bits + 2 border)
FAMILIES = {
    "tag36h11": ("DICT_APRILTAG_36h11", 8),
    "tag36h10": ("DICT_APRILTAG_36h10", 8),
    "tag25h9": ("DICT_APRILTAG_25h9", 7),
    "tag16h5": ("DICT_APRILTAG_16h5", 6),
}


class LandmarkSection(Section):
    """Detecting the survey's AprilTag and estimating its pose."""

    corner_refine: Literal["edges", "opencv_subpix", "opencv_apriltag", "none"] = "edges"  # edges: sub-pixel fit of the outer black-square edges (this module); opencv_*: OpenCV's own refinement only
    edge_iterations: int = Field(2, ge=1, le=5)  # passes of the edge refinement (each re-samples along the refined edges)
    min_tag_px: float = Field(12.0, ge=4.0)  # [px] detections whose mean edge is shorter are dropped
    pixel_sigma_px: float = Field(0.3, gt=0)  # [px] corner noise floor sigma of the covariance (added in quadrature to the RMS reprojection error)
    ambiguity_chi2: float = Field(4.0, ge=0.0)  # reject when the second IPPE solution fits worse by less than this chi² (4 (e2² - e1²) / pixel_sigma_px²) ...
    ambiguity_angle_deg: float = Field(15.0, gt=0)  # ... and the two solutions' rotations differ by more than this [deg]
    max_reproj_error_px: float = Field(2.0, gt=0)  # [px] detections with a larger RMS reprojection error are rejected


class TagPose(NamedTuple):
    R_cam_tag: np.ndarray          # [3, 3]
    t_cam_tag: np.ndarray          # [3] m
    corners_px: np.ndarray         # [4, 2] refined image corners (TL, TR, BR, BL of the bitmap)
    reproj_error_px: float         # RMS over the 4 corners
    tag_size_px: float             # mean edge length of the black square in the image
    cov_6x6: np.ndarray            # [6, 6] tangent [rx ry rz tx ty tz] (rad, m)
    ambiguity_ratio: float         # error(second solution) / error(best) (RMS px; inf if one solution)
    ambiguity_chi2: float          # 4 (e2² - e1²) / pixel_sigma_px²: how much worse the flip fits


@dataclass(frozen=True)
class Detection:
    """Outcome for one frame: a pose, or why there is none."""

    pose: TagPose | None
    status: Literal["detected", "not_found", "too_small", "ambiguous", "faces_away", "bad_fit"]
    detail: str = ""


def object_points(size_m: float) -> np.ndarray:
    """[4, 3] black-square corners in the tag frame, IPPE_SQUARE order (TL, TR, BR, BL)."""
    s = size_m / 2.0
    return np.array([[-s, s, 0.0], [s, s, 0.0], [s, -s, 0.0], [-s, -s, 0.0]])


# -- detection ---------------------------------------------------------------
def detect_corners(gray: np.ndarray, family: str, tag_id: int, refine: str = "edges",
                   edge_iterations: int = 2) -> np.ndarray | None:
    """gray: [H, W] uint8 rectified frame -> [4, 2] corners (TL, TR, BR, BL of the bitmap) of
    tag ``tag_id`` (float64), or None. ``refine``: a LandmarkSection.corner_refine mode."""
    import cv2

    ar = cv2.aruco
    params = ar.DetectorParameters()
    params.cornerRefinementMethod = {
        "opencv_subpix": ar.CORNER_REFINE_SUBPIX, "opencv_apriltag": ar.CORNER_REFINE_APRILTAG,
    }.get(refine, ar.CORNER_REFINE_NONE)
    det = ar.ArucoDetector(ar.getPredefinedDictionary(getattr(ar, FAMILIES[family][0])), params)
    corners, ids, _ = det.detectMarkers(gray)
    if ids is None:
        return None
    hits = [c.reshape(4, 2).astype(np.float64) for c, i in zip(corners, ids.ravel()) if int(i) == tag_id]
    if not hits:
        return None
    best = max(hits, key=lambda c: _mean_edge(c))
    if refine == "edges":
        best = refine_corners_edges(gray, best, FAMILIES[family][1], edge_iterations)
    return best


def _mean_edge(c: np.ndarray) -> float:
    return float(np.mean(np.linalg.norm(c - np.roll(c, -1, axis=0), axis=1)))


def refine_corners_edges(gray: np.ndarray, corners: np.ndarray, cells: int, iterations: int = 2,
                         sigma_px: float = 0.7) -> np.ndarray:
    """[4, 2] corners -> [4, 2] corners from sub-pixel lines fitted to the 4 outer edges.

    For each edge, points at 12–88 % of its length are searched along the outward normal
    within ±0.4 cell (so only the black-square / white quiet-zone step is seen) for the
    peak of d(intensity)/d(normal) of the lightly smoothed image; a parabola through the
    peak and its neighbours gives the sub-sample offset. Falls back to the input corners
    when an edge has too few good points."""
    import cv2

    img = cv2.GaussianBlur(gray.astype(np.float32), (0, 0), sigma_px)
    c = np.asarray(corners, np.float64).copy()
    for _ in range(iterations):
        lines = []
        centre = c.mean(axis=0)
        cell = _mean_edge(c) / cells
        half = float(np.clip(0.4 * cell, 1.0, 4.0))
        step = 0.2
        offs = np.arange(-half, half + 1e-9, step)                           # [S]
        for k in range(4):
            a, b = c[k], c[(k + 1) % 4]
            d = (b - a) / np.linalg.norm(b - a)
            n = np.array([-d[1], d[0]])
            if np.dot(n, (a + b) / 2 - centre) < 0:
                n = -n                                                      # outward
            m = max(8, int(np.linalg.norm(b - a)))
            ts = np.linspace(0.12, 0.88, m)
            base = a[None] + ts[:, None] * (b - a)[None]                    # [M, 2]
            pts = base[:, None, :] + offs[None, :, None] * n[None, None]    # [M, S, 2]
            prof = cv2.remap(img, pts[..., 0].astype(np.float32), pts[..., 1].astype(np.float32),
                             cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)  # [M, S]
            der = np.diff(prof, axis=1)                                     # [M, S-1] at offs + step/2
            i = np.argmax(der, axis=1)
            peak = der[np.arange(m), i]
            ok = (i > 0) & (i < der.shape[1] - 1) & (peak > 0.25 * np.median(peak.clip(min=0)) + 1e-3)
            if ok.sum() < 4:
                lines = None
                break
            j = i[ok]
            y0, y1, y2 = der[ok, j - 1], der[ok, j], der[ok, j + 1]
            den = y0 - 2 * y1 + y2
            frac = np.where(np.abs(den) > 1e-9, 0.5 * (y0 - y2) / np.where(den == 0, 1, den), 0.0)
            s = offs[j] + step / 2 + np.clip(frac, -0.5, 0.5) * step
            edge_pts = base[ok] + s[:, None] * n[None]
            lines.append(_fit_line(edge_pts))
        if lines is None:
            return c
        new = np.array([_intersect(lines[(k - 1) % 4], lines[k]) for k in range(4)])
        if not np.all(np.isfinite(new)) or np.max(np.linalg.norm(new - c, axis=1)) > 0.25 * _mean_edge(c):
            return c
        c = new
    return c


def _fit_line(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Total least squares line (point, unit direction) with one pass of 3-MAD outlier rejection."""
    for _ in range(2):
        p0 = pts.mean(axis=0)
        _, _, vt = np.linalg.svd(pts - p0)
        d = vt[0]
        r = (pts - p0) @ np.array([-d[1], d[0]])
        mad = np.median(np.abs(r - np.median(r))) + 1e-6
        keep = np.abs(r) < 3 * 1.4826 * mad + 0.05
        if keep.all() or keep.sum() < 4:
            break
        pts = pts[keep]
    return p0, d


def _intersect(l1, l2) -> np.ndarray:
    (p, d), (q, e) = l1, l2
    A = np.column_stack([d, -e])
    if abs(np.linalg.det(A)) < 1e-9:
        return np.array([np.nan, np.nan])
    s = np.linalg.solve(A, q - p)
    return p + s[0] * d


# -- pose --------------------------------------------------------------------
def project(R: np.ndarray, t: np.ndarray, K: np.ndarray, X: np.ndarray) -> np.ndarray:
    """[N, 3] tag points -> [N, 2] pixels of an ideal pinhole camera."""
    p = X @ R.T + t
    uv = p[:, :2] / p[:, 2:3]
    return uv @ K[:2, :2].T + K[:2, 2]


def pose_jacobian(R: np.ndarray, t: np.ndarray, K: np.ndarray, X: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """[2N, 6] d(pixels)/d(ξ) for T · Exp(ξ), ξ = [ω, v] (GTSAM Pose3 right perturbation);
    central differences (first order: R' = R·Exp(ω), t' = t + R v)."""
    import cv2

    J = np.zeros((2 * len(X), 6))
    for k in range(6):
        xi = np.zeros(6)
        xi[k] = eps
        cols = []
        for sgn in (1.0, -1.0):
            dR = cv2.Rodrigues(sgn * xi[:3])[0]
            cols.append(project(R @ dR, t + R @ (sgn * xi[3:]), K, X).ravel())
        J[:, k] = (cols[0] - cols[1]) / (2 * eps)
    return J


def pose_covariance(R, t, K, X, sigma_px: float) -> np.ndarray:
    """[6, 6] Σ = σ² (JᵀJ)⁻¹ (Hartley & Zisserman 2004, Result 5.10)."""
    J = pose_jacobian(R, t, K, X)
    return sigma_px ** 2 * np.linalg.inv(J.T @ J)


def rotation_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = (np.trace(Ra.T @ Rb) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def estimate_pose(corners_px: np.ndarray, K: np.ndarray, size_m: float, cfg: LandmarkSection) -> Detection:
    """[4, 2] corners (TL, TR, BR, BL) in an undistorted image with intrinsics K -> Detection."""
    import cv2

    X = object_points(size_m)
    img = np.ascontiguousarray(corners_px, np.float64).reshape(4, 1, 2)
    size_px = _mean_edge(corners_px)
    if size_px < cfg.min_tag_px:
        return Detection(None, "too_small", f"tag is {size_px:.1f} px across (< min_tag_px {cfg.min_tag_px})")
    n, rvecs, tvecs, errs = cv2.solvePnPGeneric(X, img, K, None, flags=cv2.SOLVEPNP_IPPE_SQUARE)
    if n == 0:
        return Detection(None, "bad_fit", "IPPE returned no solution")
    errs = np.asarray(errs, float).ravel()
    order = np.argsort(errs)
    best = int(order[0])
    rv, tv = cv2.solvePnPRefineLM(X, img, K, None, rvecs[best].copy(), tvecs[best].copy())
    R = cv2.Rodrigues(rv)[0]
    t = tv.ravel()
    e0 = float(np.sqrt(np.mean(np.sum((project(R, t, K, X) - corners_px) ** 2, axis=1))))
    ratio = chi2 = float("inf")
    if n > 1:
        other = int(order[1])
        R2 = cv2.Rodrigues(rvecs[other])[0]
        e1, e2 = float(errs[best]), float(errs[other])       # RMS over the 4 corners [px]
        ratio = e2 / max(e1, 1e-9)
        chi2 = 4.0 * (e2 ** 2 - e1 ** 2) / cfg.pixel_sigma_px ** 2   # SSE = 4 e_rms²
        angle = rotation_angle_deg(cv2.Rodrigues(rvecs[best])[0], R2)
        if chi2 < cfg.ambiguity_chi2 and angle > cfg.ambiguity_angle_deg:
            return Detection(None, "ambiguous",
                             f"IPPE solutions reproject {e1:.3f} / {e2:.3f} px (chi2 {chi2:.2f}) and differ by {angle:.1f} deg")
    normal = R[:, 2]
    if t[2] <= 0 or float(normal @ t) >= 0:
        return Detection(None, "faces_away", f"tag normal {np.round(normal, 3).tolist()} faces away from the camera")
    if e0 > cfg.max_reproj_error_px:
        return Detection(None, "bad_fit", f"reprojection error {e0:.2f} px > max_reproj_error_px {cfg.max_reproj_error_px}")
    sigma = float(np.hypot(cfg.pixel_sigma_px, e0))
    cov = pose_covariance(R, t, K, X, sigma)
    return Detection(TagPose(R, t, np.asarray(corners_px, float), e0, size_px, cov, ratio, chi2), "detected")


def detect_tag(gray: np.ndarray, K: np.ndarray, family: str, tag_id: int, size_m: float,
               cfg: LandmarkSection) -> Detection:
    """gray: [H, W] uint8 rectified full frame, K: [3, 3] its pinhole intrinsics."""
    corners = detect_corners(gray, family, tag_id, cfg.corner_refine, cfg.edge_iterations)
    if corners is None:
        return Detection(None, "not_found")
    return estimate_pose(corners, K, size_m, cfg)
