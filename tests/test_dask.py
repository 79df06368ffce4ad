"""run.task_runner=dask on real Dask worker processes (issue 16): a persistent Prefect
server, a LocalCluster of 2 worker processes on loopback, the same artifacts (keys and
content digests) as the thread runner, and a worker killed mid-stage.

Both runners write to the same workdir path (the thread run's workdir is moved aside
first): the aggregate frame tables list the per-frame artifacts' absolute paths, so their
digests depend on where the workdir is, not on the runner."""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from conftest import ROOT

STAGES = ("develop", "rectify", "landmark")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Server:
    """flows.present.server.start in a thread, so that a LocalCluster starts while the server does
    (its URL is known before it answers: the workers inherit it)."""

    def __init__(self, d: Path):
        import threading

        from flows.present import server

        self.dir, self.port = d, _free_port()
        self.api_url = f"http://127.0.0.1:{self.port}/api"
        self._error: BaseException | None = None

        def start():
            try:
                server.start(d, port=self.port)
            except BaseException as e:  # noqa: BLE001 - re-raised by wait()
                self._error = e

        self._thread = threading.Thread(target=start, daemon=True)
        self._thread.start()

    def wait(self) -> str:
        self._thread.join()
        if self._error is not None:
            raise self._error
        return self.api_url


@pytest.fixture(scope="module")
def prefect_server(tmp_path_factory):
    from flows.present import server

    srv = _Server(tmp_path_factory.mktemp("prefect-server"))
    yield srv
    srv._thread.join()
    server.stop(srv.dir)


@pytest.fixture(scope="module")
def prefect_api(prefect_server):
    """A persistent Prefect server (flows.present.server) for the module: worker processes report
    their task runs to it (a temporary per-process server cannot be shared)."""
    return prefect_server.wait()


@pytest.fixture(scope="module")
def cluster(prefect_server):
    """A LocalCluster of 2 single-threaded worker processes on loopback, and a client. The
    workers import the flow's modules once here (what the first task on a worker pays),
    while the server starts."""
    import distributed

    mp = pytest.MonkeyPatch()
    mp.setenv("PREFECT_API_URL", prefect_server.api_url)       # the worker processes inherit it
    lc = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None)
    client = distributed.Client(lc)
    client.run(__import__, "flows.reconstruct")
    import flows.reconstruct  # noqa: F401 - and this process, also while the server starts

    prefect_server.wait()
    yield lc, client
    client.close()
    lc.close()
    mp.undo()


def _digests(work: Path, stages=STAGES) -> dict:
    """(stage, item, key) -> content digest of every published artifact of ``stages``."""
    out = {}
    for s in stages:
        for mf in sorted((work / "artifacts" / s).glob("*/manifest.json")):
            m = json.loads(mf.read_text())
            out[(s, m.get("item"), mf.parent.name)] = m["digest"]
    return out


def _assert_all_published_intact(work: Path) -> None:
    """Every folder under artifacts/<stage>/ is a whole artifact: its manifest is there and
    every file it lists matches its sha256 (lookup(verify=full) accepts it)."""
    from storage.store import ArtifactStore

    store = ArtifactStore(work)
    for s in STAGES:
        for d in sorted((work / "artifacts" / s).iterdir()):
            assert (d / "manifest.json").is_file(), f"{d} was published without its manifest"
            assert store.lookup(s, d.name, verify="full") is not None, f"{d} is damaged"
    assert not (work / "artifacts" / ".damaged").exists()


def _worker_pids(client) -> dict[str, int]:
    """Worker address -> its process id (asked of each worker: scheduler_info() has no pid
    in distributed 2026.11)."""
    return client.run(os.getpid)


def _events(work: Path) -> list[dict]:
    run = (work / "runs" / "latest").read_text().strip()
    return [json.loads(line) for line in (work / "runs" / run / "events.jsonl").read_text().splitlines()]


def _cli(survey: Path, work: Path, api: str, *sets: str) -> list[str]:
    cmd = [sys.executable, "-m", "flows.present.cli", "run", "--survey", str(survey), "--workdir", str(work),
           "--set", "run.until=landmark", "--set", f"run.prefect_api={api}", "--set", "run.progress=log"]
    for s in sets:
        cmd += ["--set", s]
    return cmd


def _reefmap_run(survey: Path, work: Path, api: str, *sets: str) -> subprocess.CompletedProcess:
    r = subprocess.run(_cli(survey, work, api, *sets), capture_output=True, text=True, cwd=ROOT, timeout=600,
                       env=dict(os.environ, PREFECT_HOME=""))
    assert r.returncode == 0, r.stdout + r.stderr
    return r


def _move_aside(work: Path) -> None:
    work.rename(work.with_name(work.name + ".threads"))


def test_two_worker_processes_publish_the_thread_runners_artifacts(tmp_path, cluster, prefect_api, monkeypatch):
    """Fast: 2 frames through develop / rectify / landmark, in this process, on the thread
    runner and then on the 2-process LocalCluster (run.dask_address): the same keys and
    digests, every artifact whole, and the per-frame stages ran in the workers' processes."""
    from prefect.settings import PREFECT_API_URL, temporary_settings

    from flows.config import load_config
    from flows.reconstruct import run_reconstruction
    from survey_factory import make_survey

    _, client = cluster
    survey = make_survey(tmp_path / "survey", frames=2)
    work = tmp_path / "work"
    base = ["run.until=landmark", "run.max_workers=2", f"run.prefect_api={prefect_api}"]
    monkeypatch.setenv("PREFECT_API_URL", prefect_api)
    with temporary_settings(updates={PREFECT_API_URL: prefect_api}):
        s = run_reconstruction(survey, work, load_config(None, base + ["run.task_runner=threads"]), ["test"])
        assert s["state"] == "done", s
        ref = _digests(work)
        _move_aside(work)
        # every list input quoted (flows.stage._untracked, as a survey of > 256 frames has them):
        # the workers get the lists themselves and the artifacts do not change
        monkeypatch.setattr("flows.stage.MAX_TRACKED_LIST_INPUTS", 0)
        cfg = load_config(None, base + ["run.task_runner=dask", f"run.dask_address={client.scheduler.address}"])
        s = run_reconstruction(survey, work, cfg, ["test"])
        assert s["state"] == "done", s
    assert len(ref) == 3 * 2 + 3
    assert _digests(work) == ref
    _assert_all_published_intact(work)
    workers = set(_worker_pids(client).values())
    ran = {e["pid"] for e in _events(work) if e.get("event") == "done" and e.get("item") is not None}
    assert ran and ran <= workers and os.getpid() not in ran


@pytest.mark.slow
def test_reefmap_run_on_its_own_local_cluster_matches_the_thread_runner(tmp_path, prefect_api):
    """`reefmap run --set run.task_runner=dask` (flows.reconstruct.task_runner's LocalCluster
    of run.max_workers=2 processes) through develop / rectify / landmark on 6 frames: the
    thread runner's artifacts."""
    from survey_factory import make_survey

    survey = make_survey(tmp_path / "survey", frames=6)
    work = tmp_path / "work"
    _reefmap_run(survey, work, prefect_api, "run.task_runner=threads", "run.max_workers=2")
    ref = _digests(work)
    _move_aside(work)
    _reefmap_run(survey, work, prefect_api, "run.task_runner=dask", "run.max_workers=2")
    assert _digests(work) == ref and len(ref) == 3 * 6 + 3
    _assert_all_published_intact(work)


def _big_survey(root: Path, frames: int, width: int = 1600, height: int = 1200) -> Path:
    """Larger frames, so that a frame's develop / rectify lasts long enough (~0.1 s) to be
    caught in the middle."""
    from survey_factory import make_large_frames_survey

    return make_large_frames_survey(root, frames, width, height, seed=1)


def _kill_a_worker_mid_stage(work: Path, client, proc: subprocess.Popen, timeout_s: float = 300.0) -> tuple[int, str]:
    """Wait until a worker process has a develop / rectify staging folder (it is inside the
    stage: computing or writing), SIGKILL that process; (pid, staging folder name)."""
    tmp = work / "artifacts" / ".tmp"
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert proc.poll() is None, "the run finished before a worker could be killed mid-stage"
        pids = set(_worker_pids(client).values())
        try:
            staged = [d.name for d in tmp.iterdir()]
        except FileNotFoundError:
            staged = []
        for name in staged:
            stage, _key, pid, _n = name.rsplit("-", 3)
            if stage in ("develop", "rectify") and int(pid) in pids:
                os.kill(int(pid), signal.SIGKILL)
                return int(pid), name
        time.sleep(0.002)
    raise AssertionError(f"no worker entered develop / rectify within {timeout_s} s")


@pytest.mark.slow
def test_a_worker_killed_mid_stage_changes_nothing(tmp_path, cluster, prefect_api):
    """Issue 16: a persistent server, a LocalCluster of 2 worker processes on loopback, 12
    frames through develop / rectify / landmark with `reefmap run` (run.dask_address); one
    worker is SIGKILLed inside a frame's stage. Dask reruns that frame's task on a live
    worker (the nanny restarts the dead one); the run finishes with the thread runner's
    artifacts, every published artifact is whole, and the dead worker's half-written folder
    stayed in artifacts/.tmp (never published) until the next run removed it."""
    _, client = cluster
    survey = _big_survey(tmp_path / "survey", frames=12)
    work = tmp_path / "work"
    _reefmap_run(survey, work, prefect_api, "run.task_runner=threads", "run.max_workers=2")
    ref = _digests(work)
    _move_aside(work)

    dask = ["run.task_runner=dask", f"run.dask_address={client.scheduler.address}"]
    proc = subprocess.Popen(_cli(survey, work, prefect_api, *dask), cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env=dict(os.environ, PREFECT_HOME=""))
    try:
        killed, staged = _kill_a_worker_mid_stage(work, client, proc)
        out, _ = proc.communicate(timeout=600)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, out
    assert _digests(work) == ref and len(ref) == 3 * 12 + 3
    _assert_all_published_intact(work)
    stage, key = staged.rsplit("-", 3)[:2]
    assert (work / "artifacts" / stage / key / "manifest.json").is_file()      # redone elsewhere
    ev = [e for e in _events(work) if e.get("key") == key]
    assert ev[0]["event"] == "start" and ev[0]["pid"] == killed
    redone = [e for e in ev[1:] if e["event"] in ("done", "cached")]
    assert redone and all(e["pid"] != killed for e in redone), ev   # by a live worker
    if (work / "artifacts" / ".tmp" / staged).exists():    # not cleaned yet: the next run does
        _reefmap_run(survey, work, prefect_api, *dask)
        assert not (work / "artifacts" / ".tmp" / staged).exists()
        assert _digests(work) == ref


def test_code_fingerprint_survives_a_concurrent_parse(monkeypatch):
    """A Dask worker's event loop thread parses (inspect.signature) while a task thread
    fingerprints a stage's code; CPython < 3.13 then raises a spurious SystemError from
    ast.parse (python/cpython#106905), which failed the first stage on a worker. The
    fingerprint parses again and comes out the same."""
    import ast

    from flows.nodes.ingest import ingest
    from storage import hashing

    expected = hashing.code_fingerprint(ingest.fn)
    real, calls = ast.parse, []

    def flaky(*a, **k):
        if "filename" not in k:          # not storage.hashing's (pytest's own, inspect's)
            return real(*a, **k)
        calls.append(1)
        if len(calls) % 2:               # every other parse of a project file loses the race
            raise SystemError("AST constructor recursion depth mismatch (before=75, after=64)")
        return real(*a, **k)

    monkeypatch.setattr(hashing.ast, "parse", flaky)
    monkeypatch.setattr(hashing, "_TREES", {})     # parse again, not from the trees kept by content
    assert hashing.code_fingerprint(ingest.fn) == expected and len(calls) > 2


def test_the_code_fingerprint_travels_with_the_pickled_task(monkeypatch):
    """flows.stage.submit / map_cached take spec.code_version in the flow's process; the task
    a Dask worker unpickles carries it, so the worker neither parses sources nor keys the
    artifact by a different checkout's code."""
    import cloudpickle

    from flows.nodes.imaging import develop_frame
    from storage import hashing

    version = develop_frame.code_version
    blob = cloudpickle.dumps(develop_frame.task)
    monkeypatch.setattr(hashing, "code_fingerprint", lambda *a, **k: pytest.fail("fingerprinted again"))
    task = cloudpickle.loads(blob)
    spec = next(c.cell_contents for c in task.fn.__closure__ if type(c.cell_contents).__name__ == "StageSpec")
    assert spec is not develop_frame and spec.code_version == version


def test_publish_loses_a_rename_race_to_a_second_attempt_cleanly(tmp_path, monkeypatch):
    """Two attempts of one frame's task (Dask reruns the task of a worker it declared dead,
    which may still be running) publish the same key: the one whose rename comes second
    finds the folder taken and returns the winner's artifact instead of failing the stage."""
    from storage import store as store_mod
    from storage.store import ArtifactStore

    store = ArtifactStore(tmp_path)
    kw = dict(stage="develop", key="k1", inputs={}, config={}, code_version="1", figures={"ok": True}, wall_s=0.0)
    with store.staging("develop", "k1") as tmp:
        (tmp / "develop.png").write_bytes(b"frame")
        first = store.publish(tmp, **kw)
    other = tmp_path / "other-attempt"
    os.rename(first.path(), other)                 # the winner, just before its rename
    real = os.replace

    def racing(src, dst):
        if Path(dst) == first.path() and other.exists():
            real(other, dst)                       # the other attempt renames first
        return real(src, dst)

    monkeypatch.setattr(store_mod.os, "replace", racing)
    with store.staging("develop", "k1") as tmp:
        (tmp / "develop.png").write_bytes(b"frame")
        second = store.publish(tmp, **kw)
    assert second.digest == first.digest and second.path() == first.path()
    assert list(store.tmp.iterdir()) == []
    assert store.lookup("develop", "k1", verify="full") is not None


def test_long_list_inputs_carry_no_prefect_edge_per_element():
    """flows.stage._untracked: inside a flow, a list of 300 task results would be 300 upstream
    edges of the next task run (its state events carry them all: 7,365 frames made a 1.55 MB
    event, over Prefect's limit); wrapped, it is none, and it pickles back to the list."""
    import cloudpickle

    from flows import _prefect

    _prefect.configure()
    from prefect import flow, task
    from prefect.utilities.engine import collect_task_run_inputs_sync

    from flows.stage import MAX_TRACKED_LIST_INPUTS, Opaque, _untracked, unwrapped

    @task
    def one(i):
        return {"i": i, "name": f"frame-{i}"}

    @flow
    def edges():
        xs = [one.submit(i).result() for i in range(MAX_TRACKED_LIST_INPUTS + 44)]
        w = _untracked(xs)
        return len(collect_task_run_inputs_sync(xs)), len(collect_task_run_inputs_sync(w)), w, xs

    plain, wrapped, w, xs = edges()
    assert plain == MAX_TRACKED_LIST_INPUTS + 44 and wrapped == 0
    assert isinstance(w, Opaque) and unwrapped(cloudpickle.loads(cloudpickle.dumps(w))) == xs
    assert _untracked(xs[:3]) == xs[:3]   # short lists keep their edges
