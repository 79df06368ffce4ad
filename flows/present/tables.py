"""``reefmap tables``: the paper's Tables I-III from one command (issue 14).

1. :func:`plan_runs` turns a config (``configs/paper-tables.yaml``) and its ``tables`` section
   (:class:`TablesSpec`: Table I's graph variants, Table II's matrix of splat switches) into
   runs, each a full config; every config problem is reported before anything runs.
2. :func:`execute` runs them with flows.reconstruct.run_reconstruction in one workdir, so
   they share every cached upstream stage (a second ``reefmap tables`` recomputes nothing).
3. :func:`collect` reads what the runs' summaries and the artifacts' manifests recorded:
   figures (the stages' deterministic results) and the wall times measured when each
   artifact was computed (``Manifest.wall_s`` / ``timings``, never a cached run's 0 s), so
   the tables of a fully cached rerun are byte-identical.
4. :func:`write_tables` writes ``W/tables/table{1,2,3,4}.{md,tex,csv}`` (IV: the reef products): Markdown, LaTeX
   (booktabs; best / second / third marked bold / underlined / italic) and CSV, each row with
   the id of the run that computed its numbers and the digest of the config it ran with; an
   unavailable number is "n/a" with its reason in the notes.
"""
from __future__ import annotations

import csv
import io
import json
import logging
import os
import platform
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

from pydantic import ValidationError

from flows import pipeline
from storage.config_base import Section, format_validation_error
from storage.errors import ConfigError

logger = logging.getLogger("reefmap.tables")


# -- the matrix ------------------------------------------------------------------------------
class TableRun(Section):
    """One configuration of Table II: its label and the overrides (section.key=value)."""

    name: str
    set: tuple[str, ...] = ()


class TablesSpec(Section):
    """The ``tables`` section of a tables config (read by ``reefmap tables`` only)."""

    # Table I, "GTSAM with the paper's factors only": odometry + tag factors, nothing of ours
    paper_factors: tuple[str, ...] = ("graph.yaw_drift_correction=false", "graph.depth_factors=false",
                                      "graph.gravity_factors=false")
    # Table I, "GTSAM with our additions": the yaw-drift fit, gravity and depth factors
    our_factors: tuple[str, ...] = ("graph.yaw_drift_correction=true", "graph.depth_factors=true",
                                    "graph.gravity_factors=true")
    # Table II: {graph | reference poses} x {monodepth | sfm init} x {batch | incremental} x {reopt}
    table2: tuple[TableRun, ...] = (
        TableRun(name="3DGS, reference poses, SfM init", set=(
            "splat.poses=reference", "splat.init=sfm", "splat.schedule=batch", "splat.reopt=false")),
        TableRun(name="3DGS, graph poses, SfM init", set=(
            "splat.poses=graph", "splat.init=sfm", "splat.schedule=batch", "splat.reopt=false")),
        TableRun(name="3DGS, graph poses, metric-depth init", set=(
            "splat.poses=graph", "splat.init=monodepth", "splat.schedule=batch", "splat.reopt=false")),
        TableRun(name="ReefMapGS, reference poses", set=(
            "splat.poses=reference", "splat.init=monodepth", "splat.schedule=incremental", "splat.reopt=false")),
        TableRun(name="ReefMapGS without re-optimisation", set=(
            "splat.poses=graph", "splat.init=monodepth", "splat.schedule=incremental", "splat.reopt=false")),
        TableRun(name="ReefMapGS", set=(
            "splat.poses=graph", "splat.init=monodepth", "splat.schedule=incremental", "splat.reopt=true")),
    )
    reefmapgs: str = "ReefMapGS"   # the Table II row that is Table I's and Table III's ReefMapGS


@dataclass(frozen=True)
class PlannedRun:
    label: str               # "gtsam-paper", "gtsam-ours", "table2:<name>"
    overrides: tuple[str, ...]
    cfg: Any                 # flows.config.ReefMapConfig


def read_tables_config(path: str | Path | None) -> tuple[dict, TablesSpec]:
    """(the run config's sections, the tables spec) of a tables config file."""
    from storage.config_base import read_yaml_mapping

    if path is None:
        return {}, TablesSpec()
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {path} not found (configs/paper-tables.yaml is the paper's)")
    data = read_yaml_mapping(path, ConfigError, "config file", "a mapping of sections")
    raw = data.pop("tables", None) or {}
    try:
        return data, TablesSpec.model_validate(raw)
    except ValidationError as e:
        raise ConfigError(format_validation_error(e, prefix="tables", source=str(path))) from None


def plan_runs(path: str | Path | None, overrides: Iterable[str] = ()) -> tuple[list[PlannedRun], TablesSpec]:
    """Every run the tables need, validated. ``overrides`` (--set) apply to all of them."""
    from flows.config import ReefMapConfig, apply_overrides

    base, spec = read_tables_config(path)
    overrides = tuple(overrides)
    if spec.reefmapgs not in [r.name for r in spec.table2]:
        raise ConfigError(f"tables.reefmapgs = {spec.reefmapgs!r} names no row of tables.table2 "
                          f"({[r.name for r in spec.table2]}) in {path}")
    nav = ("run.until=evaluate_trajectory",)
    wanted = [("gtsam-paper", (*spec.paper_factors, *overrides, *nav)),
              ("gtsam-ours", (*spec.our_factors, *overrides, *nav))]
    wanted += [(f"table2:{r.name}", (*r.set, *overrides)) for r in spec.table2]
    runs, problems = [], []
    for label, ov in wanted:
        try:
            cfg = ReefMapConfig.model_validate(apply_overrides(base, ov))
        except ValidationError as e:
            problems.append(format_validation_error(e, source=f"{path or 'defaults'} + {label}: {' '.join(ov)}"))
            continue
        runs.append(PlannedRun(label, ov, cfg))
    if problems:
        raise ConfigError("\n".join(problems))
    return runs, spec


def execute(survey: Path, workdir: Path, runs: list[PlannedRun], command: list[str],
            run_fn: Callable[..., dict] | None = None) -> dict[str, dict]:
    """Run each planned run (sharing the workdir's cache); label -> its summary. A failed run
    does not stop the others: its numbers are n/a with the reason."""
    if run_fn is None:
        from flows.reconstruct import run_reconstruction as run_fn
    out = {}
    for r in runs:
        logger.info("tables: run %s (%s)", r.label, " ".join(r.overrides) or "the config as is")
        s = run_fn(survey, workdir, r.cfg, [*command, f"[tables {r.label}]"])
        s.pop("exception", None)
        out[r.label] = s
        logger.info("tables: run %s: %s (%s)", r.label, s.get("state"), s.get("run_id"))
    return out


# -- collecting ------------------------------------------------------------------------------
@dataclass
class Cell:
    value: float | None             # None: n/a
    why: str = ""                   # the reason when n/a
    better: str = ""                # "low" | "high" | "" (not ranked)
    digits: int = 3


@dataclass
class Row:
    cells: dict[str, Cell | str]    # column -> a number or a text cell
    run_id: str = "n/a"             # the run that computed the row's artifacts
    config_digest: str = "n/a"      # sha256 (12 hex) of that row's resolved config, run section left out
    artifacts: list[str] = field(default_factory=list)   # "stage@key" the numbers were read from


@dataclass
class Table:
    name: str                       # "table1"
    title: str
    columns: list[str]
    rows: list[Row]
    notes: list[str] = field(default_factory=list)   # a paragraph under the table (machine, legend)


def config_digest(config: dict | None) -> str:
    from storage.hashing import canonical_json, sha256_bytes

    if not config:
        return "n/a"
    return sha256_bytes(canonical_json({k: v for k, v in config.items() if k != "run"}).encode())[:12]


def computing_runs(workdir: Path) -> dict[tuple[str, str], str]:
    """(stage, artifact key) -> the id of the (first) run that computed it, from every run's journal."""
    from flows.runs import read_events

    out: dict[tuple[str, str], str] = {}
    runs = Path(workdir) / "runs"
    for d in sorted(p for p in runs.iterdir() if p.is_dir()) if runs.is_dir() else []:
        for ev in read_events(d):
            if ev.get("event") == "done" and ev.get("key"):
                out.setdefault((ev.get("stage"), ev["key"]), d.name)
    return out


class Sources:
    """What the runs recorded: a stage's figures, its artifact, the wall time that computed it."""

    def __init__(self, workdir: Path, summaries: dict[str, dict]):
        from storage.store import ArtifactStore

        self.workdir = Path(workdir)
        self.summaries = summaries
        self.store = ArtifactStore(workdir)
        self.origin = computing_runs(workdir)

    def stage(self, label: str, stage: str) -> tuple[dict | None, str]:
        """(the stage's status record, "") when it finished in run ``label``, else (None, why)."""
        s = self.summaries.get(label)
        if s is None:
            return None, f"run {label} was not run"
        st = s.get("stages", {}).get(stage)
        if st is None:
            # the run's label, not its id: a rerun with nothing changed must not change a byte of the tables
            return None, f"stage {stage} is not in run {label}: not planned or not built"
        if st.get("state") not in ("done", "cached"):
            why = st.get("error") or st.get("reason") or st.get("state")
            return None, f"stage {stage} {st.get('state')} in run {label}: {why}"
        return st, ""

    def figure(self, label: str, stage: str, key: str, better: str = "low", digits: int = 3) -> Cell:
        st, why = self.stage(label, stage)
        if st is None:
            return Cell(None, why, better, digits)
        v = st.get("figures", {}).get(key)
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            reason = v[5:-1] if isinstance(v, str) and v.startswith("n/a (") else \
                (v if isinstance(v, str) else f"{stage} recorded no {key}")
            return Cell(None, f"{stage}.{key}: {reason}", better, digits)
        return Cell(float(v), "", better, digits)

    def trajectory_ate(self, label: str, method: str) -> tuple[Cell, Cell]:
        """(ATE vs reference, ATE vs truth) of ``method`` (ekf | graph) from evaluate_trajectory,
        whose ``<method>.ate_m`` is against truth when the survey has no reference."""
        ev = "evaluate_trajectory"
        st, _ = self.stage(label, ev)
        figs = (st or {}).get("figures", {})
        if st is not None and "reference.matched" not in figs and "truth.matched" in figs:
            return (Cell(None, "the survey has no reference/trajectory.csv"),
                    self.figure(label, ev, f"{method}.ate_m"))
        return self.figure(label, ev, f"{method}.ate_m"), self.figure(label, ev, f"{method}.ate_truth_m")

    def path_length(self, label: str, stage: str, file: str) -> Cell:
        """Path length [m] of the trajectory table ``file`` of ``stage``'s artifact (x, y, z columns;
        evo's path_length: the sum of consecutive distances)."""
        from stages.evaluate_trajectory import path_length_m
        from storage import formats

        st, why = self.stage(label, stage)
        if st is None:
            return Cell(None, why, "", 2)
        m = self.manifest(stage, st.get("key"))
        if m is None or not m.path(file).is_file():
            return Cell(None, f"{stage}@{st.get('key')} has no {file}", "", 2)
        return Cell(round(path_length_m(formats.read_table(m.path(file))[["x", "y", "z"]].to_numpy(float)), 3),
                    "", "", 2)

    def provenance(self, label: str, stages: list[str]) -> tuple[str, str, list[str]]:
        s = self.summaries.get(label) or {}
        arts, run = [], "n/a"
        for name in stages:
            st = s.get("stages", {}).get(name) or {}
            keys = [st["key"]] if st.get("key") else [r["key"] for r in st.get("per_item") or [] if r.get("key")]
            if keys:
                arts.append(f"{name}@{keys[0]}" if len(keys) == 1 else f"{name}@{keys[0]}..({len(keys)} items)")
                if run == "n/a":
                    run = self.origin.get((name, keys[0]), "n/a")
        return run, config_digest(s.get("config")), arts

    def manifest(self, stage: str, key: str | None):
        return self.store.lookup(stage, key, verify="off") if key else None

    def wall_s(self, label: str, stage: str) -> tuple[float | None, dict, str]:
        """(seconds the stage's artifacts took when they were computed: the aggregate plus every
        per-item artifact, its timings, why not) of ``stage`` in run ``label``."""
        st, why = self.stage(label, stage)
        if st is None:
            return None, {}, why
        items = st.get("per_item") or []
        m = self.manifest(stage, st.get("key"))
        if m is None and not (items and st.get("key") is None):   # a stage of items only (splat.ring) has no aggregate
            return None, {}, f"the artifact {stage}@{st.get('key')} is gone from the store"
        total = float(m.wall_s) if m is not None else 0.0
        for rec in items:
            mi = self.manifest(stage, rec.get("key"))
            if mi is None:
                return None, {}, f"the per-item artifact {stage}[{rec.get('item')}] is gone from the store"
            total += float(mi.wall_s)
        return total, dict(m.timings) if m is not None else {}, ""


def _row(src: Sources, label: str, stages: list[str], cells: dict) -> Row:
    run, digest, arts = src.provenance(label, stages)
    return Row(cells, run, digest, arts)


def _ates(cells: tuple[Cell, Cell]) -> dict:
    return {"ate_m": cells[0], "ate_truth_m": cells[1]}


def table1(src: Sources, spec: TablesSpec) -> Table:
    """Method, path length, ATE against the reference and against truth (paper Table I)."""
    main = f"table2:{spec.reefmapgs}"
    ev = "evaluate_trajectory"
    rows = [
        _row(src, "gtsam-ours", [ev], {"method": "Reference",
             "path_length_m": src.figure("gtsam-ours", ev, "reference.path_length_m", "", 2),
             "ate_m": Cell(None, "the reference is what ATE is measured against"),
             "ate_truth_m": Cell(None, "the reference is not evaluated against truth by any stage"),
             "ate_tag_frame_truth_m": Cell(None, "the reference is in its own world frame")}),
        _row(src, "gtsam-ours", ["ekf", ev], {"method": "EKF dead reckoning",
             "path_length_m": src.figure("gtsam-ours", ev, "ekf.path_length_m", "", 2),
             **_ates(src.trajectory_ate("gtsam-ours", "ekf")),
             "ate_tag_frame_truth_m": Cell(None, "dead reckoning is in the odometry's frame, not the tag's")}),
        _row(src, "gtsam-paper", ["graph", ev], {"method": "GTSAM, the paper's factors only",
             "path_length_m": src.figure("gtsam-paper", ev, "graph.path_length_m", "", 2),
             **_ates(src.trajectory_ate("gtsam-paper", "graph")),
             "ate_tag_frame_truth_m": src.figure("gtsam-paper", ev, "graph.ate_tag_frame_truth_m")}),
        _row(src, "gtsam-ours", ["graph", ev], {"method": "GTSAM with our additions",
             "path_length_m": src.figure("gtsam-ours", ev, "graph.path_length_m", "", 2),
             **_ates(src.trajectory_ate("gtsam-ours", "graph")),
             "ate_tag_frame_truth_m": src.figure("gtsam-ours", ev, "graph.ate_tag_frame_truth_m")}),
        _row(src, main, ["baseline.colmap"], {"method": "COLMAP (Sim(3)-aligned)",
             "path_length_m": src.figure(main, "baseline.colmap", "path_length_m", "", 2),
             "ate_m": src.figure(main, "baseline.colmap", "ate_m"),
             "ate_truth_m": src.figure(main, "baseline.colmap", "ate_truth_m"),
             "ate_tag_frame_truth_m": Cell(None, "SfM is in its own frame and scale")}),
        _row(src, main, ["splat"], {"method": "ReefMapGS",
             "path_length_m": src.path_length(main, "splat", "trajectory.parquet"),
             "ate_m": src.figure(main, "splat", "ate_m"),
             "ate_truth_m": src.figure(main, "splat", "ate_truth_m"),
             "ate_tag_frame_truth_m": src.figure(main, "splat", "ate_tag_frame_truth_m")}),
    ]
    return Table("table1", "Trajectory accuracy: path length and ATE RMSE [m] (SE(3)-aligned; in the tag "
                 "frame: unaligned, what an alignment hides)",
                 ["method", "path_length_m", "ate_m", "ate_truth_m", "ate_tag_frame_truth_m"], rows)


def _poses(src: Sources, label: str) -> str | None:
    """splat.poses of run ``label`` as its summary recorded it."""
    return ((src.summaries.get(label) or {}).get("config") or {}).get("splat", {}).get("poses")


def table2(src: Sources, spec: TablesSpec) -> Table:
    """PSNR / SSIM / LPIPS and ATE per configuration, training and held-out views (paper Table II)."""
    rows = []
    for r in spec.table2:
        lab, er = f"table2:{r.name}", "evaluate_render"
        rows.append(_row(src, lab, ["evaluate_render", "splat"], {
            "configuration": r.name,
            "psnr_db": src.figure(lab, er, "psnr_db", "high", 2), "ssim": src.figure(lab, er, "ssim", "high"),
            "lpips": src.figure(lab, er, "lpips", "low"),
            "psnr_heldout_db": src.figure(lab, er, "psnr_heldout_db", "high", 2),
            "ssim_heldout": src.figure(lab, er, "ssim_heldout", "high"),
            "lpips_heldout": src.figure(lab, er, "lpips_heldout", "low"),
            "psnr_heldout_tracked_db": src.figure(lab, er, "psnr_heldout_tracked_db", "high", 2),
            "psnr_static_heldout_db": src.figure(lab, er, "psnr_static_heldout_db", "high", 2),
            "beta_auc": src.figure(lab, er, "beta_auc", "high"),
            "ate_m": Cell(None, "the poses are the reference (an oracle row)") if _poses(src, lab) == "reference"
            else src.figure(lab, "splat", "ate_m"),
            "ate_truth_m": src.figure(lab, "splat", "ate_truth_m")}))
    return Table("table2", "Reconstruction quality per configuration (train views as the paper; held-out beside)",
                 ["configuration", "psnr_db", "ssim", "lpips", "psnr_heldout_db", "ssim_heldout", "lpips_heldout",
                  "psnr_heldout_tracked_db", "psnr_static_heldout_db", "beta_auc", "ate_m", "ate_truth_m"], rows)


def table4(src: Sources, spec: TablesSpec) -> Table:
    """The reef products of each configuration against the truth rasters (evaluate_products, issue 36):
    DEM RMSE and bias [m], site rugosity relative error, per-cell rugosity RMSE, orthomosaic PSNR."""
    rows = []
    for r in spec.table2:
        lab, ev = f"table2:{r.name}", "evaluate_products"
        rows.append(_row(src, lab, [ev, "products"], {
            "configuration": r.name,
            "dem_rmse_m": src.figure(lab, ev, "dem_rmse_m", "low", 4),
            "dem_bias_m": src.figure(lab, ev, "dem_bias_m", "", 4),
            "site_rugosity_rel_error": src.figure(lab, ev, "site_rugosity_rel_error", "", 4),
            "rugosity_cell_rmse": src.figure(lab, ev, "rugosity_cell_rmse", "low", 4),
            "ortho_psnr_db": src.figure(lab, ev, "ortho_psnr_db", "high", 2),
            "valid_fraction": src.figure(lab, ev, "valid_fraction", "high", 3)}))
    return Table("table4", "Reef products against the truth heightfield and albedo (cells with coverage >= "
                 "products.min_coverage)",
                 ["configuration", "dem_rmse_m", "dem_bias_m", "site_rugosity_rel_error", "rugosity_cell_rmse",
                  "ortho_psnr_db", "valid_fraction"], rows,
                 ["DEM bias = mean(DEM - truth). Rugosity: chain-and-tape (Risk 1972), the truth's on the same "
                  "grid and cells; relative error = (map - truth) / truth. Orthomosaic PSNR: sRGB encodings after "
                  "one least-squares gain per channel against the linear albedo (pattern, not absolute colour)."])


# the stages each method of Table III needs (what a user who picks it runs): its stage and every
# stage it reads, from the one declaration of the stage graph
METHODS = {
    "EKF dead reckoning": list(pipeline.upstream("ekf")),
    "GTSAM pose graph": list(pipeline.upstream("graph")),
    "COLMAP": list(pipeline.upstream("baseline.colmap")),
    "ReefMapGS": list(pipeline.upstream("splat")),
}


def machine() -> str:
    """This machine in words: cores, CPU model, GPU (or none). Nothing that changes run to run."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    gpu = "none"
    try:
        import torch

        if torch.cuda.is_available():
            gpu = ", ".join(torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count()))
    except Exception:  # noqa: BLE001 - no torch / no driver: no GPU to describe
        pass
    return f"{cores} cores usable, CPU {model}, GPU {gpu}"


def table3(src: Sources, spec: TablesSpec, machine_text: str) -> Table:
    """Wall time per method and per stage, as measured when each artifact was computed (paper Table III)."""
    main = f"table2:{spec.reefmapgs}"
    rows = []
    per_stage: dict[str, tuple[float | None, dict, str]] = {}
    order = list(dict.fromkeys(s for stages in METHODS.values() for s in stages))
    for s in order:
        per_stage[s] = src.wall_s(main, s)
    for method, stages in METHODS.items():
        missing = [f"{s}: {per_stage[s][2]}" for s in stages if per_stage[s][0] is None]
        total = None if missing else sum(per_stage[s][0] for s in stages)
        rows.append(_row(src, main, [stages[-1]], {"item": f"{method} (total)",
                         "wall_s": Cell(total, "; ".join(missing), "low", 1)}))
    for s in order:
        w, timings, why = per_stage[s]
        rows.append(_row(src, main, [s], {"item": s, "wall_s": Cell(w, why, "", 1)}))
        for k, v in sorted(timings.items()):   # a stage's own phases: wall times [s] (not rates like frames_per_s)
            if isinstance(v, (int, float)) and not isinstance(v, bool) and k.endswith("_s") and "_per_" not in k:
                rows.append(_row(src, main, [s], {"item": f"  {s}: {k}", "wall_s": Cell(float(v), "", "", 1)}))
    return Table("table3", "Wall time per method and per stage [s]", ["item", "wall_s"], rows,
                 [f"Machine: {machine_text}.",
                  "Each time is what the stage took when its artifact was computed (per-frame stages: "
                  "the sum over frames, whatever ran concurrently); cached reuse costs none of it."])


def collect(workdir: Path, summaries: dict[str, dict], spec: TablesSpec, machine_text: str | None = None) -> list[Table]:
    src = Sources(workdir, summaries)
    return [table1(src, spec), table2(src, spec), table3(src, spec, machine_text or machine()), table4(src, spec)]


# -- writing ---------------------------------------------------------------------------------
HEAD = {"method": "Method", "configuration": "Configuration", "item": "Method / stage",
        "path_length_m": "Path length [m]", "ate_m": "ATE vs reference [m]", "ate_truth_m": "ATE vs truth [m]",
        "ate_tag_frame_truth_m": "Error in the tag frame vs truth [m]",
        "psnr_db": "PSNR [dB]", "ssim": "SSIM", "lpips": "LPIPS", "psnr_heldout_db": "PSNR held-out [dB]",
        "ssim_heldout": "SSIM held-out", "lpips_heldout": "LPIPS held-out",
        "psnr_heldout_tracked_db": "PSNR held-out, tracked [dB]",
        "psnr_static_heldout_db": "PSNR held-out, static pixels [dB]", "beta_auc": "β AUC (distractors)",
        "wall_s": "Wall time [s]",
        "dem_rmse_m": "DEM RMSE [m]", "dem_bias_m": "DEM bias [m]", "site_rugosity_rel_error": "Site rugosity rel. error",
        "rugosity_cell_rmse": "Rugosity per-cell RMSE", "ortho_psnr_db": "Ortho PSNR [dB]",
        "valid_fraction": "Valid fraction"}


def ranks(table: Table) -> dict[tuple[int, str], int]:
    """(row, column) -> 1 / 2 / 3 for the best, second, third value of each ranked column
    (ties share a rank; values compared as printed)."""
    out = {}
    for c in table.columns:
        vals = [(i, r.cells[c]) for i, r in enumerate(table.rows) if isinstance(r.cells.get(c), Cell)]
        vals = [(i, x) for i, x in vals if x.value is not None and x.better]
        if len(vals) < 2:
            continue
        key = {i: round(x.value, x.digits) for i, x in vals}
        order = sorted(set(key.values()), reverse=vals[0][1].better == "high")
        for i, v in key.items():
            k = order.index(v) + 1
            if k <= 3:
                out[(i, c)] = k
    return out


def _text(x: Cell | str) -> str:
    if isinstance(x, str):
        return x
    return "n/a" if x.value is None else f"{x.value:.{x.digits}f}"


def _notes(table: Table) -> list[str]:
    out = []
    for r in table.rows:
        first = next(iter(r.cells.values()))
        for c, x in r.cells.items():
            if isinstance(x, Cell) and x.value is None:
                out.append(f"{_text(first).strip()}, {HEAD.get(c, c)}: n/a ({x.why or 'not recorded'})")
    return out


def to_markdown(table: Table) -> str:
    rk = ranks(table)
    mark = {1: "**{}**", 2: "<u>{}</u>", 3: "*{}*"}
    cols = [HEAD.get(c, c) for c in table.columns] + ["Run", "Config"]
    lines = [f"### {table.title}", "", "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for i, r in enumerate(table.rows):
        cells = []
        for c in table.columns:
            t = _text(r.cells[c])
            t = "&nbsp;&nbsp;" + t.strip() if t.startswith("  ") else t   # a sub-row (a stage's phase)
            cells.append(mark[rk[(i, c)]].format(t) if (i, c) in rk else t)
        lines.append("| " + " | ".join([*cells, r.run_id, r.config_digest]) + " |")
    lines += ["", "Best **bold**, second <u>underlined</u>, third *italic*. Run: the run that computed the row's "
              "artifacts; Config: sha256 (12 hex) of its resolved config without the run section."]
    lines += [""] + [f"- {n}" for n in table.notes] if table.notes else []
    notes = _notes(table)
    if notes:
        lines += ["", "Not available:", ""] + [f"- {n}" for n in notes]
    lines += ["", "Artifacts:", ""] + [f"- {_text(next(iter(r.cells.values()))).strip()}: {', '.join(r.artifacts) or 'n/a'}"
                                      for r in table.rows]
    return "\n".join(lines) + "\n"


def _tex(s: str) -> str:
    """Plain text -> LaTeX (the ten special characters escaped)."""
    rep = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_",
           "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}", "^": r"\^{}"}
    return "".join(rep.get(ch, ch) for ch in s)


def to_latex(table: Table) -> str:
    rk = ranks(table)
    mark = {1: r"\textbf{%s}", 2: r"\underline{%s}", 3: r"\textit{%s}"}
    spec = "l" + "r" * (len(table.columns) - 1)
    out = [f"% {table.title}. Best bold, second underlined, third italic. Needs \\usepackage{{booktabs}}.",
           r"\begin{tabular}{" + spec + "}", r"\toprule",
           " & ".join(_tex(HEAD.get(c, c)) for c in table.columns) + r" \\", r"\midrule"]
    for i, r in enumerate(table.rows):
        cells = []
        for c in table.columns:
            t = _tex(_text(r.cells[c]).strip())
            if _text(r.cells[c]).startswith("  "):
                t = r"\quad " + t
            cells.append(mark[rk[(i, c)]] % t if (i, c) in rk else t)
        out.append(" & ".join(cells) + r" \\" + f"  % run {r.run_id}, config {r.config_digest}")
    out += [r"\bottomrule", r"\end{tabular}"]
    out += [f"% {n}" for n in table.notes] + [f"% n/a: {n}" for n in _notes(table)]
    return "\n".join(out) + "\n"


def to_csv(table: Table) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow([*table.columns, "rank", "run_id", "config_digest", "artifacts", "notes"])
    rk = ranks(table)
    for i, r in enumerate(table.rows):
        why = "; ".join(f"{c}: {x.why}" for c, x in r.cells.items() if isinstance(x, Cell) and x.value is None)
        rank = " ".join(f"{c}={rk[(i, c)]}" for c in table.columns if (i, c) in rk)
        w.writerow([_text(r.cells[c]).strip() for c in table.columns] + [rank, r.run_id, r.config_digest,
                                                                          " ".join(r.artifacts), why])
    return buf.getvalue()


def write_tables(workdir: Path, tables: list[Table]) -> list[Path]:
    """W/tables/<name>.{md,tex,csv}; a file whose bytes would not change is left alone."""
    out_dir = Path(workdir) / "tables"
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for t in tables:
        for ext, fn in (("md", to_markdown), ("tex", to_latex), ("csv", to_csv)):
            p = out_dir / f"{t.name}.{ext}"
            data = fn(t).encode()
            if not (p.is_file() and p.read_bytes() == data):
                tmp = p.with_suffix(f".{ext}.tmp")
                tmp.write_bytes(data)
                os.replace(tmp, p)
            written.append(p)
    return written


def make_tables(survey: Path, workdir: Path, config: str | Path | None, overrides: Iterable[str],
                command: list[str]) -> tuple[list[Path], dict[str, dict]]:
    """The whole command: plan, run, collect, write. Returns (files, summaries by run label)."""
    runs, spec = plan_runs(config, overrides)
    summaries = execute(Path(survey), Path(workdir), runs, command)
    files = write_tables(workdir, collect(Path(workdir), summaries, spec))
    # the HTML report of the ReefMapGS row's run (W/report/index.html); never fails the tables
    from flows.present.report import write_report_after_run

    rid = (summaries.get(f"table2:{spec.reefmapgs}") or {}).get("run_id")
    if rid:
        write_report_after_run(workdir, rid)
    return files, summaries


def summary_line(summaries: dict[str, dict]) -> str:
    return json.dumps({k: f"{v.get('state')} {v.get('run_id')}" for k, v in summaries.items()})
