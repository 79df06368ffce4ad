"""Navigation nodes: attitude -> ekf -> graph -> evaluate_trajectory (I/O around stages/).

Artifacts (docs/CONTRIBUTING-stages.md "Trajectories"):
- attitude: ``attitude.parquet`` stamp_s, qw, qx, qy, qz (R_odom_body), wx, wy, wz [rad/s], gap
- ekf: ``odometry_T_odom_body.parquet`` at camera stamps: stamp_s, name, x..qz (T_odom_body), vx, vy, vz,
  cov_6x6, rel_cov_6x6 (covariance of T_{i-1}⁻¹ T_i; NaN in row 0), sigma_pos_m, imu_segment (continuous
  IMU segment of the frame, −1 inside an IMU gap);
  ``track_T_odom_body.parquet`` full rate (IMU stamps): stamp_s, x..qz, vx, vy, vz
- graph: ``trajectory.parquet`` stamp_s, name, x..qz (T_world_cam), cov_6x6, sigma_pos_m;
  ``tags.parquet`` one row per tag factor: stamp_s, name, mahalanobis2, outlier, imu_segment;
  ``segments.json`` per IMU segment: frames, fitted heading drift, anchoring sightings, rejected
  sightings with their squared Mahalanobis distances
- evaluate_trajectory: ``ate.parquet`` (method, against, align, ate_m, matched, path_length_m,
  ref_path_length_m; against ``truth_tag_frame``: the graph against truth moved into the tag's
  frame, unaligned), ``metrics.json``, ``topdown.png`` (paper Fig. 4)
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pandas as pd

from flows.stage import stage, submit
from stages import attitude as att_alg
from stages import ekf as ekf_alg
from stages import evaluate_trajectory as ev_alg
from stages import graph as graph_alg
from stages.geometry import T_from_xyz_quat, match_stamps, matrix_to_quat_wxyz, poses_of, quat_wxyz_to_matrix
from storage import formats
from storage.artifacts import IngestArtifact
from storage.errors import StageError
from storage.store import Manifest
from storage.survey import IngestedSurvey

logger = logging.getLogger(__name__)
POSE_COLS = ["x", "y", "z", "qw", "qx", "qy", "qz"]


# -- attitude ----------------------------------------------------------------------
@stage("attitude", version="1")
def attitude(out: Path, cfg: att_alg.AttitudeSection, ingest: Manifest) -> dict:
    ing = IngestArtifact(ingest)
    imu = ing.sensor("imu")
    st = imu["stamp_s"].to_numpy(float)
    gyro = imu[["gyro_x", "gyro_y", "gyro_z"]].to_numpy(float)
    acc = imu[["acc_x", "acc_y", "acc_z"]].to_numpy(float)
    keep = att_alg.clean_imu(st, gyro, acc)
    r = att_alg.estimate_attitude(st[keep], gyro[keep], acc[keep], cfg, ing.survey.extrinsic("imu"))
    q = r.q_odom_body
    formats.write_table(out / "attitude.parquet", pd.DataFrame({
        "stamp_s": r.stamp_s, "qw": q[:, 0], "qx": q[:, 1], "qy": q[:, 2], "qz": q[:, 3],
        "wx": r.omega_body[:, 0], "wy": r.omega_body[:, 1], "wz": r.omega_body[:, 2], "gap": r.gap}))
    return {"rows": int(len(r.stamp_s)), "dropped_rows": int((~keep).sum()), "gaps": int(r.gap.sum()),
            "static_start": bool(r.static_start), "gyro_bias_radps": [round(float(b), 6) for b in r.gyro_bias],
            "filter": cfg.filter}


# -- ekf -----------------------------------------------------------------------------
def ekf_inputs(ingest: Manifest, attitude_m: Manifest) -> ekf_alg.EkfInputs:
    ing = IngestArtifact(ingest)
    a = formats.read_table(attitude_m.path("attitude.parquet"))
    dvl, prs, frames = ing.sensor("dvl"), ing.sensor("pressure"), ing.frames()
    return ekf_alg.EkfInputs(
        a["stamp_s"].to_numpy(float), a[["qw", "qx", "qy", "qz"]].to_numpy(float),
        a[["wx", "wy", "wz"]].to_numpy(float), a["gap"].to_numpy(bool),
        dvl["stamp_s"].to_numpy(float), dvl[["vel_x", "vel_y", "vel_z"]].to_numpy(float),
        dvl["valid"].fillna(False).to_numpy(bool), prs["stamp_s"].to_numpy(float), prs["depth_m"].to_numpy(float),
        frames["stamp_s"].to_numpy(float), ing.survey.extrinsic("dvl"))


@stage("ekf", version="1")
def ekf(out: Path, cfg: ekf_alg.EkfSection, ingest: Manifest, attitude: Manifest) -> dict:
    ing = IngestArtifact(ingest)
    inp = ekf_inputs(ingest, attitude)
    frames = ing.frames()
    r = ekf_alg.run_ekf(inp, cfg)
    cov = r.cov
    formats.write_table(out / "odometry_T_odom_body.parquet", pd.DataFrame({
        "stamp_s": r.frame_stamp_s, "name": frames["name"].to_numpy(), **ekf_alg.pose_rows(r.T_odom_body),
        "vx": r.v_body[:, 0], "vy": r.v_body[:, 1], "vz": r.v_body[:, 2],
        "cov_6x6": [c.ravel().tolist() for c in cov], "rel_cov_6x6": [c.ravel().tolist() for c in r.rel_cov],
        "sigma_pos_m": np.sqrt(np.trace(cov[:, 3:, 3:], axis1=1, axis2=2)), "imu_segment": r.imu_segment}))
    formats.write_table(out / "track_T_odom_body.parquet", pd.DataFrame({
        "stamp_s": r.track_stamp_s, **ekf_alg.pose_rows(r.track_T_odom_body),
        "vx": r.track_v_body[:, 0], "vy": r.track_v_body[:, 1], "vz": r.track_v_body[:, 2]}))
    T_cam = r.T_odom_body @ ing.survey.extrinsic("camera")
    return {"frames": int(len(r.frame_stamp_s)), "dvl_used": r.dvl_used, "dvl_invalid": r.dvl_invalid,
            "dvl_rejected": r.dvl_rejected, "depth_used": r.depth_used, "depth_rejected": r.depth_rejected,
            "path_length_m": round(ev_alg.path_length_m(T_cam[:, :3, 3]), 3),
            "final_sigma_pos_m": round(float(np.sqrt(np.trace(cov[-1, 3:, 3:]))), 4),
            "imu_segments": int(r.imu_segment.max()) + 1 if len(r.imu_segment) else 0,
            "frames_in_imu_gaps": int((r.imu_segment < 0).sum())}


# -- graph ---------------------------------------------------------------------------
def tag_detections(detections: pd.DataFrame, frames: pd.DataFrame, tol_s: float = 1e-3) -> graph_alg.TagDetections:
    """Map detections.parquet rows to frame indices (by name, else by stamp within ``tol_s``)."""
    if len(detections) == 0:
        return graph_alg.TagDetections(np.zeros(0, int), np.zeros((0, 4, 4)), np.zeros((0, 6, 6)))
    by_name = {n: i for i, n in enumerate(frames["name"])}
    by_stamp = match_stamps(detections["stamp_s"].to_numpy(float), frames["stamp_s"].to_numpy(float), tol_s)
    idx = np.array([by_name.get(n, int(j)) for n, j in zip(detections["name"], by_stamp)], np.int64)
    ok = idx >= 0
    if (~ok).any():
        logger.warning("graph: %d detection(s) match no frame and are ignored", (~ok).sum())
    d = detections[ok]
    T = T_from_xyz_quat(np.stack(d["t_cam_tag"].map(np.asarray)), np.stack(d["q_cam_tag_wxyz"].map(np.asarray)))
    cov = np.stack(d["cov_6x6"].map(lambda c: np.asarray(c, float).reshape(6, 6)))
    return graph_alg.TagDetections(idx[ok], T, cov)


def build_pose_graph(cfg: graph_alg.GraphSection, ingest: Manifest, ekf_m: Manifest, landmark: Manifest,
                     attitude_m: Manifest | None = None) -> tuple[graph_alg.PoseGraph, pd.DataFrame]:
    """The PoseGraph of a run, from artifacts (later stages rebuild it to add pose priors)."""
    ing = IngestArtifact(ingest)
    odo = formats.read_table(ekf_m.path("odometry_T_odom_body.parquet"))
    frames = ing.frames()
    det_p = landmark.path("detections.parquet")
    det_df = formats.read_table(det_p) if det_p.is_file() else pd.DataFrame(columns=["stamp_s", "name"])
    rel = np.stack(odo["rel_cov_6x6"].map(lambda c: np.asarray(c, float).reshape(6, 6)))
    depth = up = None
    if cfg.depth_factors:
        prs = ing.sensor("pressure")
        depth = np.interp(odo["stamp_s"], prs["stamp_s"], prs["depth_m"], left=np.nan, right=np.nan)
    if cfg.gravity_factors:
        if attitude_m is None:
            raise StageError("graph: gravity_factors needs the attitude artifact")
        a = formats.read_table(attitude_m.path("attitude.parquet"))
        j = np.clip(np.searchsorted(a["stamp_s"].to_numpy(), odo["stamp_s"].to_numpy()), 0, len(a) - 1)
        up = quat_wxyz_to_matrix(a[["qw", "qx", "qy", "qz"]].to_numpy(float)[j])[:, 2, :]
    seg = odo["imu_segment"].to_numpy(int) if "imu_segment" in odo.columns else None   # older ekf artifacts: one
    pg = graph_alg.PoseGraph(cfg, poses_of(odo), rel, ing.survey.extrinsic("camera"),
                             tag_detections(det_df, frames), depth, up, odo["stamp_s"].to_numpy(float), seg)
    return pg, odo


@stage("graph", version="1")
def graph(out: Path, cfg: graph_alg.GraphSection, ingest: Manifest, ekf: Manifest, landmark: Manifest,
          attitude: Manifest) -> dict:
    pg, odo = build_pose_graph(cfg, ingest, ekf, landmark, attitude)
    sol = pg.solve()
    cov, sigma = sol.cov, sol.sigma_pos_m
    if cfg.marginals and (cfg.consider_scale_sigma > 0 or cfg.consider_heading_sigma_deg > 0):
        from stages.splat.odom_scale import consider_covariance

        rel = np.stack(odo["rel_cov_6x6"].map(lambda c: np.asarray(c, float).reshape(6, 6)))
        cov, sigma = consider_covariance(
            lambda T: graph_alg.PoseGraph(cfg, T, rel, pg.T_body_cam, pg.det, pg.depth_m, pg.up_in_body, pg.stamp_s,
                                          pg.segment), poses_of(odo), sol, cfg.consider_scale_sigma,
            np.radians(cfg.consider_heading_sigma_deg))
    formats.write_table(out / "trajectory.parquet", pd.DataFrame({
        "stamp_s": odo["stamp_s"], "name": odo["name"], **ekf_alg.pose_rows(sol.T_world_cam),
        "cov_6x6": [c.ravel().tolist() for c in cov], "sigma_pos_m": sigma}))
    fi = pg.det.frame_index
    formats.write_table(out / "tags.parquet", pd.DataFrame({
        "stamp_s": odo["stamp_s"].to_numpy()[fi], "name": odo["name"].to_numpy()[fi],
        "mahalanobis2": sol.tag_mahalanobis2, "outlier": sol.outliers, "imu_segment": pg.segment[fi]}))
    segs = [s.as_dict() for s in sol.segments]
    formats.write_json(out / "segments.json", {"segments": segs})
    real = [s for s in segs if s["segment"] >= 0]
    return {"poses": int(pg.N), "tag_factors": sol.tag_factors, "outliers_rejected": int(sol.outliers.sum()),
            "iterations": sol.iterations, "anchored": sol.anchored,
            "error_initial": round(sol.error_initial, 3), "error_final": round(sol.error_final, 3),
            "kernel": cfg.robust_kernel, "yaw_drift_radps": round(sol.yaw_drift_radps, 6),
            "mean_sigma_pos_m": round(float(np.nanmean(sigma)), 4),
            "mean_sigma_pos_white_m": round(float(np.nanmean(sol.sigma_pos_m)), 4),
            "imu_segments": len(real), "segment_yaw_drift_radps": [round(s["yaw_drift_radps"], 6) for s in real],
            "segment_anchoring_sightings": [s["anchoring"] for s in real],
            "segment_rejected_sightings": [len(s["rejected_frames"]) for s in segs],
            "timings": {"solve_s": round(sol.solve_s, 3)}}


# -- evaluate_trajectory ------------------------------------------------------------------
def _frame_rows(df: pd.DataFrame, frames: pd.DataFrame) -> np.ndarray:
    """[F] the row of an estimate ([E], by ``name``) of each frame, NaN where it has none."""
    row = pd.Series(np.arange(len(df)), index=df["name"].astype(str).to_numpy())
    row = row[~row.index.duplicated()]
    return row.reindex(frames["name"].astype(str).to_numpy()).to_numpy(float)


def per_frame_cov(df: pd.DataFrame, frames: pd.DataFrame) -> np.ndarray:
    """[F, 6, 6] an estimate's ``cov_6x6`` column over the frames (NaN where missing), as :func:`_per_frame`."""
    j = _frame_rows(df, frames)
    out = np.full((len(frames), 6, 6), np.nan)
    for k in np.flatnonzero(np.isfinite(j)):
        out[k] = np.asarray(df["cov_6x6"].iloc[int(j[k])], float).reshape(6, 6)
    return out


def graph_nees(traj: pd.DataFrame, frames: pd.DataFrame, fi: np.ndarray, truth_tag: ev_alg.Traj) -> dict:
    """``graph.nees_*``: the graph's marginals against the truth in the tag frame (frames ``fi``, the rows of
    ``truth_tag``), :func:`stages.evaluate_trajectory.nees`."""
    from stages.geometry import T_from_xyz_quat

    X, Q = _per_frame(traj, frames, traj[["x", "y", "z"]].to_numpy(float), traj[["qw", "qx", "qy", "qz"]].to_numpy(float))
    T_est = T_from_xyz_quat(X[fi], Q[fi])
    T_true = T_from_xyz_quat(np.asarray(truth_tag.xyz, np.float64), np.asarray(truth_tag.q_wxyz, np.float64))
    return ev_alg.nees(T_est, per_frame_cov(traj, frames)[fi], T_true).figures("graph.")


def _per_frame(df: pd.DataFrame, frames: pd.DataFrame, xyz: np.ndarray, q_wxyz: np.ndarray):
    """Rows of an estimate ([E] by ``name``) as arrays over the frames ([F, 3], [F, 4]; NaN where missing)."""
    j = _frame_rows(df, frames)
    ok = np.isfinite(j)
    X, Q = np.full((len(frames), 3), np.nan), np.full((len(frames), 4), np.nan)
    X[ok], Q[ok] = xyz[j[ok].astype(int)], q_wxyz[j[ok].astype(int)]
    return X, Q


def reference_trajectories(survey: IngestedSurvey) -> dict[str, tuple[Path, pd.DataFrame, float]]:
    """against -> (file, table, offset [s] that puts its stamps on the common clock).

    docs/ARCHITECTURE.md "Survey folder": reference/trajectory.csv is on the camera clock (the image
    names' stamps), so clock_offsets_s.camera applies to it as to the frames; truth/trajectory.csv
    is on the common clock, and a survey may carry that file alone of truth/."""
    out = {}
    if survey.reference_trajectory:
        p = survey.reference_trajectory
        out["reference"] = (p, formats.read_trajectory_csv(p), survey.clock_offset_s("camera"))
    truth_p = survey.truth_dir / "trajectory.csv"
    if truth_p.is_file():
        out["truth"] = (truth_p, formats.read_trajectory_csv(truth_p), 0.0)
    return out


TAG_FRAME = "truth_tag_frame"   # ``against`` of the unaligned error in the tag frame (ate.parquet)


def truth_T_tag_world(survey: IngestedSurvey) -> tuple[np.ndarray, str]:
    """T_tag_world of the survey's truth (flows.nodes.evaluate.read_tag_truth), and where it came from."""
    from flows.nodes.evaluate import read_tag_truth
    from stages.geometry import invert_T

    t = read_tag_truth(survey)
    return invert_T(t.T_world_tag), t.source


def tag_frame_error(est: ev_alg.Traj, truth: ev_alg.Traj, T_tag_world: np.ndarray, max_diff_s: float) -> ev_alg.AteResult:
    """RMS position error [m] of ``est`` (tag frame, as every trajectory here) against the truth
    moved into the tag's frame, without alignment (evo APE without -a): what an SE(3) alignment
    hides where the whole trajectory is turned about the tag."""
    return ev_alg.ate(est, ev_alg.in_frame(truth, T_tag_world), "none", max_diff_s)


def associate_reference(against: str, path: Path, ref_df: pd.DataFrame, offset_s: float, frames: pd.DataFrame,
               max_diff_s: float) -> ev_alg.Association:
    st = ref_df["stamp_s"].to_numpy(float) + offset_s
    fst = frames["stamp_s"].to_numpy(float)
    a = ev_alg.associate_frames(frames["name"].to_numpy(), fst, st,
                                ref_df["image"].to_numpy() if "image" in ref_df.columns else None, max_diff_s)
    clock = (f"camera clock + clock_offsets_s.camera = {offset_s:+g} s" if against == "reference"
             else "common clock")
    if len(a.frame_index) < 3:
        raise StageError(
            f"evaluate_trajectory: {path}: only {len(a.frame_index)} of {len(ref_df)} rows match a frame "
            f"(by the image column, or by stamp within {max_diff_s} s on the {clock}); its stamps span "
            f"{st.min() if len(st) else float('nan'):.3f}..{st.max() if len(st) else float('nan'):.3f} s, the "
            f"frames' {fst.min():.3f}..{fst.max():.3f} s (common clock). Check survey.yaml clock_offsets_s.camera, "
            "add an 'image' column (frame file names), or raise evaluate_trajectory.max_time_diff_s")
    logger.info("evaluate_trajectory: %s: matched %d of %d rows to frames (%d by image, %d by stamp on the %s)",
                against, len(a.frame_index), len(ref_df), a.by_image, a.by_stamp, clock)
    return a


@stage("evaluate_trajectory", version="2")
def evaluate_trajectory(out: Path, cfg: ev_alg.EvaluateTrajectorySection, ingest: Manifest, ekf: Manifest,
                        graph: Manifest) -> dict:
    ing = IngestArtifact(ingest)
    survey, frames = ing.survey, ing.frames()
    odo = formats.read_table(ekf.path("odometry_T_odom_body.parquet"))
    traj = formats.read_table(graph.path("trajectory.parquet"))
    T_ekf_cam = poses_of(odo) @ survey.extrinsic("camera")
    est = {"ekf": (_per_frame(odo, frames, T_ekf_cam[:, :3, 3], matrix_to_quat_wxyz(T_ekf_cam[:, :3, :3])), cfg.align_ekf),
           "graph": (_per_frame(traj, frames, traj[["x", "y", "z"]].to_numpy(float),
                                traj[["qw", "qx", "qy", "qz"]].to_numpy(float)), cfg.align_graph)}
    refs = reference_trajectories(survey)
    rows = []
    figures: dict = {"ekf.path_length_m": round(ev_alg.path_length_m(T_ekf_cam[:, :3, 3]), 3),
                     "graph.path_length_m": round(ev_alg.path_length_m(traj[["x", "y", "z"]].to_numpy()), 3),
                     "graph.tag_factors": graph.figures.get("tag_factors"),
                     "graph.outliers_rejected": graph.figures.get("outliers_rejected")}
    aligned: dict = {}
    fst = frames["stamp_s"].to_numpy(float)
    for against, (path, ref_df, offset_s) in refs.items():
        a = associate_reference(against, path, ref_df, offset_s, frames, cfg.max_time_diff_s)
        suffix = "" if against == "reference" or "reference" not in refs else "_truth"
        figures[f"{against}.path_length_m"] = round(ev_alg.path_length_m(ref_df[["x", "y", "z"]].to_numpy()), 3)
        figures[f"{against}.matched"] = len(a.frame_index)
        for method, ((X, Q), align) in est.items():
            ok = np.isfinite(X[a.frame_index]).all(axis=1)
            fi, ri = a.frame_index[ok], a.ref_index[ok]
            ref = ev_alg.Traj(fst[fi], ref_df[["x", "y", "z"]].to_numpy(float)[ri],
                              ref_df[["qw", "qx", "qy", "qz"]].to_numpy(float)[ri])
            # one stamp per pair (the frame's): the association above is exact, evo only aligns
            r = ev_alg.ate(ev_alg.Traj(fst[fi], X[fi], Q[fi]), ref, align, cfg.max_time_diff_s)
            rows.append({"method": method, "against": against, "align": align, "ate_m": r.ate_rmse_m,
                         "matched": r.matched, "path_length_m": r.path_length_m,
                         "ref_path_length_m": r.ref_path_length_m, "scale": r.scale})
            figures[f"{method}.ate{suffix}_m"] = round(r.ate_rmse_m, 4)
            aligned.setdefault(against, {"ref": r.ref_xyz})[method] = r.aligned_xyz
            if against == "truth" and method == "graph":   # the EKF's frame is the odometry's, not the tag's
                T_tag_world, figures["tag_frame.source"] = truth_T_tag_world(survey)
                u = tag_frame_error(ev_alg.Traj(fst[fi], X[fi], Q[fi]), ref, T_tag_world, cfg.max_time_diff_s)
                rows.append({"method": method, "against": TAG_FRAME, "align": "none", "ate_m": u.ate_rmse_m,
                             "matched": u.matched, "path_length_m": u.path_length_m,
                             "ref_path_length_m": u.ref_path_length_m, "scale": 1.0})
                figures["graph.ate_tag_frame_truth_m"] = round(u.ate_rmse_m, 4)
                figures.update(graph_nees(traj, frames, fi, ev_alg.in_frame(ref, T_tag_world)))
        g = next(r for r in reversed(rows) if r["method"] == "graph" and r["against"] == against)
        figures[f"graph.path_length_error{suffix}_pct"] = round(
            100 * (g["path_length_m"] - g["ref_path_length_m"]) / max(g["ref_path_length_m"], 1e-9), 3)
    if not refs:
        logger.warning("evaluate_trajectory: no reference/trajectory.csv and no truth/trajectory.csv: no ATE")
    figures["graph.sigma_distance_spearman"] = round(ev_alg.uncertainty_distance_spearman(
        traj["sigma_pos_m"].to_numpy(float), traj[["x", "y", "z"]].to_numpy(float)), 4)
    formats.write_table(out / "ate.parquet", pd.DataFrame(rows, columns=[
        "method", "against", "align", "ate_m", "matched", "path_length_m", "ref_path_length_m", "scale"]))
    formats.write_json(out / "metrics.json", {"rows": rows, "figures": figures})
    if cfg.plot and aligned:
        against = "reference" if "reference" in aligned else "truth"
        plot_topdown(out / "topdown.png", aligned[against], against, survey.name)
    return {**figures, "timings": {"graph.solve_s": graph.timings.get("solve_s")}}  # wall time: never keyed


def plot_topdown(path: Path, xyz: dict[str, np.ndarray], against: str, title: str) -> None:
    """Top-down view of aligned trajectories (report code; the paper's Fig. 4)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 6), dpi=120)
    style = {"ref": ("k", against, 1.6), "ekf": ("tab:orange", "EKF dead reckoning", 1.0),
             "graph": ("tab:blue", "GTSAM pose graph", 1.0)}
    for k, p in xyz.items():
        c, label, lw = style.get(k, ("grey", k, 1.0))
        ax.plot(p[:, 0], p[:, 1], color=c, lw=lw, label=label)
    ax.plot([0], [0], "s", color="red", ms=6, label="tag")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"{title}: trajectories (top view)")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


# -- wiring ----------------------------------------------------------------------------
def navigation(ctx, cfg_attitude, cfg_ekf, cfg_graph, cfg_eval, ingest: Manifest, landmark: Manifest) -> dict:
    """attitude -> ekf -> graph -> evaluate_trajectory (flows.stage.submit: futures inside
    a Prefect flow, Manifests outside one; a failed stage skips the ones after it)."""
    a = submit(attitude, ctx, cfg_attitude, ingest=ingest)
    e = submit(ekf, ctx, cfg_ekf, ingest=ingest, attitude=a)
    g = submit(graph, ctx, cfg_graph, ingest=ingest, ekf=e, landmark=landmark, attitude=a)
    v = submit(evaluate_trajectory, ctx, cfg_eval, ingest=ingest, ekf=e, graph=g)
    return {"attitude": a, "ekf": e, "graph": g, "evaluate_trajectory": v}
