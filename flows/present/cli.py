"""``reefmap``: the command line. Thin: parses, validates, calls flows, prints.

    reefmap demo     [--workdir DIR]
    reefmap simulate --preset NAME --out DIR [--seed N] [--set k=v ...]
    reefmap run      --survey DIR --workdir DIR [--config FILE] [--set k=v ...]
    reefmap status   --workdir DIR [--json] [--run ID]
    reefmap tables   --survey DIR --workdir DIR [--config configs/paper-tables.yaml] [--set k=v ...]
    reefmap report   --workdir DIR [--run ID]          (W/report/index.html; `reefmap run` writes it too)
    reefmap export   --workdir DIR --format ply,colmap,nerfstudio,tum,parquet,products --out DIR
    reefmap view     --workdir DIR [--host 127.0.0.1] [--port 8080] [--max-gaussians N]   (viser, in a browser)
    reefmap server   start|stop|status --dir DIR [--host H --port P]
    reefmap serve    [--name NAME --cron CRON ...]    reefmap submit --survey DIR --workdir DIR
    reefmap bench    render|pipeline [...]
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from pathlib import Path

from flows.present.state import stage_state
from storage.errors import ReefMapError

logger = logging.getLogger("reefmap")

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT = 0, 1, 2
MAX_ITEM_LINES = 50   # status prints one line per item (frame, ring) up to this many items


def _setup_logging(level: str = "INFO") -> None:
    root = logging.getLogger()
    if not any(getattr(h, "_reefmap", False) for h in root.handlers):
        h = logging.StreamHandler(sys.stderr)
        h.setFormatter(logging.Formatter("%(asctime)s %(levelname)-7s %(name)s: %(message)s", "%H:%M:%S"))
        h._reefmap = True  # type: ignore[attr-defined]
        root.addHandler(h)
    root.setLevel(logging.WARNING)
    for name in ("reefmap", "flows", "stages", "storage"):
        logging.getLogger(name).setLevel(level)


def _configure_prefect(workdir: Path) -> None:
    from flows import _prefect

    _prefect.configure(os.environ.get("REEFMAP_PREFECT_HOME") or Path(workdir).resolve() / ".prefect")


def _hint(error: str) -> str:
    """The fix for a flow-level failure we know."""
    if "ephemeral Prefect API server" in error:
        return (f" (the temporary Prefect server did not start within "
                f"{os.environ.get('PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS', '90')} s, which happens on a "
                "machine busy with other jobs: raise PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS, or start one "
                "persistent server with `reefmap server start` and name it in run.prefect_api)")
    return ""


def cmd_run(args) -> int:
    import contextlib

    from storage.lock import workdir_lock

    # One run per workdir (storage.lock). An existing workdir is locked first, so that a second run
    # refuses before the config's imports (seconds); a new one only once config and survey are valid,
    # so that a bad config writes nothing. The flow takes the lock again (re-entrant) around the run.
    wd, command = Path(args.workdir), " ".join(["reefmap", *sys.argv[1:]])
    early = workdir_lock(wd, command) if wd.is_dir() else contextlib.nullcontext()
    with early:
        from flows.config import load_config

        cfg = load_config(args.config, args.set or [])          # fails before anything is written
        _setup_logging(cfg.run.log_level)
        from storage.survey import read_survey

        read_survey(args.survey)                                 # every survey problem at once
        with workdir_lock(wd, command):
            return _run_holding_lock(args, cfg)


def _run_holding_lock(args, cfg) -> int:
    workdir = Path(args.workdir)
    from flows.present.notify import notify
    from flows.present.server import use_prefect_api

    use_prefect_api(cfg.run.prefect_api)                     # a persistent server, if named
    _configure_prefect(workdir)
    from flows import _prefect

    _prefect.start_server_early()                            # boots while the pipeline's modules import
    from flows import progress
    from flows.reconstruct import run_reconstruction

    progress.set_mode(cfg.run.progress)
    summary = run_reconstruction(Path(args.survey).resolve(), workdir, cfg, sys.argv[1:])
    print_summary(summary, sys.stdout)
    from flows.present.report import write_report_after_run

    write_report_after_run(workdir, summary.get("run_id"))   # logs a warning on failure; the exit code is the run's
    notify(cfg.run.notify, summary, workdir.resolve() / "runs" / str(summary.get("run_id")) / "summary.json")
    if summary.get("state") != "done":
        tb = summary.get("traceback")
        if tb and cfg.run.log_level == "DEBUG":
            print(tb, file=sys.stderr)
        failed = [n for n, st in (summary.get("stages") or {}).items() if st.get("state") == "failed"]
        full = next((st["error"] for st in (summary.get("stages") or {}).values()
                     if str(st.get("error") or "").startswith("DiskFullError: ")), None)
        if full:   # the disk, not the code: the message says what is needed and free, and the fix
            print(f"reefmap: {full.removeprefix('DiskFullError: ')}", file=sys.stderr)
        elif failed or not summary.get("error"):
            print(f"reefmap: the run failed; each failed stage's traceback is in {summary.get('events')} "
                  f"(its \"failed\" events); rerun the same command to resume", file=sys.stderr)
        else:      # nothing failed in a stage: the flow itself did (e.g. Prefect's server never came up)
            print(f"reefmap: the run failed before any stage failed: {summary['error']}{_hint(summary['error'])}; "
                  "nothing computed was lost: rerun the same command to resume", file=sys.stderr)
        return EXIT_FAILED
    return EXIT_OK


def cmd_status(args) -> int:
    from flows.runs import run_status

    st = run_status(args.workdir, args.run)
    if st.get("run_id") is not None:
        st["disk"] = disk_usage(Path(args.workdir), st)
    if args.json:
        print(json.dumps(st, indent=1, default=str))
    else:
        print_status(st, sys.stdout)
    return EXIT_OK


def disk_usage(workdir: Path, st: dict) -> dict:
    """Bytes of the run's artifacts per stage, of the whole store, and what `reefmap gc` would free."""
    from flows import gc

    per = gc.stage_bytes(workdir, st)
    try:
        p = gc.plan(workdir, 1)
        free, total = p.delete_bytes, p.delete_bytes + p.keep_bytes
    except ReefMapError:
        free, total = 0, sum(per.values())
    return {"stage_bytes": per, "run_bytes": sum(per.values()), "store_bytes": total, "gc_frees_bytes": free}


def cmd_gc(args) -> int:
    """reefmap gc: delete the artifacts no kept run references (flows/gc.py)."""
    from flows import gc
    from storage.diskspace import short_bytes

    p = gc.collect(Path(args.workdir), args.keep_runs, dry_run=args.dry_run)
    verb = "would delete" if args.dry_run else "deleted"
    if args.dry_run:
        for e in p.delete:
            what = f"{e.stage}/{e.key}" if e.kind == "artifact" else f"{e.kind}/{e.key}"
            print(f"  {short_bytes(e.bytes):>9}  {what}")
    print(f"gc: {verb} {len(p.delete)} entries, {short_bytes(p.delete_bytes)}; kept {len(p.keep)} artifacts, "
          f"{short_bytes(p.keep_bytes)}, those of run(s) {', '.join(p.kept_runs)}")
    return EXIT_OK


def cmd_report(args) -> int:
    """reefmap report: the run's HTML page (flows/present/report.py)."""
    import time

    from flows.present.report import write_report

    t0 = time.perf_counter()
    path = write_report(args.workdir, args.run)
    print(f"wrote {path} in {time.perf_counter() - t0:.1f} s (open it in a browser; no server needed)")
    return EXIT_OK


def cmd_simulate(args) -> int:
    _setup_logging()
    try:
        from stages.simulate import load_preset, simulate
    except ImportError as e:
        raise ReefMapError(f"the simulator is not available in this build ({e})") from e
    from flows.config import apply_overrides
    from flows.progress import Progress

    overrides = _flatten(apply_overrides({}, args.set or []))
    cfg = load_preset(args.preset, overrides)
    with Progress(0, f"simulate {args.preset}") as p:
        def cb(done, total):
            p.set_total(total)
            p.update(done - p.n)

        summary = simulate(cfg, Path(args.out), seed=args.seed, progress=cb)
    print(f"wrote survey {args.out}: {summary}")
    return EXIT_OK


def _flatten(d, prefix=""):
    out = {}
    for k, v in d.items():
        key = f"{prefix}.{k}" if prefix else k
        if isinstance(v, dict):
            out.update(_flatten(v, key))
        else:
            out[key] = v
    return out


def cmd_demo(args) -> int:
    workdir = Path(args.workdir)
    survey = workdir / "survey"
    if not (survey / "survey.yaml").is_file():
        ns = argparse.Namespace(preset="demo", out=str(survey), seed=args.seed, set=[])
        rc = cmd_simulate(ns)
        if rc:
            return rc
    else:
        logging.getLogger("reefmap").info("demo survey already at %s (cached)", survey)
    from flows.config import CONFIG_DIR

    config = args.config or str(CONFIG_DIR / "demo.yaml")
    ns = argparse.Namespace(survey=str(survey), workdir=str(workdir), config=config, set=args.set)
    return cmd_run(ns)


def cmd_export(args) -> int:
    """reefmap export: the latest run's map and poses (flows/present/export.py)."""
    from flows.present.export import export_run, parse_formats

    fmts = parse_formats(args.format)
    rep = export_run(args.workdir, fmts, args.out, run_id=args.run, copy_images=not args.no_images)
    for f in fmts:
        print(f"{f}: {len(rep.written.get(f, []))} file(s)")
    for n in rep.notes:
        print(f"  {n}")
    for m in rep.missing:
        print(f"missing: {m}", file=sys.stderr)
    failed = rep.failed_formats(fmts)
    if failed:
        print(f"reefmap: nothing exported for {', '.join(failed)} (see the missing lines above)", file=sys.stderr)
        return EXIT_FAILED
    print(f"exported run {rep.run_id} to {rep.out}")
    return EXIT_OK


def cmd_view(args) -> int:
    """reefmap view: the latest run's Gaussians, trajectories, tag and products in a browser (flows/present/viewer.py)."""
    from flows.present.viewer import DEFAULT_MAX_GAUSSIANS, serve

    n = DEFAULT_MAX_GAUSSIANS if args.max_gaussians is None else args.max_gaussians
    try:
        serve(args.workdir, args.host, args.port, n, args.run)
    except KeyboardInterrupt:
        print("viewer stopped")
    return EXIT_OK


def cmd_server(args) -> int:
    """reefmap server start|stop|status: the persistent Prefect server (flows/present/server.py)."""
    from flows.present import server

    if args.action == "start":
        info = server.start(args.dir, args.host, args.port)
        print(f"Prefect server at {info.url} (pid {info.pid}); runs use it with "
              f"--set run.prefect_api={info.api_url} or PREFECT_API_URL={info.api_url}")
    elif args.action == "stop":
        print("stopped" if server.stop(args.dir) else f"no server running from {args.dir}")
    else:
        st = server.status(args.dir)
        print(json.dumps(st, indent=1))
        return EXIT_OK if st["state"] == "running" else EXIT_FAILED
    return EXIT_OK


def cmd_serve(args) -> int:
    from flows.present import server

    server.use_prefect_api(args.api)
    params = {k: v for k, v in (("survey", args.survey), ("workdir", args.workdir), ("config", args.config)) if v}
    server.serve(args.name, args.cron, params)
    return EXIT_OK


def cmd_submit(args) -> int:
    from flows.present import server

    server.use_prefect_api(args.api)
    print(server.submit(args.deployment, args.survey, args.workdir, args.config, args.set or []))
    return EXIT_OK


def cmd_tables(args) -> int:
    """reefmap tables: the paper's Tables I-III from the runs of the tables matrix (flows/present/tables.py)."""
    from flows.present.tables import make_tables, plan_runs

    runs, _ = plan_runs(args.config, args.set or [])          # every config problem before anything runs
    _setup_logging(runs[0].cfg.run.log_level)
    from storage.survey import read_survey

    read_survey(args.survey)
    _configure_prefect(Path(args.workdir))
    from flows import progress

    progress.set_mode(runs[0].cfg.run.progress)
    files, summaries = make_tables(Path(args.survey).resolve(), Path(args.workdir), args.config, args.set or [],
                                   sys.argv[1:])
    for label, s in summaries.items():
        print(f"{label}: run {s.get('run_id')} {s.get('state')} in {s.get('wall_s', 0):.1f} s")
    print(f"wrote {len(files)} files under {Path(args.workdir) / 'tables'}")
    failed = [k for k, s in summaries.items() if s.get("state") != "done"]
    if failed:
        print(f"reefmap: run(s) {', '.join(failed)} failed; their numbers are n/a with the reason "
              f"(see `reefmap status --workdir {args.workdir} --run ID`)", file=sys.stderr)
        return EXIT_FAILED
    return EXIT_OK


def _benchmarks() -> list[str]:
    """The names of benchmarks/bench_<name>.py (the checkout's, or the wheel's copy)."""
    from storage.paths import data_dir

    return sorted(p.stem[len("bench_"):] for p in data_dir("benchmarks").glob("bench_*.py"))


def cmd_bench(args) -> int:
    """Run benchmarks/bench_<what>.py as ``python benchmarks/bench_<what>.py REST`` would
    (sys.argv, its folder first on sys.path), from the checkout or the wheel's copy."""
    import runpy

    from storage.paths import data_dir

    script = data_dir("benchmarks") / f"bench_{args.what}.py"
    saved = sys.argv, list(sys.path)
    sys.argv = [str(script), *(args.rest or [])]
    sys.path.insert(0, str(script.parent))
    try:
        runpy.run_path(str(script), run_name="__main__")
    except SystemExit as e:
        return e.code if isinstance(e.code, int) else (0 if e.code is None else EXIT_FAILED)
    finally:
        sys.argv, sys.path[:] = saved[0], saved[1]
    return EXIT_OK


def print_summary(summary: dict, out) -> None:
    stages = summary.get("stages", {})
    by = {}
    for s in stages.values():
        by[s["state"]] = by.get(s["state"], 0) + 1
    counts = ", ".join(f"{n} {k}" for k, n in sorted(by.items()))
    wall = summary.get("wall_s")
    took = f" in {wall:.1f} s" if isinstance(wall, (int, float)) else ""   # none yet: running or interrupted
    out.write(f"run {summary.get('run_id')}: {summary.get('state')}{took} ({counts})\n")
    width = max((len(n) for n in stages), default=12)
    states = {name: stage_state(s) for name, s in stages.items()}
    swidth = max((len(v) for v in states.values()), default=11)
    for name, s in stages.items():
        figs = _line(name, s.get("figures", {}))
        err = f"  ERROR {s['error']}" if s.get("error") else ""
        out.write(f"  {name:<{width}} {states[name]:<{swidth}} {s.get('wall_s') or 0:8.2f} s  {figs}{err}\n")
    if summary.get("error"):
        out.write(f"error: {summary['error']}\n")
    if any(s["state"] == "failed" for s in stages.values()) and summary.get("events"):
        out.write(f"tracebacks: {summary['events']}\n")


# the figures a stage's terminal line shows first (the rest follow in their order; six in all, or
# as many as the headline has)
HEADLINE = {"splat": ("ate_truth_m", "ate_tag_frame_truth_m", "ate_m", "frames_refined", "frames_rejected",
                      "rejected_by", "gaussians"),
            "splat.ring": ("frames", "refined", "rejected", "rejected_by", "resolved", "gaussians"),
            "evaluate_render": ("psnr_db", "ssim", "psnr_heldout_db", "psnr_heldout_tracked_db", "ssim_heldout", "lpips"),
            "evaluate_products": ("dem_rmse_m", "dem_bias_m", "site_rugosity_rel_error", "rugosity_cell_rmse",
                                  "ortho_psnr_db", "valid_fraction")}


def _line(stage: str, figures: dict, n: int = 6) -> str:
    """``k=v`` of a stage's (or one of its items') first ``n`` figures, HEADLINE's first."""
    first = [k for k in HEADLINE.get(stage, ()) if k in figures]
    keys = (first + [k for k in figures if k not in first])[:max(n, len(first))]
    return " ".join(f"{k}={_fmt(figures[k])}" for k in keys)


def _fmt(v) -> str:
    """A figure for the terminal; a missing one reads n/a (the JSON keeps null)."""
    if v is None:
        return "n/a"
    if isinstance(v, (list, dict)) and len(str(v)) > 40:   # e.g. per-ring tables: in status --json
        return f"[{len(v)} entries]"
    if isinstance(v, dict):                                  # e.g. rejected_by: coverage:85,loss:2
        return ",".join(f"{k}:{_fmt(x)}" for k, x in v.items()) or "none"
    if isinstance(v, str) and len(v) > 40:
        return repr(v[:37] + "...")
    return str(v)


def print_status(st: dict, out) -> None:
    if st.get("run_id") is None:
        out.write("no run in this workdir yet\n")
        return
    print_summary(st, out)
    disk = st.get("disk")
    if disk:
        from storage.diskspace import short_bytes

        per = ", ".join(f"{n} {short_bytes(b)}" for n, b in disk["stage_bytes"].items() if b)
        out.write(f"disk: this run's artifacts {short_bytes(disk['run_bytes'])} ({per or 'none'}); the store holds "
                  f"{short_bytes(disk['store_bytes'])}; reefmap gc would free {short_bytes(disk['gc_frees_bytes'])}\n")
    for name, s in st["stages"].items():
        if "items" in s:
            out.write(f"    {name} items: {s['items']}\n")
        per = s.get("per_item") or []
        if 0 < len(per) <= MAX_ITEM_LINES:
            width = max(len(str(r["item"])) for r in per)
            for r in per:
                figs = _line(name, r.get("figures", {}))
                out.write(f"      {r['item']:<{width}} {r['state']:<11} {figs}\n")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="reefmap", description="ReefMapGS: reef survey -> metric trajectory + 3D Gaussian map")
    sub = p.add_subparsers(dest="cmd", required=True)

    d = sub.add_parser("demo", help="simulate the built-in demo survey (cached) and run the pipeline on it")
    d.add_argument("--workdir", default="work/demo")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--config", default=None, help="default: configs/demo.yaml")
    d.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE")
    d.set_defaults(func=cmd_demo)

    s = sub.add_parser("simulate", help="write a synthetic rosette survey folder")
    s.add_argument("--preset", required=True)
    s.add_argument("--out", required=True)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--set", action="append", metavar="KEY=VALUE")
    s.set_defaults(func=cmd_simulate)

    r = sub.add_parser("run", help="run (or resume) the pipeline on a survey folder")
    r.add_argument("--survey", required=True)
    r.add_argument("--workdir", required=True)
    r.add_argument("--config", default=None)
    r.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE")
    r.set_defaults(func=cmd_run)

    st = sub.add_parser("status", help="state, wall time and figures of every stage of the latest run")
    st.add_argument("--workdir", required=True)
    st.add_argument("--run", default=None, help="a run id (default: the latest)")
    st.add_argument("--json", action="store_true")
    st.set_defaults(func=cmd_status)

    g = sub.add_parser("gc", help="delete the artifacts no kept run references (never the latest run's; refused "
                                  "while a run holds the workdir)")
    g.add_argument("--workdir", required=True)
    g.add_argument("--dry-run", action="store_true", help="list what would be deleted and its size; delete nothing")
    g.add_argument("--keep-runs", type=int, default=1, metavar="N",
                   help="keep the artifacts of the N most recent runs (default 1: the latest)")
    g.set_defaults(func=cmd_gc)

    rp = sub.add_parser("report", help="write W/report/index.html for a run: plots, renders, wall times, warnings")
    rp.add_argument("--workdir", required=True)
    rp.add_argument("--run", default=None, help="a run id (default: the latest)")
    rp.set_defaults(func=cmd_report)

    e = sub.add_parser("export", help="the latest run's map and poses as 3DGS PLY, COLMAP, nerfstudio, TUM, Parquet")
    e.add_argument("--workdir", required=True)
    e.add_argument("--format", required=True, help="ply,colmap,nerfstudio,tum,parquet,products (comma-separated)")
    e.add_argument("--out", required=True)
    e.add_argument("--run", default=None, help="a run id (default: the latest)")
    e.add_argument("--no-images", action="store_true", help="colmap / nerfstudio: do not copy the rectified crops")
    e.set_defaults(func=cmd_export)

    sv = sub.add_parser("server", help="a persistent Prefect server whose database lives under --dir")
    sv.add_argument("action", choices=["start", "stop", "status"])
    sv.add_argument("--dir", required=True, help="folder of its database, home and log")
    sv.add_argument("--host", default="127.0.0.1")
    sv.add_argument("--port", type=int, default=4200)
    sv.set_defaults(func=cmd_server)

    se = sub.add_parser("serve", help="serve the reefmap-survey deployment: execute the survey runs queued for it")
    se.add_argument("--name", default="overnight", help="deployment name (reefmap-survey/NAME)")
    se.add_argument("--cron", default=None, help="schedule, e.g. '0 20 * * *' (with --survey/--workdir defaults)")
    se.add_argument("--survey", default=None)
    se.add_argument("--workdir", default=None)
    se.add_argument("--config", default=None)
    se.add_argument("--api", default=None, help="the server's API URL (default: $PREFECT_API_URL)")
    se.set_defaults(func=cmd_serve)

    sq = sub.add_parser("submit", help="queue a survey run on a served deployment")
    sq.add_argument("--deployment", default="reefmap-survey/overnight")
    sq.add_argument("--survey", required=True)
    sq.add_argument("--workdir", required=True)
    sq.add_argument("--config", default=None)
    sq.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE")
    sq.add_argument("--api", default=None, help="the server's API URL (default: $PREFECT_API_URL)")
    sq.set_defaults(func=cmd_submit)

    tb = sub.add_parser("tables", help="run the paper's table matrix (cached) and write Tables I-III under W/tables/")
    tb.add_argument("--survey", required=True)
    tb.add_argument("--workdir", required=True)
    tb.add_argument("--config", default=None, help="e.g. configs/paper-tables.yaml (its `tables` section: the matrix)")
    tb.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE", help="applies to every run")
    tb.set_defaults(func=cmd_tables)

    vw = sub.add_parser("view", help="an interactive 3D viewer of the latest run (Gaussians, trajectories, tag, "
                                     "products) served to a browser")
    vw.add_argument("--workdir", required=True)
    vw.add_argument("--host", default="127.0.0.1", help="0.0.0.0 to serve other machines")
    vw.add_argument("--port", type=int, default=8080, help="0: any free port")
    vw.add_argument("--max-gaussians", type=int, default=None, metavar="N",
                    help="show at most N Gaussians, the most opaque x largest (default 300000)")
    vw.add_argument("--run", default=None, help="a run id (default: the latest)")
    vw.set_defaults(func=cmd_view)

    b = sub.add_parser("bench", help="benchmarks that print figures")
    b.add_argument("what", choices=_benchmarks())
    b.add_argument("rest", nargs=argparse.REMAINDER)
    b.set_defaults(func=cmd_bench)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    _setup_logging()
    try:
        rc = args.func(args)
        if argv is None:   # the process's own command (the console script, python -m), not a caller's
            _skip_the_exit_collection()
        return rc
    except ReefMapError as e:
        print(f"reefmap: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("reefmap: interrupted; rerun the same command to resume", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # the reader went away (`reefmap status | head`): stop quietly, as git does (128 + SIGPIPE);
        # stdout goes to devnull so the interpreter's final flush does not raise again (Python docs, signal)
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141


def _skip_the_exit_collection() -> None:
    """Move every live object out of the garbage collector's reach before the interpreter exits.

    The collections of the interpreter's shutdown walked the whole heap that torch, Prefect and the
    pipeline leave behind: 2-3 s of a 4-frame `reefmap run`'s exit (total 23.1 / 21.2 s -> 19.0 /
    18.7 s, measured). ``gc.freeze()`` (Python >= 3.7) puts them in the permanent generation, which
    no collection examines; the process's memory goes back to the system at exit all the same.
    Called only after the command has finished: atexit handlers (Prefect's event worker and its
    temporary server, logging's flush) still run, and every artifact is already closed and renamed."""
    import gc

    gc.freeze()


if __name__ == "__main__":
    sys.exit(main())
