"""Evaluation nodes that read the survey's truth/ (simulated surveys only)."""
from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pandas as pd

from flows.stage import stage
from stages import evaluate_landmark as alg
from stages.geometry import T_from_xyz_quat, invert_T, match_stamps
from storage import formats
from storage.store import Manifest

logger = logging.getLogger(__name__)

MIN_TAG_PX = 40.0  # issue 4: recall over frames where the whole tag is visible and ≥ 40 px across


@stage("evaluate_landmark", version="1")
def evaluate_landmark(out: Path, cfg, ingest: Manifest, landmark: Manifest, rectify: Manifest) -> dict:
    survey = formats.read_json(ingest.path("survey.json"))
    truth = Path(survey["root"]) / "truth"
    if not (truth / "trajectory.csv").is_file() or not (truth / "tag_pose.json").is_file():
        why = "n/a: the survey has no truth/ (only simulated surveys do)"
        logger.info("evaluate_landmark: %s", why)
        return {"recall": None, "why": why}
    tt = formats.read_trajectory_csv(truth / "trajectory.csv")
    tag = json.loads((truth / "tag_pose.json").read_text())
    T_world_tag = np.asarray(tag["T_world_tag"], float)
    corners = np.asarray(tag["corners_world_m"], float)
    frames = formats.read_table(rectify.path("frames.parquet"))
    ok = frames[frames["ok"]]
    intr = formats.read_json(Path(ok["artifact"].iloc[0]) / "intrinsics.json")["full"]
    K, w, h = np.asarray(intr["K"], float), int(intr["width"]), int(intr["height"])
    t_true = tt["stamp_s"].to_numpy(float)
    idx = match_stamps(ok["stamp_s"].to_numpy(float), t_true, 1e-3)
    have = idx >= 0
    T_wc = T_from_xyz_quat(tt[["x", "y", "z"]].to_numpy(float), tt[["qw", "qx", "qy", "qz"]].to_numpy(float))[idx[have]]
    vis = alg.tag_visibility(T_wc, K, w, h, corners)
    should = vis.fully_visible & (vis.size_px >= MIN_TAG_PX)
    names = ok["name"].to_numpy()[have]
    det = formats.read_table(landmark.path("detections.parquet"))
    detected = np.isin(names, det["name"].to_numpy())
    figures = {"frames_with_truth": int(have.sum()), "tag_visible_frames": int(should.sum()),
               "detected_visible": int((detected & should).sum()),
               "recall": round(float((detected & should).sum() / should.sum()), 4) if should.any() else None,
               "detections_not_fully_visible": int((detected & ~vis.fully_visible).sum())}
    if len(det):
        j = match_stamps(det["stamp_s"].to_numpy(float), t_true, 1e-3)
        m = j >= 0
        T_wc_d = T_from_xyz_quat(tt[["x", "y", "z"]].to_numpy(float), tt[["qw", "qx", "qy", "qz"]].to_numpy(float))[j[m]]
        T_ct_true = invert_T(T_wc_d) @ T_world_tag
        T_ct_est = T_from_xyz_quat(np.stack(det["t_cam_tag"].to_numpy())[m], np.stack(det["q_cam_tag_wxyz"].to_numpy())[m])
        dp, ang = alg.pose_errors(T_ct_est, T_ct_true)
        figures.update(median_position_error_m=round(float(np.median(dp)), 4),
                       median_rotation_error_deg=round(float(np.median(ang)), 3),
                       max_position_error_m=round(float(dp.max()), 4))
        formats.write_table(out / "errors.parquet", pd.DataFrame({"name": det["name"].to_numpy()[m],
                                                                  "position_error_m": dp, "rotation_error_deg": ang}))
    if not should.any():
        figures["why"] = f"n/a: no frame shows the whole tag at >= {MIN_TAG_PX:.0f} px"
    return figures
