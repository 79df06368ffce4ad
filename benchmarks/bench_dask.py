"""Dask benchmark (issue 16): develop + rectify + landmark throughput on the thread runner
vs a LocalCluster of worker processes, and the scheduling overhead per frame.

    python benchmarks/bench_dask.py [--frames 24] [--width 1280] [--height 960]
                                    [--workers 2] [--tasks 100] [--json]
    reefmap bench dask [...]

Everything runs against one persistent Prefect server (flows.present.server, under a temporary
folder), as run.task_runner=dask requires. Figures:

- ``threads``: a run of run.max_workers=W threads, fresh workdir.
- ``dask_warm``: the same run on an already started LocalCluster of W single-threaded worker
  processes (run.dask_address) whose workers have imported the flow's modules.
- ``dask_cold``: ``reefmap run``'s own path (flows.reconstruct.task_runner starts and stops
  a LocalCluster of W processes): what one overnight run pays, start-up included.
- frames/s = frames / (first per-frame develop start -> last landmark event), from the run
  journal's timestamps; ``run_s`` is the whole run_reconstruction call.
- overhead per frame: a no-op per-frame stage (one small file, published) mapped over
  ``--tasks`` items through each runner: wall / tasks, minus the same stage run directly
  (StageSpec.run) split over the W slots; "Dask over threads" is the difference.

Prints figures; asserts nothing (timings are not tests). The machine load is printed beside
them: on a shared machine they are inflated."""
from __future__ import annotations

import argparse
import json
import os
import socket
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _loadavg() -> str:
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return "n/a (no /proc/loadavg)"


def make_frames_survey(root: Path, frames: int, width: int, height: int) -> Path:
    """survey_factory's survey with ``frames`` smooth random frames of width x height px."""
    from survey_factory import make_large_frames_survey

    return make_large_frames_survey(root, frames, width, height, seed=0, seconds=max(3.0, frames / 3.0 + 1.0))


def _window_s(work: Path) -> float:
    """First per-frame develop start -> last landmark event of the latest run [s]."""
    run = (work / "runs" / "latest").read_text().strip()
    ev = [json.loads(x) for x in (work / "runs" / run / "events.jsonl").read_text().splitlines()]
    t0 = min(e["t"] for e in ev if e.get("stage") == "develop" and e.get("event") == "start")
    t1 = max(e["t"] for e in ev if e.get("stage") == "landmark" and e.get("event") in ("done", "cached"))
    return t1 - t0


def imaging_run(survey: Path, work: Path, frames: int, sets: list[str]) -> dict:
    from flows.config import load_config
    from flows.reconstruct import run_reconstruction

    cfg = load_config(None, ["run.until=landmark", "run.progress=log", "run.log_level=WARNING", *sets])
    t0 = time.perf_counter()
    s = run_reconstruction(survey, work, cfg, ["bench_dask"])
    run_s = time.perf_counter() - t0
    if s["state"] != "done":
        raise SystemExit(f"bench_dask: the run in {work} failed: {s.get('error')}")
    w = _window_s(work)
    return {"run_s": run_s, "stages_s": w, "frames_per_s": frames / w, "load": _loadavg()}


def noop_overhead(n: int, workers: int, tmp: Path, runners: dict) -> dict:
    """ms per task (wall / tasks) of a no-op per-frame stage mapped through each runner of
    ``workers`` slots; its overhead per frame is that minus the direct call's ms split over
    the slots (what the runner adds to each frame's share of the wall time)."""
    from prefect import flow

    from flows.runs import new_run
    from flows.stage import outcome, stage, submit_map

    @stage("bench_dask_noop")
    def noop(out, cfg, i):
        (out / "v").write_text(str(i))
        return {}

    ctx = new_run(tmp / "noop-direct", "{}", ["bench_dask_noop"], ["bench"])
    noop.run(ctx, None, i=-1)                          # the code fingerprint: not counted
    t0 = time.perf_counter()
    for i in range(n):
        noop.run(ctx, None, i=i)
    direct = (time.perf_counter() - t0) / n
    out = {"tasks": n, "direct_ms": direct * 1e3}
    for name, make in runners.items():
        @flow(name=f"bench-dask-{name}", validate_parameters=False, task_runner=make())
        def mapped(ctx, items):       # the per-frame stages' own path (flows.stage.submit_map)
            return [outcome(f) for f in submit_map(noop, ctx, None, [str(i) for i in items], {"i": items})]

        ctx = new_run(tmp / f"noop-{name}", "{}", ["bench_dask_noop"], ["bench"])
        mapped(ctx, [-1])                              # runner start-up / worker warm-up: not counted
        t0 = time.perf_counter()
        mapped(ctx, list(range(n)))
        per = (time.perf_counter() - t0) / n
        out[name] = {"per_task_ms": per * 1e3, "overhead_ms": (per - direct / workers) * 1e3, "load": _loadavg()}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=960)
    ap.add_argument("--workers", type=int, default=2, help="threads of the thread runner = Dask worker processes")
    ap.add_argument("--tasks", type=int, default=100, help="no-op tasks for the overhead per frame")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)

    with tempfile.TemporaryDirectory(prefix="bench-dask-") as d:
        tmp = Path(d)
        from flows.present import server

        info = server.start(tmp / "server", port=_free_port())
        os.environ["PREFECT_API_URL"] = info.api_url      # before prefect is imported; workers inherit it
        try:
            from flows import _prefect

            _prefect.configure(tmp / "prefect-home")
            import distributed
            from prefect.settings import PREFECT_API_URL, temporary_settings
            from prefect.task_runners import ThreadPoolTaskRunner
            from prefect_dask import DaskTaskRunner

            survey = make_frames_survey(tmp / "survey", a.frames, a.width, a.height)
            base = [f"run.max_workers={a.workers}", f"run.prefect_api={info.api_url}"]
            res: dict = {"frames": a.frames, "size": f"{a.width}x{a.height}", "workers": a.workers,
                         "cpus": os.cpu_count()}
            with temporary_settings(updates={PREFECT_API_URL: info.api_url}):
                res["threads"] = imaging_run(survey, tmp / "w-threads", a.frames, base + ["run.task_runner=threads"])
                t0 = time.perf_counter()
                lc = distributed.LocalCluster(n_workers=a.workers, threads_per_worker=1, processes=True,
                                              host="127.0.0.1", dashboard_address=None)
                client = distributed.Client(lc)
                client.run(__import__, "flows.reconstruct")
                res["dask_cluster_start_s"] = time.perf_counter() - t0
                addr = lc.scheduler_address
                try:
                    res["dask_warm"] = imaging_run(survey, tmp / "w-dask-warm", a.frames,
                                                   base + ["run.task_runner=dask", f"run.dask_address={addr}"])
                    res["noop"] = noop_overhead(a.tasks, a.workers, tmp, {
                        "threads": lambda: ThreadPoolTaskRunner(max_workers=a.workers),
                        "dask": lambda: DaskTaskRunner(address=addr)})
                finally:
                    client.close()
                    lc.close()
                res["dask_cold"] = imaging_run(survey, tmp / "w-dask-cold", a.frames, base + ["run.task_runner=dask"])
        finally:
            server.stop(tmp / "server")

    if a.json:
        print(json.dumps(res, indent=1))
        return 0
    print(f"develop + rectify + landmark, {res['frames']} frames of {res['size']}, {a.workers} workers "
          f"({res['cpus']} CPUs)")
    for k in ("threads", "dask_warm", "dask_cold"):
        r = res[k]
        print(f"  {k:10s} {r['frames_per_s']:6.2f} frames/s  (stages {r['stages_s']:6.2f} s, run {r['run_s']:6.2f} s; "
              f"load {r['load']})")
    print(f"  LocalCluster start + worker imports: {res['dask_cluster_start_s']:.2f} s")
    n = res["noop"]
    print(f"no-op per-frame stage, {n['tasks']} tasks: direct {n['direct_ms']:.2f} ms/task")
    for k in ("threads", "dask"):
        print(f"  {k:10s} {n[k]['per_task_ms']:7.2f} ms/task, overhead {n[k]['overhead_ms']:7.2f} ms/frame "
              f"(load {n[k]['load']})")
    print(f"  Dask over threads: {n['dask']['overhead_ms'] - n['threads']['overhead_ms']:.2f} ms/frame")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
