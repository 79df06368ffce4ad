"""The reconstruction DAG (docs/ARCHITECTURE.md "Stage graph"), wired from its one declaration in flows/pipeline.py.

Flows only wire nodes; each stage plugs in here as its issue lands. Stages not yet
built are absent, not stubbed.
"""
from __future__ import annotations

import contextvars
import functools
import logging
import threading
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from flows import _prefect

_prefect.configure()
from prefect import flow  # noqa: E402
from prefect.task_runners import ThreadPoolTaskRunner  # noqa: E402

from flows import pipeline  # noqa: E402
from flows.config import ReefMapConfig, dump_config  # noqa: E402
from flows.nodes.baseline import baseline  # noqa: E402
from flows.nodes.evaluate import evaluate_landmark, evaluation_depth  # noqa: E402
from flows.nodes.features import features_stages  # noqa: E402
from flows.nodes.imaging import imaging  # noqa: E402
from flows.nodes.ingest import ingest  # noqa: E402
from flows.nodes.monodepth import monodepth_stages  # noqa: E402
from flows.nodes.navigation import navigation  # noqa: E402
from flows.nodes.evaluate_products import evaluate_products  # noqa: E402
from flows.nodes.products import products, resolve_backend  # noqa: E402
from flows.ring_loop import splat_group  # noqa: E402
from flows.runs import RunContext, finish_run, mark_pid, new_run, run_status  # noqa: E402
from flows.stage import (Failed, Skipped, UpstreamFailed, changed_sources, freeze_code_versions, outcome,  # noqa: E402
                         skip, submit)
from storage.errors import StageError  # noqa: E402
from storage.hashing import use_digest_cache  # noqa: E402
from storage.lock import workdir_lock  # noqa: E402
from storage.store import ArtifactStore, Manifest  # noqa: E402

logger = logging.getLogger("reefmap.flow")

Arts = dict[str, Any]   # stage name -> Manifest | Prefect future | Skipped | Failed


Wire = Callable[[RunContext, ReefMapConfig, Path, Arts], Arts]


@dataclass(frozen=True)
class Group:
    """How one group of the stage graph (flows.pipeline) is wired: ``wire(ctx, cfg, survey, arts) ->
    {stage: result}`` for each of its stages, where ``arts`` holds the results of the stages the group
    needs (``needs``, read from flows.pipeline.group_needs; futures until they finish: pass them to
    flows.stage.submit, which waits for them and skips the stage if one failed; a wiring that reads
    one in Python calls flows.stage.resolve first, before submitting anything)."""

    needs: tuple[str, ...]
    wire: Wire


def _group(name: str, wire: Wire) -> Group:
    return Group(pipeline.group_needs(name), wire)


def _products_group(ctx: RunContext, cfg: ReefMapConfig, a: Arts) -> Arts:
    """The reef products of the final map, then their evaluation against the survey's truth/."""
    p = submit(products, ctx, cfg.products, splat=a["splat"], ingest=a["ingest"], rectify=a["rectify"],
               backend=resolve_backend(cfg.products))
    return {"products": p, "evaluate_products": submit(evaluate_products, ctx, None, products=p, ingest=a["ingest"])}


# One wiring per group of flows.pipeline.GRAPH, keyed by the group's name (its last stage, run.until's
# names). What a group reads is declared there, not here; a new group is one entry there and one here.
GROUPS: dict[str, Group] = {
    "ingest": _group("ingest", lambda ctx, cfg, survey, a: {
        "ingest": submit(ingest, ctx, cfg.ingest, survey=survey)}),
    "landmark": _group("landmark", lambda ctx, cfg, survey, a: imaging(
        ctx, cfg.develop, cfg.rectify, cfg.landmark, a["ingest"], on_bad_frame=cfg.run.on_bad_frame)),
    "evaluate_landmark": _group("evaluate_landmark", lambda ctx, cfg, survey, a: {
        "evaluate_landmark": submit(evaluate_landmark, ctx, None, ingest=a["ingest"], landmark=a["landmark"],
                                    rectify=a["rectify"])}),
    "evaluate_trajectory": _group("evaluate_trajectory", lambda ctx, cfg, survey, a: navigation(
        ctx, cfg.attitude, cfg.ekf, cfg.graph, cfg.evaluate_trajectory, ingest=a["ingest"], landmark=a["landmark"])),
    "monodepth": _group("monodepth", lambda ctx, cfg, survey, a: monodepth_stages(
        ctx, cfg.monodepth, ingest=a["ingest"], rectify=a["rectify"])),
    "evaluate_depth": _group("evaluate_depth",
                             lambda ctx, cfg, survey, a: evaluation_depth(ctx, a["ingest"], a["rectify"], a)),
    "features": _group("features", lambda ctx, cfg, survey, a: features_stages(ctx, cfg.uncertainty, a["rectify"])),
    "evaluate_render": _group("evaluate_render", splat_group),
    "evaluate_products": _group("evaluate_products", lambda ctx, cfg, survey, a: _products_group(ctx, cfg, a)),
    "baseline.colmap": _group("baseline.colmap", lambda ctx, cfg, survey, a: baseline(
        ctx, cfg.baseline, cfg.evaluate_trajectory.max_time_diff_s, ingest=a["ingest"], rectify=a["rectify"])),
}
_unwired = [g for g in pipeline.STOP_POINTS if g not in GROUPS]
assert not _unwired, f"flows.pipeline groups without a wiring in flows.reconstruct.GROUPS: {_unwired}"  # noqa: S101


def task_runner(cfg: ReefMapConfig):
    """The Prefect task runner of run.task_runner.

    ``threads``: a thread pool of run.max_workers. ``dask`` (prefect-dask): the per-frame
    tasks run in Dask worker *processes*, on the scheduler at run.dask_address (workers on
    other machines) or on a LocalCluster of run.max_workers processes (one thread each).
    Worker processes report to Prefect's API, so they need a persistent server
    (``reefmap server start``; run.prefect_api or $PREFECT_API_URL): without one each
    worker starts its own temporary server and fails (docs/ARCHITECTURE.md
    "Prefect notes"). The workdir must be a path every worker sees (a shared filesystem); a worker
    that dies mid-stage leaves only its staging folder (ArtifactStore.staging: nothing is
    published before the one rename), and Dask reruns the task on another worker."""
    import os

    from storage.errors import ConfigError

    if cfg.run.task_runner != "dask":
        return ThreadPoolTaskRunner(max_workers=cfg.run.max_workers)
    try:
        from prefect_dask import DaskTaskRunner
    except ImportError as e:
        raise ConfigError(f"run.task_runner=dask needs prefect-dask, a dependency of reefmapgs that this "
                          f"environment lacks ({e}): reinstall (pip install -e .), or set "
                          "run.task_runner=threads") from e
    if not (cfg.run.prefect_api or os.environ.get("PREFECT_API_URL")):
        raise ConfigError("run.task_runner=dask runs stages in worker processes, which need a persistent "
                          "Prefect server: start one with `reefmap server start --dir DIR` and set "
                          "run.prefect_api=http://127.0.0.1:4200/api (or export PREFECT_API_URL)")
    if cfg.run.dask_address:
        return DaskTaskRunner(address=cfg.run.dask_address)
    return DaskTaskRunner(cluster_class="distributed.LocalCluster",
                          cluster_kwargs={"n_workers": cfg.run.max_workers, "processes": True,
                                          "threads_per_worker": 1})


class _Slots:
    """The results of every stage, published per group as its wiring returns; a group's
    thread waits here for the groups it needs (not for their stages to finish)."""

    def __init__(self):
        self._cv = threading.Condition()
        self.arts: Arts = {}

    def publish(self, results: Arts) -> None:
        with self._cv:
            self.arts.update(results)
            self._cv.notify_all()

    def wait(self, names: tuple[str, ...]) -> Arts:
        with self._cv:
            self._cv.wait_for(lambda: all(n in self.arts for n in names))
            return {n: self.arts[n] for n in names}


def _upstream_of(value: Any) -> list[str] | None:
    """The failed stages behind a result already known to be Failed / Skipped, else None."""
    if isinstance(value, Failed):
        return [value.stage]
    if isinstance(value, Skipped):
        return value.upstream
    return None


def _run_group(ctx: RunContext, cfg: ReefMapConfig, survey: Path, stages: tuple[str, ...], group: Group,
               slots: _Slots) -> None:
    """One group, in its own thread: wait until its needs are wired, wire it, publish.
    Always publishes every stage of the group, so that no other group waits for ever."""
    try:
        results = _wire_group(ctx, cfg, survey, stages, group, slots)
    except BaseException as e:  # noqa: BLE001 - e.g. the journal unwritable: the group is lost
        logger.exception("group %s: %s", stages[-1], e)
        results = {s: Failed(s, f"{type(e).__name__}: {e}") for s in stages}
    slots.publish(results)


def _wire_group(ctx: RunContext, cfg: ReefMapConfig, survey: Path, stages: tuple[str, ...], group: Group,
                slots: _Slots) -> Arts:
    # a need whose group is not planned (switched off, e.g. features with β off) is absent
    plan = set(pipeline.planned_stages(cfg.run.until, cfg))
    needs = slots.wait(tuple(n for n in group.needs if n in plan))
    failed = sorted({u for v in needs.values() for u in (_upstream_of(v) or [])})
    if failed:   # an input is known to be lost: none of this group can run
        return {s: skip(ctx, s, failed) for s in stages}
    try:
        results = group.wire(ctx, cfg, survey, needs)
    except UpstreamFailed as e:   # the wiring read an input that failed (before submitting)
        return {s: skip(ctx, s, e.upstream) for s in stages}
    except Exception as e:  # noqa: BLE001 - the wiring's own error: fail this group only
        return _wiring_failed(ctx, stages, e)
    missing = set(stages) - set(results)
    if missing:
        return _wiring_failed(ctx, stages, StageError(
            f"the wiring of group {stages} returned no result for {sorted(missing)} (flows/reconstruct.py GROUPS)"))
    return {s: results[s] for s in stages}


def _wiring_failed(ctx: RunContext, stages: tuple[str, ...], e: BaseException) -> Arts:
    """A wiring raised: its first stage not yet finished fails with the error (unless one
    of the group's stages failed on its own), the others are skipped."""
    st = run_status(ctx.workdir, ctx.run_id)["stages"]
    state = {s: st.get(s, {}).get("state", "pending") for s in stages}
    out: Arts = {}
    failed = [s for s in stages if state[s] == "failed"]
    for s in stages:
        if state[s] == "failed":
            out[s] = Failed(s, st[s].get("error") or "")
        elif state[s] in ("done", "cached"):   # finished, but its result did not reach the flow
            out[s] = Failed(s, "finished, but its group's wiring failed after it")
        elif not failed:
            err = f"{type(e).__name__}: {e}"
            logger.error("%s: failed: %s", s, err)
            ctx.log_event(stage=s, event="failed", wall_s=0.0, error=err,
                          traceback="".join(traceback.format_exception(e))[-4000:])
            out[s] = Failed(s, err)
            failed = [s]
        else:
            out[s] = skip(ctx, s, failed)
    return out


@flow(name="reconstruct", validate_parameters=False, log_prints=False)
def reconstruct_flow(ctx: RunContext, cfg: ReefMapConfig, survey: str) -> dict[str, Manifest]:
    """Every planned group in its own thread, each as soon as the groups it needs are wired,
    so independent branches (evaluate_landmark, navigation, monodepth) run concurrently; a
    failed stage skips only what reads it. Raises StageError naming the failed and skipped
    stages once every branch has finished."""
    plan = set(pipeline.planned_stages(cfg.run.until, cfg))
    groups = [tuple(d.name for d in g) for grp, g in pipeline.GRAPH if grp in plan]
    slots = _Slots()
    threads = []
    for stages in groups:
        # a copy of this context: the thread submits tasks to this flow run's task runner
        run = functools.partial(contextvars.copy_context().run, _run_group, ctx, cfg, Path(survey), stages,
                                GROUPS[stages[-1]], slots)
        t = threading.Thread(target=run, name=f"reefmap-{stages[-1]}", daemon=True)
        t.start()
        threads.append(t)
    for t in threads:
        t.join()
    final = {name: outcome(v) for name, v in slots.arts.items()}
    failed = {n: o for n, o in final.items() if isinstance(o, Failed)}
    skipped = {n: o for n, o in final.items() if isinstance(o, Skipped)}
    _journal_unjournalled(ctx, failed)
    if failed:
        raise StageError("; ".join(f"{n} failed: {o.error}" for n, o in failed.items())
                         + (f" (skipped: {', '.join(skipped)})" if skipped else ""))
    return final


def _journal_unjournalled(ctx: RunContext, failed: dict[str, Failed]) -> None:
    """A task that failed before its stage journalled (e.g. an input file gone while its key
    was computed) gets its failed event here, so that status shows it."""
    if not failed:
        return
    st = run_status(ctx.workdir, ctx.run_id)["stages"]
    for name, f in failed.items():
        if st.get(name, {}).get("state") != "failed":
            ctx.log_event(stage=name, event="failed", wall_s=0.0, error=f.error)


def run_reconstruction(survey: Path, workdir: Path, cfg: ReefMapConfig, command: list[str]) -> dict[str, Any]:
    """Start a run record, execute the flow, write the summary. Returns the summary. Holds the
    workdir's lock throughout (storage.lock): another run on the same workdir raises WorkdirLocked
    before anything is touched."""
    with workdir_lock(workdir, " ".join(["reefmap", *command])):
        return _run_locked(survey, workdir, cfg, command)


def _run_locked(survey: Path, workdir: Path, cfg: ReefMapConfig, command: list[str]) -> dict[str, Any]:
    _prefect.reap_orphaned_servers()
    ArtifactStore(workdir).clean_stale_tmp()
    ctx = new_run(workdir, dump_config(cfg), pipeline.planned_stages(cfg.run.until, cfg), command,
                  cfg.run.verify_artifacts)
    mark_pid(ctx)
    logger.info("run %s: survey %s, workdir %s", ctx.run_id, survey, workdir)
    t0 = time.perf_counter()
    flow_fn = reconstruct_flow.with_options(task_runner=task_runner(cfg))
    digests = use_digest_cache(workdir / "cache" / "file-digests.json")
    sources = freeze_code_versions()
    _prefect.wait_for_early_server()
    try:
        flow_fn(ctx, cfg, str(survey))
    except BaseException as e:
        _warn_changed_sources(ctx, sources)
        digests.save()
        summary = finish_run(ctx, "failed", time.perf_counter() - t0, error=f"{type(e).__name__}: {e}")
        if not isinstance(e, Exception):
            raise
        summary["exception"] = e
        summary["traceback"] = traceback.format_exc()
        return summary
    _warn_changed_sources(ctx, sources)
    digests.save()
    return finish_run(ctx, "done", time.perf_counter() - t0)


def _warn_changed_sources(ctx: RunContext, snapshot: dict[str, str]) -> None:
    """Source files edited while the run ran: its artifacts are keyed by the code it started with
    (the fingerprints were taken at its start), but a module imported lazily after the edit ran the
    new code under the old key. Logged and journalled (the report's warnings list it)."""
    changed = changed_sources(snapshot)
    if changed:
        msg = (f"{len(changed)} source file(s) changed while this run ran ({', '.join(changed[:5])}"
               f"{', ...' if len(changed) > 5 else ''}): its artifacts are keyed by the code at its start; "
               "a module first imported after the edit may have run the new code. Rerun to be sure")
        logger.warning("run %s: %s", ctx.run_id, msg)
        ctx.log_event(stage="run", event="warning", message=msg)
