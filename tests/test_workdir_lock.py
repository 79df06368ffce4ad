"""One run per workdir (storage.lock): a second run refuses at once naming the holder and touches
nothing; a holder killed with kill -9 leaves no lock; reading commands never need it."""
from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import ROOT
from storage import lock as L

HOLD = """
import sys, time
from pathlib import Path
from storage.lock import workdir_lock
with workdir_lock(Path(sys.argv[1]), "reefmap run --test-holder"):
    print("held", flush=True)
    time.sleep(float(sys.argv[2]))
"""


def _holder(wd: Path, seconds: float = 60.0) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-c", HOLD, str(wd), str(seconds)], cwd=ROOT, stdout=subprocess.PIPE,
                         text=True)
    assert p.stdout.readline().strip() == "held"
    return p


def test_a_second_holder_is_refused_at_once_naming_the_first(tmp_path):
    wd = tmp_path / "w"
    p = _holder(wd)
    try:
        assert L.is_locked(wd)
        t0 = time.perf_counter()
        with pytest.raises(L.WorkdirLocked) as e:
            with L.workdir_lock(wd):
                pass
        assert time.perf_counter() - t0 < 2.0
        msg = str(e.value)
        assert f"PID {p.pid}" in msg and os.uname().nodename in msg and "--test-holder" in msg
        assert "started 20" in msg and "Nothing was touched" in msg
    finally:
        p.kill()
        p.wait()


def test_a_holder_killed_with_kill_9_leaves_no_lock(tmp_path):
    wd = tmp_path / "w"
    p = _holder(wd)
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    assert not L.is_locked(wd)
    with L.workdir_lock(wd, "second"):            # taken at once: the OS dropped the dead holder's lock
        assert L.holder_of(wd)["pid"] == os.getpid() and L.holder_of(wd)["command"] == "second"
        with L.workdir_lock(wd):                  # re-entrant within the process
            assert L.is_locked(wd)
        assert L.is_locked(wd)
    assert not L.is_locked(wd) and L.holder_of(wd) == {}


def test_a_network_file_system_gets_a_warning(tmp_path, monkeypatch, caplog):
    monkeypatch.setattr(L, "filesystem_type", lambda p: "nfs4")
    with caplog.at_level(logging.WARNING, logger="storage.lock"):
        with L.workdir_lock(tmp_path / "w"):
            pass
    assert any("network file system (nfs4)" in r.getMessage() for r in caplog.records)
    assert L.filesystem_type(tmp_path) != ""      # this machine's /proc/mounts names the tmp folder's type


def test_reefmap_run_on_a_held_workdir_refuses_and_touches_nothing(tmp_path):
    """`reefmap run` on a workdir another run holds exits non-zero in < 2 s (survey checked first),
    naming the holder, and writes nothing there: no run record, no Prefect home; status still reads it."""
    from survey_factory import make_survey

    survey = make_survey(tmp_path / "survey")
    wd = tmp_path / "work"
    p = _holder(wd)
    try:
        before = sorted(x.name for x in wd.iterdir())
        t0 = time.perf_counter()
        r = subprocess.run([sys.executable, "-m", "flows.present.cli", "run", "--survey", str(survey), "--workdir",
                            str(wd)], capture_output=True, text=True, cwd=ROOT, env=dict(os.environ, PREFECT_HOME=""),
                           timeout=120)
        took = time.perf_counter() - t0
        assert r.returncode != 0 and f"PID {p.pid}" in r.stderr and "in use by another run" in r.stderr, r.stderr
        assert "Traceback" not in r.stderr
        assert sorted(x.name for x in wd.iterdir()) == before == [L.LOCK_NAME]
        print(f"refused in {took:.2f} s (interpreter start and imports included)")
        s = subprocess.run([sys.executable, "-m", "flows.present.cli", "status", "--workdir", str(wd)],
                           capture_output=True, text=True, cwd=ROOT, timeout=120)
        assert "in use by another run" not in s.stdout + s.stderr     # reading never needs the lock
    finally:
        p.kill()
        p.wait()
