"""Evaluation of tag detections against the simulator's truth (pure functions).

Which frames *should* have a detection: the tag's four corners, projected with the true
camera pose and the rectified full frame's pinhole K, lie inside the image, in front of
the camera, with a mean edge of at least ``min_size_px`` (issue 4: "recall over frames
where the whole tag is visible and ≥ 40 px across").

Truth is truth/trajectory.csv (common clock, an ``image`` column naming each row's frame) and,
when present, truth/tag_pose.json; without it world = tag frame (docs/ARCHITECTURE.md "Conventions").
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from stages.geometry import T_from_xyz_quat, invert_T, so3_log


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




# -- truth association and the figures (docs/ARCHITECTURE.md "Survey folder") ----------------
@dataclass(frozen=True)
class TagTruth:
    T_world_tag: np.ndarray     # [4, 4] the tag's pose in the world
    corners_world: np.ndarray   # [4, 3] m, black-square corners in IPPE_SQUARE order (TL, TR, BR, BL)
    source: str                 # where it came from (reported)


def tag_truth(tag_pose: dict | None, size_m: float) -> TagTruth:
    """truth/tag_pose.json's ``T_world_tag`` / ``corners_world_m``, or, for a survey whose truth/
    holds only trajectory.csv, the convention world = tag frame (docs/ARCHITECTURE.md "Conventions"):
    T_world_tag = I and the corners of survey.yaml's ``landmark.size_m`` square
    (stages.landmark.object_points, the order the detector's PnP uses)."""
    from stages.landmark import object_points

    if tag_pose is None:
        return TagTruth(np.eye(4), object_points(size_m),
                        f"world = tag frame (no truth/tag_pose.json; survey.yaml landmark.size_m = {size_m} m)")
    return TagTruth(np.asarray(tag_pose["T_world_tag"], np.float64),
                    np.asarray(tag_pose["corners_world_m"], np.float64), "truth/tag_pose.json")


def tag_jitter(frame_index: np.ndarray,   # [D] int, frame of each detection (list order)
               error_m: np.ndarray,       # [D, 3] m, t_cam_tag estimated - true
               ) -> np.ndarray:
    """[P] |e_k - e_{k-1}| [m] over detections in consecutive frames: the frame-to-frame
    tag-in-camera jitter of issue 12 (the real Yawzi logs: median ~1.4 cm at 1.3-1.8 m range)."""
    o = np.argsort(frame_index, kind="stable")
    f, e = np.asarray(frame_index)[o], np.asarray(error_m, np.float64)[o]
    pair = np.diff(f) == 1
    return np.linalg.norm(np.diff(e, axis=0), axis=1)[pair]


@dataclass(frozen=True)
class LandmarkEvaluation:
    figures: dict               # deterministic figures (counts, recall, pose errors or "n/a (reason)")
    errors: pd.DataFrame        # one row per detection with truth: name, position_error_m, rotation_error_deg


def evaluate_detections(frames: pd.DataFrame,      # rectify frames: stamp_s (common clock), name, ok
                        detections: pd.DataFrame,  # landmark detections: name, t_cam_tag, q_cam_tag_wxyz
                        truth: pd.DataFrame,       # truth/trajectory.csv: stamp_s (common clock), pose, [image]
                        tag: TagTruth,
                        K: np.ndarray, width: int, height: int,   # rectified full frame's pinhole
                        max_time_diff_s: float, min_size_px: float) -> LandmarkEvaluation:
    """Recall over the frames that should show the tag and T_cam_tag errors of the detections.

    Frames and truth rows are associated by ``stages.evaluate_trajectory.associate_frames``: a row's
    ``image`` names its frame; a row without one is the frame with the nearest stamp within
    ``max_time_diff_s`` (both on the common clock). Every figure that cannot be computed is the
    string "n/a (reason)", never a crash or a made-up number."""
    from stages.evaluate_trajectory import associate_frames

    names = frames["name"].astype(str).to_numpy()
    a = associate_frames(names, frames["stamp_s"].to_numpy(np.float64), truth["stamp_s"].to_numpy(np.float64),
                         truth["image"].to_numpy() if "image" in truth.columns else None, max_time_diff_s)
    row = np.full(len(frames), -1, np.int64)
    row[a.frame_index] = a.ref_index
    T_wc_all = T_from_xyz_quat(truth[["x", "y", "z"]].to_numpy(np.float64),
                               truth[["qw", "qx", "qy", "qz"]].to_numpy(np.float64))
    have = frames["ok"].to_numpy(bool) & (row >= 0)
    vis = tag_visibility(T_wc_all[row[have]], K, width, height, tag.corners_world)
    should = vis.fully_visible & (vis.size_px >= min_size_px)
    det_names = detections["name"].astype(str).to_numpy()
    detected = np.isin(names[have], det_names)
    figures: dict = {"frames_with_truth": int(have.sum()), "truth_matched_by_image": a.by_image,
                     "truth_matched_by_stamp": a.by_stamp, "tag_truth": tag.source,
                     "tag_visible_frames": int(should.sum()), "detected_visible": int((detected & should).sum()),
                     "recall": round(float((detected & should).sum() / should.sum()), 4) if should.any() else None,
                     "detections_not_fully_visible": int((detected & ~vis.fully_visible).sum())}
    if not have.any():
        figures["why"] = (f"n/a (none of the {len(frames)} frames matches a truth/trajectory.csv row, by its "
                          f"'image' column or by stamp within {max_time_diff_s} s on the common clock)")
    elif not should.any():
        figures["why"] = f"n/a (no frame shows the whole tag at >= {min_size_px:.0f} px)"
    frame_of = pd.Series(np.arange(len(frames)), index=names)
    frame_of = frame_of[~frame_of.index.duplicated()]
    fi = frame_of.reindex(det_names).fillna(-1).to_numpy(np.int64)     # [D] frame of each detection
    j = np.where(fi >= 0, row[np.maximum(fi, 0)], -1) if len(row) else np.full(len(fi), -1)  # [D] truth row
    m = j >= 0
    figures["detections_with_truth"] = int(m.sum())
    if not m.any():
        figures["pose_error"] = (f"n/a (none of the {len(detections)} detections has a truth row)" if len(detections)
                                 else "n/a (no detections)")
        return LandmarkEvaluation(figures, pd.DataFrame({"name": [], "position_error_m": [], "rotation_error_deg": []}))
    T_ct_true = invert_T(T_wc_all[j[m]]) @ tag.T_world_tag
    T_ct_est = T_from_xyz_quat(np.stack(detections["t_cam_tag"].to_numpy())[m],
                               np.stack(detections["q_cam_tag_wxyz"].to_numpy())[m])
    dp, ang = pose_errors(T_ct_est, T_ct_true)
    figures.update(median_position_error_m=round(float(np.median(dp)), 4),
                   median_rotation_error_deg=round(float(np.median(ang)), 3),
                   max_position_error_m=round(float(dp.max()), 4),
                   tag_range_median_m=round(float(np.median(np.linalg.norm(T_ct_true[:, :3, 3], axis=1))), 3))
    jit = tag_jitter(fi[m], T_ct_est[:, :3, 3] - T_ct_true[:, :3, 3])
    figures["tag_jitter_pairs"] = int(len(jit))
    figures["tag_jitter_median_m"] = (round(float(np.median(jit)), 4) if len(jit) else
                                      "n/a (no two consecutive frames both have a detection with truth)")
    return LandmarkEvaluation(figures, pd.DataFrame({"name": det_names[m], "position_error_m": dp,
                                                     "rotation_error_deg": ang}))
