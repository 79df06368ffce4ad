"""reefmap gc (flows/gc.py): deletes the artifacts no kept run references, never the latest run's,
lists them with --dry-run, refuses while a run holds the workdir; status shows bytes per stage."""
from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import ROOT


def _ingest_run(survey: Path, wd: Path, gap: float) -> tuple[str, str]:
    """One run of the ingest stage alone (no Prefect): (run id, its artifact key)."""
    from flows.config import IngestSection
    from flows.nodes.ingest import ingest
    from flows.runs import finish_run, new_run

    ctx = new_run(wd, "ingest: {}\n", ("ingest",), ["test"])
    m = ingest.run(ctx, IngestSection(max_gap_warn_s=gap), survey=survey)
    finish_run(ctx, "done", 0.1)
    time.sleep(0.01)
    return ctx.run_id, m.key


@pytest.fixture
def two_runs(tmp_path):
    from survey_factory import make_survey

    survey = make_survey(tmp_path / "survey")
    wd = tmp_path / "work"
    old = _ingest_run(survey, wd, 1.0)
    new = _ingest_run(survey, wd, 2.0)
    assert old[1] != new[1]
    return survey, wd, old, new


def test_gc_keeps_the_latest_run_s_artifacts_and_deletes_the_rest(two_runs):
    from flows import gc

    survey, wd, (old_run, old_key), (new_run, new_key) = two_runs
    arts = wd / "artifacts" / "ingest"
    (wd / "artifacts" / ".tmp" / "ingest-dead-1").mkdir(parents=True)          # a run that died mid-stage
    (wd / "artifacts" / ".tmp" / "ingest-dead-1" / "half.parquet").write_bytes(b"x" * 1000)
    dry = gc.collect(wd, keep_runs=1, dry_run=True)
    assert {(e.kind, e.key) for e in dry.delete} == {("artifact", old_key), ("tmp", "ingest-dead-1")}
    assert dry.kept_runs == [new_run] and (arts / old_key).is_dir()             # a dry run deletes nothing
    assert dry.delete_bytes == gc.folder_bytes(arts / old_key) + 1000
    assert gc.collect(wd, keep_runs=2, dry_run=True).delete == [e for e in dry.delete if e.kind == "tmp"]
    done = gc.collect(wd, keep_runs=1)
    assert done.delete_bytes == dry.delete_bytes
    assert not (arts / old_key).exists() and (arts / new_key).is_dir()
    assert not (wd / "artifacts" / ".tmp" / "ingest-dead-1").exists()
    # what the latest run uses is intact: its stage is a cache hit
    from flows.config import IngestSection
    from flows.nodes.ingest import ingest
    from flows.runs import new_run as nr

    ctx = nr(wd, "ingest: {}\n", ("ingest",), ["test"])
    assert ingest.lookup(ctx, IngestSection(max_gap_warn_s=2.0), survey=survey) is not None
    with pytest.raises(ValueError, match="at least 1"):
        gc.plan(wd, 0)


def test_gc_refuses_while_a_run_holds_the_workdir_and_without_run_records(two_runs, tmp_path):
    from flows import gc
    from storage.errors import StoreError
    from storage.lock import WorkdirLocked

    _, wd, (_, old_key), _ = two_runs
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time\nfrom pathlib import Path\n"
                               "from storage.lock import workdir_lock\n"
                               "with workdir_lock(Path(sys.argv[1]), 'reefmap run'):\n"
                               "    print('held', flush=True); time.sleep(60)", str(wd)],
                              cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(WorkdirLocked, match=f"PID {holder.pid}"):
            gc.collect(wd, keep_runs=1)
        assert (wd / "artifacts" / "ingest" / old_key).is_dir()
    finally:
        holder.kill()
        holder.wait()
    bare = tmp_path / "bare"
    (bare / "artifacts" / "ingest" / "k").mkdir(parents=True)
    with pytest.raises(StoreError, match="no run records"):
        gc.collect(bare, dry_run=True)
    assert (bare / "artifacts" / "ingest" / "k").is_dir()


def test_cli_gc_and_status_show_the_bytes(two_runs):
    _, wd, (_, old_key), _ = two_runs
    run = lambda *a: subprocess.run([sys.executable, "-m", "flows.present.cli", *a], capture_output=True, text=True,
                                    cwd=ROOT, timeout=120)
    st = json.loads(run("status", "--workdir", str(wd), "--json").stdout)
    assert st["disk"]["stage_bytes"]["ingest"] > 0 and st["disk"]["gc_frees_bytes"] > 0
    assert st["disk"]["store_bytes"] == st["disk"]["run_bytes"] + st["disk"]["gc_frees_bytes"]
    text = run("status", "--workdir", str(wd)).stdout
    assert "disk: this run's artifacts" in text and "reefmap gc would free" in text, text
    r = run("gc", "--workdir", str(wd), "--dry-run")
    assert r.returncode == 0 and f"ingest/{old_key}" in r.stdout and "would delete 1 entries" in r.stdout, r.stdout
    r = run("gc", "--workdir", str(wd))
    assert r.returncode == 0 and "deleted 1 entries" in r.stdout
    assert json.loads(run("status", "--workdir", str(wd), "--json").stdout)["disk"]["gc_frees_bytes"] == 0
