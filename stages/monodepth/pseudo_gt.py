"""Per-frame pseudo ground truth: the reference cloud seen by one rectified crop -> sparse metric
depth -> dense depth (aligned relative prediction, or interpolated sparse depth) + validity mask.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from stages.monodepth.align import align_relative, densify_sparse, reject_sparse_outliers
from stages.monodepth.geometry import SparseDepth, project_points, zbuffer_filter
from stages.monodepth.reference import ReferenceModel, image_key


class FrameSparse(NamedTuple):
    sparse: SparseDepth
    visibility: str          # "tracks" (COLMAP observations) | "zbuffer" (all points, occlusion-filtered)
    reproj_px: float         # median |K_crop·obs − K_crop·π(T X)| over observed points [crop px]; nan if none


class FramePseudoGT(NamedTuple):
    depth_m: np.ndarray      # [H, W] float32, 0 = invalid
    mask: np.ndarray         # [H, W] bool
    method: str              # "align" | "interpolate" | "none"
    n_sparse: int            # sparse points after occlusion / outlier filtering
    n_inliers: int           # points consistent with the dense result
    scale: float             # align: disparity scale (nan otherwise)
    shift: float             # align: disparity shift [1/m] (nan otherwise)


def frame_sparse(ref: ReferenceModel, name: str, T_cam_world: np.ndarray, K_crop: np.ndarray, width: int,
                 height: int, min_depth_m: float) -> FrameSparse:
    """Sparse depth of one crop. Points the COLMAP image observes when it is in the model, else all
    points with a z-buffer occlusion filter. Also checks the crop K: the image's own observations
    (undistorted, normalised) mapped through K_crop must land where K_crop projects their 3D points."""
    obs = ref.images.get(image_key(name))
    reproj = float("nan")
    if obs is not None and len(obs.point_ids):
        lut = {int(i): k for k, i in enumerate(ref.point_ids)}
        idx = np.array([lut[int(i)] for i in obs.point_ids if int(i) in lut], np.int64)
        sp = project_points(K_crop, T_cam_world, ref.points_world[idx], width, height, min_depth_m, ref.point_ids[idx])
        uv_obs = obs.xy_norm @ K_crop[:2, :2].T + K_crop[:2, 2]
        pos = {int(i): k for k, i in enumerate(obs.point_ids)}
        if len(sp.ids):
            o = np.array([pos[int(i)] for i in sp.ids])
            reproj = float(np.median(np.linalg.norm(uv_obs[o] - sp.uv, axis=1)))
        return FrameSparse(sp, "tracks", reproj)
    sp = project_points(K_crop, T_cam_world, ref.points_world, width, height, min_depth_m, ref.point_ids)
    return FrameSparse(zbuffer_filter(sp), "zbuffer", reproj)


def frame_pseudo_gt(sparse: SparseDepth, shape: tuple[int, int], method: str, *, disparity: np.ndarray | None,
                    min_points: int, outlier_rel: float, max_gap_px: float, min_depth_m: float,
                    max_depth_m: float, inlier_rel: float, ransac_iters: int, huber_k: float,
                    seed: int) -> FramePseudoGT:
    """method "align": fit scale/shift of ``disparity`` ([H, W], relative model output) to the
    sparse depth; "interpolate": densify the sparse depth itself (no model needed)."""
    H, W = shape
    empty = FramePseudoGT(np.zeros(shape, np.float32), np.zeros(shape, bool), "none", len(sparse.z_m), 0,
                          float("nan"), float("nan"))
    keep = (sparse.z_m > min_depth_m) & (sparse.z_m < max_depth_m)
    uv, z = sparse.uv[keep], sparse.z_m[keep]
    if len(z) >= min_points:
        k = reject_sparse_outliers(uv, z, outlier_rel)
        uv, z = uv[k], z[k]
    if len(z) < min_points:
        return empty._replace(n_sparse=len(z))
    if method == "align":
        if disparity is None:
            raise ValueError("method 'align' needs the relative model's disparity map")
        dense, fit = align_relative(disparity, uv, z, min_depth_m, max_depth_m, inlier_rel=inlier_rel,
                                    ransac_iters=ransac_iters, huber_k=huber_k, seed=seed)
        return FramePseudoGT(dense.depth_m, dense.mask, "align", len(z), int(fit.inliers.sum()), fit.scale, fit.shift)
    dense = densify_sparse(uv, z, (H, W), max_gap_px)
    return FramePseudoGT(dense.depth_m, dense.mask, "interpolate", len(z), len(z), float("nan"), float("nan"))


def interpolate_altitude(stamp_s: np.ndarray, dvl_stamp_s: np.ndarray, altitude_m: np.ndarray, valid: np.ndarray,
                         min_altitude_m: float) -> np.ndarray:
    """DVL altitude at frame stamps [F] m: linear interpolation over valid pings, glitches
    (below min_altitude_m, non-finite) dropped; nan when the DVL has no usable altitude."""
    ok = valid & np.isfinite(altitude_m) & (altitude_m >= min_altitude_m)
    if ok.sum() == 0:
        return np.full(len(stamp_s), np.nan)
    return np.interp(stamp_s, dvl_stamp_s[ok], altitude_m[ok])
