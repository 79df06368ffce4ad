"""Backbone requirements 1-5 and 8 on a three-stage flow plus a dynamic ring subflow."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import toyflow
from flows.runs import run_status
from toyflow import BSection, RingSection, ToyConfig, computed, run_toy

HERE = Path(__file__).parent


@pytest.fixture
def source(tmp_path):
    p = tmp_path / "source.txt"
    p.write_text("reef")
    return p


def test_second_identical_run_recomputes_nothing(tmp_path, source):
    wd = tmp_path / "work"
    ctx1, out1 = run_toy(wd, source)
    first = computed(wd)
    n = out1["rings"]
    assert first == ["a", "b", "c"] + [f"ring{r}" for r in range(n)]
    t0 = time.perf_counter()
    ctx2, out2 = run_toy(wd, source)
    assert computed(wd) == first                      # nothing recomputed
    st = run_status(wd, ctx2.run_id)
    assert {s["state"] for s in st["stages"].values()} == {"cached"}
    assert out2["last"].digest == out1["last"].digest
    assert time.perf_counter() - t0 < 30


def test_config_change_recomputes_downstream_only(tmp_path, source):
    wd = tmp_path / "work"
    run_toy(wd, source)
    before = len(computed(wd))
    _, out = run_toy(wd, source, ToyConfig(b=BSection(factor=5)))
    new = computed(wd)[before:]
    assert "a" not in new
    assert new[:2] == ["b", "c"]
    assert new[2:] == [f"ring{r}" for r in range(out["rings"])]
    # a ring-only change recomputes rings, not a/b/c
    before = len(computed(wd))
    run_toy(wd, source, ToyConfig(b=BSection(factor=5), ring=RingSection(width=2)))
    assert all(x.startswith("ring") for x in computed(wd)[before:])


def test_corrupted_or_deleted_artifact_is_recomputed(tmp_path, source):
    wd = tmp_path / "work"
    _, out = run_toy(wd, source)
    before = len(computed(wd))
    b_file = out["b"].path("b.txt")
    b_file.write_text("999999")                        # corrupt (size and content change)
    _, out2 = run_toy(wd, source)
    assert computed(wd)[before:] == ["b"]              # c's input digest is unchanged
    assert out2["b"].path("b.txt").read_text() != "999999"
    assert list((wd / "artifacts" / ".damaged").iterdir())
    before = len(computed(wd))
    out2["a"].path("a.txt").unlink()                   # delete
    run_toy(wd, source)
    assert computed(wd)[before:] == ["a"]


def test_ring_loop_resumes_at_failed_ring(tmp_path, source, monkeypatch):
    wd = tmp_path / "work"
    source.write_text("reefs")                         # 5*2*3=30 -> c=31 -> rings = 1 + 30 % 4 = 3
    monkeypatch.setenv("TOY_FAIL_RING", "1")
    with pytest.raises(Exception, match="ring 1 failed"):
        run_toy(wd, source)
    assert computed(wd) == ["a", "b", "c", "ring0", "ring1"]
    st = run_status(wd)
    assert st["state"] == "failed" and st["stages"]["ring"]["state"] == "failed"
    assert "ring 1 failed" in st["stages"]["ring"]["error"]
    monkeypatch.delenv("TOY_FAIL_RING")
    _, out = run_toy(wd, source)
    assert out["rings"] == 3
    assert computed(wd)[5:] == ["ring1", "ring2"]       # ring0 and a/b/c were cached


def test_kill_9_mid_stage_then_resume(tmp_path, source):
    wd = tmp_path / "work"
    marker = tmp_path / "hang.pid"
    env = dict(os.environ, TOY_HANG_MARKER=str(marker), PYTHONPATH=os.pathsep.join([str(HERE), str(HERE.parent)]))
    proc = subprocess.Popen([sys.executable, "-c", "import toyflow; toyflow.main()", str(wd), str(source)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    deadline = time.time() + 120
    while not marker.exists():
        assert proc.poll() is None, proc.stderr.read().decode()[-3000:]
        assert time.time() < deadline, "stage c never started"
        time.sleep(0.2)
    os.kill(proc.pid, signal.SIGKILL)                 # the run only: its temporary server is orphaned
    proc.wait()
    time.sleep(0.5)
    orphans = _orphaned_servers()
    assert orphans, "expected the killed run to leave its temporary Prefect server behind"
    assert computed(wd) == ["a", "b", "c"]
    tmp_dirs = list((wd / "artifacts" / ".tmp").iterdir())
    assert tmp_dirs and (tmp_dirs[0] / "partial.txt").exists()   # half-written, never published
    assert not (wd / "artifacts" / "c").exists()
    st = run_status(wd)
    assert st["state"] == "interrupted" and st["stages"]["c"]["state"] == "interrupted"
    assert st["stages"]["b"]["state"] == "done"

    _, out = run_toy(wd, source)                        # same command again, no hang
    time.sleep(0.5)
    assert not (orphans & _orphaned_servers())          # the orphaned server was stopped
    assert computed(wd)[:4] == ["a", "b", "c", "c"]     # only c (and the rings) recomputed
    assert computed(wd)[4:] == [f"ring{r}" for r in range(out["rings"])]
    assert not list((wd / "artifacts" / ".tmp").iterdir())  # the half-written folder was removed
    assert out["c"].path("c.txt").exists()


def _orphaned_servers() -> set[int]:
    from flows._prefect import find_orphaned_servers

    return set(find_orphaned_servers())


def test_helper_change_invalidates_stage(tmp_path):
    """A change in a helper module the stage calls (not the stage body) changes its key."""
    pkg = tmp_path / "userpkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "helpers.py").write_text("def scale(x):\n    return 2 * x\n")
    (pkg / "pipeline.py").write_text(
        "from pathlib import Path\n"
        "from flows.stage import stage\n"
        "from userpkg.helpers import scale\n\n"
        "@stage('h')\n"
        "def h(out, cfg, x):\n"
        "    (out / 'v.txt').write_text(str(scale(x)))\n"
        "    return {'v': scale(x)}\n"
    )
    script = (
        "import sys; from pathlib import Path\n"
        "from flows.runs import new_run\n"
        "from userpkg.pipeline import h\n"
        "ctx = new_run(Path(sys.argv[1]), '{}', ['h'], ['t'])\n"
        "m = h.run(ctx, None, x=21)\n"
        "print(m.key, m.figures['v'])\n"
    )
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path), str(HERE.parent)]))
    run = lambda: subprocess.run([sys.executable, "-c", script, str(tmp_path / "w")], env=env,
                                 capture_output=True, text=True, check=True).stdout.split()
    k1, v1 = run()
    k2, v2 = run()
    assert (k1, v1) == (k2, "42")
    (pkg / "helpers.py").write_text("def scale(x):\n    return 3 * x\n")
    k3, v3 = run()
    assert k3 != k1 and v3 == "63"
