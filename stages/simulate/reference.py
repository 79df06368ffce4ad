"""reference/: a Metashape-like reference (noisy poses, noisy seafloor points with tracks).

The sparse model is self-consistent like a bundle-adjusted one: its 2D observations are
the projections of its own (noisy) points through its own (noisy) poses plus
``obs_noise_px``; which points each image sees comes from the TRUE geometry (in frame,
unoccluded by the depth test against the rendered depth).

Pixel convention: the survey (OpenCV) puts pixel centres at integer coordinates; COLMAP
puts them at +0.5. The model is written in COLMAP's convention: cx_colmap = cx + 0.5,
points2D = uv_opencv + 0.5.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pycolmap
from scipy.spatial import cKDTree

from .camera import Intrinsics, project
from .config import ReferenceConfig
from .geometry import invert_T, small_rotation_noise
from .scene import Scene, sample_height


class SparseBuilder:
    """Collects, frame by frame, which true seafloor points each image observes."""

    def __init__(self, cfg: ReferenceConfig, scene: Scene, rays_raw: np.ndarray, rng: np.random.Generator):
        self.cfg = cfg
        E = scene.extent_m * 0.97
        xy = rng.uniform(-E, E, (cfg.points, 2))
        self.points_true = np.column_stack([xy, sample_height(scene, xy[:, 0], xy[:, 1])])  # [P, 3]
        self.points_ref = self.points_true + rng.normal(0, cfg.point_noise_m, self.points_true.shape)
        self._tree = cKDTree(xy) if cfg.points else None
        edge = np.zeros(rays_raw.shape[:2], bool)  # every 4th pixel of the frame border
        edge[0, ::4] = edge[-1, ::4] = edge[::4, 0] = edge[::4, -1] = True
        self._edge = edge
        self._edge_rays = rays_raw[edge]  # [B, 3] unit rays (camera frame)
        self._rng = rng
        self.obs: list[np.ndarray] = []  # per frame: point indices [k]
        self.colours = np.zeros((cfg.points, 3), np.uint8)

    def observe(self, intr: Intrinsics, T_world_cam: np.ndarray, depth_raw: np.ndarray, srgb8: np.ndarray) -> None:
        """depth_raw [H, W] z-depth of the RAW (distorted) view, srgb8 [H, W, 3] its colours."""
        if self._tree is None:
            self.obs.append(np.zeros(0, np.int64))
            return
        c = T_world_cam[:3, 3]
        rng_edge = depth_raw[self._edge] / self._edge_rays[:, 2]  # [B] range along the border rays
        pw = (self._edge_rays * np.nan_to_num(rng_edge, nan=0.0)[:, None]) @ T_world_cam[:3, :3].T
        footprint = float(np.hypot(pw[:, 0], pw[:, 1]).max()) + 0.2  # [m] frame footprint radius
        if np.isnan(rng_edge).any():  # part of the border sees no floor: fall back to a generous radius
            footprint = max(footprint, 3 * float(np.nanmax(depth_raw)))
        idx = np.asarray(self._tree.query_ball_point(c[:2], footprint), np.int64)
        T_cw = invert_T(T_world_cam)
        pc = self.points_true[idx] @ T_cw[:3, :3].T + T_cw[:3, 3]
        ok = pc[:, 2] > 0.05
        idx, pc = idx[ok], pc[ok]
        uv = project(intr, pc)
        ui, vi = np.rint(uv[:, 0]).astype(np.int64), np.rint(uv[:, 1]).astype(np.int64)
        inside = (ui >= 0) & (ui < intr.width) & (vi >= 0) & (vi < intr.height)
        idx, pc, ui, vi = idx[inside], pc[inside], ui[inside], vi[inside]
        d = depth_raw[vi, ui]
        vis = np.isfinite(d) & (np.abs(d - pc[:, 2]) < self.cfg.occlusion_tol_m + 0.01 * pc[:, 2])
        idx, ui, vi = idx[vis], ui[vis], vi[vis]
        if len(idx) > self.cfg.max_obs_per_image:
            pick = np.sort(self._rng.choice(len(idx), self.cfg.max_obs_per_image, replace=False))
            idx, ui, vi = idx[pick], ui[pick], vi[pick]
        self.colours[idx] = srgb8[vi, ui]
        self.obs.append(idx)

    def write(self, folder: Path, intr: Intrinsics, names: list[str], T_world_cam_ref: np.ndarray) -> tuple[int, int]:
        """Write the COLMAP model; returns (points, observations)."""
        folder.mkdir(parents=True, exist_ok=True)
        rec = pycolmap.Reconstruction()
        K, D = intr.K, intr.D
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5
        if intr.model == "fisheye":
            model, params = "OPENCV_FISHEYE", [fx, fy, cx, cy, *D[:4]]
        elif intr.model == "pinhole":
            model, params = "PINHOLE", [fx, fy, cx, cy]
        elif len(D) == 5 and D[4] != 0:
            model, params = "FULL_OPENCV", [fx, fy, cx, cy, *D[:4], D[4], 0, 0, 0]
        else:
            model, params = "OPENCV", [fx, fy, cx, cy, *D[:4]]
        cam = pycolmap.Camera(model=model, width=intr.width, height=intr.height, params=params, camera_id=1)
        rec.add_camera_with_trivial_rig(cam)
        counts = np.bincount(np.concatenate(self.obs) if self.obs else np.zeros(0, np.int64), minlength=self.cfg.points)
        keep = counts >= 2
        slot = {}  # (frame, point) -> index of the 2D point in that image
        for f, (name, idx) in enumerate(zip(names, self.obs)):
            idx = idx[keep[idx]]
            T_cw = invert_T(T_world_cam_ref[f])
            pc = self.points_ref[idx] @ T_cw[:3, :3].T + T_cw[:3, 3]
            uv = project(intr, pc) + 0.5 + self._rng.normal(0, self.cfg.obs_noise_px, (len(idx), 2))
            img = pycolmap.Image(name=name, keypoints=uv.reshape(-1, 2), camera_id=1, image_id=f + 1)
            rec.add_image_with_trivial_frame(img, pycolmap.Rigid3d(pycolmap.Rotation3d(T_cw[:3, :3]), T_cw[:3, 3]))
            for k, p in enumerate(idx):
                slot.setdefault(int(p), []).append((f + 1, k))
        n_obs = 0
        for p in np.flatnonzero(keep):
            tr = pycolmap.Track()
            for image_id, k in slot.get(int(p), []):
                tr.add_element(image_id, k)
            if tr.length() >= 2:
                rec.add_point3D(self.points_ref[p], tr, self.colours[p])
                n_obs += tr.length()
        rec.write(str(folder))
        return rec.num_points3D(), n_obs


def noisy_poses(T_world_cam: np.ndarray, cfg: ReferenceConfig, rng: np.random.Generator) -> np.ndarray:
    """Reference poses [F, 4, 4]: truth with position noise and a small rotation perturbation."""
    out = T_world_cam.copy()
    out[:, :3, :3] = T_world_cam[:, :3, :3] @ small_rotation_noise(rng, len(out), np.deg2rad(cfg.pose_noise_deg))
    noise = rng.normal(0, 1.0, (len(out), 3))
    if cfg.pose_noise_corr_frames > 0 and len(out) > 1:
        from scipy.ndimage import gaussian_filter1d

        noise = gaussian_filter1d(noise, cfg.pose_noise_corr_frames, axis=0, mode="nearest")
        noise /= max(float(noise.std()), 1e-12)       # keep the configured std per axis
    out[:, :3, 3] += cfg.pose_noise_m * noise
    return out
