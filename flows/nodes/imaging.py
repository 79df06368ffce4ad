"""Imaging nodes: develop, rectify, landmark — per frame (mapped), then one aggregate each.

Per-frame stages share the aggregate's stage name (``develop``, ``rectify``, ``landmark``)
and carry the frame's name as ``item``, so ``reefmap status`` shows one line per stage
with the per-frame counts (done / cached) and the aggregate's figures.

Cache keys of the per-frame tasks depend only on that frame (its bytes, or the per-frame
artifact of the stage before), the calibration / landmark block of survey.json (plain
JSON values, not the ingest manifest, whose digest changes whenever a frame is added) and
the stage's config section: adding frames to a survey recomputes only the new frames.

Bad frames (empty, truncated, unknown format, wrong size) never raise in a per-frame task:
the artifact records ``ok: false`` and the reason, downstream per-frame tasks pass the
reason on, and the aggregates list them (``frames_failed``, ``failed``). Under
``on_bad_frame="fail"`` the develop aggregate raises a StageError naming them instead,
before anything downstream runs (the per-frame keys do not depend on this switch).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from flows.stage import resolve, stage, submit, submit_map
from stages import develop as dev_alg
from stages import landmark as lm_alg
from stages import rectify as rect_alg
from stages.develop import DevelopSection
from stages.geometry import matrix_to_quat_wxyz
from stages.landmark import LandmarkSection
from stages.rectify import RectifySection
from storage import formats
from storage.artifacts import IngestArtifact
from storage.errors import StageError
from storage.store import Manifest

logger = logging.getLogger(__name__)


# -- per-frame nodes -----------------------------------------------------------
@stage("develop", version="1")
def develop_frame(out: Path, cfg: DevelopSection, frame: Path, ext: str) -> dict:
    """One frame file -> develop.png (8-bit sRGB) [+ linear.exr]."""
    name = frame.name
    try:
        data = frame.read_bytes()
        d = dev_alg.develop_bytes(data, f"{frame.stem}{ext}", cfg)
    except dev_alg.BadFrame as e:
        logger.warning("develop: frame %s skipped: %s", name, e.reason)
        return {"ok": False, "reason": e.reason}
    except OSError as e:
        return {"ok": False, "reason": f"cannot read the file ({e.strerror or e})"}
    formats.write_png(out / "develop.png", d.srgb8)
    if cfg.write_linear_exr:
        formats.write_exr_rgb(out / "linear.exr", d.linear)
    h, w = d.srgb8.shape[:2]
    return {"ok": True, "source": d.source, "width": w, "height": h,
            "wb_gains": [round(g, 5) for g in d.wb_gains], "exposure_gain": round(d.exposure_gain, 5),
            "matrix": d.matrix_source}


@stage("rectify", version="1")
def rectify_frame(out: Path, cfg: RectifySection, developed: Manifest, camera: dict) -> dict:
    """develop.png -> full.png (undistorted), crop.png (centre crop, resized), intrinsics.json."""
    if not developed.figures.get("ok", False):
        return {"ok": False, "reason": f"develop: {developed.figures.get('reason', 'failed')}"}
    r = rect_alg.make_rectifier(camera, cfg)
    img = formats.read_png(developed.path("develop.png"))
    try:
        res = rect_alg.rectify(img, r, cfg.interpolation)
    except StageError as e:
        return {"ok": False, "reason": str(e)}
    formats.write_png(out / "full.png", res.full)
    formats.write_png(out / "crop.png", res.crop)
    formats.write_json(out / "intrinsics.json", rect_alg.intrinsics_json(r))
    return {"ok": True, "crop_width": r.crop_size[0], "crop_height": r.crop_size[1],
            "valid_fraction": round(r.valid_fraction, 4)}


@stage("landmark", version="1")
def landmark_frame(out: Path, cfg: LandmarkSection, rectified: Manifest, landmark: dict) -> dict:
    """full.png + intrinsics.json -> detection.json (pose, covariance) or the reason for none."""
    import cv2

    if not rectified.figures.get("ok", False):
        return {"ok": False, "reason": rectified.figures.get("reason", "rectify failed")}
    K = np.asarray(formats.read_json(rectified.path("intrinsics.json"))["full"]["K"], float)
    gray = cv2.cvtColor(formats.read_png(rectified.path("full.png")), cv2.COLOR_RGB2GRAY)
    det = lm_alg.detect_tag(gray, K, landmark["family"], int(landmark["id"]), float(landmark["size_m"]), cfg)
    rec: dict[str, Any] = {"status": det.status, "detail": det.detail}
    if det.pose is not None:
        p = det.pose
        rec.update(t_cam_tag=p.t_cam_tag.tolist(), q_cam_tag_wxyz=matrix_to_quat_wxyz(p.R_cam_tag).tolist(),
                   reproj_error_px=p.reproj_error_px, tag_size_px=p.tag_size_px,
                   range_m=float(np.linalg.norm(p.t_cam_tag)), cov_6x6=p.cov_6x6.ravel().tolist(),
                   corners_px=p.corners_px.tolist(), ambiguity_ratio=min(p.ambiguity_ratio, 1e6),
                   ambiguity_chi2=min(p.ambiguity_chi2, 1e9))
    formats.write_json(out / "detection.json", rec)
    return {"ok": True, "status": det.status}


# -- aggregates ----------------------------------------------------------------
def _frame_table(ingest: Manifest, per_frame: list[Manifest]) -> pd.DataFrame:
    frames = IngestArtifact(ingest).frames()
    if len(frames) != len(per_frame):
        raise StageError(f"{len(per_frame)} per-frame artifacts for {len(frames)} frames in "
                         f"{ingest.path('frames.parquet')}; rerun the flow")
    return pd.DataFrame({
        "stamp_s": frames["stamp_s"].to_numpy(np.float64),
        "name": frames["name"].astype(str).to_numpy(),
        "ok": [bool(m.figures.get("ok", False)) for m in per_frame],
        "reason": [str(m.figures.get("reason", "")) for m in per_frame],
        "artifact": [str(m.path()) for m in per_frame],
    })


def _failed(t: pd.DataFrame) -> list[dict[str, str]]:
    return [{"name": n, "reason": r} for n, r in zip(t["name"], t["reason"]) if r]


@stage("develop", version="1")
def develop_aggregate(out: Path, cfg: DevelopSection, ingest: Manifest, frames: list[Manifest],
                      on_bad_frame: str = "skip") -> dict:
    t = _frame_table(ingest, frames)
    failed = _failed(t[~t["ok"]])
    if failed and on_bad_frame == "fail":
        lines = "; ".join(f"{f['name']}: {f['reason']}" for f in failed)
        raise StageError(f"{len(failed)} frame(s) cannot be developed ({lines}); remove or replace them, "
                         "or set run.on_bad_frame=skip to go on without them")
    formats.write_table(out / "frames.parquet", t)
    # which colour matrix the RAW frames were developed with (stages.develop.MATRIX_SOURCES)
    matrices: dict[str, int] = {}
    for m in frames:
        if m.figures.get("ok") and m.figures.get("source") == "raw":
            matrices[m.figures["matrix"]] = matrices.get(m.figures["matrix"], 0) + 1
    return {"frames_ok": int(t["ok"].sum()), "frames_failed": len(failed), "failed": failed,
            "matrices": dict(sorted(matrices.items()))}


@stage("rectify", version="1")
def rectify_aggregate(out: Path, cfg: RectifySection, ingest: Manifest, frames: list[Manifest]) -> dict:
    t = _frame_table(ingest, frames)
    formats.write_table(out / "frames.parquet", t)
    ok = [m for m in frames if m.figures.get("ok")]
    fig = {"frames": int(t["ok"].sum()), "frames_failed": int((~t["ok"]).sum()), "failed": _failed(t[~t["ok"]]),
           "crop_width": ok[0].figures["crop_width"] if ok else None,
           "crop_height": ok[0].figures["crop_height"] if ok else None,
           "full_valid_fraction": ok[0].figures["valid_fraction"] if ok else None}
    return fig


DETECTION_COLUMNS = ("stamp_s", "name", "t_cam_tag", "q_cam_tag_wxyz", "reproj_error_px", "tag_size_px",
                     "range_m", "cov_6x6")


@stage("landmark", version="1")
def landmark_aggregate(out: Path, cfg: LandmarkSection, ingest: Manifest, frames: list[Manifest]) -> dict:
    t = _frame_table(ingest, frames)
    rows, status = [], []
    for (stamp, name, ok), m in zip(t[["stamp_s", "name", "ok"]].itertuples(index=False), frames):
        if not ok:
            status.append(("failed", ""))
            continue
        d = formats.read_json(m.path("detection.json"))
        status.append((d["status"], d.get("detail", "")))
        if d["status"] == "detected":
            rows.append({"stamp_s": float(stamp), "name": name, **{k: d[k] for k in DETECTION_COLUMNS[2:]}})
    det = pd.DataFrame(rows, columns=list(DETECTION_COLUMNS))
    formats.write_table(out / "detections.parquet", det)
    t = t.assign(status=[s for s, _ in status], detail=[d for _, d in status])
    formats.write_table(out / "frames.parquet", t)
    counts = t["status"].value_counts().to_dict()
    n_ok = int(t["ok"].sum())
    return {
        "detections": len(det),
        # without truth the visible-tag denominator is unknown: detections / readable frames
        "detections_per_frame_no_truth": round(len(det) / n_ok, 4) if n_ok else 0.0,
        "median_reproj_error_px": round(float(det["reproj_error_px"].median()), 4) if len(det) else None,
        "median_range_m": round(float(det["range_m"].median()), 4) if len(det) else None,
        "rejected": {k: int(v) for k, v in counts.items() if k not in ("detected", "not_found", "failed")},
        "frames_failed": int((~t["ok"]).sum()),
        "failed": _failed(t[~t["ok"]]),
    }


# -- wiring --------------------------------------------------------------------
@dataclass(frozen=True)
class FramePlan:
    names: list[str]
    paths: list[Path]
    exts: list[str]
    camera: dict
    landmark: dict


def frame_plan(ingest: Manifest) -> FramePlan:
    """The frames and the calibration / landmark blocks the per-frame tasks key on: plain
    dicts, those of survey.json (a stage input's value is part of its cache key)."""
    ing = IngestArtifact(ingest)
    frames, meta = ing.frames(), ing.survey.meta
    paths = [Path(f) for f in frames["file"]]
    return FramePlan(list(frames["name"].astype(str)), paths, [p.suffix.lower() for p in paths],
                     meta.camera.model_dump(mode="json"), meta.landmark.model_dump(mode="json"))


def imaging(ctx, cfg_develop: DevelopSection, cfg_rectify: RectifySection, cfg_landmark: LandmarkSection,
            ingest: Manifest, on_bad_frame: str = "skip") -> dict[str, Any]:
    """Map the per-frame stages over the frames, then aggregate each (flows.stage.submit:
    futures inside a Prefect flow, Manifests outside one).

    Returns {"develop", "rectify", "landmark"} aggregates. ``on_bad_frame`` is
    cfg.run.on_bad_frame ("skip" | "fail")."""
    from flows.progress import track

    ingest = resolve(ingest)
    plan = frame_plan(ingest)
    logger.info("imaging: %d frames", len(plan.names))
    # submit_map: frames whose artifact exists are looked up without a Prefect task
    dev = track(submit_map(develop_frame, ctx, cfg_develop, plan.names,
                           {"frame": plan.paths, "ext": plan.exts}), "develop")
    out = {"develop": submit(develop_aggregate, ctx, cfg_develop, ingest=ingest, frames=dev,
                             on_bad_frame=on_bad_frame)}
    rect_f = submit_map(rectify_frame, ctx, cfg_rectify, plan.names, {"developed": dev}, {"camera": plan.camera})
    land_f = submit_map(landmark_frame, ctx, cfg_landmark, plan.names, {"rectified": rect_f},
                        {"landmark": plan.landmark})
    rect = track(rect_f, "rectify")
    out["rectify"] = submit(rectify_aggregate, ctx, cfg_rectify, ingest=ingest, frames=rect)
    land = track(land_f, "landmark")
    out["landmark"] = submit(landmark_aggregate, ctx, cfg_landmark, ingest=ingest, frames=land)
    return out
