"""Prefect, offline and quiet (docs/ARCHITECTURE.md "Prefect notes").

Must run before ``prefect`` is imported: settings are read from the environment.
PREFECT_HOME goes under the workdir (or ~/.cache/reefmap/prefect), never ~/.prefect;
telemetry is off; Prefect's own loggers only speak on warnings.
"""
from __future__ import annotations

import logging
import os
import shutil
import subprocess
import sys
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
    named = home is not None
    if home is None:
        home = os.environ.get("PREFECT_HOME") or Path.home() / ".cache" / "reefmap" / "prefect"
    home = Path(home)
    home.mkdir(parents=True, exist_ok=True)
    os.environ["PREFECT_HOME"] = str(home)
    for k, v in _QUIET.items():
        os.environ.setdefault(k, v)
    if named:  # a run's own home (reefmap commands), not the import-time call of every flows module
        seed_database(home)
    # asyncio: the temporary server's message consumers are cancelled at interpreter exit
    # and asyncio reports it as an unretrieved exception (seen intermittently here).
    for name in ("prefect", "prefect.events", "prefect._internal", "uvicorn", "httpx", "docket"):
        logging.getLogger(name).setLevel(logging.ERROR)
    for name in ("prefect.server", "asyncio"):
        logging.getLogger(name).setLevel(logging.CRITICAL)
    return home


# Builds an empty database at Prefect's migration head (run in a child process, so that this
# process never imports Prefect's server; the temporary server runs in one of its own anyway).
_MIGRATE = ("import asyncio; from prefect.server.database import provide_database_interface as db; "
            "asyncio.run(db().create_db())")


def _template_path() -> Path | None:
    """Where the migrated empty database of the installed Prefect lives, or None without Prefect."""
    from importlib import metadata

    try:
        version = metadata.version("prefect")
    except metadata.PackageNotFoundError:
        return None
    root = Path(os.environ.get("REEFMAP_PREFECT_DB_CACHE") or Path.home() / ".cache" / "reefmap" / "prefect-db")
    return root / f"prefect-{version}.db"


def seed_database(home: Path) -> bool:
    """Give a new PREFECT_HOME a copy of an empty database already at Prefect's migration head.

    The temporary server of a run in a new workdir otherwise creates its SQLite database and runs
    every Alembic migration first: 6.0 s of a 14.5 s start on this 2-core machine (measured; 8.0 s
    with the database there). The template is built once per Prefect version, by Prefect's own
    migrations, and holds nothing but their version row. Only Prefect's default database in
    ``home`` is seeded: not one of ``PREFECT_API_DATABASE_CONNECTION_URL``, not a persistent
    server's (``PREFECT_API_URL``), never an existing file. Anything that goes wrong leaves the
    server to migrate as before (``REEFMAP_PREFECT_SEED=0`` turns this off)."""
    if (os.environ.get("REEFMAP_PREFECT_SEED", "1") == "0" or os.environ.get("PREFECT_API_URL")
            or os.environ.get("PREFECT_API_DATABASE_CONNECTION_URL")
            or os.environ.get("PREFECT_SERVER_DATABASE_CONNECTION_URL")):
        return False
    target = Path(home) / "prefect.db"
    if target.exists():
        return False
    log = logging.getLogger("reefmap.flow")
    try:
        template = _template_path()
        if template is None:
            return False
        if not template.is_file():
            _build_template(template)
        tmp = target.with_name(f".prefect.db.{os.getpid()}.tmp")
        shutil.copyfile(template, tmp)
        try:
            os.link(tmp, target)  # atomic, and never over a database a server made meanwhile
        finally:
            tmp.unlink()
        return True
    except Exception as exc:  # noqa: BLE001 - an optimisation: never fail a run over it
        log.debug("prefect database not seeded (the server migrates its own): %s", exc)
        return False


def _build_template(template: Path) -> None:
    """Run Prefect's migrations into a scratch PREFECT_HOME and move the database to ``template``."""
    import tempfile

    template.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=".build-", dir=template.parent) as scratch:
        env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")}
        env.update(_QUIET, PREFECT_HOME=scratch)
        subprocess.run([sys.executable, "-c", _MIGRATE], env=env, check=True, timeout=300,
                       stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        built = Path(scratch) / "prefect.db"
        # a database still in WAL mode would need its -wal file: check it is whole on its own
        import sqlite3
        from contextlib import closing

        with closing(sqlite3.connect(built)) as con:
            (head,) = con.execute("SELECT version_num FROM alembic_version").fetchone()
            con.execute("PRAGMA wal_checkpoint(TRUNCATE)")
        if not head:
            raise OSError(f"{built}: no migration version after Prefect's migrations")
        os.replace(built, template)  # atomic; a concurrent builder's copy is the same


_early: "threading.Thread | None" = None


def start_server_early() -> bool:
    """Start the run's temporary Prefect server now, in the background, instead of when the flow
    first asks for a client; :func:`wait_for_early_server` joins it before the flow starts.

    The server is a child process that takes seconds to boot (importing Prefect's server and
    opening its database): started before the pipeline's own imports, the two overlap. It is
    Prefect's own server object (``SubprocessASGIServer``, one per process), so the flow's client
    finds it running. Nothing is started where a persistent server is named (``PREFECT_API_URL``)
    or Prefect's temporary servers are off. A failure here is left to the flow, which starts the
    server again and reports its error as before (``REEFMAP_PREFECT_EARLY=0`` turns this off)."""
    global _early
    import threading

    if _early is not None or os.environ.get("REEFMAP_PREFECT_EARLY", "1") == "0":
        return False
    from prefect.settings import PREFECT_API_URL, PREFECT_SERVER_EPHEMERAL_ENABLED

    if os.environ.get("PREFECT_API_URL") or PREFECT_API_URL.value() or not PREFECT_SERVER_EPHEMERAL_ENABLED.value():
        return False
    reap_orphaned_servers()  # before a new server of this PREFECT_HOME opens its database
    # imported here, in the caller's thread: a module imported by two threads at once can be
    # handed half-initialised to one of them
    from prefect.server.api.server import SubprocessASGIServer

    def boot() -> None:
        try:
            SubprocessASGIServer().start()
        except Exception as exc:  # noqa: BLE001 - the flow's own start reports it
            logging.getLogger("reefmap.flow").debug("early start of the Prefect server failed: %s", exc)

    _early = threading.Thread(target=boot, name="reefmap-prefect-start", daemon=True)
    _early.start()
    return True


def wait_for_early_server() -> None:
    """Block until :func:`start_server_early`'s server answers (or its start failed)."""
    if _early is not None:
        _early.join()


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
