"""evaluate_render node: the final map rendered at the final poses (``stages.splat.evaluate``).

Artifact: ``frames.parquet`` (one row per frame: PSNR, SSIM, LPIPS, coverage, static-pixel PSNR,
test-time tracking), ``examples/ring<k>_<stem>.png`` (frame | render | error).
"""
from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from flows.nodes.splat_io import load_frames
from flows.progress import Progress
from flows.stage import stage
from stages import rectify as rect_alg
from stages.geometry import poses_of
from stages.rectify import RectifySection
from stages.splat.config import EvaluateRenderSection, SplatSection, UncertaintySection
from stages.splat.evaluate import (distractor_figures, evaluate_frames, evaluation_rows, heldout_track_params,
                                   no_heldout_reason, render_figures, tracked_figures)
from stages.splat import lpips as lpips_alg
from stages.splat.gaussians import GaussianMap
from stages.splat.ring_step import beta_params
from stages.splat.uncertainty import BetaModel
from storage import formats
from storage.artifacts import IngestArtifact
from storage.store import Manifest

logger = logging.getLogger(__name__)


@stage("evaluate_render", version="1")
def evaluate_render(out: Path, cfg: EvaluateRenderSection, splat: Manifest, rings: Manifest, rectify: Manifest,
                    monodepth: Manifest, background: tuple, backend: str, threads: int,
                    lpips_files: Optional[list[Path]] = None, ingest: Optional[Manifest] = None,
                    ucfg: Optional[UncertaintySection] = None, features: Optional[Manifest] = None,
                    track: Optional[SplatSection] = None) -> dict:
    """PSNR / SSIM (/ LPIPS) of the final map on the training and the held-out frames; with
    ``cfg.track_heldout`` (and ``track``, the splat section whose tracking settings apply) after
    test-time tracking of the held-out frames; on a survey with distractor truth masks
    (``truth/distractors/<stem>.png``) static-pixel PSNR and β's AUC (:mod:`stages.splat.evaluate`).
    ``lpips_files``: the installed weight files of LPIPS-``cfg.lpips`` (:func:`stages.splat.lpips.source_files`;
    given so that their bytes key the artifact), None when LPIPS is off or not installed."""
    torch.set_num_threads(threads)
    rdf = formats.read_table(rings.path("rings.parquet"))
    T = poses_of(formats.read_table(splat.path("trajectory_map.parquet")))
    gmap, _ = GaussianMap.from_npz(splat.path("map.npz"))
    lp, lp_reason = None, lpips_alg.unavailable(cfg.lpips) or "n/a (no LPIPS weight files given)"
    if lpips_files is not None and cfg.lpips is not None:
        lp, lp_reason = _Timed(lpips_alg.LPIPS(cfg.lpips)), ""
    frames = load_frames(rdf, evaluation_rows(rdf, cfg.training_every), rectify, monodepth, features)
    if lp is not None and frames and lpips_alg.too_small(cfg.lpips, *frames[0].rgb.shape[:2]):
        lp, lp_reason = None, lpips_alg.too_small(cfg.lpips, *frames[0].rgb.shape[:2])
    masks = distractor_masks(ingest, rectify, [f.name for f in frames])
    beta = (BetaModel.from_npz(splat.path("beta.npz"), beta_params(ucfg, 0))
            if ucfg is not None and splat.path("beta.npz").is_file() else None)
    tp = heldout_track_params(cfg, track, backend)
    with Progress(len(frames), "evaluate_render") as prog:
        ev = evaluate_frames(gmap, frames, T, masks, beta, torch.tensor(background, dtype=torch.float32), tp,
                             backend, lp, cfg.examples_per_ring, progress=prog.update)
    (out / "examples").mkdir()
    for name, img in ev.examples.items():
        formats.write_png(out / "examples" / name, img)
    df = ev.frames
    formats.write_table(out / "frames.parquet", df)
    ho = df[df["heldout"]]
    figs = render_figures(df, lp is not None, lp_reason)
    figs["training_every"] = cfg.training_every
    figs["training_frames_in_loop"] = int(((rdf["ring"] >= 0) & ~rdf["heldout"].astype(bool)).sum())
    figs.update(tracked_figures(ho, tp, lp is not None, lp_reason, cfg))
    if not len(ho):
        figs["psnr_heldout_db"] = figs["ssim_heldout"] = no_heldout_reason(
            formats.read_json(rings.path("rings.json")).get("heldout_every"), int((rdf["ring"] >= 0).sum()))
        for k in ("psnr_heldout_tracked_db", "ssim_heldout_tracked"):
            figs[k] = figs["psnr_heldout_db"]
    figs.update(distractor_figures(df, masks, beta, ev.beta_scores, ev.beta_labels))
    logger.info("evaluate_render: PSNR %s dB / SSIM %s on %d training frames, %s dB / %s on %d held-out",
                figs["psnr_db"], figs["ssim"], figs["frames"], figs["psnr_heldout_db"], figs["ssim_heldout"],
                figs["heldout_frames"])
    if lp is not None:
        figs["timings"] = {"lpips_s": round(lp.seconds, 3)}
    return figs


class _Timed:
    """An LPIPS callable that adds up the wall time spent in it (a timing, never keyed)."""

    def __init__(self, fn):
        self.fn, self.seconds = fn, 0.0

    def __call__(self, x, y):
        t0 = time.perf_counter()
        try:
            return self.fn(x, y)
        finally:
            self.seconds += time.perf_counter() - t0


def distractor_masks(ingest: Optional[Manifest], rectify: Manifest, names: list[str]) -> dict[str, dict]:
    """name -> {"any": [h, w] float mask in the crop (0 static .. 1 distractor), "transient", "shadow"}
    from the survey's ``truth/distractors/<stem>.png`` (the image's own pixel grid), rectified and
    cropped exactly as the frames are (the rectify artifact's config)."""
    if ingest is None:
        return {}
    survey = IngestArtifact(ingest).survey
    d = survey.truth_dir / "distractors"
    if not d.is_dir():
        return {}
    # the plain camera block of survey.json, as rectify was given it (stages/rectify.py make_rectifier)
    r = rect_alg.make_rectifier(survey.meta.camera.model_dump(mode="json"),
                                RectifySection.model_validate(rectify.config))
    types = d.parent / "distractor_types"

    def crop(m: np.ndarray) -> np.ndarray:
        m = (m if m.ndim == 2 else m[..., 0]).astype(np.float32)
        return rect_alg.rectify(m[..., None], r, "linear").crop.reshape(r.crop_size[1], r.crop_size[0])

    out = {}
    for n in names:
        p = d / f"{Path(n).stem}.png"
        if p.is_file():
            out[n] = {"any": crop(formats.read_png(p) / 255.0)}
            tp = types / p.name
            if tp.is_file():   # one bit per source (stages/simulate/distractors.py): 1 fish, 2 marine snow, 4 shadow
                t = formats.read_png(tp)
                t = t if t.ndim == 2 else t[..., 0]
                out[n]["transient"] = crop(((t & 3) > 0).astype(np.float32))
                out[n]["shadow"] = crop(((t & 4) > 0).astype(np.float32))
    return out
