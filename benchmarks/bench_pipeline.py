"""Backbone benchmark: cold start of a run, fully cached rerun, per-task overhead.

    python benchmarks/bench_pipeline.py [--json] [--tasks 200]

Prints figures; asserts nothing (timings are not tests)."""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))


def _cli(args, env):
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "flows.present.cli", *args], cwd=ROOT, env=env, capture_output=True, text=True)
    if r.returncode:
        raise SystemExit(r.stderr[-2000:])
    return time.perf_counter() - t0


def per_task_overhead(n: int, tmp: Path) -> dict:
    from flows import _prefect

    _prefect.configure(tmp / "prefect-inproc")
    from prefect import flow, unmapped

    from flows.runs import new_run
    from flows.stage import stage

    @stage("bench_noop")
    def noop(out, cfg, i):
        (out / "v").write_text(str(i))
        return {}

    @flow(name="bench", validate_parameters=False)
    def mapped(ctx, items):
        return [f.result() for f in noop.task.map(ctx=unmapped(ctx), cfg=unmapped(None), item=[str(i) for i in items], i=items)]

    wd = tmp / "overhead"
    ctx = new_run(wd, "{}", ["bench_noop"], ["bench"])
    mapped(ctx, [0])                                     # server start-up, not counted
    t0 = time.perf_counter()
    for i in range(n):
        noop.run(ctx, None, i=10_000 + i)
    direct = (time.perf_counter() - t0) / n
    t0 = time.perf_counter()
    mapped(ctx, list(range(n)))
    prefect_cold = (time.perf_counter() - t0) / n
    t0 = time.perf_counter()
    mapped(ctx, list(range(n)))
    prefect_cached = (time.perf_counter() - t0) / n
    return {"tasks": n, "direct_compute_ms": direct * 1e3, "prefect_compute_ms": prefect_cold * 1e3,
            "prefect_cached_ms": prefect_cached * 1e3, "overhead_ms": (prefect_cold - direct) * 1e3}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--tasks", type=int, default=200)
    a = ap.parse_args(argv)
    from survey_factory import make_survey

    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        survey = make_survey(tmp / "survey", frames=8)
        env = dict(os.environ, REEFMAP_PREFECT_HOME="")
        env.pop("REEFMAP_PREFECT_HOME")
        wd = tmp / "work"
        args = ["run", "--survey", str(survey), "--workdir", str(wd), "--set", "graph.on_no_tag=odometry"]
        cold = _cli(args, env)
        cached = _cli(args, env)
        bare = _cli(["status", "--workdir", str(wd)], env)
        ov = per_task_overhead(a.tasks, tmp)
    res = {"cold_run_s": cold, "cached_rerun_s": cached, "cli_startup_s": bare, **ov}
    if a.json:
        print(json.dumps(res, indent=1))
    else:
        print(f"cold run (new workdir, new Prefect home): {cold:6.2f} s")
        print(f"fully cached rerun                      : {cached:6.2f} s")
        print(f"CLI start-up without Prefect (status)   : {bare:6.2f} s")
        print(f"per task, {ov['tasks']} tasks: direct {ov['direct_compute_ms']:.1f} ms, through Prefect "
              f"{ov['prefect_compute_ms']:.1f} ms (overhead {ov['overhead_ms']:.1f} ms), cached {ov['prefect_cached_ms']:.1f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
