"""Overnight operations (issue 16): the Dask task runner's config, the end-of-run hook, and
the persistent Prefect server (start / status / stop)."""
from __future__ import annotations

import http.server
import json
import socket
import threading

import pytest

from flows.config import load_config
from storage.errors import ConfigError



# -- config ---------------------------------------------------------------------------------
@pytest.mark.parametrize("address", ["tcp://10.0.0.5:8786", "tcp://scheduler.lab:8786", "tls://h:1"])
def test_dask_address_accepts_scheduler_urls(address):
    assert load_config(None, [f"run.dask_address={address}"]).run.dask_address == address


@pytest.mark.parametrize("address", ["10.0.0.5:8786", "http://h:8786", "tcp://h:8786/x", "tcp://"])
def test_dask_address_rejects_what_dask_cannot_dial(address):
    with pytest.raises(ConfigError) as e:
        load_config(None, [f"run.dask_address={address}"])
    assert "run.dask_address" in str(e.value) and address in str(e.value)


def test_prefect_api_must_be_an_api_url():
    assert load_config(None, ["run.prefect_api=http://127.0.0.1:4200/api"]).run.prefect_api.endswith("/api")
    with pytest.raises(ConfigError, match="run.prefect_api"):
        load_config(None, ["run.prefect_api=127.0.0.1:4200"])


# -- task runner ---------------------------------------------------------------------------------
def test_threads_runner_uses_max_workers():
    from prefect.task_runners import ThreadPoolTaskRunner

    from flows.reconstruct import task_runner

    r = task_runner(load_config(None, ["run.max_workers=3"]))
    assert isinstance(r, ThreadPoolTaskRunner) and r._max_workers == 3


def test_dask_runner_without_prefect_dask_names_the_fix(monkeypatch):
    import sys

    from flows.reconstruct import task_runner

    monkeypatch.setitem(sys.modules, "prefect_dask", None)     # `import prefect_dask` raises ImportError

    with pytest.raises(ConfigError, match=r"prefect-dask.*pip install -e \..*run.task_runner=threads"):
        task_runner(load_config(None, ["run.task_runner=dask"]))


def test_dask_runner_needs_a_persistent_server(monkeypatch):
    from flows.reconstruct import task_runner

    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    with pytest.raises(ConfigError, match="reefmap server start"):
        task_runner(load_config(None, ["run.task_runner=dask"]))


def test_dask_runner_address_or_local_processes():
    from prefect_dask import DaskTaskRunner

    from flows.reconstruct import task_runner

    api = "run.prefect_api=http://127.0.0.1:4200/api"
    r = task_runner(load_config(None, ["run.task_runner=dask", "run.dask_address=tcp://10.0.0.5:8786", api]))
    assert isinstance(r, DaskTaskRunner) and r.address == "tcp://10.0.0.5:8786"
    r = task_runner(load_config(None, ["run.task_runner=dask", "run.max_workers=2", api]))
    assert r.cluster_kwargs == {"n_workers": 2, "processes": True, "threads_per_worker": 1}


# -- notification hook ------------------------------------------------------------------------------
SUMMARY = {"run_id": "20260101-000000-abcdef", "state": "failed", "wall_s": 1.5, "error": "graph failed",
           "stages": {"graph": {"state": "failed"}}, "exception": RuntimeError("x"), "traceback": "tb"}


def test_notify_command_gets_the_summary_path_and_state(tmp_path):
    from flows.present.notify import notify

    out = tmp_path / "hook.txt"
    msg = notify(f'echo "$REEFMAP_STATE $REEFMAP_RUN_ID $REEFMAP_SUMMARY" > {out}', SUMMARY, tmp_path / "s.json")
    assert "exited 0" in msg
    assert out.read_text().split() == ["failed", SUMMARY["run_id"], str(tmp_path / "s.json")]
    assert notify(None, SUMMARY, None) is None


def test_notify_failing_command_is_reported_not_raised(tmp_path):
    from flows.present.notify import notify

    assert "exited 3" in notify("echo broken >&2; exit 3", SUMMARY, None)
    assert "broken" in notify("echo broken >&2; exit 3", SUMMARY, None)


def test_notify_webhook_posts_the_summary_json():
    from flows.present.notify import notify

    got = {}

    class Hook(http.server.BaseHTTPRequestHandler):
        def do_POST(self):  # noqa: N802 - http.server's name
            got["body"] = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
            self.send_response(204)
            self.end_headers()

        def log_message(self, *a):
            pass

    srv = http.server.HTTPServer(("127.0.0.1", 0), Hook)
    t = threading.Thread(target=srv.handle_request, daemon=True)
    t.start()
    try:
        msg = notify(f"http://127.0.0.1:{srv.server_address[1]}/hook", SUMMARY, None)
    finally:
        t.join(10)
        srv.server_close()
    assert "HTTP 204" in msg
    assert got["body"]["run_id"] == SUMMARY["run_id"] and got["body"]["state"] == "failed"
    assert "traceback" not in got["body"] and "exception" not in got["body"]


def test_notify_unreachable_webhook_is_reported_not_raised():
    from flows.present.notify import notify

    with socket.socket() as s:          # a loopback port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    assert "failed" in notify(f"http://127.0.0.1:{port}/", SUMMARY, None)


# -- the persistent server ---------------------------------------------------------------------------
def test_server_status_and_stop_without_a_server(tmp_path):
    from flows.present import server

    assert server.status(tmp_path)["state"] == "stopped"
    assert server.stop(tmp_path) is False


def test_server_env_keeps_its_database_and_home_under_the_folder(tmp_path):
    from flows.present.server import server_env

    env = server_env(tmp_path, "127.0.0.1", 4321)
    assert env["PREFECT_HOME"] == str(tmp_path.resolve() / "home")
    assert env["PREFECT_SERVER_DATABASE_CONNECTION_URL"].endswith(str(tmp_path.resolve() / "prefect.db"))
    assert env["PREFECT_SERVER_API_PORT"] == "4321" and "PREFECT_API_URL" not in env


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_server_start_status_stop(tmp_path):
    """A real `prefect server start` under tmp_path: answers, survives the orphan reaper of a
    workdir's temporary servers, and stops."""
    import httpx

    from flows import _prefect
    from flows.present import server

    info = server.start(tmp_path / "srv", port=_free_port())
    try:
        st = server.status(tmp_path / "srv")
        assert st["state"] == "running" and st["api_url"] == info.api_url
        assert httpx.get(f"{info.api_url}/health", timeout=5).json() is True
        assert (tmp_path / "srv" / "prefect.db").is_file()
        assert server.start(tmp_path / "srv", port=info.port).pid == info.pid      # already running
        assert _prefect.find_orphaned_servers(tmp_path / "work" / ".prefect") == []
    finally:
        assert server.stop(tmp_path / "srv") is True
    assert server.status(tmp_path / "srv")["state"] == "stopped"


@pytest.mark.slow
def test_run_against_the_persistent_server_shows_in_its_api(tmp_path):
    """`reefmap run --set run.prefect_api=URL`: the flow run and its stage task runs are
    recorded by the persistent server (what its UI shows), and the notify hook runs."""
    import os
    import subprocess
    import sys

    import httpx

    from conftest import ROOT
    from flows.present import server
    from survey_factory import make_survey

    survey = make_survey(tmp_path / "survey", frames=3)
    info = server.start(tmp_path / "srv", port=_free_port())
    hook = tmp_path / "hook.txt"
    try:
        r = subprocess.run([sys.executable, "-m", "flows.present.cli", "run", "--survey", str(survey), "--workdir",
                            str(tmp_path / "work"), "--set", "run.until=landmark", "--set", "run.progress=log",
                            "--set", f"run.prefect_api={info.api_url}",
                            "--set", f"run.notify=echo $REEFMAP_STATE > {hook}"],
                           capture_output=True, text=True, cwd=ROOT, timeout=600, env=dict(os.environ, PREFECT_HOME=""))
        assert r.returncode == 0, r.stdout + r.stderr
        flows_ = httpx.post(f"{info.api_url}/flow_runs/filter", json={}, timeout=30).json()
        assert [f["state_type"] for f in flows_] == ["COMPLETED"]
        tasks = httpx.post(f"{info.api_url}/task_runs/filter", json={}, timeout=30).json()
        names = {t["name"].split("[")[0] for t in tasks}
        assert {"ingest", "develop", "rectify", "landmark"} <= names, names
        assert hook.read_text().strip() == "done"
    finally:
        server.stop(tmp_path / "srv")


@pytest.mark.slow
def test_deployment_run_from_the_queue(tmp_path):
    """`reefmap serve` + `reefmap submit`: a queued survey run executes on the served
    deployment and completes, visible in the server's API."""
    import os
    import subprocess
    import sys
    import time

    import httpx

    from conftest import ROOT
    from flows.present import server
    from survey_factory import make_survey

    survey = make_survey(tmp_path / "survey", frames=3)
    info = server.start(tmp_path / "srv", port=_free_port())
    env = dict(os.environ, PREFECT_HOME="", PREFECT_API_URL=info.api_url)
    env.pop("REEFMAP_PREFECT_HOME", None)
    serve = subprocess.Popen([sys.executable, "-m", "flows.present.cli", "serve", "--name", "test"], cwd=ROOT, env=env,
                             stdout=open(tmp_path / "serve.log", "w"), stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 120
        while not httpx.post(f"{info.api_url}/deployments/filter", json={}, timeout=30).json():
            assert serve.poll() is None and time.monotonic() < deadline, (tmp_path / "serve.log").read_text()
            time.sleep(1)
        r = subprocess.run([sys.executable, "-m", "flows.present.cli", "submit", "--deployment", "reefmap-survey/test",
                            "--survey", str(survey), "--workdir", str(tmp_path / "work"),
                            "--set", "run.until=landmark", "--set", "run.progress=log"],
                           capture_output=True, text=True, cwd=ROOT, env=env, timeout=120)
        assert r.returncode == 0, r.stdout + r.stderr
        run_id = r.stdout.strip().splitlines()[-1]
        deadline = time.monotonic() + 400
        while True:
            fr = httpx.get(f"{info.api_url}/flow_runs/{run_id}", timeout=30).json()
            if fr["state_type"] in ("COMPLETED", "FAILED", "CRASHED") or time.monotonic() > deadline:
                break
            time.sleep(2)
        assert fr["state_type"] == "COMPLETED", (fr["state_type"], (tmp_path / "serve.log").read_text()[-3000:])
        summary = json.loads((tmp_path / "work" / "runs" / (tmp_path / "work" / "runs" / "latest").read_text()
                              / "summary.json").read_text())
        assert summary["state"] == "done"
    finally:
        serve.terminate()
        serve.wait(30)
        server.stop(tmp_path / "srv")
