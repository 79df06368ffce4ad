"""The end-of-run notification hook (``run.notify``), run by ``reefmap run`` (flows/present/cli.py)
and by the deployed ``reefmap-survey`` flow (flows/present/deployment.py).

At the end of a run, an ``http(s)://`` URL gets the summary POSTed as JSON; anything else is
a shell command run with ``$REEFMAP_SUMMARY`` (the summary.json path), ``$REEFMAP_STATE`` and
``$REEFMAP_RUN_ID`` set. A failing hook is logged, never fails the run.
"""
from __future__ import annotations

import json
import logging
import os
import subprocess
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)


def notify(hook: str | None, summary: dict[str, Any], summary_path: Path | None) -> str | None:
    """Run the end-of-run hook; returns what happened (for the log), None without a hook."""
    if not hook:
        return None
    state, run_id = str(summary.get("state")), str(summary.get("run_id"))
    body = {k: v for k, v in summary.items() if k not in ("exception", "traceback")}
    try:
        if hook.startswith(("http://", "https://")):
            import httpx

            r = httpx.post(hook, json=json.loads(json.dumps(body, default=str)), timeout=30.0)
            msg = f"notify: POST {hook} -> HTTP {r.status_code}"
        else:
            env = {**os.environ, "REEFMAP_SUMMARY": str(summary_path or ""), "REEFMAP_STATE": state,
                   "REEFMAP_RUN_ID": run_id}
            r = subprocess.run(hook, shell=True, env=env, timeout=300, capture_output=True, text=True)
            msg = f"notify: `{hook}` exited {r.returncode}" + (f": {r.stderr.strip()[-300:]}" if r.returncode else "")
    except Exception as e:  # noqa: BLE001 - a hook never fails the run
        msg = f"notify: {hook} failed: {type(e).__name__}: {e}"
        logger.warning(msg)
        return msg
    logger.info(msg)
    return msg
