"""The stage graph, declared once: every stage, the stages whose artifacts it reads, its group.

Everything that needs the graph reads it from here: the reconstruct flow (which groups to start,
what each waits for: :func:`group_needs`), the ring subflow (the splat group's stages), ``run.until``
and ``--until`` (:data:`STOP_POINTS`), the run plan that orders ``reefmap status``
(:func:`planned_stages`), the report and Table III (:func:`upstream`). ``flows.stage`` checks at run
time that a declared stage reads artifacts only of the stages declared as its inputs, so this table
cannot drift from the wiring. A test walks it (every input produced upstream, every stage reachable).

A group is a run of stages mapped over frames together (or one stage); it is named by its last
stage, which is what ``run.until`` names. Groups run concurrently as soon as the groups they need
have been wired (``flows.reconstruct``); a failed stage skips only what reads it.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Optional


@dataclass(frozen=True)
class StageDecl:
    name: str
    inputs: tuple[str, ...]          # stages whose artifacts this one reads (each declared before it)
    summary: str                     # what it makes, in a line
    optional: tuple[str, ...] = ()   # inputs that may be absent (their group switched off)


# (group, its stages) in execution order. A group's stages read the groups before it, never after.
GRAPH: tuple[tuple[str, tuple[StageDecl, ...]], ...] = (
    ("ingest", (
        StageDecl("ingest", (), "the survey folder read and checked: survey.json, frames.parquet, sensors/*.parquet"),)),
    ("landmark", (
        StageDecl("develop", ("ingest",), "per frame: RAW developed to sRGB (develop.png, linear.exr)"),
        StageDecl("rectify", ("ingest", "develop"), "per frame: undistorted full frame and centre crop, intrinsics"),
        StageDecl("landmark", ("ingest", "rectify"), "per frame: the AprilTag's pose and covariance; detections.parquet"))),
    ("evaluate_landmark", (
        StageDecl("evaluate_landmark", ("ingest", "landmark", "rectify"), "tag detections against the truth tag pose"),)),
    ("evaluate_trajectory", (
        StageDecl("attitude", ("ingest",), "IMU attitude (AHRS): attitude.parquet"),
        StageDecl("ekf", ("ingest", "attitude"), "EKF dead reckoning with DVL and pressure: odometry at the frames"),
        StageDecl("graph", ("ingest", "ekf", "landmark", "attitude"),
                  "GTSAM pose graph: odometry + tag + depth + gravity factors, marginals; trajectory.parquet"),
        StageDecl("evaluate_trajectory", ("ingest", "ekf", "graph"), "ATE of EKF and graph against reference/truth"))),
    ("monodepth", (
        StageDecl("monodepth.pseudo_gt", ("ingest", "rectify"), "per-frame pseudo ground-truth depth (DVL plane, sparse)"),
        StageDecl("monodepth.train", ("rectify", "monodepth.pseudo_gt"), "the monocular depth network fine-tuned"),
        StageDecl("monodepth", ("ingest", "rectify", "monodepth.pseudo_gt", "monodepth.train"),
                  "metric depth per frame: depth/*.exr, frames.parquet"))),
    ("evaluate_depth", (
        StageDecl("evaluate_depth", ("ingest", "rectify", "monodepth.pseudo_gt", "monodepth.train", "monodepth"),
                  "AbsRel of the depth model, the pseudo-GT and the DVL plane against truth"),)),
    ("features", (
        StageDecl("features", ("rectify",), "per frame: the uncertainty MLP's input features (β on only)"),)),
    ("evaluate_render", (
        StageDecl("rings", ("ingest", "graph", "rectify", "monodepth"),
                  "frames grouped into rings by distance from the tag; held-out frames"),
        StageDecl("splat.seed", ("rings", "graph", "rectify", "monodepth", "ingest", "features"),
                  "ring 0: the map seeded from metric depth; the loop's first state", optional=("features",)),
        StageDecl("splat.ring", ("splat.seed", "rings", "rectify", "monodepth", "ingest", "ekf", "landmark", "attitude",
                                 "features"),
                  "per ring (a dynamic subflow): track, 3DGS pose priors, re-solve, grow, map", optional=("features",)),
        StageDecl("splat", ("splat.seed", "splat.ring", "rings", "rectify", "monodepth", "ingest", "ekf", "landmark",
                            "attitude", "features"),
                  "the final pass over every frame; the loop's trajectory, map.ply, ate.parquet",
                  optional=("features",)),
        StageDecl("evaluate_render", ("splat", "rings", "rectify", "monodepth", "ingest", "features"),
                  "PSNR / SSIM / LPIPS of the final map on training and held-out frames", optional=("features",)))),
    ("evaluate_products", (
        StageDecl("products", ("splat", "ingest", "rectify"),
                  "reef products of the final map: orthomosaic, DEM, slope, rugosity as GeoTIFFs (COG)"),
        StageDecl("evaluate_products", ("products", "ingest"),
                  "DEM RMSE / bias, rugosity error, orthomosaic PSNR against truth/"))),
    ("baseline.colmap", (
        StageDecl("baseline.colmap", ("ingest", "rectify"), "pycolmap SfM on the same frames (Table I / III baseline)"),)),
)

# Groups a config switch turns off (not planned, as if absent): the group -> whether cfg plans it.
GROUP_SWITCHES: dict[str, Callable[[Any], bool]] = {
    "baseline.colmap": lambda cfg: cfg.baseline.colmap,
    "features": lambda cfg: cfg.uncertainty.mode() is not None,
    "evaluate_products": lambda cfg: cfg.products.enabled,
}
RING_STAGE = "splat.ring"   # the stage the ring subflow runs once per ring

DECLS: dict[str, StageDecl] = {d.name: d for _, g in GRAPH for d in g}
GROUP_OF: dict[str, str] = {d.name: grp for grp, g in GRAPH for d in g}
STAGE_GROUPS: tuple[tuple[str, ...], ...] = tuple(tuple(d.name for d in g) for _, g in GRAPH)
STAGES: tuple[str, ...] = tuple(DECLS)
STOP_POINTS: tuple[str, ...] = tuple(grp for grp, _ in GRAPH)


def group_stages(group: str) -> tuple[str, ...]:
    return next(tuple(d.name for d in g) for grp, g in GRAPH if grp == group)


def group_needs(group: str) -> tuple[str, ...]:
    """The stages of other groups that a group's stages read, in declaration order."""
    own = set(group_stages(group))
    want = {i for s in own for i in DECLS[s].inputs} - own
    return tuple(s for s in STAGES if s in want)


def group_optional(group: str) -> tuple[str, ...]:
    """Needs of the group that may be absent (their group switched off)."""
    return tuple(s for s in group_needs(group)
                 if all(s in DECLS[m].optional for m in group_stages(group) if s in DECLS[m].inputs))


def planned_stages(until: Optional[str], cfg: Any = None) -> tuple[str, ...]:
    """The stages a run with ``run.until = until`` executes, in order; with ``cfg``, without
    the groups its switches turn off (:data:`GROUP_SWITCHES`). Reads :data:`GRAPH` when called
    (a test may extend it with stages of its own)."""
    out: list[str] = []
    for grp, g in GRAPH:
        if cfg is None or GROUP_SWITCHES.get(grp, lambda c: True)(cfg):
            out.extend(d.name for d in g)
        if grp == until:
            break
    return tuple(out)


def upstream(stage: str, with_optional: bool = False) -> tuple[str, ...]:
    """``stage`` and every stage it reads, directly or not, in declaration order (what a user who
    wants that stage's artifact runs)."""
    need, todo = {stage}, [stage]
    while todo:
        d = DECLS[todo.pop()]
        for i in d.inputs:
            if i not in need and (with_optional or i not in d.optional):
                need.add(i)
                todo.append(i)
    return tuple(s for s in STAGES if s in need)


def check_reads(stage: str, read_from: set[str]) -> Optional[str]:
    """Why a run of ``stage`` that read artifacts of the stages ``read_from`` breaks the declaration
    (None when it keeps it, or when ``stage`` is not declared here: a test's own stage)."""
    d = DECLS.get(stage)
    if d is None:
        return None
    extra = sorted(read_from - set(d.inputs) - {stage})
    if not extra:
        return None
    return (f"stage {stage} read the artifacts of {extra}, which flows/pipeline.py does not declare among its "
            f"inputs {list(d.inputs)}: add them to its StageDecl there")
