"""Prefect, offline and quiet (DESIGN.md "Prefect, as measured here").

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
    for name in ("prefect", "prefect.events", "prefect._internal", "uvicorn", "httpx", "docket"):
        logging.getLogger(name).setLevel(logging.ERROR)
    return home
