"""Benchmark of uncertainty-aware mapping (issue 15) on this machine:

- feature extraction throughput (frames/s) at a crop size: the patch-statistics fallback,
  the pretrained AlexNet / VGG16 taps (the default without DINOv2; ``--project`` channels after
  the fixed random projection, 0 = all), and DINOv2 ViT-S/14's architecture (``Dinov2Config`` defaults of dinov2-small: 384 wide,
  12 layers, 6 heads) with random weights — the same arithmetic as the pretrained model,
  since no weights are on this machine (or ``--dinov2 DIR``: a local model folder);
- the time a mapping step costs with β on against off (render + paper Eq. 3 + backward +
  Adam, plus the MLP's paper Eq. 4 step), on a synthetic floor.

    python benchmarks/bench_uncertainty.py [--width 320 --height 180] [--gaussians 50000] [--json]

Medians over repeats; quote them with the machine's load.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.bench_splat import floor_view, scene  # noqa: E402
from stages.render import render  # noqa: E402
from stages.splat import features as feat_alg  # noqa: E402
from stages.splat.frames import Frame  # noqa: E402
from stages.splat.gaussians import GaussianMap, LearningRates  # noqa: E402
from stages.splat.mapping import BetaWeighting, MapParams, optimise  # noqa: E402
from stages.splat.uncertainty import BetaModel, BetaParams  # noqa: E402


def _dinov2(folder: str | None):
    if folder:
        return feat_alg.load_dinov2(folder), "dinov2 (" + folder + ")"
    from transformers import Dinov2Config, Dinov2Model

    torch.manual_seed(0)
    cfg = Dinov2Config(hidden_size=384, num_hidden_layers=12, num_attention_heads=6, intermediate_size=1536,
                       patch_size=14, image_size=518)
    return Dinov2Model(cfg).eval(), "dinov2 ViT-S/14 architecture, random weights"


def _rate(fn, n: int) -> float:
    fn()   # warm-up
    ts = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return 1.0 / float(np.median(ts))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=180)
    ap.add_argument("--gaussians", type=int, default=50000)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--input-width", type=int, default=322)
    ap.add_argument("--dinov2", default=None, help="a local Dinov2Model folder (default: ViT-S/14, random weights)")
    ap.add_argument("--project", type=int, default=0, help="alex / vgg: random projection to this many channels")
    ap.add_argument("--threads", type=int, default=len(os.sched_getaffinity(0)))
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    rgb = np.random.default_rng(0).random((a.height, a.width, 3)).astype(np.float32)
    out = {"width": a.width, "height": a.height, "threads": a.threads, "load": os.getloadavg()[0]}
    out["patch_stats_frames_per_s"] = round(_rate(lambda: feat_alg.patch_stats(rgb, 8), a.repeats * 4), 1)
    from stages import pretrained

    pre = {}
    for net in feat_alg.PRETRAINED:
        why = feat_alg.pretrained_unavailable(net)
        if why:
            out[f"{net}_frames_per_s"] = f"n/a ({why})"
            continue
        bb = pretrained.load_backbone(net)
        out[f"{net}_frames_per_s"] = round(_rate(lambda: feat_alg.pretrained_features(bb, net, rgb, 8, a.project),
                                                 a.repeats), 2)
        pre[net] = feat_alg.pretrained_features(bb, net, rgb, 8, a.project)
        out[f"{net}_grid"] = list(pre[net].shape)
    model, which = _dinov2(a.dinov2)
    out["dinov2_model"] = which
    out["dinov2_frames_per_s"] = round(_rate(lambda: feat_alg.dinov2_features(model, rgb, a.input_width), a.repeats), 2)
    grid = feat_alg.dinov2_features(model, rgb, a.input_width).shape
    out["dinov2_grid"] = list(grid)

    # mapping step with and without β
    K, T_wc, cam = floor_view(a.width, a.height)
    arr = scene(a.gaussians)
    p = MapParams(densify_every=10**9, extent=4.0)
    for mode, feats in (("off", None), ("patch_stats", feat_alg.patch_stats(rgb, 8)),
                        ("dinov2", np.random.default_rng(1).normal(size=grid).astype(np.float32)),
                        *pre.items()):
        gmap = GaussianMap(arr, LearningRates(1.6e-4 * 4, 5e-3, 5e-2, 2.5e-3))
        with torch.no_grad():
            tgt = render(gmap.detached(), cam, torch.as_tensor(np.linalg.inv(T_wc), dtype=torch.float32),
                         torch.zeros(3)).color.clone()
        ft = None if feats is None else torch.as_tensor(feats)
        f = Frame(0, "f", 0.0, 0, False, tgt, np.full((a.height, a.width), 2.0, np.float32), K, ft)
        w = None if ft is None else BetaWeighting(BetaModel(ft.shape[-1], BetaParams()))
        optimise(gmap, [f], {"f": np.linalg.inv(T_wc)}, 2, p, np.random.default_rng(0), 0, torch.zeros(3), weights=w)
        t0 = time.perf_counter()
        optimise(gmap, [f], {"f": np.linalg.inv(T_wc)}, a.steps, p, np.random.default_rng(0), 0, torch.zeros(3),
                 weights=w)
        out[f"map_step_ms_beta_{mode}"] = round(1e3 * (time.perf_counter() - t0) / a.steps, 1)
    for mode in ("patch_stats", "dinov2", *pre):
        out[f"added_ms_per_step_{mode}"] = round(out[f"map_step_ms_beta_{mode}"] - out["map_step_ms_beta_off"], 1)
    if a.json:
        print(json.dumps(out, indent=1))
    else:
        for k, v in out.items():
            print(f"{k:>32}: {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
