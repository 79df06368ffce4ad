"""``reefmap report``: one self-contained HTML page per run (issue 14), ``W/report/index.html``.

It opens from disk with no server and no network: the CSS is inline, there is no script,
and every image is a PNG written beside the page (``W/report/img/``, relative ``src``).
What it shows comes from the run's journal (``runs/<id>/events.jsonl`` through
:func:`flows.runs.run_status`) and its artifacts (:func:`flows.present.export.run_artifacts`,
which also finds the stages a partial run took from earlier runs):

- the top-down trajectory plot (the paper's Fig. 4): reference, truth, EKF, GTSAM graph,
  ReefMapGS (the splat stage's trajectory and its map poses) and the tag;
- the graph's per-pose σ_pos against the horizontal distance from the tag;
- per-ring curves of the ReefMapGS loop (PSNR, mean pose correction, re-solves, Gaussians);
- renders next to frames (evaluate_render's side-by-side PNGs), a few per ring;
- monodepth depth maps of a few frames, colour-mapped, beside their rectified frames;
- the reef products: orthomosaic, hillshaded DEM, rugosity map, and their figures against truth;
- per-stage wall times; every warning of the run; the figures table of every stage.

A section whose artifacts are missing (a run stopped by ``run.until``, a failed stage)
says ``n/a (reason)``. A section that cannot be drawn from what is there (a damaged file)
says so with the error and the page is still written. Report code only: plots live here,
never in the stages (docs/ARCHITECTURE.md "Conventions", rule 12).
"""
from __future__ import annotations

import html
import json
import logging
import os
import re
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pandas as pd

from flows.present.state import stage_state
from stages.splat.rings import NOT_KEYFRAME
from storage import formats
from storage.artifacts import IngestArtifact
from storage.errors import ReefMapError
from storage.store import ArtifactStore

logger = logging.getLogger(__name__)

REPORT_DIR = "report"           # under the workdir
RENDERS_PER_RING = 2            # renders next to frames shown per ring (evaluate_render writes examples_per_ring)
DEPTH_FRAMES = 4                # monodepth maps shown (evenly spaced over the usable frames)
MAX_ITEM_ROWS = 200             # per-item figure tables longer than this are summarised (status --json has them)
DPI = 110
# stage figures that count inputs a stage dropped (ekf dvl_rejected, attitude gaps, rings unusable_frames ...)
REJECTION_FIGURE = re.compile(r"(rejected|invalid|failed|gaps|dropped|unusable|outliers)")

# the trajectories of the top-down plot: label, colour, line width, line style (paper Fig. 4)
TRAJECTORY_STYLE = {
    "reference": ("reference", "black", 1.8, "-"),
    "truth": ("truth (simulated)", "0.55", 1.2, "--"),
    "ekf": ("EKF dead reckoning", "tab:orange", 1.0, "-"),
    "graph": ("GTSAM pose graph", "tab:blue", 1.1, "-"),
    "splat": ("ReefMapGS", "tab:green", 1.3, "-"),
    "splat_map": ("ReefMapGS map poses", "tab:olive", 0.8, ":"),
}


class ReportError(ReefMapError):
    """The report cannot be written (no run in the workdir, an unknown run id)."""


@dataclass
class Section:
    id: str
    title: str
    body: str = ""                  # HTML
    na: str | None = None           # the reason the section has nothing to show


@dataclass
class ReportContext:
    """What every section reads: the run's status, its artifacts, where images go."""

    workdir: Path
    run_id: str
    status: dict[str, Any]
    arts: Any                        # flows.present.export.RunArtifacts
    img_dir: Path                    # W/report.tmp-*/img while the report is written
    trajs: dict[str, Any] = field(default_factory=dict)      # flows.present.export.Trajectory by name
    traj_missing: list[str] = field(default_factory=list)    # why a trajectory is not there
    images: list[str] = field(default_factory=list)          # relative paths written

    def stage(self, name: str) -> dict[str, Any]:
        return self.status["stages"].get(name) or {}

    def why_missing(self, stage: str) -> str:
        from flows.present.export import why_missing

        return why_missing(self.arts, stage)

    def image(self, rel: str) -> Path:
        p = self.img_dir / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        self.images.append(f"img/{rel}")
        return p


# -- the entry points -------------------------------------------------------------------------
def write_report(workdir: str | os.PathLike, run_id: str | None = None) -> Path:
    """Write ``W/report/index.html`` (+ ``img/``) for a run (the latest by default); returns its path.

    The page is built in a temporary folder and moved into place, so a reader never sees
    a half-written report; the previous report is replaced."""
    from flows.present.export import ExportError, run_artifacts, trajectories, ExportReport
    from flows.runs import latest_run_id, run_status

    t0 = time.perf_counter()
    workdir = Path(workdir).resolve()
    rid = run_id or latest_run_id(workdir)
    if rid is None:
        raise ReportError(f"no run in workdir {workdir} (runs/latest is missing): run `reefmap run` first")
    if not (workdir / "runs" / rid / "plan.json").is_file():
        known = sorted(p.name for p in (workdir / "runs").iterdir() if p.is_dir()) if (workdir / "runs").is_dir() else []
        raise ReportError(f"run {rid!r} is not in {workdir / 'runs'} (no plan.json); runs there: "
                          f"{', '.join(known[-5:]) or 'none'}")
    try:
        arts = run_artifacts(workdir, rid)
    except ExportError as e:
        raise ReportError(str(e)) from e
    final = workdir / REPORT_DIR
    tmp = workdir / f".{REPORT_DIR}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "img").mkdir(parents=True)
    try:
        ctx = ReportContext(workdir, rid, run_status(workdir, rid), arts, tmp / "img")
        rep = ExportReport(rid, str(final))
        try:
            ctx.trajs = trajectories(arts, rep)
        except Exception as e:  # noqa: BLE001 - a damaged table: the trajectory sections say so
            rep.missing.append(f"trajectories: {type(e).__name__}: {e}")
        ctx.traj_missing = rep.missing
        sections = [_safe(fn, ctx) for fn in SECTIONS]
        page = render_page(ctx, sections, time.perf_counter() - t0)
        (tmp / "index.html").write_text(page, encoding="utf-8")
        old = workdir / f".{REPORT_DIR}.old-{os.getpid()}"
        if final.exists():
            os.replace(final, old)
        os.replace(tmp, final)
        shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    logger.info("report: %s (%d images, %d of %d sections n/a) in %.2f s", final / "index.html",
                len(ctx.images), sum(s.na is not None for s in sections), len(sections), time.perf_counter() - t0)
    return final / "index.html"


def write_report_after_run(workdir: str | os.PathLike, run_id: str | None) -> Path | None:
    """What ``reefmap run`` calls at its end: the report, or a logged warning (never raises,
    so a report problem never changes the run's exit code)."""
    try:
        p = write_report(workdir, run_id)
    except Exception as e:  # noqa: BLE001 - the run's outcome is what the exit code says
        logger.warning("report: not written (%s: %s); `reefmap report --workdir %s` retries", type(e).__name__, e,
                       workdir)
        return None
    return p


def _safe(fn: Callable[[ReportContext], Section], ctx: ReportContext) -> Section:
    try:
        return fn(ctx)
    except Exception as e:  # noqa: BLE001 - one unreadable artifact must not lose the whole page
        logger.warning("report: section %s failed: %s: %s", fn.__name__, type(e).__name__, e)
        sid, title = getattr(fn, "sid", fn.__name__.strip("_")), getattr(fn, "title", fn.__name__.strip("_"))
        return Section(sid, title, na=f"this section could not be drawn: {type(e).__name__}: {e}")


def _titled(sid: str, title: str):
    """The section's id (its anchor) and title, also for the n/a a failed section shows."""
    def deco(fn):
        fn.sid, fn.title = sid, title
        return fn
    return deco


# -- plotting helpers -------------------------------------------------------------------------
def _figure(w: float, h: float):
    """A matplotlib Figure on the Agg canvas (no pyplot state: safe beside any backend)."""
    from matplotlib.figure import Figure

    return Figure(figsize=(w, h), dpi=DPI)


def _save(fig, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path, metadata={"Software": None})
    fig.clear()


def umeyama_se3(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R [3, 3], t [3] minimising Σ‖dst - (R·src + t)‖² (Umeyama 1991, eqs. 40-42 with c = 1).

    src, dst: [N, 3] corresponding points, N >= 3."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    S = (dst - mu_d).T @ (src - mu_s) / len(src)
    U, _, Vt = np.linalg.svd(S)
    W = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        W[2, 2] = -1.0
    R = U @ W @ Vt
    return R, mu_d - R @ mu_s


def _positions(traj) -> tuple[np.ndarray, np.ndarray]:
    """(names [M], xyz [M, 3]) of a trajectory's finite rows."""
    t = traj.table
    xyz = t[["x", "y", "z"]].to_numpy(float)
    ok = np.isfinite(xyz).all(axis=1)
    return t["name"].astype(str).to_numpy()[ok], xyz[ok]


# -- sections ---------------------------------------------------------------------------------
@_titled("run", "Run")
def _overview(ctx: ReportContext) -> Section:
    st = ctx.status
    plan = _read_json(ctx.workdir / "runs" / ctx.run_id / "plan.json") or {}
    ingest = ctx.arts.get("ingest")
    try:
        survey = IngestArtifact(ingest).survey if ingest is not None else None
        survey_row = f"{survey.meta.name} ({survey.root})" if survey is not None else "n/a (no ingest artifact)"
    except ReefMapError as e:   # a damaged survey.json: the report still shows the rest
        survey_row = f"n/a ({e})"
    counts: dict[str, int] = {}
    for s in st["stages"].values():
        counts[s["state"]] = counts.get(s["state"], 0) + 1
    wall = st.get("wall_s")
    rows = [("run", ctx.run_id), ("state", st.get("state")),
            ("wall time", f"{wall:.1f} s" if isinstance(wall, (int, float)) else "n/a (the run has no summary: "
                                                                            "running or interrupted)"),
            ("survey", survey_row),
            ("started", time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(plan["started_s"]))
             if "started_s" in plan else "n/a"),
            ("command", "reefmap " + " ".join(plan.get("command") or [])),
            ("stages", ", ".join(f"{n} {k}" for k, n in sorted(counts.items())) or "none")]
    if st.get("error"):
        rows.append(("error", st["error"]))
    for name, rid in ctx.arts.borrowed.items():
        rows.append((f"{name}", f"artifact from {rid if rid.startswith('the store') else 'run ' + rid} "
                                f"(this run did not run it; it is what its stages read)"))
    return Section("run", "Run", _kv_table(rows))


@_titled("trajectories", "Trajectories (top view)")
def _trajectories(ctx: ReportContext) -> Section:
    trajs = ctx.trajs
    if not trajs:
        return Section("trajectories", "Trajectories (top view)",
                       na="; ".join(ctx.traj_missing) or f"run {ctx.run_id} has no trajectory")
    anchor = next((trajs[k] for k in ("graph", "splat", "splat_map") if k in trajs), None)
    graph = ctx.arts.get("graph")
    anchored = graph is not None and bool(graph.figures.get("anchored"))
    fig = _figure(6.4, 6.0)
    ax = fig.add_subplot(1, 1, 1)
    notes, rows = [], []
    a_names, a_xyz = _positions(anchor) if anchor is not None else (None, None)
    a_index = {n: i for i, n in enumerate(a_names)} if anchor is not None else {}
    for name, traj in trajs.items():
        names, xyz = _positions(traj)
        if not len(xyz):
            notes.append(f"{name}: no finite pose in {traj.source}")
            continue
        how = "as estimated (world = tag frame)" if anchored else "as estimated (world = odometry frame)"
        if name in ("reference", "truth", "ekf") and anchor is not None:
            # another frame (a reference's own, the odometry's): SE(3)-aligned onto the anchor
            # over the frames both have (evaluate_trajectory aligns the same way for its ATE)
            pairs = [(i, a_index[n]) for i, n in enumerate(names) if n in a_index]
            if len(pairs) >= 3:
                i, j = np.array(pairs).T
                R, t = umeyama_se3(xyz[i], a_xyz[j])
                xyz = xyz @ R.T + t
                how = f"SE(3)-aligned onto the {anchor.name} trajectory over {len(pairs)} common frames"
            else:
                how = f"own frame: only {len(pairs)} frames in common with {anchor.name} (3 needed to align)"
        label, colour, lw, ls = TRAJECTORY_STYLE.get(name, (name, "grey", 1.0, "-"))
        ax.plot(xyz[:, 0], xyz[:, 1], color=colour, lw=lw, ls=ls, label=label)
        rows.append((label, f"{len(xyz)} poses; {how}; {traj.source}"))
    if anchored and anchor is not None:
        ax.plot([0.0], [0.0], "s", color="red", ms=7, label="AprilTag (world origin)")
        rows.append(("tag", "the world origin (the graph is anchored on it)"))
    else:
        notes.append("tag: not shown (n/a: the graph is not anchored on the tag, "
                     + ("no graph stage)" if graph is None else "no tag factor: world = odometry frame)"))
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title("trajectories, top view")
    _save(fig, ctx.image("trajectories.png"))
    body = _img("img/trajectories.png", "top-down view of the run's trajectories") + _kv_table(rows)
    body += _notes(notes + [m for m in ctx.traj_missing if ".tum" in m or "trajector" in m])
    return Section("trajectories", "Trajectories (top view)", body)


@_titled("uncertainty", "Pose uncertainty against distance from the tag")
def _uncertainty(ctx: ReportContext) -> Section:
    sid, title = "uncertainty", "Pose uncertainty against distance from the tag"
    graph = ctx.arts.get("graph")
    if graph is None:
        return Section(sid, title, na=ctx.why_missing("graph"))
    if not graph.figures.get("anchored"):
        return Section(sid, title, na=f"the graph is not anchored on the tag (tag factors: "
                                      f"{graph.figures.get('tag_factors', 'n/a')}): no distance from it")
    t = formats.read_table(graph.path("trajectory.parquet"))
    if "sigma_pos_m" not in t.columns:
        return Section(sid, title, na=f"{graph.path('trajectory.parquet')} has no sigma_pos_m column")
    xyz = t[["x", "y", "z"]].to_numpy(float)
    sigma = t["sigma_pos_m"].to_numpy(float)
    d = np.linalg.norm(xyz[:, :2], axis=1)     # horizontal distance to the tag (world origin) [m]
    ok = np.isfinite(d) & np.isfinite(sigma)
    if not ok.any():
        return Section(sid, title, na=f"no pose of {graph.path('trajectory.parquet')} has a finite σ_pos")
    fig = _figure(6.4, 3.8)
    ax = fig.add_subplot(1, 1, 1)
    sc = ax.scatter(d[ok], sigma[ok] * 100.0, c=t["stamp_s"].to_numpy(float)[ok] - float(t["stamp_s"].min()),
                    s=9, cmap="viridis")
    fig.colorbar(sc, ax=ax, label="time since the first frame [s]")
    ax.set_xlabel("horizontal distance from the tag [m]")
    ax.set_ylabel("σ_pos [cm] (graph marginals)")
    ax.grid(alpha=0.3)
    _save(fig, ctx.image("uncertainty.png"))
    ev = ctx.arts.get("evaluate_trajectory")
    rho = ev.figures.get("graph.sigma_distance_spearman") if ev is not None else None
    rows = [("poses", f"{int(ok.sum())} of {len(t)} with a finite σ_pos"),
            ("σ_pos [m]", f"median {np.median(sigma[ok]):.4f}, max {np.max(sigma[ok]):.4f}"),
            ("Spearman ρ(σ_pos, distance)", _fmt(rho) if ev is not None
             else f"n/a ({ctx.why_missing('evaluate_trajectory')})")]
    body = _img("img/uncertainty.png", "pose uncertainty against distance from the tag") + _kv_table(rows)
    body += _notes(["σ_pos = sqrt of the trace of the position block of each pose's marginal covariance "
                    "(graph trajectory.parquet, GTSAM Marginals)."])
    return Section(sid, title, body)


@_titled("rings", "ReefMapGS rings")
def _rings(ctx: ReportContext) -> Section:
    sid, title = "rings", "ReefMapGS rings"
    ring_stage = ctx.stage("splat.ring")
    per = [r for r in ring_stage.get("per_item") or [] if r.get("figures")]
    if not per:
        why = ring_stage.get("reason") or ring_stage.get("state")
        return Section(sid, title, na=f"no finished splat.ring item in run {ctx.run_id} "
                                      f"({'stage splat.ring is ' + why if why else 'the run has no splat.ring stage'})")
    figs = pd.DataFrame([{"item": r["item"], "state": r["state"], **r["figures"]} for r in per])
    if "ring" not in figs.columns:
        figs["ring"] = [int(re.sub(r"\D", "", str(i)) or -1) for i in figs["item"]]
    figs = figs.sort_values("ring")
    seed = ctx.stage("splat.seed").get("figures") or {}
    notes = []
    fig = _figure(9.0, 6.0)
    axes = [fig.add_subplot(2, 2, k) for k in range(1, 5)]
    # (a) PSNR per ring: evaluate_render's per-frame table, grouped by ring
    er = ctx.arts.get("evaluate_render")
    psnr_note = None
    if er is not None and er.path("frames.parquet").is_file():
        f = formats.read_table(er.path("frames.parquet"))
        for held, colour, label in ((False, "tab:blue", "trained views"), (True, "tab:red", "held-out views")):
            g = f[f["heldout"] == held].groupby("ring")["psnr_db"].mean()
            if len(g):
                axes[0].plot(g.index, g.to_numpy(), "o-", color=colour, label=label)
        if "psnr_tracked_db" in f.columns:     # evaluate_render.track_heldout: after test-time tracking
            g = f[f["heldout"].astype(bool)].groupby("ring")["psnr_tracked_db"].mean().dropna()
            if len(g):
                axes[0].plot(g.index, g.to_numpy(), "s--", color="tab:orange", label="held-out views, tracked")
        axes[0].legend(fontsize=8)
    else:
        psnr_note = f"PSNR per ring: n/a ({ctx.why_missing('evaluate_render')})"
        axes[0].text(0.5, 0.5, "PSNR: n/a", ha="center", va="center", transform=axes[0].transAxes)
        notes.append(psnr_note)
    axes[0].set_title("PSNR of the final map [dB]")
    # (b) mean pose correction
    if "mean_correction_m" in figs.columns:
        axes[1].plot(figs["ring"], figs["mean_correction_m"].astype(float) * 100.0, "o-", color="tab:green",
                     label="translation [cm]")
    if "mean_correction_deg" in figs.columns:
        axes[1].plot(figs["ring"], figs["mean_correction_deg"].astype(float), "s--", color="tab:purple",
                     label="rotation [deg]")
    axes[1].legend(fontsize=8)
    axes[1].set_title("mean pose correction by tracking")
    # (c) re-solves: which rings re-solved the whole graph, and the running count
    if "resolved" in figs.columns:
        res = np.array([bool(v) for v in figs["resolved"]])   # None (not recorded) counts as no re-solve
        axes[2].bar(figs["ring"], res.astype(int), color="tab:cyan", label="re-solved in this ring")
        axes[2].plot(figs["ring"], np.cumsum(res), "o-", color="k", label="re-solves so far")
        axes[2].legend(fontsize=8)
    else:
        notes.append("re-solves: n/a (the splat.ring figures have no 'resolved')")
    axes[2].set_title("graph re-solves (3DGS priors)")
    # (d) Gaussians after each ring (ring 0 = the seed)
    gx = ([0] if "gaussians" in seed else []) + figs["ring"].tolist()
    gy = ([seed["gaussians"]] if "gaussians" in seed else []) + (figs["gaussians"].tolist()
                                                                 if "gaussians" in figs.columns else [])
    if len(gx) == len(gy) and gy:
        axes[3].plot(gx, gy, "o-", color="tab:brown")
    axes[3].set_title("Gaussians in the map after the ring")
    from matplotlib.ticker import MaxNLocator

    for ax in axes:
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_xlabel("ring")
        ax.grid(alpha=0.3)
    _save(fig, ctx.image("rings.png"))
    cols = [c for c in ("ring", "state", "frames", "refined", "rejected", "mean_correction_m", "mean_correction_deg",
                        "resolved", "priors", "added", "pruned", "gaussians", "mean_l1", "frontier_sigma_pos_m",
                        "seed_sigma_pos_m", "steps") if c in figs.columns]
    body = _img("img/rings.png", "per-ring curves") + _df_table(figs[cols])
    return Section(sid, title, body + _notes(notes))


@_titled("renders", "Renders next to frames")
def _renders(ctx: ReportContext) -> Section:
    sid, title = "renders", "Renders next to frames"
    er = ctx.arts.get("evaluate_render")
    if er is None:
        return Section(sid, title, na=ctx.why_missing("evaluate_render"))
    ex = sorted(p for p in er.path("examples").glob("*.png")) if er.path("examples").is_dir() else []
    if not ex:
        return Section(sid, title, na=f"{er.path('examples')} has no PNG (evaluate_render.examples_per_ring is 0?)")
    frames = formats.read_table(er.path("frames.parquet")) if er.path("frames.parquet").is_file() else None
    by_stem = {}
    if frames is not None:
        for r in frames.itertuples(index=False):
            by_stem[Path(str(r.name)).stem] = r
    shown: dict[int, int] = {}
    cards = []
    for p in ex:
        m = re.match(r"ring(\d+)_(.+)\.png$", p.name)
        ring, stem = (int(m.group(1)), m.group(2)) if m else (-1, p.stem)
        if shown.get(ring, 0) >= RENDERS_PER_RING:
            continue
        shown[ring] = shown.get(ring, 0) + 1
        rel = f"renders/{p.name}"
        shutil.copyfile(p, ctx.image(rel))
        r = by_stem.get(stem)
        cap = f"ring {ring}, frame {stem}"
        if r is not None:
            cap += (f": PSNR {_fmt(r.psnr_db, 2)} dB, SSIM {_fmt(r.ssim, 3)}"
                    + (" (held out)" if bool(r.heldout) else " (trained)"))
        cards.append(_img(f"img/{rel}", cap, caption=cap))
    body = "<p>Each image: the rectified frame | the final map rendered at the final pose | |error| " \
           "(normalised to its maximum).</p>" + "".join(cards)
    return Section(sid, title, body)


@_titled("beta", "Uncertainty β (distractors)")
def _beta(ctx: ReportContext) -> Section:
    """β maps the loop saved per ring (frame | β), and evaluate_render's distractor figures."""
    sid, title = "beta", "Uncertainty β (distractors)"
    sp = ctx.stage("splat").get("figures") or {}
    mode = sp.get("uncertainty")
    if mode is not None and str(mode).startswith("n/a"):
        return Section(sid, title, na=str(mode))
    store = ArtifactStore(ctx.workdir)
    items = [("splat.seed", ctx.stage("splat.seed"))] + [
        ("splat.ring", r) for r in ctx.stage("splat.ring").get("per_item") or []]
    cards = []
    for stage_name, rec in items:
        key, figs = rec.get("key"), rec.get("figures") or {}
        for rel in figs.get("beta_examples") or []:
            src = store.artifact_dir(stage_name, key) / rel if key else None
            if src is None or not src.is_file():
                continue
            name = f"beta/{Path(rel).name}"
            shutil.copyfile(src, ctx.image(name))
            cap = f"{stage_name} {rec.get('item') or 'ring-000'}: frame | β ({Path(rel).stem})"
            cards.append(_img(f"img/{name}", cap, caption=cap))
    if mode is None and not cards:
        return Section(sid, title, na="no β in this run (no splat figure names the uncertainty features, and no "
                                      "splat.seed / splat.ring artifact holds a β map)")
    er = ctx.stage("evaluate_render").get("figures") or {}
    rows = [("features", mode or "n/a (the splat stage did not finish)"), ("β MLP steps", sp.get("beta_steps")), ("β loss (last 50 steps)", sp.get("beta_loss"))]
    rows += [(k, er.get(k)) for k in ("beta_auc", "beta_mean_distractor", "beta_mean_static", "psnr_static_db",
                                      "psnr_static_heldout_db", "distractor_pixel_frac") if k in er]
    body = _kv_table(rows) + ("<p>β colour scale: from uncertainty.beta_min (dark) to the frame's largest β "
                              "(bright).</p>" + "".join(cards) if cards else _notes(["no β map was saved "
                                                                                      "(uncertainty.examples_per_ring is 0?)"]))
    return Section(sid, title, body)


@_titled("depth", "Depth maps")
def _depth(ctx: ReportContext) -> Section:
    sid, title = "depth", "Depth maps"
    md = ctx.arts.get("monodepth")
    if md is None:
        return Section(sid, title, na=ctx.why_missing("monodepth"))
    t = formats.read_table(md.path("frames.parquet"))
    ok = t[t["ok"].astype(bool) & (t["depth"].astype(str) != "")]
    if not len(ok):
        return Section(sid, title, na=f"no frame of {md.path('frames.parquet')} has a depth map")
    pick = ok.iloc[np.unique(np.linspace(0, len(ok) - 1, min(DEPTH_FRAMES, len(ok))).round().astype(int))]
    from flows.present.export import rectified_frames

    _, crops, _ = rectified_frames(ctx.arts)
    maps = []
    for r in pick.itertuples(index=False):
        d = np.asarray(formats.read_exr(md.path(str(r.depth))), float)
        if str(r.mask) and md.path(str(r.mask)).is_file():
            mask = formats.read_png(md.path(str(r.mask)))
            mask = (mask[..., 0] if mask.ndim == 3 else mask) > 0
            if mask.shape == d.shape:
                d = np.where(mask, d, np.nan)
        d = np.where(d > 0, d, np.nan)
        maps.append((str(r.name), d, crops.get(str(r.name))))
    vals = np.concatenate([m[1][np.isfinite(m[1])] for m in maps]) if maps else np.array([])
    if not len(vals):
        return Section(sid, title, na="the chosen depth maps have no valid pixel")
    lo, hi = np.percentile(vals, [1, 99])
    fig = _figure(7.2, 2.0 * len(maps) + 0.4)
    for k, (name, d, crop) in enumerate(maps):
        a0 = fig.add_subplot(len(maps), 2, 2 * k + 1)
        if crop is not None:
            a0.imshow(formats.read_png(crop))
        else:
            a0.text(0.5, 0.5, "no rectified frame", ha="center", va="center", transform=a0.transAxes)
        a0.set_title(Path(name).stem, fontsize=8)
        a1 = fig.add_subplot(len(maps), 2, 2 * k + 2)
        im = a1.imshow(np.ma.masked_invalid(d), cmap="turbo", vmin=lo, vmax=hi)
        a1.set_title(f"depth [m]: median {np.nanmedian(d):.2f}", fontsize=8)
        fig.colorbar(im, ax=a1, fraction=0.046, pad=0.02)
        for a in (a0, a1):
            a.set_xticks([])
            a.set_yticks([])
    _save(fig, ctx.image("depth.png"))
    src = md.figures.get("depth_source") or md.figures.get("model_source")
    rows = [("frames with a depth map", f"{len(ok)} of {len(t)}"), ("depth source", _fmt(src)),
            ("colour scale", f"{lo:.2f} .. {hi:.2f} m (1st-99th percentile of the maps shown); "
                             "masked pixels are blank")]
    ed = ctx.arts.get("evaluate_depth")
    if ed is not None:
        rows.append(("AbsRel / δ1 (evaluate_depth)", f"{_fmt(ed.figures.get('absrel'))} / "
                                                     f"{_fmt(ed.figures.get('delta1'))}"))
        rows.append(("AbsRel of the baselines: DVL plane / the plane anchored to the reference points (no network)",
                     f"{_fmt(ed.figures.get('absrel_plane'))} / {_fmt(ed.figures.get('absrel_reference_plane'))}"))
    return Section(sid, title, _img("img/depth.png", "depth maps") + _kv_table(rows))


def hillshade(dem: np.ndarray, gsd_m: float, azimuth_deg: float = 315.0, altitude_deg: float = 45.0,
              z_factor: float = 1.0) -> np.ndarray:
    """Shaded relief in [0, 1] of a north-up DEM (NaN = nodata), as ``gdaldem hillshade`` computes
    it: Horn's (1981) 3x3 gradient, Lambertian shading by a sun at ``azimuth_deg`` (clockwise from
    north, 315 = north-west) and ``altitude_deg`` above the horizon; NaN where a neighbour is."""
    z = np.pad(np.asarray(dem, np.float64) * z_factor, 1, mode="edge")
    a, b, c = z[:-2, :-2], z[:-2, 1:-1], z[:-2, 2:]     # the row above (north)
    d, f = z[1:-1, :-2], z[1:-1, 2:]
    g, h, i = z[2:, :-2], z[2:, 1:-1], z[2:, 2:]        # the row below (south)
    dzdx = ((c + 2 * f + i) - (a + 2 * d + g)) / (8 * gsd_m)    # towards east
    dzdy = ((a + 2 * b + c) - (g + 2 * h + i)) / (8 * gsd_m)    # towards north
    az, alt = np.radians(azimuth_deg), np.radians(altitude_deg)
    light = np.array([np.sin(az) * np.cos(alt), np.cos(az) * np.cos(alt), np.sin(alt)])
    shade = (-dzdx * light[0] - dzdy * light[1] + light[2]) / np.sqrt(1 + dzdx ** 2 + dzdy ** 2)
    shade[~np.isfinite(dem)] = np.nan       # Horn's kernel skips the centre: a hole stays a hole
    return np.clip(shade, 0.0, 1.0)


PRODUCT_FIGURES = (("DEM RMSE against truth [m]", "dem_rmse_m"), ("DEM bias (DEM - truth) [m]", "dem_bias_m"),
                   ("DEM |error| 95th percentile [m]", "dem_abs_p95_m"), ("DEM cells evaluated", "dem_cells"),
                   ("site rugosity (map)", "site_rugosity"), ("site rugosity (truth, same grid)", "site_rugosity_truth"),
                   ("site rugosity relative error", "site_rugosity_rel_error"),
                   ("per-cell rugosity RMSE / MAE", ("rugosity_cell_rmse", "rugosity_cell_mae")),
                   ("orthomosaic PSNR vs truth albedo [dB] (per-channel gain)", "ortho_psnr_db"),
                   ("orthomosaic PSNR without gains [dB]", "ortho_psnr_nogain_db"),
                   ("valid fraction (coverage >= min_coverage)", "valid_fraction"))
PRODUCTS_MAX_PX = 900    # the pictures are decimated to at most this many cells a side


@_titled("products", "Reef products: orthomosaic, DEM, rugosity")
def _products(ctx: ReportContext) -> Section:
    """The orthomosaic, the hillshaded DEM and the rugosity map of the products stage, with
    evaluate_products' figures against the truth rasters."""
    from flows.nodes.evaluate_products import read_raster

    sid, title = "products", "Reef products: orthomosaic, DEM, rugosity"
    pr = ctx.arts.get("products")
    if pr is None:
        return Section(sid, title, na=ctx.why_missing("products"))
    meta = _read_json(pr.path("products.json")) or {}
    dem, tf = read_raster(pr.path("dem.tif"))
    ortho, _ = read_raster(pr.path("orthomosaic.tif"))
    rug, rtf = read_raster(pr.path("rugosity.tif"))
    H, W = dem.shape
    gsd = float(tf[1])
    step = max(1, int(np.ceil(max(H, W) / PRODUCTS_MAX_PX)))
    ext = (tf[0], tf[0] + W * gsd, tf[3] - H * gsd, tf[3])          # left, right, bottom, top [m]
    rext = (rtf[0], rtf[0] + rug.shape[1] * rtf[1], rtf[3] - rug.shape[0] * rtf[1], rtf[3])
    hs = hillshade(dem[::step, ::step], gsd * step)
    fig = _figure(12.0, 4.4)
    a0, a1, a2 = (fig.add_subplot(1, 3, k) for k in (1, 2, 3))
    rgba = np.nan_to_num(ortho[::step, ::step], nan=0.0) / 255.0
    a0.imshow(rgba if rgba.shape[-1] == 4 else rgba[..., :3], extent=ext, interpolation="nearest")
    a0.set_title(f"orthomosaic ({gsd * 1000:.1f} mm cells)", fontsize=9)
    a1.imshow(np.ma.masked_invalid(hs), cmap="gray", vmin=0, vmax=1, extent=ext,
              interpolation="nearest")
    fin = dem[np.isfinite(dem)]
    rng = f"z {fin.min():.2f} .. {fin.max():.2f} m" if len(fin) else "no valid height"
    a1.set_title(f"DEM, hillshade (sun 315°, 45°): {rng}", fontsize=9)
    ok = rug[np.isfinite(rug)]
    vmin, vmax = (float(np.percentile(ok, 1)), float(np.percentile(ok, 99))) if len(ok) else (1.0, 1.1)
    im = a2.imshow(np.ma.masked_invalid(rug), cmap="viridis", vmin=vmin, vmax=max(vmax, vmin + 1e-3), extent=rext,
                   interpolation="nearest")
    fig.colorbar(im, ax=a2, fraction=0.046, pad=0.03, label="chain-and-tape ratio")
    a2.set_title(f"rugosity per {_fmt(meta.get('rugosity_cell_m'))} m cell (Risk 1972)", fontsize=9)
    for a in (a0, a1, a2):
        a.plot([0], [0], marker="+", color="red", markersize=8)      # the tag
        a.set_xlabel("x [m] (tag frame)", fontsize=8)
        a.tick_params(labelsize=7)
    a0.set_ylabel("y [m]", fontsize=8)
    _save(fig, ctx.image("products.png"))
    ev = ctx.arts.get("evaluate_products")
    figs = ev.figures if ev is not None else {}
    pics = _img("img/products.png", "orthomosaic, hillshaded DEM, rugosity map")
    if ev is not None and ev.path("dem_error.tif").is_file():
        err, etf = read_raster(ev.path("dem_error.tif"))
        err = err[::step, ::step]
        e_ok = np.abs(err[np.isfinite(err)])
        lim = float(np.percentile(e_ok, 99)) if len(e_ok) else 0.05
        fig = _figure(6.0, 4.6)
        ax = fig.add_subplot(1, 1, 1)
        im = ax.imshow(np.ma.masked_invalid(err), cmap="RdBu_r", vmin=-max(lim, 1e-3), vmax=max(lim, 1e-3),
                       extent=ext, interpolation="nearest")
        fig.colorbar(im, ax=ax, fraction=0.046, pad=0.03, label="DEM - truth [m]")
        ax.plot([0], [0], marker="+", color="black", markersize=8)
        ax.set_title("DEM error against truth/heightfield.tif", fontsize=9)
        ax.set_xlabel("x [m] (tag frame)", fontsize=8)
        ax.set_ylabel("y [m]", fontsize=8)
        ax.tick_params(labelsize=7)
        _save(fig, ctx.image("products_dem_error.png"))
        pics += _img("img/products_dem_error.png", "DEM error map",
                     caption="DEM - truth on the cells the figures use (colour scale: ±99th percentile of |error|)")
    rows: list[tuple[str, Any]] = [("grid", f"{W} x {H} cells of {gsd * 1000:.1f} mm"
                                           + (f", pictures decimated by {step}" if step > 1 else "")),
                                   ("site surface-area ratio (Jenness 2004)", _fmt(meta.get("site_surface_area_ratio"))),
                                   ("UTM", f"EPSG:{meta['utm_epsg']}" if meta.get("utm_epsg") else
                                    "n/a (survey.yaml gives no tag latitude/longitude)")]
    if ev is None:
        rows.append(("evaluation", ctx.why_missing("evaluate_products")))
    else:
        for label, key in PRODUCT_FIGURES:
            keys = key if isinstance(key, tuple) else (key,)
            rows.append((label, " / ".join(_fmt(figs.get(k)) for k in keys)))
    notes = ["The DEM is each cell's expected height of the first surface along the vertical; the hillshade is "
             "gdaldem's (Horn 1981 gradient, Lambertian sun). The red + is the tag. The orthomosaic PSNR compares "
             "sRGB encodings after one least-squares gain per channel (exposure and white balance are not "
             "recoverable from the survey): it rates the pattern, not absolute colour."]
    return Section(sid, title, pics + _kv_table(rows) + _notes(notes))


@_titled("walltimes", "Wall times")
def _walltimes(ctx: ReportContext) -> Section:
    store = ArtifactStore(ctx.workdir)
    rows = []
    for name, s in ctx.status["stages"].items():
        computed = computed_wall_s(store, name, s)
        timings = s.get("timings") or {}
        rows.append({"stage": name, "state": stage_state(s), "this run [s]": s.get("wall_s"),
                     "when computed [s]": computed if computed is not None else "n/a (no artifact)",
                     "timings [s]": ", ".join(f"{k}={_fmt(v)}" for k, v in timings.items()) or ""})
    if not rows:
        return Section("walltimes", "Wall times", na=f"run {ctx.run_id} journalled no stage")
    df = pd.DataFrame(rows)
    plot = ""
    comp = [(r["stage"], float(r["when computed [s]"])) for r in rows if isinstance(r["when computed [s]"], float)
            and r["when computed [s]"] > 0]
    if comp:  # the stages by the time their artifacts took, longest on top
        comp.sort(key=lambda x: x[1])
        fig = _figure(6.4, 0.9 + 0.22 * len(comp))
        ax = fig.add_subplot(1, 1, 1)
        ax.barh(range(len(comp)), [v for _, v in comp], color="#4c72b0")
        ax.set_yticks(range(len(comp)), [n for n, _ in comp], fontsize=7)
        ax.set_xscale("log")
        ax.set_xlabel("wall time when computed [s] (log scale)")
        ax.grid(alpha=0.3, axis="x")
        _save(fig, ctx.image("walltimes.png"))
        plot = _img("img/walltimes.png", "wall time per stage")
    body = plot + _df_table(df) + _notes([
        "this run: the journal's wall time (a cached stage costs only its lookup); when computed: the wall time "
        "the artifact this run used was computed in (its manifest; for stages mapped over frames or rings, the "
        "sum over the items); timings: the phases a stage measured (never part of a cache key).",
        f"run total: {_fmt(ctx.status.get('wall_s'))} s"])
    return Section("walltimes", "Wall times", body)


@_titled("warnings", "Warnings")
def _warnings(ctx: ReportContext) -> Section:
    groups: list[tuple[str, pd.DataFrame]] = []

    def add(title: str, rows: list[dict]) -> None:
        if rows:
            groups.append((title, pd.DataFrame(rows)))

    st = ctx.status["stages"]
    add("stage failures, skips and interruptions",
        [{"stage": n, "state": s["state"], "why": s.get("error") or s.get("reason") or
          ("started, never finished (the process died)" if s["state"] == "interrupted" else
           "planned, never started" if s["state"] == "pending" else "")}
         for n, s in st.items() if s["state"] in ("failed", "skipped", "interrupted", "pending")])
    from flows.runs import read_events

    add("run warnings", [{"stage": e.get("stage"), "warning": e.get("message")}
                         for e in read_events(ctx.workdir / "runs" / ctx.run_id) if e.get("event") == "warning"])
    add("failed items (frames, rings)",
        [{"stage": e.get("stage"), "item": e.get("item"), "error": e.get("error")}
         for e in read_events(ctx.workdir / "runs" / ctx.run_id) if e.get("event") == "failed" and e.get("item")])
    bad = []
    for name in ("develop", "rectify", "landmark"):
        for f in (st.get(name, {}).get("figures") or {}).get("failed") or []:
            if isinstance(f, dict):
                bad.append({"stage": name, "frame": f.get("name"), "reason": f.get("reason")})
    for name, file, flag in (("monodepth", "frames.parquet", "ok"), ("rings", "rings.parquet", "usable")):
        m = ctx.arts.get(name)
        if m is not None and m.path(file).is_file():
            t = formats.read_table(m.path(file))
            if flag in t.columns and "reason" in t.columns:
                for r in t[~t[flag].astype(bool)].itertuples(index=False):
                    if str(r.reason).startswith(NOT_KEYFRAME):     # a choice (rings.keyframe_every), not a fault
                        continue
                    bad.append({"stage": name, "frame": str(r.name), "reason": str(r.reason) or "(no reason given)"})
    add("bad frames", bad)
    rej = []
    lm = ctx.arts.get("landmark")
    if lm is not None and lm.path("frames.parquet").is_file():
        t = formats.read_table(lm.path("frames.parquet"))
        if "status" in t.columns:
            for r in t[~t["status"].isin(["detected", "not_found", "failed"])].itertuples(index=False):
                rej.append({"stage": "landmark", "frame": str(r.name), "status": str(r.status),
                            "detail": str(getattr(r, "detail", ""))})
    g = ctx.arts.get("graph")
    if g is not None and g.path("tags.parquet").is_file():
        t = formats.read_table(g.path("tags.parquet"))
        if "outlier" in t.columns:
            for r in t[t["outlier"].astype(bool)].itertuples(index=False):
                rej.append({"stage": "graph", "frame": str(r.name), "status": "outlier",
                            "detail": f"Mahalanobis² {float(r.mahalanobis2):.1f} beyond the graph's χ² gate"})
    add("rejected tag detections", rej)
    add("frames tracking rejected (ReefMapGS)", _tracking_rejections(ctx))
    add("rejected or missing inputs (counts)",
        [{"stage": n, "figure": k, "value": v} for n, s in st.items() for k, v in (s.get("figures") or {}).items()
         if REJECTION_FIGURE.search(k) and isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0])
    na = []
    for n, s in st.items():
        for k, v in (s.get("figures") or {}).items():
            if v is None or (isinstance(v, str) and v.startswith("n/a")):
                na.append({"stage": n, "figure": k, "value": v if v is not None else "n/a (the stage gave no value)"})
    add("n/a metrics", na)
    add("missing artifacts", [{"stage": n, "why": w} for n, w in ctx.arts.missing.items()
                              if st.get(n, {}).get("state") not in ("done", "cached")]   # mapped: items only
        + [{"stage": "trajectories", "why": m} for m in ctx.traj_missing])
    if not groups:
        return Section("warnings", "Warnings", "<p>No warning: every stage finished, no frame was rejected and "
                                               "every metric has a value.</p>")
    toc = "<ul>" + "".join(f"<li>{_e(t)}: {len(df)}</li>" for t, df in groups) + "</ul>"
    body = toc + "".join(_details(f"{t} ({len(df)})", _df_table(df), open_=len(df) <= 20) for t, df in groups)
    return Section("warnings", "Warnings", body)


@_titled("figures", "Figures of every stage")
def _figures(ctx: ReportContext) -> Section:
    parts = []
    for name, s in ctx.status["stages"].items():
        figs = s.get("figures") or {}
        rows = [(k, _fmt_figure(v)) for k, v in figs.items()]
        inner = _kv_table(rows) if rows else "<p class='na'>n/a (no figure: " + _e(stage_state(s)) + ")</p>"
        per = s.get("per_item") or []
        if per:
            inner += f"<p>{len(per)} items: {_e(json.dumps(s.get('items', {})))}</p>"
            if len(per) <= MAX_ITEM_ROWS:
                df = pd.DataFrame([{"item": r["item"], "state": r["state"],
                                    **{k: _fmt_figure(v) for k, v in (r.get("figures") or {}).items()}} for r in per])
                inner += _details(f"per-item figures of {name}", _df_table(df), open_=False)
            else:
                inner += (f"<p>per-item figures of the {len(per)} items: <code>reefmap status --json --run "
                          f"{_e(ctx.run_id)}</code> or <code>reefmap export --format parquet</code></p>")
        parts.append(_details(f"{name}: {stage_state(s)}", inner, open_=False))
    if not parts:
        return Section("figures", "Figures of every stage", na=f"run {ctx.run_id} journalled no stage")
    return Section("figures", "Figures of every stage", "".join(parts))


SECTIONS = (_overview, _trajectories, _uncertainty, _rings, _renders, _beta, _depth, _products, _walltimes, _warnings,
            _figures)


def _tracking_rejections(ctx: ReportContext) -> list[dict]:
    store = ArtifactStore(ctx.workdir)
    out = []
    for r in ctx.stage("splat.ring").get("per_item") or []:
        if not r.get("key"):
            continue
        p = store.artifact_dir("splat.ring", r["key"]) / "tracks.parquet"
        if not p.is_file():
            continue
        t = formats.read_table(p)
        if "accepted" in t.columns:
            for row in t[~t["accepted"].astype(bool)].itertuples(index=False):
                out.append({"ring": r["item"], "frame": str(row.name),
                            "reason": str(getattr(row, "reason", "")) or "(no reason given)"})
    return out


def computed_wall_s(store: ArtifactStore, name: str, s: dict) -> float | None:
    """The wall time the artifact(s) the run used took to compute (manifests' wall_s)."""
    total, found = 0.0, False
    keys = ([s["key"]] if s.get("key") else []) + [r["key"] for r in s.get("per_item") or [] if r.get("key")]
    for key in keys:
        m = _read_json(store.artifact_dir(name, key) / "manifest.json")
        if m is not None and isinstance(m.get("wall_s"), (int, float)):
            total += float(m["wall_s"])
            found = True
    return round(total, 3) if found else None


# -- HTML -----------------------------------------------------------------------------------
CSS = """
body{font-family:system-ui,-apple-system,'Segoe UI',Roboto,sans-serif;margin:0 auto;max-width:1100px;
padding:0 1.2em 3em;color:#1b1f24;line-height:1.4}
h1{font-size:1.5em;margin:.8em 0 .2em}h2{font-size:1.2em;border-bottom:1px solid #ccd;padding-bottom:.2em;
margin-top:1.6em}
nav{background:#f3f5f8;padding:.5em .8em;border-radius:6px;font-size:.9em}nav a{margin-right:1em}
table{border-collapse:collapse;font-size:.85em;margin:.5em 0}td,th{border:1px solid #d6dae0;padding:.2em .5em;
text-align:left;vertical-align:top}th{background:#f3f5f8}td.num{text-align:right;font-variant-numeric:tabular-nums}
.na{color:#8a4b00;background:#fff6e6;padding:.4em .6em;border-left:3px solid #e0a040}
figure{margin:.6em 0;display:inline-block;max-width:100%}figure img,img.plot{max-width:100%;height:auto}
figcaption{font-size:.8em;color:#444}details{margin:.3em 0}summary{cursor:pointer}
.notes{font-size:.85em;color:#444}code{background:#f3f5f8;padding:0 .2em}
"""


def render_page(ctx: ReportContext, sections: list[Section], elapsed_s: float) -> str:
    title = f"ReefMapGS report: run {ctx.run_id}"
    nav = "<nav>" + "".join(f'<a href="#{s.id}">{_e(s.title)}</a>' for s in sections) + "</nav>"
    body = []
    for s in sections:
        content = f'<p class="na">n/a ({_e(s.na)})</p>' if s.na is not None else s.body
        body.append(f'<section id="{s.id}"><h2>{_e(s.title)}</h2>{content}</section>')
    foot = (f"<p class='notes'>Written by <code>reefmap report</code> from {_e(str(ctx.workdir))} "
            f"in {elapsed_s:.2f} s.</p>")
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{_e(title)}</title><style>{CSS}</style></head><body>"
            f"<h1>{_e(title)}</h1>{nav}{''.join(body)}{foot}</body></html>\n")


def _e(x: Any) -> str:
    return html.escape(str(x), quote=True)


def _img(src: str, alt: str, caption: str | None = None) -> str:
    img = f'<img class="plot" src="{_e(src)}" alt="{_e(alt)}">'
    return f"<figure>{img}<figcaption>{_e(caption)}</figcaption></figure>" if caption else f"<figure>{img}</figure>"


def _kv_table(rows: list[tuple[str, Any]]) -> str:
    return "<table>" + "".join(f"<tr><th>{_e(k)}</th><td>{_e(v)}</td></tr>" for k, v in rows) + "</table>"


def _df_table(df: pd.DataFrame) -> str:
    head = "".join(f"<th>{_e(c)}</th>" for c in df.columns)
    rows = []
    for r in df.itertuples(index=False):
        cells = []
        for v in r:
            num = isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)
            cells.append(f'<td class="num">{_e(_fmt(v))}</td>' if num else f"<td>{_e(_fmt(v))}</td>")
        rows.append("<tr>" + "".join(cells) + "</tr>")
    return f"<table><tr>{head}</tr>{''.join(rows)}</table>"


def _details(summary: str, inner: str, open_: bool) -> str:
    return f"<details{' open' if open_ else ''}><summary>{_e(summary)}</summary>{inner}</details>"


def _notes(lines: list[str]) -> str:
    return "".join(f"<p class='notes'>{_e(n)}</p>" for n in lines if n)


def _fmt(v: Any, digits: int = 4) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, (bool, np.bool_)):
        return str(bool(v))
    if isinstance(v, (float, np.floating)):
        if not np.isfinite(v):
            return "n/a"
        return f"{float(v):.{digits}g}" if abs(v) < 1e-3 or abs(v) >= 1e6 else f"{round(float(v), digits)}"
    return str(v)


def _fmt_figure(v: Any) -> str:
    if isinstance(v, (list, dict)):
        return json.dumps(v, default=str)
    return _fmt(v)


def _read_json(p: Path) -> dict | None:
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError):
        return None
