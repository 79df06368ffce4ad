"""Benchmark of the monodepth stage on this machine's CPU.

1. Inference frames/s of the metric model at the working resolution (demo crop 320×180 ->
   model input ``input_width``), batch 1, ``torch_threads`` threads.
2. The demo survey end to end (simulate -> ingest -> develop -> rectify -> monodepth): pseudo-GT,
   fine-tuning and inference wall times, and the held-out figures.

    .venv/bin/python benchmarks/bench_monodepth.py [--work /tmp/bench_monodepth] [--budget 240]

Prints one JSON object. The workdir is reused: a second run only re-times what changed.
"""
from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import numpy as np


def bench_inference(cfg, crop_wh=(320, 180), frames: int = 20) -> dict:
    import torch

    from stages.monodepth import model as mdl

    torch.set_num_threads(cfg.torch_threads)
    m = mdl.build_random(cfg.random_init_hidden, cfg.random_init_layers, cfg.random_init_heads, cfg.max_depth_m)
    size = mdl.input_size(*crop_wh, cfg.input_width)
    rgb = np.random.default_rng(0).integers(0, 255, (crop_wh[1], crop_wh[0], 3), dtype=np.uint8)
    x = mdl.preprocess(rgb, size)[None]
    mdl.predict(m, x, (crop_wh[1], crop_wh[0]))            # warm-up
    t0 = time.perf_counter()
    for _ in range(frames):
        mdl.predict(m, mdl.preprocess(rgb, size)[None], (crop_wh[1], crop_wh[0]))
    dt = time.perf_counter() - t0
    return {"input_hw": list(size), "crop_wh": list(crop_wh), "frames_per_s": round(frames / dt, 2),
            "params": int(sum(p.numel() for p in m.parameters())), "threads": cfg.torch_threads}


def bench_demo(work: Path, cfg) -> dict:
    from flows.config import IngestSection
    from flows.nodes.imaging import develop_frame, frame_plan, rectify_aggregate, rectify_frame
    from flows.nodes.ingest import ingest
    from flows.nodes.monodepth import monodepth
    from flows.runs import new_run
    from stages.develop import DevelopSection
    from stages.rectify import RectifySection
    from stages.simulate import load_preset, simulate

    survey = work / "survey"
    out: dict = {}
    if not survey.exists():
        t = time.perf_counter()
        s = simulate(load_preset("demo"), survey, seed=0)
        out["simulate_s"] = round(time.perf_counter() - t, 1)
        out["frames"] = s.frames
    ctx = new_run(work / "work", "{}", ["ingest", "develop", "rectify", "monodepth"], ["bench"])
    ing = ingest.run(ctx, IngestSection(), survey=survey)
    plan = frame_plan(ing)
    t = time.perf_counter()
    dev = [develop_frame.run(ctx, DevelopSection(), item=n, frame=p, ext=e) for n, p, e in zip(plan.names, plan.paths, plan.exts)]
    rect = [rectify_frame.run(ctx, RectifySection(), item=n, developed=d, camera=plan.camera) for n, d in zip(plan.names, dev)]
    r = rectify_aggregate.run(ctx, RectifySection(), ingest=ing, frames=rect)
    out["imaging_s"] = round(time.perf_counter() - t, 1)
    t = time.perf_counter()
    m = monodepth(ctx, cfg, ing, r)
    out["monodepth_s"] = round(time.perf_counter() - t, 1)
    stages = {}
    for ev in (json.loads(line) for line in (ctx.run_dir / "events.jsonl").read_text().splitlines()):
        if ev.get("stage", "").startswith("monodepth") and ev.get("event") in ("done", "cached"):
            stages[ev["stage"]] = {"event": ev["event"], "wall_s": round(ev.get("wall_s", 0.0), 1)}
    out["stages"] = stages
    out["figures"] = m.figures
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("/tmp/bench_monodepth"))
    ap.add_argument("--budget", type=float, default=None, help="monodepth.train_budget_s [s]")
    ap.add_argument("--skip-demo", action="store_true")
    a = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    for n in ("httpx", "prefect"):
        logging.getLogger(n).setLevel(logging.WARNING)
    from stages.monodepth.config import MonodepthSection

    cfg = MonodepthSection(**({"train_budget_s": a.budget} if a.budget else {}))
    res = {"inference": bench_inference(cfg)}
    if not a.skip_demo:
        a.work.mkdir(parents=True, exist_ok=True)
        res["demo"] = bench_demo(a.work, cfg)
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
