"""A full disk (storage.diskspace, storage.errors.DiskFullError): a write that finds no space, and a
stage that would not fit, stop with one error naming the path, the cause, the bytes needed and free
and the fix; nothing half-written is published, and the rerun after freeing space recomputes only
what did not finish.

The unit tests inject the failure (an ENOSPC at the store's writes, cv2.imwrite returning False);
the others run on a real small file system: a tmpfs mounted for the test (needs root, or
CAP_SYS_ADMIN; skipped with the reason otherwise), unmounted in a finally.
"""
from __future__ import annotations

import errno
import json
import os
import pickle
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from conftest import ROOT
from flows.config import IngestSection
from flows.nodes.imaging import develop_frame, frame_plan
from flows.nodes.ingest import ingest
from flows.runs import new_run, read_events
from flows.stage import stage, submit_map
from stages.develop import DevelopSection
from storage import diskspace, formats
from storage.errors import DiskFullError, StoreError
from storage.store import MANIFEST, ArtifactStore
from survey_factory import make_large_frames_survey

# "it needs 225.0 KiB (230,400 bytes), 76.0 KiB (77,824 bytes) free on the file system mounted at ..."
NEEDS_FREE = re.compile(r"it needs (?:about )?[^(,]*?\(?([\d,]+) bytes\)?, [^(,]*?\(?([\d,]+) bytes\)? free "
                        r"on the file system mounted at")


@stage("test_disk_full.blob", version="1")
def blob(out: Path, cfg, n: int) -> dict:
    """n bytes of data + a small JSON."""
    (out / "blob.bin").write_bytes(np.random.default_rng(n).integers(0, 255, n, dtype=np.uint8).tobytes())
    formats.write_json(out / "meta.json", {"n": n})
    return {"n": n}


def _events(ctx, **match):
    return [e for e in read_events(ctx.run_dir) if all(e.get(k) == v for k, v in match.items())]


def _published_verify(workdir: Path) -> int:
    """Every published manifest's files verify in full; returns how many artifacts there are."""
    st = ArtifactStore(workdir)
    n = 0
    for mf in sorted(st.root.glob(f"*/*/{MANIFEST}")):
        stage_name, key = mf.parent.parent.name, mf.parent.name
        if stage_name.startswith("."):            # .tmp/, .damaged/: not published
            continue
        assert st.lookup(stage_name, key, verify="full") is not None, f"{mf.parent} does not verify"
        n += 1
    assert not (st.root / ".damaged").exists()
    return n


def _assert_disk_full_message(msg: str, path_part: str):
    assert "no space left" in msg and path_part in msg, msg
    m = NEEDS_FREE.search(msg)
    assert m, msg
    assert "--workdir" in msg and "rerun the same command to resume" in msg, msg
    return int(m.group(1).replace(",", "")), int(m.group(2).replace(",", ""))


# -- unit: injected failures -------------------------------------------------------------------
def _enospc(path=None):
    return OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), *([str(path)] if path else []))


@pytest.mark.parametrize("where", ["manifest", "fsync", "stage"])
def test_enospc_in_the_store_raises_disk_full_and_publishes_nothing(tmp_path, monkeypatch, where):
    import storage.store as store_mod

    monkeypatch.setenv(diskspace.ENV_MIN_FREE, "1K")
    ctx = new_run(tmp_path / "work", "{}", ["test_disk_full.blob"], ["test"])
    if where == "manifest":     # the store's manifest write: half of it lands, then ENOSPC
        real_open = open

        class HalfWriter:
            def __init__(self, f):
                self.f = f

            def write(self, b):
                self.f.write(b[: len(b) // 2])
                raise _enospc()

            def __getattr__(self, name):
                return getattr(self.f, name)

            def __enter__(self):
                return self

            def __exit__(self, *exc):
                self.f.close()

        def fake_open(path, mode="r", *a, **k):
            f = real_open(path, mode, *a, **k)
            return HalfWriter(f) if Path(path).name == MANIFEST and "w" in mode else f

        monkeypatch.setattr(store_mod, "open", fake_open, raising=False)
    elif where == "fsync":      # a file's fsync in publish (delayed allocation: the space is found late)
        def fake_sha(p, fsync=False):
            raise _enospc(p)

        monkeypatch.setattr(store_mod, "_sha256", fake_sha)
    else:                       # the stage's own write into the staging folder (np.save, torch.save, ...)
        def failing(out, cfg, n):
            (out / "part.bin").write_bytes(b"x" * 100)
            raise _enospc(out / "part.bin")

        monkeypatch.setattr(blob, "fn", failing)
    with pytest.raises(DiskFullError) as ei:
        blob.run(ctx, None, n=5000)
    e = ei.value
    needed, free = _assert_disk_full_message(str(e), {"manifest": MANIFEST, "fsync": "blob.bin",
                                                      "stage": "part.bin"}[where])
    assert e.needed == needed and needed > 0 and e.free == free >= 0
    st = ArtifactStore(ctx.workdir)
    assert not (st.root / "test_disk_full.blob").exists()            # nothing published
    assert not list(st.tmp.iterdir())                                # the staging folder is gone
    failed = _events(ctx, event="failed")
    assert len(failed) == 1 and failed[0]["error"].startswith("DiskFullError: no space left")
    assert "Traceback" in failed[0]["traceback"]
    assert pickle.loads(pickle.dumps(e)).needed == e.needed          # a Dask worker sends it back whole
    monkeypatch.undo()                                               # space again: the same call publishes
    monkeypatch.setenv(diskspace.ENV_MIN_FREE, "1K")
    m = blob.run(ctx, None, n=5000)
    assert m.figures == {"n": 5000} and _published_verify(ctx.workdir) == 1


def test_imwrite_returning_false_on_a_full_file_system_is_disk_full(tmp_path, monkeypatch):
    import cv2

    monkeypatch.setattr(cv2, "imwrite", lambda *a, **k: False)
    img = np.zeros((48, 64, 3), np.uint8)
    monkeypatch.setattr(diskspace, "free_bytes", lambda p: 1000)
    with pytest.raises(DiskFullError) as ei:
        formats.write_png(tmp_path / "a.png", img)
    assert (ei.value.needed, ei.value.free) == (img.nbytes, 1000)
    assert _assert_disk_full_message(str(ei.value), "a.png") == (img.nbytes, 1000)
    monkeypatch.setattr(diskspace, "free_bytes", lambda p: 50 << 30)   # room enough: another cause
    with pytest.raises(StoreError) as ei:
        formats.write_png(tmp_path / "a.png", img)
    assert not isinstance(ei.value, DiskFullError)
    assert "cannot write PNG" in str(ei.value) and "50.0 GiB" in str(ei.value)


def test_the_floor_comes_from_the_environment(monkeypatch):
    monkeypatch.delenv(diskspace.ENV_MIN_FREE, raising=False)
    assert diskspace.min_free_bytes() == 256 << 20
    for raw, want in (("0", 0), ("4096", 4096), ("64K", 64 << 10), ("1.5G", 3 << 29), ("256MiB", 256 << 20)):
        monkeypatch.setenv(diskspace.ENV_MIN_FREE, raw)
        assert diskspace.min_free_bytes() == want, raw
    monkeypatch.setenv(diskspace.ENV_MIN_FREE, "lots")
    with pytest.raises(StoreError, match=diskspace.ENV_MIN_FREE):
        diskspace.min_free_bytes()


# -- real: a small tmpfs -----------------------------------------------------------------------
@pytest.fixture
def tmpfs(tmp_path):
    """mount(size) -> a fresh tmpfs of that size under tmp_path; all unmounted at the end."""
    mounted: list[Path] = []

    def mount(size: str) -> Path:
        d = tmp_path / f"fs{len(mounted)}"
        d.mkdir()
        try:
            r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(d)],
                               capture_output=True, text=True, timeout=30)
        except (OSError, subprocess.TimeoutExpired) as e:
            pytest.skip(f"cannot mount a tmpfs for the full-disk test ({e}); it needs root or CAP_SYS_ADMIN")
        if r.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs for the full-disk test (mount: {r.stderr.strip()}); "
                        "it needs root or CAP_SYS_ADMIN")
        mounted.append(d)
        return d

    try:
        yield mount
    finally:
        for d in reversed(mounted):
            if subprocess.run(["umount", str(d)], capture_output=True).returncode != 0:
                subprocess.run(["umount", "-l", str(d)], capture_output=True)


def _fill(fs: Path, leave: int) -> Path:
    """A ballast file that leaves ``leave`` bytes free on ``fs``."""
    ballast = fs / "ballast"
    size = diskspace.free_bytes(fs) - leave
    assert size > 0
    with open(ballast, "wb") as f:
        f.write(b"\xff" * size)
    return ballast


WRITERS = {
    "png": ("a.png", lambda p: formats.write_png(p, np.random.default_rng(0).integers(0, 255, (800, 800, 3),
                                                                                      dtype=np.uint8))),
    "exr": ("a.exr", lambda p: formats.write_exr_rgb(p, np.random.default_rng(0).random((700, 700, 3)))),
    "parquet": ("a.parquet", lambda p: formats.write_table(p, pd.DataFrame({"x": np.random.default_rng(0)
                                                                            .random(400_000)}))),
    "json": ("a.json", lambda p: formats.write_json(p, {"x": np.random.default_rng(0).random(200_000)})),
    "ply": ("a.ply", lambda p: formats.write_ply(p, {"x": np.random.default_rng(0).random(400_000)})),
}


def test_every_writer_reports_a_full_file_system(tmpfs):
    fs = tmpfs("1m")
    for kind, (name, write) in WRITERS.items():
        with pytest.raises(DiskFullError) as ei:
            write(fs / name)
        e = ei.value
        needed, free = _assert_disk_full_message(str(e), str(fs / name))
        assert needed == e.needed > 1 << 20 >= free == e.free, (kind, str(e))
        assert f"mounted at {fs}" in str(e), str(e)
        assert not (fs / name).exists(), kind          # the half-written file is gone


def test_a_stage_that_would_not_fit_stops_before_it_starts_and_resumes(tmp_path, tmpfs, monkeypatch):
    """develop, mapped over 8 frames without Prefect (flows.stage.submit_map): with the mean size of
    its 2 published frames known, 6 frames left do not fit in what is free: it stops before any
    starts; after freeing space the same call computes those 6 only."""
    monkeypatch.setenv(diskspace.ENV_MIN_FREE, "64K")
    survey = make_large_frames_survey(tmp_path / "survey", frames=8, width=320, height=240)
    work = tmpfs("8m") / "work"
    ctx = new_run(work, "{}", ["ingest", "develop"], ["test"])
    ing = ingest.run(ctx, IngestSection(), survey=survey)
    plan = frame_plan(ing)
    cfg = DevelopSection()

    def develop(ctx, n):
        return submit_map(develop_frame, ctx, cfg, plan.names[:n], {"frame": plan.paths[:n], "ext": plan.exts[:n]})

    first = develop(ctx, 2)
    mean = np.mean([sum(f.size for f in m.files) + m.path(MANIFEST).stat().st_size for m in first])
    ballast = _fill(work.parent, leave=int(64 * 1024 + 1.5 * mean))
    ctx2 = new_run(work, "{}", ["develop"], ["test"])
    with pytest.raises(DiskFullError) as ei:
        develop(ctx2, 8)
    msg = str(ei.value)
    needed, free = _assert_disk_full_message(msg, str(work))
    assert (needed, free) == (ei.value.needed, ei.value.free) and needed > free, msg
    assert "no space left for stage develop" in msg and "Nothing of develop was started" in msg, msg
    assert "6 frame(s) left" in msg and "the mean of 2 published artifact(s) of develop" in msg, msg
    assert abs(needed - (64 * 1024 + 6 * mean)) <= 1, (needed, mean)      # floor + frames left x mean
    assert not _events(ctx2, event="start")                          # nothing of it started
    assert [e["stage"] for e in _events(ctx2, event="failed")] == ["develop"]
    assert _published_verify(work) == 3                              # ingest + the 2 frames
    ballast.unlink()                                                  # space freed: the same call resumes
    ctx3 = new_run(work, "{}", ["develop"], ["test"])
    develop(ctx3, 8)
    done = {e["item"] for e in _events(ctx3, event="done")}
    cached = {e["item"] for e in _events(ctx3, event="cached")}
    assert cached == set(plan.names[:2]) and done == set(plan.names[2:])
    assert _published_verify(work) == 9


def _cli(*args, env_extra=None):
    env = dict(os.environ, PREFECT_HOME="", **(env_extra or {}))
    return subprocess.run([sys.executable, "-m", "flows.present.cli", *args], capture_output=True, text=True,
                          cwd=ROOT, env=env, timeout=400)


def test_a_run_that_fills_the_disk_fails_clearly_and_the_rerun_recomputes_only_what_did_not_finish(tmp_path, tmpfs):
    """`reefmap run --set run.until=landmark` on a survey of 6 frames of 640x480 in a workdir with
    4.3 MiB free: develop fits, rectify fills the disk. The run ends with the message (no traceback on
    the console), every published artifact verifies, and after freeing space the same command
    computes only the frames that did not finish."""
    survey = make_large_frames_survey(tmp_path / "survey", frames=6, width=640, height=480)
    fs = tmpfs("24m")
    ballast = _fill(fs, leave=4400 << 10)
    work = fs / "work"
    cmd = ("run", "--survey", str(survey), "--workdir", str(work), "--set", "run.until=landmark",
           "--set", "run.progress=log")
    env = {diskspace.ENV_MIN_FREE: "64K"}
    r = _cli(*cmd, env_extra=env)
    assert r.returncode == 1, r.stdout + r.stderr[-3000:]
    assert "Traceback" not in r.stderr, r.stderr[-5000:]
    assert "no space left" in r.stdout, r.stdout
    assert "reefmap: no space left" in r.stderr and "free on the file system" in r.stderr, r.stderr[-3000:]
    summary = json.loads((work / "runs" / (work / "runs" / "latest").read_text().strip() / "summary.json").read_text())
    assert "DiskFullError: no space left" in summary["error"], summary["error"]
    _assert_disk_full_message(summary["error"], str(fs))
    assert f"mounted at {fs}" in summary["error"]
    ev = [json.loads(line) for line in open(summary["events"])]
    full = [e for e in ev if e["event"] == "failed" and "DiskFullError" in e.get("error", "")]
    assert full and all("Traceback" in e["traceback"] for e in full)   # the traceback stays in the journal
    _published_verify(work)                                           # nothing half-written was published
    done1 = {(e["stage"], e["item"]) for e in ev if e["event"] == "done" and e.get("item") is not None}
    assert ("develop", "1000000000.png") in done1

    ballast.unlink()                                                  # free space, rerun the same command
    r2 = _cli(*cmd, env_extra=env)
    assert r2.returncode == 0, r2.stdout + r2.stderr[-3000:]
    run2 = (work / "runs" / "latest").read_text().strip()
    ev2 = [json.loads(line) for line in open(work / "runs" / run2 / "events.jsonl")]
    for name in ("develop", "rectify", "landmark"):
        items = {e["item"] for e in ev2 if e["stage"] == name and e.get("item") is not None}
        assert len(items) == 6, name
        done2 = {e["item"] for e in ev2 if e["stage"] == name and e["event"] == "done" and e.get("item")}
        cached2 = {e["item"] for e in ev2 if e["stage"] == name and e["event"] == "cached" and e.get("item")}
        finished1 = {i for s, i in done1 if s == name}
        assert cached2 == finished1 and done2 == items - finished1, (name, summary["stages"].get(name))
    assert _published_verify(work) == 1 + 3 * 7       # ingest + 6 frames and the aggregate of each imaging stage


def test_the_journal_keeps_whole_lines_on_a_full_disk(tmp_path, tmpfs):
    """A journal on a disk with no room: the run's reserve is given up so the failure event is
    journalled whole; once the reserve is spent, an event that does not fit is dropped whole
    (never a cut line that the next event glues onto); finish_run frees the reserve."""
    from flows import runs

    fs = tmpfs("4m")
    ctx = new_run(fs / "work", "{}", ["develop"], ["test"])
    reserve = ctx.run_dir / runs.JOURNAL_RESERVE
    assert reserve.stat().st_size == runs.JOURNAL_RESERVE_BYTES
    ctx.log_event(stage="develop", event="start")
    ballast = _fill(fs, leave=0)
    while True:                                   # tmpfs counts pages: take the last ones too
        try:
            with open(ballast, "ab") as f:
                f.write(b"\xff" * 512)
        except OSError:
            break
    big = "x" * 9000                               # longer than the journal's last page holds
    ctx.log_event(stage="develop", event="failed", error="DiskFullError: no space left", traceback=big)
    assert not reserve.exists()
    for i in range(40):                            # the reserve's room, then nothing
        ctx.log_event(stage="develop", event="failed", item=f"f{i}", traceback=big)
    lines = (ctx.run_dir / "events.jsonl").read_text().splitlines()
    ev = [json.loads(line) for line in lines]       # every line parses
    assert [e["event"] for e in ev[:2]] == ["start", "failed"] and ev[1]["traceback"] == big
    assert 2 < len(ev) < 42                        # some of the 40 fitted in the reserve's room, not all
    ballast.unlink()
    ctx.log_event(stage="develop", event="done")
    assert json.loads((ctx.run_dir / "events.jsonl").read_text().splitlines()[-1])["event"] == "done"


def test_a_new_run_drops_the_reserve_of_a_run_that_was_killed(tmp_path):
    from flows import runs

    dead = new_run(tmp_path / "work", "{}", ["develop"], ["test"])
    plan = json.loads((dead.run_dir / "plan.json").read_text())
    (dead.run_dir / "plan.json").write_text(json.dumps(dict(plan, pid=2 ** 22 + 12345)))   # no such process
    live = new_run(tmp_path / "work", "{}", ["develop"], ["test"])
    assert not (dead.run_dir / runs.JOURNAL_RESERVE).exists()
    assert (live.run_dir / runs.JOURNAL_RESERVE).exists()
    runs.finish_run(live, "done", 1.0)
    assert not (live.run_dir / runs.JOURNAL_RESERVE).exists()
