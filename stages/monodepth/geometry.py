"""Camera geometry of the monodepth stage: sparse depth from a posed point cloud, back-projection,
resampling a depth map between pinhole intrinsics, and the DVL-altitude plane.

Conventions (docs/ARCHITECTURE.md "Conventions"): OpenCV camera (x right, y down, z forward); ``T_a_b`` maps b to a;
pixel centres at integer coordinates; depth = z in the camera frame [m].
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from stages.geometry import make_T  # noqa: F401  (re-exported: the one SE(3) builder)


class SparseDepth(NamedTuple):
    uv: np.ndarray      # [N, 2] px in the target image
    z_m: np.ndarray     # [N] m, camera z
    ids: np.ndarray     # [N] int64 point ids (or indices)


def project_points(K: np.ndarray, T_cam_world: np.ndarray, pts_world: np.ndarray, width: int, height: int,
                   min_depth_m: float = 1e-3, ids: np.ndarray | None = None) -> SparseDepth:
    """Pinhole projection. K: [3, 3]; T_cam_world: [4, 4]; pts_world: [N, 3] m. Keeps points in front
    of the camera whose pixel (rounded) falls inside the width × height image."""
    p = pts_world @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    z = p[:, 2]
    front = z > min_depth_m
    uvw = p[front] @ K.T
    uv = uvw[:, :2] / uvw[:, 2:3]
    inside = (uv[:, 0] > -0.5) & (uv[:, 0] < width - 0.5) & (uv[:, 1] > -0.5) & (uv[:, 1] < height - 0.5)
    idx = np.flatnonzero(front)[inside]
    ids = np.arange(len(pts_world)) if ids is None else np.asarray(ids)
    return SparseDepth(uv[inside], z[front][inside], ids[idx])


def zbuffer_filter(sp: SparseDepth, cell_px: float = 4.0, rel: float = 0.05) -> SparseDepth:
    """Drop points more than ``rel`` behind the nearest point of their cell_px × cell_px cell
    (a point hidden behind nearer geometry when visibility is not known from the tracks)."""
    if len(sp.z_m) == 0:
        return sp
    cell = np.floor(sp.uv / cell_px).astype(np.int64)
    key = cell[:, 0] * 1_000_003 + cell[:, 1]
    _, inv = np.unique(key, return_inverse=True)
    zmin = np.full(inv.max() + 1, np.inf)
    np.minimum.at(zmin, inv, sp.z_m)
    keep = sp.z_m <= zmin[inv] * (1.0 + rel)
    return SparseDepth(sp.uv[keep], sp.z_m[keep], sp.ids[keep])


def pixel_rays(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """[H, W, 3] rays K⁻¹ [u, v, 1] (z = 1), so a point is ray × depth."""
    vv, uu = np.mgrid[0:height, 0:width].astype(np.float64)
    pix = np.stack([uu, vv, np.ones_like(uu)], -1)
    return pix @ np.linalg.inv(K).T


def backproject(K: np.ndarray, depth_m: np.ndarray, mask: np.ndarray | None = None,
                T_world_cam: np.ndarray | None = None) -> np.ndarray:
    """[M, 3] points (camera frame, or world with T_world_cam [4, 4]) of the valid pixels."""
    H, W = depth_m.shape
    ok = (depth_m > 0) & np.isfinite(depth_m) if mask is None else mask & (depth_m > 0)
    p = pixel_rays(K, W, H)[ok] * depth_m[ok][:, None]
    if T_world_cam is not None:
        p = p @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]
    return p


def resample_depth(depth_src: np.ndarray, K_src: np.ndarray, K_dst: np.ndarray, width: int, height: int) -> np.ndarray:
    """A z-depth map of one pinhole view seen through other intrinsics (same camera pose: z is
    unchanged, only pixels move: p_src = K_src K_dst⁻¹ p_dst). Nearest neighbour, so depth edges
    stay sharp; 0 outside the source. depth_src: [Hs, Ws] m -> [height, width] m."""
    Hs, Ws = depth_src.shape
    q = pixel_rays(K_dst, width, height) @ K_src.T       # [H, W, 3], z = 1
    u = np.round(q[..., 0]).astype(np.int64)
    v = np.round(q[..., 1]).astype(np.int64)
    ok = (u >= 0) & (u < Ws) & (v >= 0) & (v < Hs)
    out = np.zeros((height, width), np.float32)
    out[ok] = depth_src[v[ok], u[ok]]
    return out


def plane_depth(K: np.ndarray, width: int, height: int, T_body_cam: np.ndarray, floor_z_body_m: float) -> np.ndarray:
    """Depth of the horizontal floor z_body = floor_z_body_m seen by the camera of a level vehicle
    (roll = pitch = 0; body z up). Ray r_b = R_body_cam K⁻¹p from c = t_body_cam meets the floor at
    λ = (floor_z − c_z) / r_b,z and, since K⁻¹p has z = 1, depth = λ. [H, W] m, 0 where it never does."""
    rays_b = pixel_rays(K, width, height) @ T_body_cam[:3, :3].T
    lam = (floor_z_body_m - T_body_cam[2, 3]) / np.where(np.abs(rays_b[..., 2]) > 1e-9, rays_b[..., 2], np.nan)
    return np.where(np.isfinite(lam) & (lam > 0), lam, 0.0).astype(np.float32)


def dvl_footprint(K: np.ndarray, width: int, height: int, T_body_cam: np.ndarray, T_body_dvl: np.ndarray,
                  altitude_m: float) -> tuple[np.ndarray, float] | None:
    """Where the DVL's altitude beam (its −z axis) meets the floor, seen by the camera:
    (uv [2] px, depth [m]) or None when outside the image / behind the camera. The point is
    p_body = t_dvl + altitude · R_body_dvl (0, 0, −1); p_cam = T_body_cam⁻¹ p_body."""
    if not np.isfinite(altitude_m):
        return None
    p_b = T_body_dvl[:3, 3] + altitude_m * (T_body_dvl[:3, :3] @ np.array([0.0, 0.0, -1.0]))
    T_cb = np.linalg.inv(T_body_cam)
    p_c = T_cb[:3, :3] @ p_b + T_cb[:3, 3]
    if p_c[2] <= 1e-3:
        return None
    uv = (K @ p_c)[:2] / p_c[2]
    if not (0 <= uv[0] <= width - 1 and 0 <= uv[1] <= height - 1):
        return None
    return uv, float(p_c[2])


def anchor_scale(depth_m: np.ndarray, uv: np.ndarray, depth_at_uv_m: float, radius_px: float) -> float:
    """Scale s so that s × median(depth in a radius_px window at uv) = depth_at_uv_m (nan if no valid pixel)."""
    H, W = depth_m.shape
    u0, v0, r = int(round(uv[0])), int(round(uv[1])), max(1, int(round(radius_px)))
    win = depth_m[max(0, v0 - r):min(H, v0 + r + 1), max(0, u0 - r):min(W, u0 + r + 1)]
    win = win[win > 0]
    return float(depth_at_uv_m / np.median(win)) if win.size else float("nan")
