"""The ``reefmap-survey`` flow that ``reefmap serve`` deploys (flows/present/server.py imports it;
it imports nothing of server.py, so the two make no cycle).

A module of its own, with the flow at module level: the runner that serves a deployment
loads the flow by its entrypoint (``flows/present/deployment.py:survey_run``) in a fresh process.
"""
from __future__ import annotations

from pathlib import Path

from flows import _prefect

_prefect.configure()
from prefect import flow  # noqa: E402

FLOW_NAME = "reefmap-survey"


@flow(name=FLOW_NAME, retries=1, retry_delay_seconds=30, validate_parameters=False)
def survey_run(survey: str, workdir: str, config: str | None = None, overrides: list[str] | None = None) -> dict:
    """One survey through the pipeline; a failed run fails the flow run (retried once: a
    resume, so only what failed reruns). Runs the run.notify hook at the end."""
    from flows.config import load_config
    from flows.reconstruct import run_reconstruction
    from flows.present.notify import notify
    from storage.errors import StageError
    from storage.survey import read_survey

    cfg = load_config(config, overrides or [])
    read_survey(survey)
    summary = run_reconstruction(Path(survey).resolve(), Path(workdir), cfg, ["deployment", survey])
    notify(cfg.run.notify, summary, Path(workdir).resolve() / "runs" / str(summary.get("run_id")) / "summary.json")
    if summary.get("state") != "done":
        raise StageError(f"run {summary.get('run_id')} {summary.get('state')}: {summary.get('error')}")
    return {"run_id": summary.get("run_id"), "state": summary.get("state"), "wall_s": summary.get("wall_s")}
