"""The reconstruction DAG (DESIGN.md "The stages and their artifacts").

Flows only wire nodes; each stage plugs in here as its issue lands. Stages not yet
built are absent, not stubbed.
"""
from __future__ import annotations

import logging
import time
import traceback
from pathlib import Path
from typing import Any

from flows import _prefect

_prefect.configure()
from prefect import flow  # noqa: E402
from prefect.task_runners import ThreadPoolTaskRunner  # noqa: E402

from flows.config import STAGES, ReefMapConfig, dump_config, planned_stages  # noqa: E402
from flows.nodes.evaluate import evaluate_landmark  # noqa: E402
from flows.nodes.imaging import imaging  # noqa: E402
from flows.nodes.ingest import ingest  # noqa: E402
from flows.nodes.monodepth import monodepth  # noqa: E402
from flows.nodes.navigation import navigation  # noqa: E402
from flows.runs import RunContext, finish_run, mark_pid, new_run  # noqa: E402
from storage.hashing import use_digest_cache  # noqa: E402
from storage.store import ArtifactStore, Manifest  # noqa: E402

logger = logging.getLogger("reefmap.flow")

# The stages this flow executes, in order (status lists them as pending until they run);
# run.until cuts the plan after a group (flows.config.STAGE_GROUPS).
PLAN = STAGES


def task_runner(cfg: ReefMapConfig):
    if cfg.run.task_runner == "dask":
        try:
            from prefect_dask import DaskTaskRunner
        except ImportError as e:
            from storage.errors import ConfigError

            raise ConfigError("run.task_runner=dask needs the dask extra: pip install 'reefmapgs[dask]'") from e
        return DaskTaskRunner(cluster_kwargs={"n_workers": cfg.run.max_workers, "processes": False})
    return ThreadPoolTaskRunner(max_workers=cfg.run.max_workers)


@flow(name="reconstruct", validate_parameters=False, log_prints=False)
def reconstruct_flow(ctx: RunContext, cfg: ReefMapConfig, survey: str) -> dict[str, Manifest]:
    arts: dict[str, Manifest] = {}
    until = cfg.run.until
    arts["ingest"] = ingest.task(ctx, cfg.ingest, survey=Path(survey))
    if until == "ingest":
        return arts
    arts.update(imaging(ctx, cfg.develop, cfg.rectify, cfg.landmark, arts["ingest"],
                        on_bad_frame=cfg.run.on_bad_frame))
    if until == "landmark":
        return arts
    arts["evaluate_landmark"] = evaluate_landmark.task(ctx, None, ingest=arts["ingest"], landmark=arts["landmark"],
                                                       rectify=arts["rectify"])
    if until == "evaluate_landmark":
        return arts
    arts.update(navigation(ctx, cfg.attitude, cfg.ekf, cfg.graph, cfg.evaluate_trajectory,
                           ingest=arts["ingest"], landmark=arts["landmark"]))
    if until == "evaluate_trajectory":
        return arts
    arts["monodepth"] = monodepth(ctx, cfg.monodepth, ingest=arts["ingest"], rectify=arts["rectify"])
    return arts


def run_reconstruction(survey: Path, workdir: Path, cfg: ReefMapConfig, command: list[str]) -> dict[str, Any]:
    """Start a run record, execute the flow, write the summary. Returns the summary."""
    workdir.mkdir(parents=True, exist_ok=True)
    _prefect.reap_orphaned_servers()
    ArtifactStore(workdir).clean_stale_tmp()
    ctx = new_run(workdir, dump_config(cfg), planned_stages(cfg.run.until), command,
                  cfg.run.verify_artifacts)
    mark_pid(ctx)
    logger.info("run %s: survey %s, workdir %s", ctx.run_id, survey, workdir)
    t0 = time.perf_counter()
    flow_fn = reconstruct_flow.with_options(task_runner=task_runner(cfg))
    digests = use_digest_cache(workdir / "cache" / "file-digests.json")
    try:
        flow_fn(ctx, cfg, str(survey))
    except BaseException as e:
        digests.save()
        summary = finish_run(ctx, "failed", time.perf_counter() - t0, error=f"{type(e).__name__}: {e}")
        if not isinstance(e, Exception):
            raise
        summary["exception"] = e
        summary["traceback"] = traceback.format_exc()
        return summary
    digests.save()
    return finish_run(ctx, "done", time.perf_counter() - t0)
