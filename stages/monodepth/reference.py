"""The reference reconstruction (reference/sparse COLMAP model, reference/trajectory.csv) as
arrays: points, per-image poses and the points each image observes.

pycolmap's quaternions are x, y, z, w; we only take matrices from it (``cam_from_world().matrix()``),
so no quaternion convention crosses this module. Trajectory rows are T_world_cam, w x y z.
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import NamedTuple

import numpy as np

from stages.geometry import T_from_xyz_quat, match_stamps
from stages.monodepth.errors import DepthError
from storage import formats

logger = logging.getLogger(__name__)


class ImageObs(NamedTuple):
    T_cam_world: np.ndarray    # [4, 4]
    point_ids: np.ndarray      # [M] int64 ids of the 3D points this image observes
    xy_norm: np.ndarray        # [M, 2] observations in normalised (undistorted) camera coordinates


class ReferenceModel(NamedTuple):
    points_world: np.ndarray   # [P, 3] m
    point_ids: np.ndarray      # [P] int64
    images: dict               # image key (file stem) -> ImageObs


def image_key(name: str) -> str:
    """Frames and COLMAP images are matched by file stem (``12345.dng`` ~ ``images/12345.png``)."""
    return Path(str(name)).stem


def load_sparse(sparse_dir: str | Path) -> ReferenceModel:
    import pycolmap

    d = Path(sparse_dir)
    try:
        rec = pycolmap.Reconstruction(str(d))
    except Exception as e:  # pycolmap raises RuntimeError / ValueError on bad models
        raise DepthError(f"cannot read the reference COLMAP model {d}: {e}") from e
    ids = np.array(sorted(rec.point3D_ids()), np.int64) if hasattr(rec, "point3D_ids") else np.array(sorted(rec.points3D), np.int64)
    pts = np.array([rec.points3D[int(i)].xyz for i in ids], np.float64).reshape(-1, 3)
    images = {}
    for _, im in rec.images.items():
        if not im.has_pose:
            continue
        T = np.eye(4)
        T[:3, :] = np.asarray(im.cam_from_world().matrix())
        obs = [(p.xy, p.point3D_id) for p in im.points2D if p.has_point3D()]
        if obs:
            xy = np.array([o[0] for o in obs], np.float64)
            pid = np.array([o[1] for o in obs], np.int64)
            xn = np.asarray(im.camera.cam_from_img(xy), np.float64)
            ok = np.isfinite(xn).all(axis=1)
            xy_norm, pid = xn[ok], pid[ok]
        else:
            xy_norm, pid = np.zeros((0, 2)), np.zeros(0, np.int64)
        images[image_key(im.name)] = ImageObs(T, pid, xy_norm)
    logger.info("reference model %s: %d points, %d posed images", d, len(ids), len(images))
    return ReferenceModel(pts, ids, images)


class ReferenceTrajectory(NamedTuple):
    stamp_s: np.ndarray       # [T] s, camera clock (the image names' stamps; docs/ARCHITECTURE.md "Survey folder")
    T_world_cam: np.ndarray   # [T, 4, 4]
    image: np.ndarray         # [T] str image file name, "" where the file has none


def load_trajectory(csv: str | Path) -> ReferenceTrajectory:
    """reference/trajectory.csv (storage.formats.read_trajectory_csv) as poses."""
    df = formats.read_trajectory_csv(csv)
    T = T_from_xyz_quat(df[["x", "y", "z"]].to_numpy(), df[["qw", "qx", "qy", "qz"]].to_numpy())
    image = df["image"].to_numpy(str) if "image" in df.columns else np.full(len(df), "", dtype=object)
    return ReferenceTrajectory(df["stamp_s"].to_numpy(np.float64), T.reshape(-1, 4, 4), image)


def pose_for_frame(ref: ReferenceModel | None, traj: ReferenceTrajectory | None, name: str,
                   stamp_camera_s: float, tol_s: float):
    """T_cam_world of a frame: the COLMAP image of the same stem, else the trajectory row of the same
    image name, else the row nearest to the frame's own stamp (camera clock, as the reference's)
    within tol_s. Returns (T or None, source)."""
    if ref is not None and image_key(name) in ref.images:
        return ref.images[image_key(name)].T_cam_world, "colmap"
    if traj is not None and len(traj.stamp_s):
        hit = np.flatnonzero(traj.image == name)
        if len(hit) == 0:
            hit = match_stamps(np.array([stamp_camera_s]), traj.stamp_s, tol_s)
            hit = hit[hit >= 0]
        if len(hit):
            return np.linalg.inv(traj.T_world_cam[int(hit[0])]), "trajectory"
    return None, "none"
