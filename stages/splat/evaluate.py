"""evaluate_render, pure: the final map rendered at the final poses, per frame and in figures.

PSNR / SSIM (/ LPIPS) on the frames the map was trained on (as the paper) and on the held-out
frames (tracked only). With test-time tracking (``evaluate_render.track_heldout``) each held-out
frame is also tracked against the final, frozen map from its final pose and rendered there
(``*_heldout_tracked`` figures): the evaluation protocol of pose-optimising radiance fields
(BARF, Lin et al. 2021, Sec. 4; CF-3DGS, Fu et al. 2024), so that the figure measures the map and
not the pose a schedule left the frame at. On a survey with distractor truth masks: PSNR on the
static pixels only and, with β on, the AUC of β against the masks.

The flow layer (``flows.nodes.evaluate_render``) loads frames, masks and models and writes the
table and the example images these functions return.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as np
import pandas as pd
import torch

from stages.render import render

from .config import EvaluateRenderSection, SplatSection
from .frames import Frame
from .loop import inv, track_params
from .losses import psnr, ssim
from .track import abort_bounds, track_frame
from .uncertainty import BetaModel, auc

# the per-frame columns of test-time tracking (NaN / False on training frames, or with it off)
UNTRACKED = {"psnr_tracked_db": np.nan, "ssim_tracked": np.nan, "lpips_tracked": np.nan, "tracked": False,
             "tracked_correction_m": np.nan, "tracked_correction_deg": np.nan, "tracked_reason": ""}
FRAME_COLUMNS = ["name", "ring", "heldout", "psnr_db", "ssim", "lpips", "coverage", "distractor_frac",
                 "psnr_static_db", *UNTRACKED]


def heldout_track_params(cfg: EvaluateRenderSection, track: Optional[SplatSection], backend: str):
    """The tracking settings of test-time pose refinement: the loop's own (``track``), with its abort
    limits and no innovation gate (the final map, not the graph, is what the frame is held against)."""
    if not cfg.track_heldout or track is None:
        return None
    return abort_bounds(track_params(track, backend), track.track.abort_factor)


@dataclass
class RenderEvaluation:
    frames: pd.DataFrame                                   # one row per frame (FRAME_COLUMNS)
    examples: dict[str, np.ndarray] = field(default_factory=dict)  # file name -> [h, 3w, 3] uint8: frame | render | error
    beta_scores: list = field(default_factory=list)        # per frame with masks and β: β [h*w]
    beta_labels: list = field(default_factory=list)        # ... and its masks: kind -> bool [h*w]


def evaluate_frames(gmap, frames: Sequence[Frame], T_world_cam: np.ndarray, masks: dict, beta: Optional[BetaModel],
                    bg: torch.Tensor, tp, backend: str, lp, examples_per_ring: int,
                    progress: Optional[Callable[[int], None]] = None) -> RenderEvaluation:
    """Every frame rendered from the frozen map ``gmap`` at ``T_world_cam[frame.index]``; held-out
    frames also tracked when ``tp`` (:func:`heldout_track_params`) is given. ``masks``: name ->
    {"any": [h, w] float 0 static .. 1 distractor, optional "transient"/"shadow"}; ``lp``: an LPIPS
    callable or None."""
    g = gmap.detached()
    out = RenderEvaluation(pd.DataFrame())
    shown: dict[int, int] = {}
    rows = []
    for f in frames:
        with torch.no_grad():
            r = render(g, f.camera, torch.as_tensor(inv(T_world_cam[f.index]), dtype=torch.float32), bg,
                       backend=backend)
            pred = r.color.clamp(0, 1)
            row = {"name": f.name, "ring": f.ring, "heldout": f.heldout, "psnr_db": psnr(pred, f.rgb),
                   "ssim": float(ssim(pred, f.rgb)), "lpips": float(lp(pred, f.rgb)) if lp is not None else np.nan,
                   "coverage": float((r.alpha > 0.5).float().mean())}
            mk = masks.get(f.name)
            m = mk["any"] if mk is not None else None
            row["distractor_frac"] = float((m > 0.01).mean()) if m is not None else np.nan
            row["psnr_static_db"] = psnr_where(pred, f.rgb, m <= 0.01) if m is not None else np.nan
            if m is not None and beta is not None and f.feats is not None:
                b = beta.beta_image(f.feats, tuple(f.rgb.shape[:2])).numpy()
                out.beta_scores.append(b.ravel())
                out.beta_labels.append({k: (v > 0.5).ravel() for k, v in mk.items()} | {"static": (m <= 0.01).ravel()})
        row.update(tracked_row(g, f, inv(T_world_cam[f.index]), bg, tp, backend, lp, row,
                               beta.weight(f.feats, tuple(f.rgb.shape[:2]))
                               if beta is not None and f.feats is not None else None)
                   if tp is not None and f.heldout else dict(UNTRACKED))
        rows.append(row)
        if shown.get(f.ring, 0) < examples_per_ring:
            shown[f.ring] = shown.get(f.ring, 0) + 1
            err = (pred - f.rgb).abs().mean(-1, keepdim=True).expand(-1, -1, 3).clamp(0, 1)
            img = torch.cat([f.rgb, pred, err / max(float(err.max()), 1e-6)], 1)
            out.examples[f"ring{f.ring:03d}_{Path(f.name).stem}.png"] = (img.numpy() * 255 + 0.5).astype(np.uint8)
        if progress is not None:
            progress(1)
    out.frames = pd.DataFrame(rows, columns=FRAME_COLUMNS)
    return out


def tracked_row(g, f: Frame, T_cam_world: np.ndarray, bg: torch.Tensor, tp, backend: str, lp, at_final: dict,
                weight: Optional[torch.Tensor] = None) -> dict:
    """A held-out frame tracked against the frozen map ``g`` from its final pose ``T_cam_world`` and
    rendered at the refined pose. The final pose stands (its figures ``at_final``: psnr_db, ssim,
    lpips) where tracking rejects the refinement, or where the refined pose renders the whole frame
    worse: tracking's loss counts only the pixels covered at both poses, and on tektite a few accepted
    refinements slid to poses 5 dB worse over the frame. ``weight``: β's per-pixel weights, as the
    loop tracks with them."""
    r = track_frame(g, f.camera, T_cam_world, f.rgb, bg, tp, weight=weight)
    reason = r.reason
    if r.accepted:
        with torch.no_grad():
            pred = render(g, f.camera, torch.as_tensor(r.T_cam_world, dtype=torch.float32), bg,
                          backend=backend).color.clamp(0, 1)
            p = psnr(pred, f.rgb)
        if p >= at_final["psnr_db"]:
            return {"psnr_tracked_db": p, "ssim_tracked": float(ssim(pred, f.rgb)),
                    "lpips_tracked": float(lp(pred, f.rgb)) if lp is not None else np.nan, "tracked": True,
                    "tracked_correction_m": r.correction_m, "tracked_correction_deg": r.correction_deg,
                    "tracked_reason": ""}
        reason = f"the refined pose renders the frame worse (PSNR {p:.2f} < {at_final['psnr_db']:.2f} dB)"
    return {"psnr_tracked_db": at_final["psnr_db"], "ssim_tracked": at_final["ssim"],
            "lpips_tracked": at_final["lpips"], "tracked": False, "tracked_correction_m": 0.0,
            "tracked_correction_deg": 0.0, "tracked_reason": reason}


def evaluation_rows(rings_df: pd.DataFrame, training_every: int) -> np.ndarray:
    """The rows of ``rings.parquet`` that ``evaluate_render`` renders: every held-out frame and every
    ``training_every``-th training frame in ring order (the first of each run of k), a sample that
    depends on the survey alone. Frames outside the loop (ring < 0) are never rendered."""
    rows = np.flatnonzero(rings_df["ring"].to_numpy() >= 0)
    held = rings_df["heldout"].to_numpy(bool)[rows]
    train = rows[~held]
    keep = np.concatenate([rows[held], train[::training_every]])
    return np.sort(keep)


def render_figures(df: pd.DataFrame, lp_on: bool, lp_reason: str) -> dict:
    """The means over the training and the held-out frames of :func:`evaluate_frames`' table."""
    tr, ho = df[~df["heldout"]], df[df["heldout"]]

    def mean(s):
        return round(float(s.mean()), 4) if len(s) and np.isfinite(s).all() else None

    return {"frames": int(len(tr)), "heldout_frames": int(len(ho)),
            "psnr_db": mean(tr["psnr_db"]), "ssim": mean(tr["ssim"]),
            "lpips": mean(tr["lpips"]) if lp_on else lp_reason,
            "psnr_heldout_db": mean(ho["psnr_db"]), "ssim_heldout": mean(ho["ssim"]),
            "lpips_heldout": mean(ho["lpips"]) if lp_on else lp_reason,
            "coverage": mean(df["coverage"])}


def tracked_figures(ho: pd.DataFrame, tp, lp_on: bool, lp_reason: str, cfg: EvaluateRenderSection) -> dict:
    """``*_heldout_tracked``: the held-out frames' means after test-time tracking; n/a with the reason
    when it is off."""
    if tp is None:
        why = ("n/a (evaluate_render.track_heldout is off)" if not cfg.track_heldout
               else "n/a (no tracking settings given)")
        return dict.fromkeys(("psnr_heldout_tracked_db", "ssim_heldout_tracked", "lpips_heldout_tracked",
                              "heldout_tracked", "heldout_tracked_correction_m"), why)
    ok = ho[ho["tracked"].astype(bool)]
    return {"psnr_heldout_tracked_db": round(float(ho["psnr_tracked_db"].mean()), 4) if len(ho) else None,
            "ssim_heldout_tracked": round(float(ho["ssim_tracked"].mean()), 4) if len(ho) else None,
            "lpips_heldout_tracked": (round(float(ho["lpips_tracked"].mean()), 4) if len(ho) else None)
            if lp_on else lp_reason,
            "heldout_tracked": int(len(ok)),
            "heldout_tracked_correction_m": round(float(ok["tracked_correction_m"].mean()), 5) if len(ok) else None}


def no_heldout_reason(heldout_every: Optional[int], loop_frames: int) -> str:
    if not heldout_every:
        return "n/a (no held-out frames: rings.heldout_every is 0)"
    return (f"n/a (no held-out frames: rings.heldout_every is {heldout_every}, and the loop has {loop_frames} "
            "frame(s); each ring keeps at least one frame for mapping)")


def psnr_where(pred: torch.Tensor, target: torch.Tensor, where: np.ndarray) -> float:
    """[dB] PSNR over the pixels ``where`` [H, W] is true (NaN when none)."""
    w = torch.as_tensor(np.asarray(where, bool))
    return psnr(pred[w], target[w]) if bool(w.any()) else float("nan")


def distractor_figures(df: pd.DataFrame, masks: dict, beta, b_scores: list, b_labels: list) -> dict:
    """Static-pixel PSNR and, with β, the AUC of β against the distractor masks (overall and per kind)."""
    if not masks:
        why = "n/a (the survey has no truth/distractors masks)"
        return {"psnr_static_db": why, "psnr_static_heldout_db": why, "beta_auc": why}
    tr, ho = df[~df["heldout"] & df["psnr_static_db"].notna()], df[df["heldout"] & df["psnr_static_db"].notna()]
    figs = {"psnr_static_db": round(float(tr["psnr_static_db"].mean()), 4) if len(tr) else None,
            "psnr_static_heldout_db": round(float(ho["psnr_static_db"].mean()), 4) if len(ho) else None,
            "distractor_pixel_frac": round(float(df["distractor_frac"].mean()), 5)}
    if beta is None:
        figs["beta_auc"] = "n/a (β off)"
    elif b_scores:
        s = np.concatenate(b_scores)
        lab = {k: np.concatenate([d[k] for d in b_labels]) for k in b_labels[0]}
        static = lab["static"]
        a = auc(s, lab["any"])
        figs["beta_auc"] = round(a, 4) if np.isfinite(a) else "n/a (no distractor pixel in the masks)"
        figs["beta_mean_distractor"] = round(float(s[lab["any"]].mean()), 4) if lab["any"].any() else None
        figs["beta_mean_static"] = round(float(s[static].mean()), 4) if static.any() else None
        # per kind (the simulator's type bits): each kind's pixels against the static ones only
        for kind in ("transient", "shadow"):
            if kind in lab:
                y = lab[kind]
                keep = y | static
                ak = auc(s[keep], y[keep])
                figs[f"beta_auc_{kind}"] = (round(ak, 4) if np.isfinite(ak)
                                            else f"n/a (no {kind} pixel in the masks)")
    else:
        figs["beta_auc"] = "n/a (no frame with both a mask and features)"
    return figs
