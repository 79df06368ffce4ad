"""Camera geometry: intrinsics from the FOV, pixel rays of the distorted and pinhole grids,
projection with distortion (OpenCV models, pixel centres at integer coordinates)."""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from storage.errors import SimulationError

from .config import CameraConfig


@dataclass(frozen=True)
class Intrinsics:
    """Calibration as written to survey.yaml (OpenCV convention)."""

    model: str  # opencv | fisheye | pinhole
    width: int  # [px]
    height: int  # [px]
    K: np.ndarray  # [3, 3] px
    D: np.ndarray  # [n] distortion coefficients (opencv k1 k2 p1 p2 [k3]; fisheye k1..k4)

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])


def _radial_scale(model: str, D: np.ndarray, half_angle: float) -> float:
    """Distorted normalised radius of a ray at ``half_angle`` from the axis on the x axis."""
    if model == "fisheye":  # Kannala-Brandt as in cv2.fisheye: theta_d = theta (1 + k1 θ² + ...)
        th = half_angle
        k = np.pad(D, (0, 4 - len(D)))
        return th * (1 + k[0] * th**2 + k[1] * th**4 + k[2] * th**6 + k[3] * th**8)
    x = np.tan(half_angle)
    if model == "pinhole":
        return x
    k = np.pad(D, (0, 5 - len(D)))  # Brown-Conrady as in cv2.projectPoints (tangential 0 on the axis)
    r2 = x * x
    return x * (1 + k[0] * r2 + k[1] * r2**2 + k[4] * r2**3)


def intrinsics_from_config(cfg: CameraConfig) -> Intrinsics:
    """fx = fy so that the distorted image's half width spans hfov/2; principal point = w/2, h/2."""
    D = np.asarray(cfg.distortion if cfg.model != "pinhole" else (), dtype=np.float64)
    xd = _radial_scale(cfg.model, D, np.deg2rad(cfg.hfov_deg) / 2)
    if not xd > 0:
        raise SimulationError(f"camera.distortion {cfg.distortion} folds the image edge back (hfov_deg={cfg.hfov_deg})")
    f = (cfg.width / 2) / xd
    K = np.array([[f, 0, cfg.width / 2], [0, f, cfg.height / 2], [0, 0, 1.0]])
    return Intrinsics(cfg.model, cfg.width, cfg.height, K, D)


def perturbed_intrinsics(intr: Intrinsics, focal_error: float, principal_point_error_px) -> Intrinsics:
    """The real camera's calibration: fx, fy scaled by (1 + focal_error), (cx, cy) shifted by
    ``principal_point_error_px``; distortion unchanged. Returns ``intr`` itself when both are 0."""
    du, dv = (float(v) for v in principal_point_error_px)
    if focal_error == 0 and du == 0 and dv == 0:
        return intr
    K = intr.K.copy()
    K[0, 0] *= 1 + focal_error
    K[1, 1] *= 1 + focal_error
    K[0, 2] += du
    K[1, 2] += dv
    return Intrinsics(intr.model, intr.width, intr.height, K, intr.D)


def pixel_grid(width: int, height: int) -> np.ndarray:  # [H, W, 2] px (u, v), centres at integers
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    return np.stack([u, v], axis=-1)


def project(intr: Intrinsics, pts_cam: np.ndarray) -> np.ndarray:
    """Points [N, 3] in the camera frame -> distorted pixels [N, 2] (z must be > 0)."""
    pts = np.ascontiguousarray(pts_cam, dtype=np.float64).reshape(-1, 1, 3)
    if len(pts) == 0:
        return np.zeros((0, 2))
    rv = np.zeros(3)
    if intr.model == "fisheye":
        uv, _ = cv2.fisheye.projectPoints(pts, rv, rv, intr.K, intr.D)
    else:
        uv, _ = cv2.projectPoints(pts, rv, rv, intr.K, intr.D if len(intr.D) else None)
    return uv.reshape(-1, 2)


def undistort_normalised(intr: Intrinsics, uv: np.ndarray) -> np.ndarray:
    """Distorted pixels [N, 2] -> normalised pinhole coordinates [N, 2] (x/z, y/z)."""
    pts = np.ascontiguousarray(uv, dtype=np.float64).reshape(-1, 1, 2)
    if intr.model == "pinhole":
        xy = (pts.reshape(-1, 2) - intr.K[:2, 2]) / np.diag(intr.K)[:2]
        return xy
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    if intr.model == "fisheye":
        xy = cv2.fisheye.undistortPoints(pts, intr.K, intr.D, criteria=crit)
    else:
        xy = cv2.undistortPoints(pts, intr.K, intr.D, None, None, None, crit)
    return xy.reshape(-1, 2)


def distorted_rays(intr: Intrinsics) -> np.ndarray:
    """Unit ray directions [H, W, 3] (camera frame) of every RAW pixel.

    Inverts the distortion with cv2.undistortPoints and checks the round trip: a model
    that cannot be inverted over the whole frame is refused.
    """
    uv = pixel_grid(intr.width, intr.height).reshape(-1, 2)
    xy = undistort_normalised(intr, uv)
    rays = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
    back = project(intr, rays)
    err = np.abs(back - uv).max()
    if not np.isfinite(err) or err > 0.05:
        raise SimulationError(
            f"camera distortion {intr.D.tolist()} ({intr.model}) is not invertible over the "
            f"{intr.width}x{intr.height} frame (round-trip error {err:.3g} px); reduce hfov_deg or the coefficients"
        )
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    return rays.reshape(intr.height, intr.width, 3)


def pinhole_rays(intr: Intrinsics) -> np.ndarray:
    """Unit ray directions [H, W, 3] of the undistorted pinhole view with the same K."""
    uv = pixel_grid(intr.width, intr.height)
    x = (uv[..., 0] - intr.K[0, 2]) / intr.K[0, 0]
    y = (uv[..., 1] - intr.K[1, 2]) / intr.K[1, 1]
    rays = np.stack([x, y, np.ones_like(x)], axis=-1)
    return rays / np.linalg.norm(rays, axis=-1, keepdims=True)


def undistort_maps(intr: Intrinsics, K_new: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """cv2.remap maps [H, W] float32: for each pixel of the undistorted pinhole view with
    ``K_new`` (default: the same K), where it lies in the distorted RAW frame of ``intr``
    (cv2.initUndistortRectifyMap's newCameraMatrix)."""
    size = (intr.width, intr.height)
    K_new = intr.K if K_new is None else np.asarray(K_new, np.float64)
    if intr.model == "fisheye":
        return cv2.fisheye.initUndistortRectifyMap(intr.K, intr.D, np.eye(3), K_new, size, cv2.CV_32FC1)
    if intr.model == "pinhole":
        if np.array_equal(K_new, intr.K):
            u, v = np.meshgrid(np.arange(intr.width, dtype=np.float32), np.arange(intr.height, dtype=np.float32))
            return u, v
        return cv2.initUndistortRectifyMap(intr.K, None, None, K_new, size, cv2.CV_32FC1)
    return cv2.initUndistortRectifyMap(intr.K, intr.D, None, K_new, size, cv2.CV_32FC1)
