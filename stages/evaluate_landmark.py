"""Evaluation of tag detections against the simulator's truth (pure functions).

Which frames *should* have a detection: the tag's four corners, projected with the true
camera pose and the rectified full frame's pinhole K, lie inside the image, in front of
the camera, with a mean edge of at least ``min_size_px`` (issue 4: "recall over frames
where the whole tag is visible and ≥ 40 px across").
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stages.geometry import invert_T, so3_log


@dataclass(frozen=True)
class TagVisibility:
    fully_visible: np.ndarray   # [F] bool: all corners inside the frame and in front
    size_px: np.ndarray         # [F] mean projected edge length [px] (NaN when behind)


def tag_visibility(T_world_cam: np.ndarray,     # [F, 4, 4]
                   K: np.ndarray,               # [3, 3] pinhole of the rectified full frame
                   width: int, height: int,
                   corners_world: np.ndarray,   # [4, 3] m, in corner order
                   margin_px: float = 1.0) -> TagVisibility:
    T_cam_world = invert_T(T_world_cam)
    pc = np.einsum("fij,cj->fci", T_cam_world[:, :3, :3], corners_world) + T_cam_world[:, None, :3, 3]  # [F, 4, 3]
    z = pc[..., 2]
    front = np.all(z > 1e-3, axis=1)
    uv = np.einsum("ij,fcj->fci", K, pc)
    uv = uv[..., :2] / np.where(np.abs(uv[..., 2:3]) < 1e-9, 1e-9, uv[..., 2:3])                          # [F, 4, 2]
    inside = np.all((uv[..., 0] >= margin_px) & (uv[..., 0] <= width - 1 - margin_px)
                    & (uv[..., 1] >= margin_px) & (uv[..., 1] <= height - 1 - margin_px), axis=1)
    edges = np.linalg.norm(uv - np.roll(uv, -1, axis=1), axis=2).mean(axis=1)
    return TagVisibility(front & inside, np.where(front, edges, np.nan))


def pose_errors(T_cam_tag_est: np.ndarray, T_cam_tag_true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position error [m] and rotation angle error [deg] per detection ([D, 4, 4] each)."""
    dp = np.linalg.norm(T_cam_tag_est[:, :3, 3] - T_cam_tag_true[:, :3, 3], axis=1)
    dR = np.einsum("dji,djk->dik", T_cam_tag_true[:, :3, :3], T_cam_tag_est[:, :3, :3])
    ang = np.degrees(np.linalg.norm(so3_log(dR), axis=-1))
    return dp, ang


