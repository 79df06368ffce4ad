"""The ReefMapGS group of the DAG: rings -> splat.seed -> the ring loop -> splat -> evaluate_render.

The ring loop is a dynamic Prefect subflow (``splat-rings``): the number of rings is known
only once the rings stage has run on the graph's poses, and ring k+1 starts from ring k's
artifact. Each ring is a cached stage run (``splat.ring[ring-00k]``) keyed on the previous
ring's artifact, so a run killed in ring k resumes there: rings < k are cache hits (the log
says ``cached``), ring k restarts from ring k-1's files.
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from flows import _prefect, pipeline

_prefect.configure()
from prefect import flow  # noqa: E402

from flows.nodes import splat as nodes  # noqa: E402
from flows.nodes import splat_io  # noqa: E402
from flows.nodes.evaluate_render import evaluate_render  # noqa: E402
from flows.runs import RunContext  # noqa: E402
from flows.stage import Failed, Opaque, UpstreamFailed, unwrapped, in_flow, outcome, resolve, skip, submit  # noqa: E402
from stages.splat import lpips as lpips_alg  # noqa: E402
from storage.errors import StageError  # noqa: E402
from storage.store import Manifest  # noqa: E402

logger = logging.getLogger("reefmap.flow")

GROUP = "evaluate_render"                  # this group of flows.pipeline.GRAPH
STAGES = pipeline.group_stages(GROUP)     # rings, splat.seed, splat.ring, splat, evaluate_render
NEEDS = pipeline.group_needs(GROUP)
OPTIONAL = pipeline.group_optional(GROUP)  # features: planned only when β is on (flows.pipeline.GROUP_SWITCHES)


RING_STEP = nodes.splat_ring   # the stage flows.pipeline.RING_STAGE names, once per ring
assert RING_STEP.name == pipeline.RING_STAGE  # noqa: S101


def _ring_inputs(cfg, a: dict[str, Manifest], threads: int, numerics: str) -> dict[str, Any]:
    return {"rectify": a["rectify"], "monodepth": a["monodepth"], "ingest": a["ingest"], "ekf": a["ekf"],
            "landmark": a["landmark"], "attitude": a["attitude"], "graph_cfg": cfg.graph, "threads": threads,
            "numerics": numerics, **_beta_inputs(cfg, a)}


def _beta_inputs(cfg, a: dict[str, Manifest]) -> dict[str, Any]:
    """β's inputs of the splat stages: the uncertainty section and the features artifact; both
    None when β is off (then no uncertainty setting keys the loop)."""
    feats = a.get("features")
    return {"ucfg": cfg.uncertainty if feats is not None else None, "features": feats}


def rings_loop_body(ctx: RunContext, cfg, a: dict[str, Manifest], rings_m: Manifest, seed_m: Manifest,
                    threads: int, numerics: str) -> list[Manifest]:
    """Rings 1 .. R-1 in order (ring 0 is the seed); each waits for the one before."""
    out: list[Manifest] = []
    if cfg.splat.schedule != "incremental":
        return out
    prev = seed_m
    n = int(rings_m.figures["rings"])
    inputs = _ring_inputs(cfg, a, threads, numerics)
    for k, item in enumerate(nodes.ring_items(n)[1:], start=1):
        prev = resolve(submit(RING_STEP, ctx, cfg.splat, item=item, prev=prev, rings=rings_m, ring=k,
                              **inputs))
        out.append(prev)
    return out


@flow(name="splat-rings", validate_parameters=False, log_prints=False)
def rings_subflow(ctx: RunContext, cfg, a: Opaque, rings_m: Manifest, seed_m: Manifest,
                  threads: int, numerics: str) -> list[Manifest]:
    """``a``, the upstream manifests, comes wrapped: Prefect stores a flow run's parameters through the API
    (at most 512 KB serialised), and the per-frame stages' manifests list one input digest per frame (1.9 MB
    on a 4,794-frame survey). Prefect records an unencodable parameter as a placeholder ("<Opaque>")."""
    return rings_loop_body(ctx, cfg, unwrapped(a), rings_m, seed_m, threads, numerics)


def splat_group(ctx: RunContext, cfg, survey: Path, needs: dict[str, Any]) -> dict[str, Any]:
    """The wiring of the group (flows.reconstruct.GROUPS; its stages and needs: flows.pipeline). A failed stage fails itself and
    skips the stages after it; the ones before keep their artifacts."""
    results: dict[str, Any] = {}
    try:
        a = {k: resolve(needs[k]) if k in needs else None for k in NEEDS}
        missing = [k for k in NEEDS if a[k] is None and k not in OPTIONAL]
        if missing:
            raise StageError(f"the splat group needs {missing}, which this run does not plan")
    except UpstreamFailed as e:
        return {s: skip(ctx, s, e.upstream) for s in STAGES}
    threads = splat_io.resolve_threads(cfg.splat)
    try:
        numerics = splat_io.resolve_numerics(cfg.splat)   # keys the training stages (float rounding)
        results["rings"] = rings_m = resolve(submit(
            nodes.rings, ctx, cfg.rings, ingest=a["ingest"], graph=a["graph"], rectify=a["rectify"],
            monodepth=a["monodepth"], poses=cfg.splat.poses, max_time_diff_s=cfg.evaluate_trajectory.max_time_diff_s))
        results["splat.seed"] = seed_m = resolve(submit(
            nodes.splat_seed, ctx, cfg.splat, rings=rings_m, graph=a["graph"], rectify=a["rectify"],
            monodepth=a["monodepth"], ingest=a["ingest"], threads=threads, numerics=numerics,
            **_beta_inputs(cfg, a)))
        loop = rings_subflow if in_flow() else rings_subflow.fn
        try:
            ring_arts = loop(ctx, cfg, Opaque(a), rings_m, seed_m, threads, numerics)
        except UpstreamFailed:
            raise
        except Exception as e:  # noqa: BLE001 - a ring failed inside the subflow: journalled by the stage
            raise UpstreamFailed(["splat.ring"]) from e
        results["splat.ring"] = ring_arts[-1] if ring_arts else seed_m
        results["splat"] = splat_m = resolve(submit(
            nodes.splat_final, ctx, cfg.splat, last=results["splat.ring"], rings=rings_m, rectify=a["rectify"],
            monodepth=a["monodepth"], ingest=a["ingest"], ekf=a["ekf"], landmark=a["landmark"],
            attitude=a["attitude"], graph_cfg=cfg.graph, ring_artifacts=ring_arts, threads=threads,
            numerics=numerics, max_time_diff_s=cfg.evaluate_trajectory.max_time_diff_s, **_beta_inputs(cfg, a),
            beta_off=None if a.get("features") is not None else cfg.uncertainty.off_reason()))
        lp_net = cfg.evaluate_render.lpips
        lp = lpips_alg.source_files(lp_net) if lp_net is not None and not lpips_alg.unavailable(lp_net) else None
        results["evaluate_render"] = submit(
            evaluate_render, ctx, cfg.evaluate_render, splat=splat_m, rings=rings_m, rectify=a["rectify"],
            monodepth=a["monodepth"], background=list(cfg.splat.background), backend=cfg.splat.backend,
            threads=threads, lpips_files=lp, ingest=a["ingest"], track=cfg.splat, **_beta_inputs(cfg, a))
    except UpstreamFailed as e:
        failed = next((s for s in STAGES if s not in results), STAGES[-1])
        results[failed] = Failed(failed, str(e.__cause__ or e))
        for s in STAGES:
            results.setdefault(s, skip(ctx, s, [failed]))
    return {s: outcome(v) if not in_flow() else v for s, v in results.items()}
