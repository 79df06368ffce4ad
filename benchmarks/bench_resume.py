"""Resume of a tektite-sized workdir (issue 13): the fully cached lookup and the restart after a kill -9.

    .venv/bin/python benchmarks/bench_resume.py [--work /tmp/bench_resume] [--frames 4800]
        [--artifact-kb 64] [--raw-kb 128] [--keep]

Builds a synthetic workdir, not a real survey: ``--frames`` small "RAW" files and three chained
per-frame stages (develop -> rectify -> landmark shaped: frame file -> one file -> one file ->
one file), published through the real store. Then prints, as JSON:

1. ``resume_lookup_s``: the fully cached resume, every frame looked up through
   ``StageSpec.lookup`` (key + manifest + verification, as ``map_cached`` does) with
   ``run.verify_artifacts`` = full (what ``true`` meant before: re-hash every file), fast
   (what ``true`` means now: size + mtime_ns) and off. The files are in the page cache (just
   written), so "full" is measured at its fastest; on a cold cache it reads every byte from disk.
2. ``first_frame_after_kill_s``: a run hashing the survey is killed with SIGKILL halfway; the
   time of the next run to its first computed frame (the survey's key needs every frame's
   digest first), with the digest table saved only at the end of a run (before) and saved
   incrementally (now).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from flows.runs import new_run  # noqa: E402
from flows.stage import stage  # noqa: E402
from storage import hashing  # noqa: E402


@stage("bench_develop")
def develop(out: Path, cfg, frame: Path) -> dict:
    data = frame.read_bytes()
    n = _KB["artifact"] * 1024
    (out / "develop.png").write_bytes((data * (1 + n // max(len(data), 1)))[:n])
    return {"ok": True}


@stage("bench_rectify")
def rectify(out: Path, cfg, developed) -> dict:
    (out / "crop.png").write_bytes(developed.path("develop.png").read_bytes()[::-1])
    return {"ok": True}


@stage("bench_landmark")
def landmark(out: Path, cfg, rectified) -> dict:
    (out / "detection.json").write_bytes(rectified.path("crop.png").read_bytes()[:512])
    return {"ok": True, "status": "not_found"}


_KB = {"artifact": 64}


@contextmanager
def _no_fsync():
    """Building the workdir is set-up, not what is measured: skip the fsyncs of publish."""
    import storage.store as store_mod

    real_fsync, real_dir, real_sha = os.fsync, store_mod.fsync_dir, store_mod._sha256
    os.fsync = lambda fd: None
    store_mod.fsync_dir = lambda p: None
    store_mod._sha256 = lambda p, fsync=False: real_sha(p, False)
    try:
        yield
    finally:
        os.fsync, store_mod.fsync_dir, store_mod._sha256 = real_fsync, real_dir, real_sha


def make_survey(root: Path, frames: int, raw_kb: int) -> list[Path]:
    root.mkdir(parents=True, exist_ok=True)
    paths = []
    for i in range(frames):
        p = root / f"{1_700_000_000_000_000_000 + i * 333_333_333}.raw"
        if not p.exists():
            p.write_bytes(i.to_bytes(4, "little") * (raw_kb * 256))
        paths.append(p)
    return paths


def build(work: Path, frames: list[Path]) -> float:
    ctx = new_run(work, "{}", ["bench_develop", "bench_rectify", "bench_landmark"], ["bench", "build"])
    t0 = time.perf_counter()
    with _no_fsync():
        for p in frames:
            d = develop.run(ctx, None, item=p.name, frame=p)
            r = rectify.run(ctx, None, item=p.name, developed=d)
            landmark.run(ctx, None, item=p.name, rectified=r)
    return time.perf_counter() - t0


def resume_lookup(work: Path, frames: list[Path], verify) -> float:
    ctx = new_run(work, "{}", ["bench_develop", "bench_rectify", "bench_landmark"], ["bench", "resume"],
                  verify_artifacts=verify)
    t0 = time.perf_counter()
    for p in frames:
        d = develop.lookup(ctx, None, item=p.name, frame=p)
        r = rectify.lookup(ctx, None, item=p.name, developed=d)
        m = landmark.lookup(ctx, None, item=p.name, rectified=r)
        assert m is not None, f"{p.name}: not cached"
    return time.perf_counter() - t0


def child_hash(table: Path, survey: Path, flush_every: int, marker: Path) -> None:
    """The run that gets killed: hashes the survey's frames and reports its progress."""
    cache = hashing.use_digest_cache(table, flush_every=flush_every, flush_every_s=10.0 if flush_every < 10**9 else 1e12)
    for i, f in enumerate(sorted(survey.iterdir())):
        hashing.digest_path(f)
        marker.write_text(str(i + 1))
    cache.save()


def first_frame_after_kill(work: Path, survey: Path, frames: list[Path], flush_every: int) -> dict:
    table = work / "cache" / "file-digests.json"
    table.unlink(missing_ok=True)
    marker = work / "hash-progress"
    marker.unlink(missing_ok=True)
    proc = subprocess.Popen([sys.executable, __file__, "--child", str(table), str(survey), str(flush_every),
                             str(marker)], env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])})
    half = len(frames) // 2
    while True:
        try:
            done = int(marker.read_text() or 0)
        except (OSError, ValueError):
            done = 0
        if done >= half:
            break
        if proc.poll() is not None:
            raise RuntimeError("the hashing run ended before it was killed")
        time.sleep(0.01)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    killed_at = int(marker.read_text())
    # the resumed run: the survey's key needs every digest, then the first frame computes
    shutil.rmtree(work / "artifacts" / "bench_develop" / develop.key(None, {"frame": frames[0]}), ignore_errors=True)
    t0 = time.perf_counter()
    cache = hashing.use_digest_cache(table, flush_every=200, flush_every_s=10.0)   # read from disk
    saved = len(cache)
    hashing.digest_path(survey)
    ctx = new_run(work, "{}", ["bench_develop"], ["bench", "after-kill"])
    develop.run(ctx, None, item=frames[0].name, frame=frames[0])
    dt = time.perf_counter() - t0
    return {"hashed_when_killed": killed_at, "digests_saved": saved, "s": round(dt, 3)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--work", default="/tmp/bench_resume")
    ap.add_argument("--frames", type=int, default=4800)
    ap.add_argument("--artifact-kb", type=int, default=64, help="size of each per-frame stage's file [KiB]")
    ap.add_argument("--raw-kb", type=int, default=128, help="size of each survey frame [KiB]")
    ap.add_argument("--keep", action="store_true", help="keep the workdir")
    ap.add_argument("--child", nargs=4, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        child_hash(Path(a.child[0]), Path(a.child[1]), int(a.child[2]), Path(a.child[3]))
        return
    _KB["artifact"] = a.artifact_kb
    work = Path(a.work)
    shutil.rmtree(work, ignore_errors=True)
    survey = work / "survey" / "images"
    frames = make_survey(survey, a.frames, a.raw_kb)
    hashing.use_digest_cache(work / "cache" / "file-digests.json")
    out: dict = {"frames": a.frames, "per_frame_stages": 3, "artifacts": 3 * a.frames,
                 "artifact_kb": a.artifact_kb, "raw_kb": a.raw_kb}
    out["build_s"] = round(build(work, frames), 1)
    hashing.use_digest_cache(work / "cache" / "file-digests.json").save()
    out["store_mb"] = round(sum(f.stat().st_size for f in (work / "artifacts").rglob("*") if f.is_file()) / 2**20, 1)
    out["resume_lookup_s"] = {mode: round(resume_lookup(work, frames, mode), 2) for mode in ("full", "fast", "off")}
    out["resume_lookup_s"]["before (true = full)"] = out["resume_lookup_s"]["full"]
    out["resume_lookup_s"]["now (true = fast)"] = round(resume_lookup(work, frames, True), 2)
    out["first_frame_after_kill_s"] = {
        "before (digests saved at the end of a run)": first_frame_after_kill(work, survey, frames, 10**12),
        "now (saved every 200 files / 10 s)": first_frame_after_kill(work, survey, frames, 200),
    }
    print(json.dumps(out, indent=1))
    if not a.keep:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
