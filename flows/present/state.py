"""How a stage's state reads, one wording for the terminal (flows/present/cli.py) and the
HTML report (flows/present/report.py): both import it from here, neither from the other."""
from __future__ import annotations


def stage_state(s: dict) -> str:
    """A stage's state for the terminal: ``skipped (upstream graph failed)`` names the cause."""
    return f"skipped ({s['reason']})" if s["state"] == "skipped" and s.get("reason") else s["state"]
