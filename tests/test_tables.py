"""reefmap tables: the matrix, Tables I-III from (faked) run summaries and artifacts, n/a with
reasons, ranks, provenance, and byte-identical files from a fully cached rerun."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from conftest import ROOT
from flows.present import tables as T
from flows.config import load_config
from storage import formats
from storage.errors import ConfigError
from storage.store import ArtifactStore

SPEC = T.TablesSpec()
MAIN = f"table2:{SPEC.reefmapgs}"


class FakeWorkdir:
    """Artifacts published in a real store and journals of the runs that computed them."""

    def __init__(self, root: Path):
        self.root = root
        self.store = ArtifactStore(root)
        self.n = 0

    def artifact(self, run_id: str, stage: str, figures: dict, wall_s: float, timings: dict | None = None,
                 files: dict[str, pd.DataFrame] | None = None, item: str | None = None) -> str:
        self.n += 1
        key = f"{stage.replace('.', '')}{self.n:04d}"
        with self.store.staging(stage, key) as tmp:
            for name, df in (files or {}).items():
                formats.write_table(tmp / name, df)
            self.store.publish(tmp, stage=stage, key=key, inputs={}, config={}, code_version="t", figures=figures,
                               wall_s=wall_s, item=item, timings=timings)
        d = self.root / "runs" / run_id
        d.mkdir(parents=True, exist_ok=True)
        with open(d / "events.jsonl", "a") as f:
            f.write(json.dumps({"stage": stage, "event": "done", "key": key, "item": item}) + "\n")
        return key


def fake_runs(root: Path, splat_missing: bool = False) -> tuple[dict[str, dict], FakeWorkdir]:
    """Summaries of the tables' runs: first computed (state done), as a first `reefmap tables` leaves them."""
    w = FakeWorkdir(root)
    cfg = load_config(ROOT / "configs" / "paper-tables.yaml").model_dump(mode="json")

    def ev(run, graph_ate):
        return w.artifact(run, "evaluate_trajectory", {
            "reference.path_length_m": 40.123, "reference.matched": 149, "truth.matched": 149, "ekf.path_length_m": 41.5, "graph.path_length_m": 40.2,
            "ekf.ate_m": 0.31, "ekf.ate_truth_m": 0.3, "graph.ate_m": graph_ate, "graph.ate_truth_m": graph_ate + 0.01,
            "graph.ate_tag_frame_truth_m": graph_ate + 0.2},
            0.5)

    summaries = {}
    for label, run_id, g in (("gtsam-paper", "r1", 0.144), ("gtsam-ours", "r2", 0.047)):
        k = ev(run_id, g)
        summaries[label] = {"run_id": run_id, "state": "done", "config": {**cfg, "graph": {"x": label}},
                            "stages": {"evaluate_trajectory": {"state": "done", "key": k, "figures":
                                                               w.store.lookup("evaluate_trajectory", k).figures}}}
    for i, row in enumerate(SPEC.table2):
        run_id = f"r{3 + i}"
        stages = {}

        def add(stage, figures, wall, timings=None, files=None, per_item=()):
            k = w.artifact(run_id, stage, figures, wall, timings, files)
            items = [{"item": it, "key": w.artifact(run_id, stage, {}, wt, item=it)} for it, wt in per_item]
            stages[stage] = {"state": "done", "key": k, "figures": figures, **({"per_item": items} if items else {})}

        if row.name == SPEC.reefmapgs:   # the full pipeline with its wall times
            for s in T.METHODS["ReefMapGS"]:
                if s == "splat":
                    continue
                if s == "splat.ring":   # a stage of items only (one per ring), no aggregate artifact
                    items = [{"item": f"ring-00{k}", "key": w.artifact(run_id, s, {}, 4.0, item=f"ring-00{k}")}
                             for k in (1, 2)]
                    stages[s] = {"state": "done", "key": None, "figures": {}, "per_item": items}
                    continue
                add(s, {}, 1.0, {"frames_per_s": 45.0} if s == "monodepth" else None,
                    per_item=[("f1", 2.0), ("f2", 3.0)] if s == "develop" else ())
            add("baseline.colmap", {"ate_m": 0.09, "ate_truth_m": "n/a (COLMAP registered 2 of 149 frames)",
                                    "path_length_m": 39.0}, 100.0, {"extract_s": 20.0, "match_s": 60.0, "map_s": 20.0})
        xyz = np.c_[np.arange(5.0), np.zeros(5), np.zeros(5)]
        if not (splat_missing and row.name == SPEC.reefmapgs):
            add("splat", {"ate_m": 0.02 + 0.01 * i, "ate_truth_m": 0.03 + 0.01 * i, "ate_tag_frame_truth_m": 0.1 + 0.01 * i},
                50.0,
                files={"trajectory.parquet": pd.DataFrame(xyz, columns=["x", "y", "z"])})
        else:
            stages["splat"] = {"state": "failed", "error": "StageError: rings: none of the frames is usable"}
        add("evaluate_render", {"psnr_db": 20.0 + i, "ssim": 0.5 + 0.05 * (i % 3), "lpips": "n/a (no weights)",
                                "psnr_heldout_db": 18.0 + i, "ssim_heldout": 0.4, "lpips_heldout": "n/a (no weights)",
                                "psnr_heldout_tracked_db": 18.5 + i}, 5.0)
        add("evaluate_products", {"dem_rmse_m": 0.02 + 0.001 * i, "dem_bias_m": -0.004, "valid_fraction": 0.9,
                                  "site_rugosity_rel_error": 0.01 * i, "rugosity_cell_rmse": 0.005,
                                  "ortho_psnr_db": "n/a (no truth/albedo.tif)" if i == 0 else 20.0 + i}, 2.0)
        poses = next(o.split("=")[1] for o in row.set if o.startswith("splat.poses="))
        summaries[f"table2:{row.name}"] = {"run_id": run_id, "state": "done", "stages": stages,
                                           "config": {**cfg, "splat": {**cfg["splat"], "poses": poses}}}
    return summaries, w


def cached(summaries: dict[str, dict]) -> dict[str, dict]:
    """The same runs as a second `reefmap tables` records them: every stage cached, 0 s, new run ids."""
    out = {}
    for label, s in summaries.items():
        st = {n: {**v, "state": "cached" if v["state"] == "done" else v["state"], "wall_s": 0.0}
              for n, v in s["stages"].items()}
        out[label] = {**s, "run_id": "again-" + s["run_id"], "stages": st}
    return out


def _table(tables, name):
    return next(t for t in tables if t.name == name)


def test_plan_runs_from_the_paper_config():
    runs, spec = T.plan_runs(ROOT / "configs" / "paper-tables.yaml", ["run.max_workers=1"])
    labels = [r.label for r in runs]
    assert labels[:2] == ["gtsam-paper", "gtsam-ours"] and len(labels) == 2 + len(spec.table2)
    paper, ours = runs[0].cfg, runs[1].cfg
    assert paper.run.until == ours.run.until == "evaluate_trajectory"
    assert not paper.graph.yaw_drift_correction and not paper.graph.depth_factors and not paper.graph.gravity_factors
    assert ours.graph.yaw_drift_correction and ours.graph.depth_factors and ours.graph.gravity_factors
    main = runs[labels.index(MAIN)].cfg
    assert main.splat.schedule == "incremental" and main.splat.reopt and main.baseline.colmap
    assert all(r.cfg.run.max_workers == 1 for r in runs)
    assert {(r.cfg.splat.poses, r.cfg.splat.init, r.cfg.splat.schedule, r.cfg.splat.reopt) for r in runs[2:]} \
        .__len__() == len(spec.table2)


def test_plan_runs_reports_bad_matrix_entries(tmp_path):
    p = tmp_path / "t.yaml"
    p.write_text("tables:\n  table2:\n    - name: x\n      set: [splat.poses=sideways]\n  reefmapgs: x\n")
    with pytest.raises(ConfigError, match="splat.poses"):
        T.plan_runs(p)
    p.write_text("tables:\n  reefmapgs: nosuchrow\n")
    with pytest.raises(ConfigError, match="nosuchrow"):
        T.plan_runs(p)
    p.write_text("tables:\n  bogus: 1\n")
    with pytest.raises(ConfigError, match="tables.bogus"):
        T.plan_runs(p)


def test_tables_values_na_reasons_ranks_and_provenance(tmp_path):
    summaries, _ = fake_runs(tmp_path)
    tabs = T.collect(tmp_path, summaries, SPEC, machine_text="2 cores usable, CPU test, GPU none")
    t1 = _table(tabs, "table1")
    rows = {r.cells["method"]: r for r in t1.rows}
    assert rows["GTSAM, the paper's factors only"].cells["ate_m"].value == 0.144
    assert rows["GTSAM with our additions"].cells["ate_m"].value == 0.047
    assert rows["GTSAM with our additions"].run_id == "r2" and rows["GTSAM, the paper's factors only"].run_id == "r1"
    assert rows["Reference"].cells["path_length_m"].value == 40.123
    assert rows["ReefMapGS"].cells["path_length_m"].value == 4.0          # from splat's trajectory.parquet
    assert rows["ReefMapGS"].cells["ate_m"].value == pytest.approx(0.07)   # the ReefMapGS row is the 6th of Table II
    colmap = rows["COLMAP (Sim(3)-aligned)"]
    assert colmap.cells["ate_truth_m"].value is None and "registered 2 of 149" in colmap.cells["ate_truth_m"].why
    # the error in the tag frame: the graph rows and the loop's; the others say why they have none
    assert rows["GTSAM with our additions"].cells["ate_tag_frame_truth_m"].value == pytest.approx(0.247)
    assert rows["ReefMapGS"].cells["ate_tag_frame_truth_m"].value == pytest.approx(0.15)
    assert "odometry's frame" in rows["EKF dead reckoning"].cells["ate_tag_frame_truth_m"].why
    assert colmap.cells["ate_tag_frame_truth_m"].value is None and colmap.cells["ate_tag_frame_truth_m"].why
    assert colmap.run_id == "r8" and colmap.config_digest == T.config_digest(summaries[MAIN]["config"])
    md = T.to_markdown(t1)
    # ATE vs reference, lower is better: GTSAM ours 0.047 best, ReefMapGS 0.07 second, COLMAP 0.09 third
    assert "**0.047**" in md and "<u>0.070</u>" in md and "*0.090*" in md
    assert "registered 2 of 149" in md and "the reference is what ATE is measured against" in md
    tex = T.to_latex(t1)
    assert r"\toprule" in tex and r"\textbf{0.047}" in tex and r"\underline{0.070}" in tex and r"\textit{0.090}" in tex
    t2 = _table(tabs, "table2")
    assert [r.cells["psnr_db"].value for r in t2.rows] == [20.0 + i for i in range(len(SPEC.table2))]
    assert all(r.cells["lpips"].value is None and "no weights" in r.cells["lpips"].why for r in t2.rows)
    assert [r.cells["psnr_heldout_tracked_db"].value for r in t2.rows] == [18.5 + i for i in range(len(SPEC.table2))]
    assert "PSNR held-out, tracked [dB]" in T.to_markdown(t2)
    assert r"\textbf{25.00}" in T.to_latex(t2)                            # PSNR: higher is better
    oracle = [r for r in t2.rows if "reference poses" in r.cells["configuration"]]
    assert oracle and all(r.cells["ate_m"].value is None and "oracle" in r.cells["ate_m"].why for r in oracle)
    assert all(r.cells["ate_truth_m"].value is not None for r in oracle)
    t3 = _table(tabs, "table3")
    w = {r.cells["item"]: r.cells["wall_s"].value for r in t3.rows}
    assert w["develop"] == 6.0                                             # aggregate 1 s + frames 2 s + 3 s
    assert w["COLMAP (total)"] == 1.0 + 6.0 + 1.0 + 100.0                  # ingest + develop + rectify + colmap
    assert w["  baseline.colmap: match_s"] == 60.0 and "  monodepth: frames_per_s" not in w
    assert w["splat.ring"] == 8.0                                          # two rings of 4 s
    assert w["ReefMapGS (total)"] == 11 * 1.0 + 6.0 + 8.0 + 50.0
    assert "2 cores usable, CPU test, GPU none" in T.to_markdown(t3)
    csv_text = T.to_csv(t1)
    assert csv_text.splitlines()[0].endswith("rank,run_id,config_digest,artifacts,notes")


def test_a_survey_with_truth_only_puts_the_graph_ate_under_truth(tmp_path):
    summaries, _ = fake_runs(tmp_path)
    st = summaries["gtsam-ours"]["stages"]["evaluate_trajectory"]
    st["figures"] = {"truth.matched": 149, "graph.ate_m": 0.05, "graph.path_length_m": 40.0}
    row = next(r for r in _table(T.collect(tmp_path, summaries, SPEC, "m"), "table1").rows
               if r.cells["method"] == "GTSAM with our additions")
    assert row.cells["ate_truth_m"].value == 0.05
    assert row.cells["ate_m"].value is None and "no reference" in row.cells["ate_m"].why


def test_a_failed_stage_is_na_with_its_error(tmp_path):
    summaries, _ = fake_runs(tmp_path, splat_missing=True)
    tabs = T.collect(tmp_path, summaries, SPEC, machine_text="m")
    rmg = next(r for r in _table(tabs, "table1").rows if r.cells["method"] == "ReefMapGS")
    assert rmg.cells["ate_m"].value is None and "none of the frames is usable" in rmg.cells["ate_m"].why
    w = next(r for r in _table(tabs, "table3").rows if r.cells["item"] == "ReefMapGS (total)").cells["wall_s"]
    assert w.value is None and "splat" in w.why


def test_a_cached_rerun_writes_byte_identical_tables(tmp_path):
    summaries, _ = fake_runs(tmp_path)
    files = T.write_tables(tmp_path, T.collect(tmp_path, summaries, SPEC, machine_text="m"))
    first = {p.name: p.read_bytes() for p in files}
    assert sorted(first) == sorted(f"table{i}.{e}" for i in (1, 2, 3, 4) for e in ("md", "tex", "csv"))
    # the rerun: every stage cached (wall 0 s in its summary), new run ids of its own
    again = T.collect(tmp_path, cached(summaries), SPEC, machine_text="m")
    files = T.write_tables(tmp_path, again)
    assert {p.name: p.read_bytes() for p in files} == first
    assert b"again-" not in first["table1.csv"] and b"r8" in first["table1.csv"]


def test_a_rerun_with_na_cells_writes_byte_identical_tables(tmp_path):
    """The n/a notes of a stage that failed, or is not in a run (baseline.colmap not planned), name the
    run's label, never its id: a second `reefmap tables` with nothing changed rewrites no byte."""
    summaries, _ = fake_runs(tmp_path, splat_missing=True)
    del summaries[MAIN]["stages"]["baseline.colmap"]
    files = T.write_tables(tmp_path, T.collect(tmp_path, summaries, SPEC, machine_text="m"))
    first = {p.name: p.read_bytes() for p in files}
    text = first["table1.md"].decode()
    assert "stage baseline.colmap is not in run " + MAIN + ": not planned" in text, text
    again = T.write_tables(tmp_path, T.collect(tmp_path, cached(summaries), SPEC, machine_text="m"))
    assert {p.name: p.read_bytes() for p in again} == first
    assert not any(b"again-" in b for b in first.values())


def test_execute_runs_every_planned_config_and_goes_on_after_a_failure(tmp_path):
    runs, _ = T.plan_runs(ROOT / "configs" / "paper-tables.yaml")
    seen = []

    def run_fn(survey, workdir, cfg, command):
        seen.append((cfg.run.until, cfg.splat.schedule, command[-1]))
        state = "failed" if len(seen) == 1 else "done"
        return {"run_id": f"x{len(seen)}", "state": state, "stages": {}, "exception": RuntimeError("x")}

    out = T.execute(tmp_path / "s", tmp_path / "w", runs, ["tables"], run_fn=run_fn)
    assert list(out) == [r.label for r in runs] and len(seen) == len(runs)
    assert out["gtsam-paper"]["state"] == "failed" and "exception" not in out["gtsam-paper"]
    assert seen[0][0] == "evaluate_trajectory" and seen[-1][2] == f"[tables {MAIN}]"


def test_cli_tables_is_wired():
    from flows.present.cli import build_parser

    a = build_parser().parse_args(["tables", "--survey", "s", "--workdir", "w", "--set", "run.max_workers=1"])
    assert a.func.__name__ == "cmd_tables" and a.set == ["run.max_workers=1"]


def test_make_tables_writes_the_report_of_the_reefmapgs_run(tmp_path, monkeypatch):
    import flows.present.report as R

    calls = []
    monkeypatch.setattr(T, "execute", lambda survey, wd, runs, cmd: {
        "gtsam-paper": {"run_id": "r-nav", "state": "done"}, "table2:ReefMapGS": {"run_id": "r-main", "state": "done"}})
    monkeypatch.setattr(T, "collect", lambda wd, summaries, spec: [])
    monkeypatch.setattr(R, "write_report_after_run", lambda wd, rid: calls.append((Path(wd), rid)))
    files, _ = T.make_tables(tmp_path / "s", tmp_path / "w", None, [], ["tables"])
    assert files == [] and calls == [(tmp_path / "w", "r-main")]


def test_table4_reef_products(tmp_path):
    summaries, _ = fake_runs(tmp_path)
    t4 = _table(T.collect(tmp_path, summaries, SPEC, machine_text="m"), "table4")
    rows = [r.cells for r in t4.rows]
    assert [c["configuration"] for c in rows] == [r.name for r in SPEC.table2]
    assert rows[1]["dem_rmse_m"].value == pytest.approx(0.021) and rows[1]["dem_bias_m"].value == -0.004
    assert rows[2]["site_rugosity_rel_error"].value == pytest.approx(0.02)
    assert rows[0]["ortho_psnr_db"].value is None and "no truth/albedo.tif" in rows[0]["ortho_psnr_db"].why
    md = T.to_markdown(t4)
    assert "DEM RMSE [m]" in md and "Ortho PSNR [dB]" in md and "no truth/albedo.tif" in md
