"""Overnight operations (issue 16): a persistent Prefect server and a deployment of the
reconstruction that a worker serves.

Server (``reefmap server start|stop|status --dir DIR``): ``prefect server start`` in its own
session, detached from the shell, with everything under the folder the operator names::

    DIR/server.json     pid, url, host, port (written once the API answers)
    DIR/server.log      the server's output
    DIR/home/           its PREFECT_HOME; DIR/prefect.db its SQLite database

Runs use it when ``run.prefect_api`` (or ``$PREFECT_API_URL``) names its API, e.g.
``http://127.0.0.1:4200/api``; runs and their stages then show in its UI at
``http://127.0.0.1:4200``. Its PREFECT_HOME is not a workdir's ``.prefect``, so the reaper of
orphaned temporary servers (flows/_prefect.py) never stops it.

Deployment (``reefmap serve`` / ``reefmap submit``): :func:`survey_run` is a flow with the
parameters survey, workdir, config, overrides; ``serve`` registers it as the deployment
``reefmap-survey/<name>`` (optionally on a cron schedule) and executes the flow runs queued
for it; ``submit`` queues one. A failed run is retried once (``run_retries``): a resume, so
finished stages are cached and only what failed reruns. The flow lives in
flows/present/deployment.py, which this module imports (lazily), never the reverse.

The end-of-run notification hook (``run.notify``) is flows/present/notify.py.
"""
from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from storage.errors import ReefMapError

logger = logging.getLogger(__name__)

DEFAULT_HOST, DEFAULT_PORT = "127.0.0.1", 4200


class ServerError(ReefMapError):
    """The persistent Prefect server cannot be started, reached or stopped."""


@dataclass(frozen=True)
class ServerInfo:
    pid: int
    host: str
    port: int
    dir: str

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    @property
    def api_url(self) -> str:
        return f"{self.url}/api"


def _state_file(d: Path) -> Path:
    return Path(d) / "server.json"


def server_env(d: Path, host: str, port: int) -> dict[str, str]:
    """The environment of the server process: its own home and database, offline, UI on."""
    d = Path(d).resolve()
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")}
    env.update({
        "PREFECT_HOME": str(d / "home"),
        "PREFECT_SERVER_DATABASE_CONNECTION_URL": f"sqlite+aiosqlite:///{d / 'prefect.db'}",
        "PREFECT_SERVER_API_HOST": host, "PREFECT_SERVER_API_PORT": str(port),
        "PREFECT_UI_ENABLED": "true", "PREFECT_SERVER_ANALYTICS_ENABLED": "false", "DO_NOT_TRACK": "1",
        "PREFECT_LOGGING_LEVEL": "WARNING",
    })
    return env


def _healthy(url: str, timeout_s: float = 2.0) -> bool:
    import httpx

    try:
        return httpx.get(f"{url}/api/health", timeout=timeout_s).status_code == 200
    except httpx.HTTPError:
        return False


def _alive(pid: int) -> bool:
    """The pid runs and is a Prefect server (a pid reused after a reboot is not ours to stop)."""
    from storage.store import pid_alive

    if not pid_alive(pid):
        return False
    cmdline = Path(f"/proc/{pid}/cmdline")
    try:
        return b"prefect" in cmdline.read_bytes() if cmdline.parent.is_dir() else True
    except OSError:
        return False


def read_info(d: Path) -> ServerInfo | None:
    p = _state_file(d)
    if not p.is_file():
        return None
    try:
        return ServerInfo(**json.loads(p.read_text()))
    except (ValueError, TypeError) as e:
        raise ServerError(f"{p} is unreadable ({e}); delete it if no server runs from {d}") from e


def status(d: str | Path) -> dict[str, Any]:
    """{state: running | stopped | unhealthy, pid, url, api_url, dir}."""
    d = Path(d)
    info = read_info(d)
    if info is None:
        return {"state": "stopped", "dir": str(d)}
    alive = _alive(info.pid)
    state = "running" if alive and _healthy(info.url) else ("unhealthy" if alive else "stopped")
    return {"state": state, **asdict(info), "url": info.url, "api_url": info.api_url}


def start(d: str | Path, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, wait_s: float = 180.0) -> ServerInfo:
    """Start ``prefect server start`` detached (own session) and wait until its API answers."""
    d = Path(d).resolve()
    d.mkdir(parents=True, exist_ok=True)
    st = status(d)
    if st["state"] == "running":
        logger.info("Prefect server already running at %s (pid %d)", st["url"], st["pid"])
        return read_info(d)
    if st["state"] == "unhealthy":
        raise ServerError(f"a server process (pid {st['pid']}) of {d} is alive but {st['url']} does not answer; "
                          f"`reefmap server stop --dir {d}` first (log: {d / 'server.log'})")
    if _healthy(f"http://{host}:{port}", 1.0):
        raise ServerError(f"http://{host}:{port} already answers as a Prefect server that {d} did not start; "
                          "use it (run.prefect_api) or pick another --port")
    (d / "home").mkdir(exist_ok=True)
    log = open(d / "server.log", "ab")
    cmd = [sys.executable, "-m", "prefect", "server", "start", "--host", host, "--port", str(port)]
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                            env=server_env(d, host, port), cwd=str(d), start_new_session=True)
    log.close()
    info = ServerInfo(proc.pid, host, port, str(d))
    t0 = time.monotonic()
    while time.monotonic() - t0 < wait_s:
        if proc.poll() is not None:
            raise ServerError(f"prefect server exited with code {proc.returncode} while starting; "
                              f"see {d / 'server.log'}")
        if _healthy(info.url, 1.0):
            tmp = _state_file(d).with_suffix(".tmp")
            tmp.write_text(json.dumps(asdict(info)))
            os.replace(tmp, _state_file(d))
            logger.info("Prefect server at %s (pid %d, database %s) after %.1f s",
                        info.url, proc.pid, d / "prefect.db", time.monotonic() - t0)
            return info
        time.sleep(0.5)
    _stop_pid(proc.pid)
    raise ServerError(f"prefect server did not answer at {info.url}/api/health within {wait_s:.0f} s; "
                      f"see {d / 'server.log'}")


def _stop_pid(pid: int, wait_s: float = 20.0) -> None:
    """SIGTERM the server's process group (its uvicorn child too), SIGKILL after ``wait_s``."""
    try:
        os.killpg(pid, signal.SIGTERM)
    except ProcessLookupError:
        return
    t0 = time.monotonic()
    while time.monotonic() - t0 < wait_s:
        try:
            done, _ = os.waitpid(pid, os.WNOHANG)   # our child: reap it
        except ChildProcessError:
            done = 0 if _alive(pid) else pid
        if done == pid or not _alive(pid):
            return
        time.sleep(0.2)
    try:
        os.killpg(pid, signal.SIGKILL)
    except ProcessLookupError:
        pass


def stop(d: str | Path) -> bool:
    """Stop the server started from ``d``; False when none was running."""
    d = Path(d)
    info = read_info(d)
    if info is None:
        return False
    was = _alive(info.pid)
    if was:
        _stop_pid(info.pid)
    _state_file(d).unlink(missing_ok=True)
    return was


# -- runs against a server ---------------------------------------------------------------
def use_prefect_api(api_url: str | None) -> str | None:
    """run.prefect_api -> $PREFECT_API_URL (before Prefect starts a client); the URL in use."""
    if api_url:
        os.environ["PREFECT_API_URL"] = api_url
    return os.environ.get("PREFECT_API_URL")


# -- the deployment ----------------------------------------------------------------------
def survey_flow():
    """The ``reefmap-survey`` flow (flows/present/deployment.py: a module-level flow, so that the
    runner that serves it can load it by entrypoint; imported here lazily, Prefect is slow)."""
    from flows.present.deployment import survey_run

    return survey_run


def serve(name: str, cron: str | None = None, parameters: dict[str, Any] | None = None) -> None:
    """Register the deployment ``reefmap-survey/<name>`` and execute its queued runs (blocks)."""
    if not os.environ.get("PREFECT_API_URL"):
        raise ServerError("reefmap serve needs a persistent Prefect server: `reefmap server start --dir DIR`, "
                          "then export PREFECT_API_URL=http://127.0.0.1:4200/api (or pass --api)")
    survey_flow().serve(name=name, cron=cron, parameters=parameters or {}, print_starting_message=True)


def submit(deployment: str, survey: str, workdir: str, config: str | None, overrides: list[str]) -> str:
    """Queue a flow run of ``deployment`` (``reefmap-survey/<name>``); returns its id."""
    if not os.environ.get("PREFECT_API_URL"):
        raise ServerError("reefmap submit needs PREFECT_API_URL (or --api) naming the server the deployment is on")
    from flows import _prefect

    _prefect.configure()
    from prefect.deployments import run_deployment

    fr = run_deployment(deployment, parameters={"survey": str(Path(survey).resolve()),
                                                "workdir": str(Path(workdir).resolve()),
                                                "config": str(Path(config).resolve()) if config else None,
                                                "overrides": list(overrides)}, timeout=0)
    return str(fr.id)
