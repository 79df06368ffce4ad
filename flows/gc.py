"""Garbage collection of the artifact store: what no kept run references goes.

A run references every artifact its journal names with a key (``runs/<id>/events.jsonl``: the
``start``, ``done`` and ``cached`` events of each stage and item); a per-frame aggregate's tables
point at its per-frame artifacts, which the same run journals as items. ``reefmap gc`` keeps the
artifacts of the ``keep_runs`` most recent runs (the latest always among them) and deletes the
rest, with what lies in ``artifacts/.damaged/`` (quarantined, never read) and ``artifacts/.tmp/``
(work in progress of runs that died). Two safety rules: it never runs while a run holds the
workdir (storage.lock; it takes the lock itself), and it never deletes an artifact created after
the oldest kept run started (the journal is not fsynced: a power loss can cut its last lines, and
such an artifact may be one of them).
"""
from __future__ import annotations

import json
import logging
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

from flows.runs import read_events
from storage.lock import workdir_lock
from storage.errors import StoreError
from storage.store import MANIFEST

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class Entry:
    kind: str          # "artifact" | "damaged" | "tmp"
    stage: str
    key: str
    path: Path
    bytes: int
    created_s: float = 0.0


@dataclass
class Plan:
    kept_runs: list[str]
    delete: list[Entry] = field(default_factory=list)
    keep: list[Entry] = field(default_factory=list)

    @property
    def delete_bytes(self) -> int:
        return sum(e.bytes for e in self.delete)

    @property
    def keep_bytes(self) -> int:
        return sum(e.bytes for e in self.keep)


def folder_bytes(path: Path) -> int:
    """[bytes] the sizes of every file under ``path`` (links not followed)."""
    total = 0
    for root, _, files in os.walk(path):
        for f in files:
            try:
                total += os.lstat(os.path.join(root, f)).st_size
            except OSError:
                pass
    return total


def run_ids(workdir: Path) -> list[str]:
    """Every run of the workdir, oldest first (by the start time in its plan; two runs started in the
    same second have ids that do not sort by time)."""
    runs = Path(workdir) / "runs"
    names = [p.name for p in runs.iterdir() if p.is_dir()] if runs.is_dir() else []
    return sorted(names, key=lambda r: (_started_s(workdir, r), r))


def referenced(workdir: Path, runs: list[str]) -> set[tuple[str, str]]:
    """(stage, key) of every artifact the journals of ``runs`` name."""
    out = set()
    for r in runs:
        for ev in read_events(Path(workdir) / "runs" / r):
            if ev.get("key") and ev.get("stage"):
                out.add((ev["stage"], ev["key"]))
    return out


def _started_s(workdir: Path, run: str) -> float:
    try:
        return float(json.loads((Path(workdir) / "runs" / run / "plan.json").read_text()).get("started_s", 0.0))
    except (OSError, ValueError):
        return 0.0


def scan(workdir: Path) -> list[Entry]:
    """Every artifact folder of the store, and the quarantined and unfinished ones."""
    arts = Path(workdir) / "artifacts"
    out: list[Entry] = []
    if not arts.is_dir():
        return out
    for sd in sorted(p for p in arts.iterdir() if p.is_dir() and not p.name.startswith(".")):
        for kd in sorted(p for p in sd.iterdir() if p.is_dir()):
            try:
                m = json.loads((kd / MANIFEST).read_text())
                stage, created = m.get("stage", sd.name), float(m.get("created_s", 0.0))
            except (OSError, ValueError):
                stage, created = sd.name, 0.0
            out.append(Entry("artifact", stage, kd.name, kd, folder_bytes(kd), created))
    for kind, sub in (("damaged", ".damaged"), ("tmp", ".tmp")):
        d = arts / sub
        if d.is_dir():
            for p in sorted(d.iterdir()):
                out.append(Entry(kind, "", p.name, p, folder_bytes(p) if p.is_dir() else p.stat().st_size))
    return out


def plan(workdir: Path, keep_runs: int = 1) -> Plan:
    """What :func:`collect` would delete, keeping the ``keep_runs`` (≥ 1) most recent runs' artifacts."""
    if keep_runs < 1:
        raise ValueError("keep_runs must be at least 1: the latest run's artifacts are never deleted")
    runs = run_ids(workdir)
    if not runs:
        raise StoreError(f"{workdir}: no run records (runs/ is empty or missing), so nothing says which artifacts "
                         "are in use; gc deletes nothing. Run the pipeline once, or delete the workdir by hand")
    kept = runs[-keep_runs:]
    latest = (Path(workdir) / "runs" / "latest")
    if latest.is_file() and latest.read_text().strip() in runs and latest.read_text().strip() not in kept:
        kept.append(latest.read_text().strip())
    refs = referenced(workdir, kept)
    since = min((_started_s(workdir, r) for r in kept), default=float("inf"))
    out = Plan(kept)
    for e in scan(workdir):
        keep = e.kind == "artifact" and ((e.stage, e.key) in refs or (since and e.created_s >= since))
        (out.keep if keep else out.delete).append(e)
    return out


def collect(workdir: Path, keep_runs: int = 1, dry_run: bool = False) -> Plan:
    """Delete what :func:`plan` lists (nothing with ``dry_run``), holding the workdir's lock: a run in
    progress makes it raise storage.lock.WorkdirLocked before anything is read or deleted."""
    with workdir_lock(Path(workdir), "reefmap gc"):
        p = plan(Path(workdir), keep_runs)
        if not dry_run:
            for e in p.delete:
                shutil.rmtree(e.path, ignore_errors=True) if e.path.is_dir() else e.path.unlink(missing_ok=True)
            logger.info("gc: deleted %d entries, %d bytes; kept the artifacts of runs %s", len(p.delete),
                        p.delete_bytes, ", ".join(p.kept_runs))
        return p


def stage_bytes(workdir: Path, status: dict) -> dict[str, int]:
    """stage -> [bytes] of the artifacts a run (its ``run_status``) used, per-item ones summed."""
    arts = Path(workdir) / "artifacts"
    out = {}
    for name, s in (status.get("stages") or {}).items():
        keys = [s["key"]] if s.get("key") else []
        keys += [r["key"] for r in s.get("per_item") or [] if r.get("key")]
        out[name] = sum(folder_bytes(arts / name / k) for k in dict.fromkeys(keys))
    return out
