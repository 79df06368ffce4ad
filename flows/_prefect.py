"""Prefect, offline and quiet (docs/ARCHITECTURE.md "Prefect notes").

Must run before ``prefect`` is imported: settings are read from the environment.
PREFECT_HOME goes under the workdir (or ~/.cache/reefmap/prefect), never ~/.prefect;
telemetry is off; Prefect's own loggers only speak on warnings.
"""
from __future__ import annotations

import logging
import os
from pathlib import Path

_QUIET = {
    "DO_NOT_TRACK": "1",
    "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
    "PREFECT_LOGGING_LEVEL": "WARNING",
    "PREFECT_LOGGING_INTERNAL_LEVEL": "ERROR",
    # The temporary server cancels its event services at exit and logs the cancellation
    # as tracebacks; our journal, not Prefect's event log, is the record of a run.
    "PREFECT_SERVER_LOGGING_LEVEL": "CRITICAL",
    "PREFECT_LOGGING_LOG_PRINTS": "false",
    "PREFECT_UI_ENABLED": "false",
    "PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS": "90",
    "PREFECT_RESULTS_PERSIST_BY_DEFAULT": "false",
    # The temporary server's background writers (task-run recorder, event persister)
    # store every task state event in its SQLite file. Their write transactions collide
    # with the next flow run's creation, which gets SQLITE_BUSY_SNAPSHOT -> HTTP 503 and
    # retries after 2, 4, 8 s: measured 14.6 s lost before a flow run that followed 200
    # mapped tasks (39.9 -> 8.5 ms per cached mapped task with these off). Nothing here
    # reads Prefect's task-run records: the run journal is the record (flows/runs.py).
    # A user's persistent server (PREFECT_API_URL) keeps its own settings.
    "PREFECT_SERVER_SERVICES_TASK_RUN_RECORDER_ENABLED": "false",
    "PREFECT_SERVER_SERVICES_EVENT_PERSISTER_ENABLED": "false",
}


def configure(home: str | os.PathLike | None = None) -> Path:
    """Set Prefect's environment; returns the PREFECT_HOME in use."""
    if "prefect" in __import__("sys").modules and home is not None:
        current = os.environ.get("PREFECT_HOME")
        if current and Path(current) != Path(home):
            logging.getLogger(__name__).debug("prefect already imported with PREFECT_HOME=%s", current)
    if home is None:
        home = os.environ.get("PREFECT_HOME") or Path.home() / ".cache" / "reefmap" / "prefect"
    home = Path(home)
    home.mkdir(parents=True, exist_ok=True)
    os.environ["PREFECT_HOME"] = str(home)
    for k, v in _QUIET.items():
        os.environ.setdefault(k, v)
    # asyncio: the temporary server's message consumers are cancelled at interpreter exit
    # and asyncio reports it as an unretrieved exception (seen intermittently here).
    for name in ("prefect", "prefect.events", "prefect._internal", "uvicorn", "httpx", "docket"):
        logging.getLogger(name).setLevel(logging.ERROR)
    for name in ("prefect.server", "asyncio"):
        logging.getLogger(name).setLevel(logging.CRITICAL)
    return home


def find_orphaned_servers(home: str | os.PathLike | None = None) -> list[int]:
    """Pids of temporary Prefect servers of this PREFECT_HOME whose run is gone.

    A run killed with ``kill -9`` cannot stop the temporary server it started: the
    server is re-parented (to init, or to a sub-reaper that is not Python) and keeps a
    core busy (docs/ARCHITECTURE.md "Prefect notes"). Linux /proc only; elsewhere [].
    """
    home = str(Path(home or os.environ.get("PREFECT_HOME", "")).resolve())
    proc = Path("/proc")
    found: list[int] = []
    if not proc.is_dir():
        return found
    for d in proc.iterdir():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            cmd = (d / "cmdline").read_bytes()
            if b"prefect.server" not in cmd or b"uvicorn" not in cmd:
                continue
            ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            env = dict(kv.split(b"=", 1) for kv in (d / "environ").read_bytes().split(b"\0") if b"=" in kv)
            parent_cmd = b"" if ppid <= 1 else (proc / str(ppid) / "cmdline").read_bytes()
        except (OSError, ValueError, IndexError):
            continue
        if b"python" in parent_cmd:
            continue  # a live run owns it
        if str(Path(env.get(b"PREFECT_HOME", b"").decode()).resolve()) == home:
            found.append(int(d.name))
    return found


def reap_orphaned_servers(home: str | os.PathLike | None = None) -> list[int]:
    """Stop the servers :func:`find_orphaned_servers` finds, before a new run starts its own."""
    import signal

    stopped = []
    for pid in find_orphaned_servers(home):
        try:
            os.kill(pid, signal.SIGTERM)
            stopped.append(pid)
        except OSError:
            continue
    if stopped:
        logging.getLogger("reefmap.flow").warning(
            "stopped %d temporary Prefect server(s) left running by a killed run (pid %s)",
            len(stopped), ", ".join(map(str, stopped)))
    return stopped
