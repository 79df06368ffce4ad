"""Generation time and peak memory of ``reefmap simulate``, plus realism figures.

    .venv/bin/python benchmarks/bench_simulate.py                # demo preset
    .venv/bin/python benchmarks/bench_simulate.py --tektite      # + the full tektite survey (long)
    .venv/bin/python benchmarks/bench_simulate.py --predict yawzi tektite   # geometry-only figures

Each survey is simulated in a child process so ru_maxrss is that run's own peak.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import resource
import sys
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _run(preset: str, overrides: dict, out: str, q) -> None:
    from stages.simulate import load_preset, simulate
    from stages.simulate.realism import measure_survey

    cfg = load_preset(preset, overrides)
    t0 = time.perf_counter()
    s = simulate(cfg, Path(out), seed=0)
    wall = time.perf_counter() - t0
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    real = measure_survey(Path(out))
    q.put({"preset": preset, "overrides": overrides, "wall_s": round(wall, 1), "peak_rss_mb": round(peak_mb),
           "summary": {k: v for k, v in asdict(s).items() if k != "out_dir"}, "realism": asdict(real)})


def bench(preset: str, overrides: dict) -> dict:
    with tempfile.TemporaryDirectory() as d:
        q = mp.get_context("spawn").Queue()
        p = mp.get_context("spawn").Process(target=_run, args=(preset, overrides, str(Path(d) / preset), q))
        p.start()
        res = q.get()
        p.join()
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tektite", action="store_true", help="also simulate the full tektite preset (~4,800 frames)")
    ap.add_argument("--max-frames", type=int, default=None, help="cap tektite's frames (timing extrapolation)")
    ap.add_argument("--predict", nargs="*", default=[], help="geometry-only tag/DVL figures of these presets")
    a = ap.parse_args()
    runs = [bench("demo", {})]
    if a.tektite:
        runs.append(bench("tektite", {} if a.max_frames is None else {"max_frames": a.max_frames}))
    for r in runs:
        print(json.dumps(r, indent=1, default=float))
    if a.predict:
        from stages.simulate import load_preset
        from stages.simulate.realism import TARGETS, predict_tag_visibility
        print("targets:", TARGETS)
        for name in a.predict:
            print(name, json.dumps(predict_tag_visibility(load_preset(name), 0), default=float))


if __name__ == "__main__":
    main()
