"""Features node: the per-frame features of the uncertainty MLP (stages/splat/features.py).

One per-frame stage ``features`` (item = the frame's name) mapped over the frames'
rectify artifacts, then an aggregate ``features`` with ``frames.parquet`` (name, ok,
reason, artifact, grid). Each frame's artifact holds ``features.npy``: float16 on the patch
grid [h, w, C]. A per-frame key depends only on that frame's rectify artifact, the feature
fields of the ``uncertainty`` section and the model's content (the DINOv2 folder, or the
SHA-256 of the alex / vgg weight file): adding frames or changing the MLP's settings
recomputes nothing here.

The group runs only when β is on (``uncertainty.mode()``: DINOv2 weights given, or a
fallback chosen whose weights are installed); flows.pipeline.GROUP_SWITCHES plans it out
otherwise.
"""
from __future__ import annotations

import functools
import json
import logging
import threading
import time
from pathlib import Path
from typing import Any, Optional

import numpy as np

from flows.nodes.imaging import _frame_table  # imported, not moved: editing imaging.py would re-key every frame
from flows.stage import resolve, stage, submit, submit_map
from stages.splat import features as feat_alg
from stages.splat.config import UncertaintySection
from storage import formats
from storage.errors import StageError
from storage.store import MANIFEST, Manifest

logger = logging.getLogger(__name__)
FEATURE_FIELDS = ("fallback", "input_width", "patch_px", "stride", "project_dim")   # the DINOv2 folder keys through its content (model_dir), the alex / vgg weights through weights_sha256


_LOAD_LOCK = threading.Lock()


def _dinov2(folder: str):
    """The model of ``folder``, loaded once per process. Under a lock: per-frame tasks run in
    threads, and transformers' lazy top-level imports are not thread-safe (two threads
    importing ``Dinov2Model`` at once got "cannot import name 'Dinov2Model'")."""
    with _LOAD_LOCK:
        return _dinov2_cached(folder)


@functools.lru_cache(maxsize=2)
def _dinov2_cached(folder: str):
    return feat_alg.load_dinov2(folder)


@functools.lru_cache(maxsize=2)
def _backbone_cached(net: str):
    from stages import pretrained

    return pretrained.load_backbone(net)


def _backbone(net: str):
    """The pretrained ``net`` backbone, converted / loaded once per process (under the lock: the
    first conversion writes the cache file)."""
    with _LOAD_LOCK:
        return _backbone_cached(net)


@stage("features", version="1", config_fields=FEATURE_FIELDS, config_unkeyed=("dinov2_weights", "enabled"))
def features_frame(out: Path, cfg: UncertaintySection, rectified: Manifest, model_dir: Optional[Path],
                   weights_sha256: Optional[str] = None) -> dict:
    """crop.png -> features.npy (float16 [h, w, C])."""
    if not rectified.figures.get("ok", False):
        return {"ok": False, "reason": f"rectify: {rectified.figures.get('reason', 'failed')}"}
    rgb = formats.read_png(rectified.path("crop.png"))
    rgb = rgb.astype(np.float32) / (65535.0 if rgb.dtype == np.uint16 else 255.0)
    t0 = time.perf_counter()
    if model_dir is not None:
        f = feat_alg.dinov2_features(_dinov2(str(model_dir)), rgb, cfg.input_width)
        source = "dinov2"
    elif cfg.fallback in feat_alg.PRETRAINED:
        small = feat_alg.too_small(cfg.fallback, *rgb.shape[:2])
        if small:   # the frame gets no features (β off for the loop, "n/a (no features)"), the run goes on
            return {"ok": False, "reason": small}
        f = feat_alg.pretrained_features(_backbone(cfg.fallback), cfg.fallback, rgb, cfg.stride, cfg.project_dim)
        source = cfg.fallback
    elif cfg.fallback == "patch_stats":
        f = feat_alg.patch_stats(rgb, cfg.patch_px)
        source = "patch_stats"
    else:
        raise StageError("features: no uncertainty.dinov2_weights folder and uncertainty.fallback is off; "
                         "nothing to compute (the features group should not have been planned)")
    np.save(out / "features.npy", f.astype(np.float16))
    return {"ok": True, "source": source, "grid": [int(f.shape[0]), int(f.shape[1])], "channels": int(f.shape[2]),
            "timings": {"extract_s": round(time.perf_counter() - t0, 4)}}


@stage("features", version="1", config_fields=FEATURE_FIELDS, config_unkeyed=("dinov2_weights", "enabled"))
def features_aggregate(out: Path, cfg: UncertaintySection, rectify: Manifest, frames: list[Manifest]) -> dict:
    df = _frame_table(rectify, frames)   # the imaging aggregates' table: stamp, name, ok, reason, artifact
    ok = df["ok"].tolist()
    formats.write_table(out / "frames.parquet", df)
    good = [m for m in frames if m.figures.get("ok")]
    ex = [float(m.timings.get("extract_s", np.nan)) for m in good if m.timings]
    fps = round(len(ex) / float(np.nansum(ex)), 3) if ex and np.nansum(ex) > 0 else None
    return {"frames": int(sum(ok)), "frames_failed": int(len(ok) - sum(ok)),
            "source": good[0].figures["source"] if good else None,
            "grid": good[0].figures["grid"] if good else None,
            "channels": good[0].figures["channels"] if good else None,
            "timings": {"frames_per_s": fps}}


def per_frame_manifests(agg: Manifest) -> list[Manifest]:
    """The per-frame Manifests an aggregate's frames.parquet lists (column ``artifact``)."""
    t = formats.read_table(agg.path("frames.parquet"))
    out = []
    for a in t["artifact"]:
        p = Path(a)
        try:
            out.append(Manifest.from_json(json.loads((p / MANIFEST).read_text()), p))
        except (OSError, ValueError) as e:
            raise StageError(f"{agg.stage}: the per-frame artifact {p} is unreadable ({e}); rerun the flow "
                             f"(it recomputes that frame)") from None
    return out


def features_stages(ctx, cfg: UncertaintySection, rectify: Any) -> dict[str, Any]:
    from flows.progress import track

    rectify = resolve(rectify)
    mode = cfg.mode()
    model_dir = feat_alg.check_dinov2_folder(cfg.dinov2_weights) if mode == "dinov2" else None
    sha = feat_alg.pretrained_source(mode) if mode in feat_alg.PRETRAINED else None
    per = per_frame_manifests(rectify)
    names = [str(m.item) for m in per]
    fr = track(submit_map(features_frame, ctx, cfg, names, {"rectified": per},
                          {"model_dir": model_dir, "weights_sha256": sha}),
               "features")
    return {"features": submit(features_aggregate, ctx, cfg, rectify=rectify, frames=fr)}


def load_features(features: Optional[Manifest], names) -> dict[str, np.ndarray]:
    """name -> float16 [h, w, C] for the frames whose features exist."""
    if features is None:
        return {}
    t = formats.read_table(features.path("frames.parquet")).set_index("name")
    out = {}
    for n in names:
        if n in t.index and bool(t.loc[n, "ok"]):
            out[n] = np.load(Path(t.loc[n, "artifact"]) / "features.npy")
    return out
