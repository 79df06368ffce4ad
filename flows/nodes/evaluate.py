"""Evaluation nodes: the only stages that read the survey's truth/ (docs/ARCHITECTURE.md "Survey folder")."""
from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from flows.stage import stage, submit
from stages import evaluate_landmark as alg
from storage import formats
from storage.artifacts import IngestArtifact
from storage.errors import StageError
from storage.store import Manifest
from storage.survey import IngestedSurvey

logger = logging.getLogger(__name__)

MIN_TAG_PX = 40.0  # issue 4: recall over frames where the whole tag is visible and ≥ 40 px across
# [s] a truth row without an ``image`` is the frame nearest in stamp within this (common clock;
# the default of evaluate_trajectory.max_time_diff_s)
MAX_TIME_DIFF_S = 0.02


def read_tag_truth(survey: IngestedSurvey) -> alg.TagTruth:
    """The tag's true pose: truth/tag_pose.json, or, without it, world = tag frame
    (:func:`stages.evaluate_landmark.tag_truth`); a file that is not a finite 4x4 T_world_tag with
    its corners names itself and the fix."""
    p = survey.truth_dir / "tag_pose.json"
    try:
        pose = json.loads(p.read_text()) if p.is_file() else None
        t = alg.tag_truth(pose, float(survey.meta.landmark.size_m))
        if t.T_world_tag.shape != (4, 4) or not np.isfinite(t.T_world_tag).all():
            raise ValueError(f"T_world_tag has shape {t.T_world_tag.shape}, not a finite 4x4")
    except (ValueError, KeyError, TypeError) as ex:
        raise StageError(f"evaluate: {p}: cannot read T_world_tag ({ex}); it must hold a 4x4 'T_world_tag' "
                         "and 'corners_world_m', or be removed (world = tag frame)") from ex
    return t


@stage("evaluate_landmark", version="2")
def evaluate_landmark(out: Path, cfg, ingest: Manifest, landmark: Manifest, rectify: Manifest) -> dict:
    """Tag recall and T_cam_tag errors against truth/trajectory.csv (+ truth/tag_pose.json when present)."""
    survey = IngestArtifact(ingest).survey
    truth = survey.truth_dir
    if not (truth / "trajectory.csv").is_file():
        why = "n/a (the survey has no truth/trajectory.csv; only simulated surveys do)"
        logger.info("evaluate_landmark: %s", why)
        return {"recall": None, "why": why}
    tag = read_tag_truth(survey)
    frames = formats.read_table(rectify.path("frames.parquet"))
    ok = frames[frames["ok"]]
    if ok.empty:
        return {"recall": None, "why": f"n/a (no frame was rectified: {rectify.path('frames.parquet')})"}
    intr = formats.read_json(Path(ok["artifact"].iloc[0]) / "intrinsics.json")["full"]
    ev = alg.evaluate_detections(frames, formats.read_table(landmark.path("detections.parquet")),
                                 formats.read_trajectory_csv(truth / "trajectory.csv"), tag,
                                 np.asarray(intr["K"], float), int(intr["width"]), int(intr["height"]),
                                 MAX_TIME_DIFF_S, MIN_TAG_PX)
    f = ev.figures
    logger.info("evaluate_landmark: %d frames matched to truth (%d by image, %d by stamp); recall %s; "
                "median tag position error %s m", f["frames_with_truth"], f["truth_matched_by_image"],
                f["truth_matched_by_stamp"], f["recall"], f.get("median_position_error_m", f.get("pose_error")))
    if len(ev.errors):
        formats.write_table(out / "errors.parquet", ev.errors)
    return f


# -- evaluate_depth: the monodepth maps against truth/depth (held-out frames) -------------------
def _truth_depth(survey: IngestedSurvey, name: str, K_crop: np.ndarray, w: int, h: int) -> np.ndarray | None:
    """truth/depth/<stem>.npy (undistorted full pinhole view, K of survey.yaml) seen through the crop K."""
    from stages.monodepth import geometry as geo
    from stages.monodepth.reference import image_key

    p = survey.truth_dir / "depth" / f"{image_key(name)}.npy"
    if not p.is_file():
        return None
    return geo.resample_depth(np.load(p).astype(np.float32), survey.meta.camera.K(), K_crop, w, h)


DEPTH_METHODS = ("plane", "reference_plane", "pseudo_gt", "model", "model_raw", "model_dvl_anchor")


@stage("evaluate_depth", version="1")
def evaluate_depth(out: Path, cfg, ingest: Manifest, rectify: Manifest, pseudo_gt: Manifest, train: Manifest,
                   monodepth: Manifest) -> dict:
    """Held-out AbsRel / δ1 (Eigen et al. 2014) of the written depth maps, the raw and the
    DVL-anchored model output, the pseudo-GT and the DVL plane baseline against truth/depth, and
    the DVL plane anchored to the reference points as the written maps are, with no network
    (``reference_plane``: what the network adds is ``absrel_gain_vs_reference_plane``).

    Frames: the validation split when monodepth.train fine-tuned, else every frame (none of
    this survey was trained on). The ingest manifest keys truth/ (its ``digests.truth``)."""
    from flows.nodes.monodepth import _plane, reference_anchor
    from stages.monodepth import anchor
    from stages.monodepth import geometry as geo
    from stages.monodepth.metrics import depth_metrics, pooled

    survey = IngestArtifact(ingest).survey
    if not (survey.truth_dir / "depth").is_dir():
        return {"eval_frames": 0, "eval": "n/a (the survey has no truth/depth; only simulated surveys do)"}
    split = formats.read_json(train.path("split.json"))
    val = set(split.get("val", []))
    md = formats.read_table(monodepth.path("frames.parquet"))
    pg = formats.read_table(pseudo_gt.path("frames.parquet")).set_index("name")
    art = formats.read_table(rectify.path("frames.parquet")).set_index("name")["artifact"]
    has_model = monodepth.figures.get("model_source", "none") != "none"
    params = monodepth.figures.get("anchor_params")
    params = params if has_model and params and params.get("kind") != "off" else None
    ev: dict[str, list] = {k: [] for k in DEPTH_METHODS}
    point_err: list[np.ndarray] = []
    for r in md.itertuples(index=False):
        if not r.depth or (split.get("trained") and r.name not in val):
            continue
        intr = formats.read_json(Path(art[r.name]) / "intrinsics.json")["crop"]
        K, w, h = np.asarray(intr["K"], np.float64), int(intr["width"]), int(intr["height"])
        truth = _truth_depth(survey, r.name, K, w, h)
        if truth is None:
            continue
        depth = formats.read_exr(monodepth.path(r.depth))
        mask = formats.read_png(monodepth.path(r.mask)) > 0
        mask = mask[..., 0] if mask.ndim == 3 else mask
        alt = float(pg.loc[r.name, "dvl_altitude_m"]) if r.name in pg.index else float("nan")
        plane = _plane(survey, K, w, h, alt)
        ev["plane"].append(depth_metrics(plane, truth))
        if params is not None and (plane > 0).any():
            # the network's contribution: the DVL plane anchored to the frame's reference points
            # exactly as the written map is, with no network at all
            a = reference_anchor(params, pseudo_gt, pg, r.name, plane, K)
            if a.kind != "none":
                ev["reference_plane"].append(depth_metrics(anchor.apply(plane, a.coef, K), truth, mask))
        ev["model"].append(depth_metrics(depth, truth, mask))
        if has_model:
            # written = the raw output with the frame's anchor applied (stages.monodepth.anchor)
            raw = anchor.unapply(depth, r.anchor_coef, K) if str(r.anchor) != "none" else depth
            ev["model_raw"].append(depth_metrics(raw, truth, mask))
            if np.isfinite(r.anchor_scale):
                ev["model_dvl_anchor"].append(depth_metrics(raw * r.anchor_scale, truth, mask))
        if r.name in pg.index and bool(pg.loc[r.name, "ok"]):
            z = np.load(pseudo_gt.path(pg.loc[r.name, "file"]))
            ev["pseudo_gt"].append(depth_metrics(z["depth_m"], truth, z["mask"]))
        both = mask & (truth > 0)
        ray = np.linalg.norm(geo.pixel_rays(K, w, h), axis=-1)   # z-depth -> range along the ray
        point_err.append((np.abs(depth - truth) * ray)[both])
    figures: dict = {"eval_frames": len(ev["model"]),
                     "frames": "held-out (validation split)" if split.get("trained") else "all (none trained on)"}
    for k, lst in ev.items():
        m = pooled(lst)
        figures[f"absrel_{k}"] = round(m.absrel, 4) if m.pixels else None
        figures[f"delta1_{k}"] = round(m.delta1, 4) if m.pixels else None
    figures["absrel"] = figures["absrel_model"]
    figures["delta1"] = figures["delta1_model"]
    if figures["absrel_model"] is not None and figures["absrel_plane"]:
        figures["absrel_gain_vs_plane"] = round(1.0 - figures["absrel_model"] / figures["absrel_plane"], 4)
        if figures["absrel_model_raw"] is not None:
            figures["absrel_gain_raw_vs_plane"] = round(1.0 - figures["absrel_model_raw"] / figures["absrel_plane"], 4)
    if figures["absrel_model"] is not None and figures["absrel_reference_plane"]:
        # what the network adds to its anchor: > 0 when the written maps beat the anchored plane
        figures["absrel_gain_vs_reference_plane"] = round(1.0 - figures["absrel_model"] / figures["absrel_reference_plane"], 4)
    if point_err:
        figures["point_error_median_m"] = round(float(np.median(np.concatenate(point_err))), 4)
    if not ev["model"]:
        figures["eval"] = "n/a (no truth/depth for the evaluated frames)"
    logger.info("evaluate_depth: %d frames; AbsRel model %s / pseudo-GT %s / DVL plane %s", figures["eval_frames"],
                figures["absrel_model"], figures["absrel_pseudo_gt"], figures["absrel_plane"])
    return figures


def evaluation_depth(ctx, ingest, rectify, stages: dict) -> dict:
    """Wiring: {"evaluate_depth"} from the monodepth stages' results (flows.stage.submit)."""
    return {"evaluate_depth": submit(evaluate_depth, ctx, None, ingest=ingest, rectify=rectify,
                                     pseudo_gt=stages["monodepth.pseudo_gt"], train=stages["monodepth.train"],
                                     monodepth=stages["monodepth"])}
