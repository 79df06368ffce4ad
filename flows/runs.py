"""Run records: the journal every stage appends to, the per-run summary, and the
status view that ``reefmap status`` prints (docs/ARCHITECTURE.md "Artifacts, caching and resume").

Layout::

    runs/<run-id>/config.yaml     the resolved config
    runs/<run-id>/plan.json       the stages this run intends to execute, in order
    runs/<run-id>/events.jsonl    one JSON line per stage event (start/done/cached/failed)
    runs/<run-id>/summary.json    written at the end: status + config + dependency versions
    runs/<run-id>/.journal-reserve  64 KiB kept while the run lives, given up to journal its
                                  failure events when the disk is full (``append_line``)
    runs/latest                   the id of the newest run
"""
from __future__ import annotations

import errno
import fcntl
import json
import os
import platform
import re
import secrets
import sys
import threading
import time
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any, Iterable

from storage.store import pid_alive

_lock = threading.Lock()

DEPENDENCIES = (
    "prefect", "torch", "gtsam", "filterpy", "opencv-python-headless", "rawpy", "colour-science",
    "pycolmap", "pandas", "pyarrow", "OpenEXR", "ahrs", "evo", "transformers", "pytorch-msssim",
    "plyfile", "pidng", "rosbags", "numpy", "pydantic", "prefect-dask", "distributed",
)


@dataclass(frozen=True)
class RunContext:
    """What every stage task receives: where to read and write, and which run it is."""

    workdir: str
    run_id: str
    verify_artifacts: bool | str = True   # run.verify_artifacts: full | fast | off (true = fast)

    @property
    def run_dir(self) -> Path:
        return Path(self.workdir) / "runs" / self.run_id

    def log_event(self, **event: Any) -> None:
        event.setdefault("t", time.time())
        event.setdefault("host", platform.node())   # which machine / Dask worker process ran it
        event.setdefault("pid", os.getpid())
        line = json.dumps(event, default=str, sort_keys=True) + "\n"
        with _lock:
            append_line(self.run_dir / "events.jsonl", line.encode(), self.run_dir / JOURNAL_RESERVE)


JOURNAL_RESERVE = ".journal-reserve"
JOURNAL_RESERVE_BYTES = 64 << 10   # room for a few dozen failure events with their tracebacks


def append_line(path: Path, data: bytes, reserve: Path | None = None) -> bool:
    """Append one whole line to a journal, or nothing of it.

    A full disk makes ``write`` short or fail, which would leave a cut line that the next
    event glues onto. Under an exclusive lock (threads and processes alike), a write that
    runs out of space is cut back to the journal's old end; the run's reserve file (made by
    ``new_run``) is then given up and the line written again, so the failure events of a
    run that filled the disk still reach the journal. Without room even then the event is
    dropped with a warning on stderr (the store, not the journal, decides what a rerun
    reuses). Returns whether the line was written."""
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        for attempt in (0, 1):
            end = os.fstat(fd).st_size
            try:
                view = memoryview(data)
                while view:                     # O_APPEND: every chunk lands at the end
                    view = view[os.write(fd, view):]
                return True
            except OSError as e:
                if e.errno not in (errno.ENOSPC, errno.EDQUOT):
                    raise
                os.ftruncate(fd, end)           # never leave half a line
                if attempt or reserve is None or not reserve.exists():
                    break
                reserve.unlink(missing_ok=True)
        sys.stderr.write(f"reefmap: no space left to journal an event in {path}; it was dropped\n")
        return False
    finally:
        os.close(fd)


def _make_reserve(path: Path, size: int = JOURNAL_RESERVE_BYTES) -> None:
    """Best effort: a run that starts on an almost full disk simply has no reserve.
    Random bytes, so a compressing file system cannot store the reserve in nothing."""
    try:
        with open(path, "wb") as f:
            f.write(os.urandom(size))
    except OSError:
        path.unlink(missing_ok=True)


def new_run(workdir: str | Path, config_yaml: str, plan: Iterable[str], command: list[str],
            verify_artifacts: bool | str = True) -> RunContext:
    workdir = Path(workdir).resolve()
    run_id = time.strftime("%Y%m%d-%H%M%S") + "-" + secrets.token_hex(3)
    ctx = RunContext(str(workdir), run_id, verify_artifacts)
    ctx.run_dir.mkdir(parents=True)
    (ctx.run_dir / "config.yaml").write_text(config_yaml)
    (ctx.run_dir / "plan.json").write_text(json.dumps({"stages": list(plan), "command": command,
                                                       "started_s": time.time()}, indent=1))
    (ctx.run_dir / "events.jsonl").touch()
    _make_reserve(ctx.run_dir / JOURNAL_RESERVE)
    _drop_stale_reserves(workdir / "runs", keep=ctx.run_dir)
    tmp = workdir / "runs" / f".latest.{os.getpid()}"
    tmp.write_text(run_id)
    os.replace(tmp, workdir / "runs" / "latest")
    return ctx


def _drop_stale_reserves(runs: Path, keep: Path) -> None:
    """The reserves of runs whose process is gone (a kill -9 skips ``finish_run``)."""
    for r in runs.glob(f"*/{JOURNAL_RESERVE}"):
        if r.parent == keep:
            continue
        try:
            pid = json.loads((r.parent / "plan.json").read_text()).get("pid")
        except (OSError, ValueError):
            pid = None
        if pid is not None and not pid_alive(int(pid)):
            r.unlink(missing_ok=True)


def latest_run_id(workdir: str | Path) -> str | None:
    p = Path(workdir) / "runs" / "latest"
    return p.read_text().strip() if p.is_file() else None


def read_events(run_dir: Path) -> list[dict]:
    out = []
    p = run_dir / "events.jsonl"
    if not p.is_file():
        return out
    for line in p.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except ValueError:
            continue  # a line cut by a kill -9
    return out


def run_status(workdir: str | Path, run_id: str | None = None) -> dict[str, Any]:
    """{run_id, state, wall_s, stages: {name: {state, wall_s, figures, timings, ...}}}.

    Stage state: done (computed in this run) / cached (every artifact reused) /
    failed (with the error) / skipped (not run because a stage it reads failed: ``upstream``
    names them, ``reason`` says so) / interrupted (started, never finished: the process
    died) / running / pending (planned, not started). A stage mapped over items (frames,
    rings) also has ``items`` (counts) and ``per_item``: [{item, state, key, figures}] in
    item order (natural sort: "ring-2" before "ring-10")."""
    workdir = Path(workdir)
    run_id = run_id or latest_run_id(workdir)
    if run_id is None:
        return {"run_id": None, "state": "none", "stages": {}}
    run_dir = workdir / "runs" / run_id
    plan = json.loads((run_dir / "plan.json").read_text()) if (run_dir / "plan.json").is_file() else {}
    summary_p = run_dir / "summary.json"
    finished = json.loads(summary_p.read_text()) if summary_p.is_file() else None
    stages: dict[str, dict[str, Any]] = {n: {"state": "pending", "wall_s": 0.0, "figures": {}} for n in plan.get("stages", [])}
    open_: dict[tuple, dict] = {}
    per_item: dict[str, dict[str, dict]] = {}
    for ev in read_events(run_dir):
        name = ev.get("stage")
        s = stages.setdefault(name, {"state": "pending", "wall_s": 0.0, "figures": {}})
        item = ev.get("item")
        k = (name, item)
        kind = ev.get("event")
        if item is not None:
            rec = per_item.setdefault(name, {}).setdefault(item, {"item": item, "state": "running", "key": None,
                                                                  "figures": {}})
            rec["state"] = kind if kind != "start" else rec["state"]
            rec["key"] = ev.get("key", rec["key"])
            if kind != "start":
                rec["figures"] = ev.get("figures", {})
        if kind == "start":
            open_[k] = ev
            continue
        open_.pop(k, None)
        if kind == "skipped":
            if s["state"] in ("pending", "skipped"):
                s["state"] = "skipped"
                s["upstream"] = ev.get("upstream", [])
                s["reason"] = f"upstream {', '.join(s['upstream'])} failed"
            continue
        if item is not None:
            c = s.setdefault("items", {"done": 0, "cached": 0, "failed": 0})
            c[kind] = c.get(kind, 0) + 1
        else:
            s["figures"] = ev.get("figures", {})
            s["timings"] = ev.get("timings", {})   # wall times, beside the figures (never keyed)
            s["key"] = ev.get("key")
        s["wall_s"] = round(s["wall_s"] + float(ev.get("wall_s", 0.0)), 4)
        if kind == "failed":
            s["state"] = "failed"
            s["error"] = ev.get("error")
        elif s["state"] != "failed":
            if kind == "done" or s["state"] == "done":
                s["state"] = "done"
            else:
                s["state"] = "cached"
    alive = finished is None and pid_alive(plan.get("pid", -1))
    for (name, item) in open_:
        s = stages[name]
        if s["state"] != "failed":
            s["state"] = "running" if alive else "interrupted"
        if item is not None and per_item[name][item]["state"] == "running" and not alive:
            per_item[name][item]["state"] = "interrupted"
    for name, recs in per_item.items():
        stages[name]["per_item"] = [recs[i] for i in sorted(recs, key=_natural_key)]
    if finished is not None:
        state = finished.get("state", "done")
    elif alive:
        state = "running"
    else:
        state = "interrupted"
    return {
        "run_id": run_id,
        "state": state,
        "wall_s": finished.get("wall_s") if finished else None,
        "stages": stages,
        "events": str(run_dir / "events.jsonl"),   # the journal: each failed stage's traceback
        **({"error": finished["error"]} if finished and finished.get("error") else {}),
    }


def _natural_key(item: str) -> tuple:
    """Sort key that orders the digit runs of an item name by value ("f-9" < "f-10")."""
    return tuple((0, int(t), "") if t.isdigit() else (1, 0, t) for t in re.split(r"(\d+)", str(item)) if t)


def finish_run(ctx: RunContext, state: str, wall_s: float, error: str | None = None,
               extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """Write runs/<id>/summary.json: status + resolved config + dependency versions."""
    import yaml

    summary_path = ctx.run_dir / "summary.json"
    (ctx.run_dir / JOURNAL_RESERVE).unlink(missing_ok=True)   # its room is for the summary now
    status = run_status(ctx.workdir, ctx.run_id)
    status.update(state=state, wall_s=round(wall_s, 3))
    if error:
        status["error"] = error
    status["config"] = yaml.safe_load((ctx.run_dir / "config.yaml").read_text())
    status["versions"] = dependency_versions()
    status.update(extra or {})
    tmp = summary_path.with_suffix(".tmp")
    tmp.write_text(json.dumps(status, indent=1, default=str))
    os.replace(tmp, summary_path)
    return status


def dependency_versions() -> dict[str, str]:
    out = {"python": platform.python_version(), "reefmapgs": _version("reefmapgs")}
    for d in DEPENDENCIES:
        out[d] = _version(d)
    return out


def _version(dist: str) -> str:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "not installed"


def mark_pid(ctx: RunContext) -> None:
    p = ctx.run_dir / "plan.json"
    plan = json.loads(p.read_text())
    plan["pid"] = os.getpid()
    p.write_text(json.dumps(plan, indent=1))
