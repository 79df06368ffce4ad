"""The reconstruction DAG: independent branches run concurrently, a failed branch stops only
what depends on it, status says which stage failed / finished / was skipped, per-item figures
reach status and the summary, and monodepth inference never reads truth/ (issue 13)."""
from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from survey_factory import make_survey


def _cli(argv, capsys):
    from flows.present import cli

    rc = cli.main(argv)
    out = capsys.readouterr()
    return rc, out.out, out.err


@pytest.fixture(scope="module")
def failed_graph_run(tmp_path_factory):
    """The tiny survey has no tag in view: graph (on_no_tag=error) fails. A toy group that
    reads graph and monodepth stands in for the ring loop; another reads monodepth only."""
    from flows import config, pipeline, reconstruct
    from flows.config import load_config
    from flows.reconstruct import GROUPS, Group, run_reconstruction
    from flows.stage import stage, submit

    @stage("toy_rings")
    def toy_rings(out, cfg, graph, monodepth):
        raise AssertionError("toy_rings must not run when graph failed")

    @stage("toy_depth_user")
    def toy_depth_user(out, cfg, monodepth):
        (out / "n.txt").write_text(str(monodepth.figures["frames"]))
        return {"frames": monodepth.figures["frames"]}

    groups = (*config.STAGE_GROUPS, ("toy_rings",), ("toy_depth_user",))
    mp = pytest.MonkeyPatch()
    mp.setattr(config, "STAGE_GROUPS", groups)
    mp.setattr(config, "STAGES", tuple(s for g in groups for s in g))
    mp.setattr(pipeline, "GRAPH", (*pipeline.GRAPH, *((g[0], (pipeline.StageDecl(g[0], (), "a toy"),)) for g in groups[-2:])))
    mp.setitem(GROUPS, "toy_rings", Group(("graph", "monodepth"), lambda ctx, cfg, survey, a: {
        "toy_rings": submit(toy_rings, ctx, None, graph=a["graph"], monodepth=a["monodepth"])}))
    mp.setitem(GROUPS, "toy_depth_user", Group(("monodepth",), lambda ctx, cfg, survey, a: {
        "toy_depth_user": submit(toy_depth_user, ctx, None, monodepth=a["monodepth"])}))
    root = tmp_path_factory.mktemp("dag")
    survey = make_survey(root / "survey")
    wd = root / "work"
    cfg = load_config(None, ["graph.on_no_tag=error", "run.progress=log", "monodepth.input_width=56"])
    try:
        summary = run_reconstruction(survey, wd, cfg, ["test"])
    finally:
        mp.undo()
    return wd, summary


def test_a_failed_branch_stops_only_its_dependents(failed_graph_run):
    from storage.store import ArtifactStore

    wd, summary = failed_graph_run
    st = summary["stages"]
    assert summary["state"] == "failed" and "graph" in summary["error"]
    assert st["graph"]["state"] == "failed" and "no tag detection" in st["graph"]["error"]
    for s in ("evaluate_trajectory", "toy_rings"):
        assert st[s]["state"] == "skipped" and st[s]["upstream"] == ["graph"], (s, st[s])
        assert st[s]["reason"] == "upstream graph failed"
    # everything that does not read the graph finished
    for s in ("ingest", "develop", "rectify", "landmark", "evaluate_landmark", "attitude", "ekf",
              "monodepth.pseudo_gt", "monodepth.train", "monodepth", "evaluate_depth", "toy_depth_user"):
        assert st[s]["state"] == "done", (s, st[s])
    m = ArtifactStore(wd).lookup("monodepth", st["monodepth"]["key"])
    assert m is not None and len(list(m.path("depth").iterdir())) == 4
    assert st["toy_depth_user"]["figures"] == {"frames": 4}


def test_status_names_failed_finished_and_skipped_stages(failed_graph_run, capsys):
    wd, summary = failed_graph_run
    rc, out, _ = _cli(["status", "--workdir", str(wd), "--json"], capsys)
    st = json.loads(out)
    assert st["state"] == "failed" and st["stages"]["evaluate_trajectory"]["state"] == "skipped"
    assert st["events"] == str(Path(wd).resolve() / "runs" / st["run_id"] / "events.jsonl")
    rc, out, _ = _cli(["status", "--workdir", str(wd)], capsys)
    line = next(x for x in out.splitlines() if x.strip().startswith("evaluate_trajectory"))
    assert "skipped (upstream graph failed)" in line
    assert next(x for x in out.splitlines() if x.strip().startswith("monodepth ")).split()[1] == "done"
    assert f"tracebacks: {st['events']}" in out
    # the traceback is where the message says
    events = [json.loads(x) for x in Path(st["events"]).read_text().splitlines()]
    tb = [e["traceback"] for e in events if e.get("stage") == "graph" and e["event"] == "failed"]
    assert tb and "Traceback" in tb[0] and "no tag detection" in tb[0]


def test_per_item_figures_reach_status_and_summary(failed_graph_run, capsys):
    wd, summary = failed_graph_run
    rc, out, _ = _cli(["status", "--workdir", str(wd), "--json"], capsys)
    per = json.loads(out)["stages"]["develop"]["per_item"]
    names = sorted((p.name for p in (wd.parent / "survey" / "images").iterdir()), key=lambda n: int(n.split(".")[0]))
    assert [r["item"] for r in per] == names
    assert all(r["state"] == "done" and r["key"] and r["figures"]["ok"] is True and r["figures"]["width"] == 64
               for r in per), per
    assert summary["stages"]["develop"]["per_item"] == per          # summary.json carries the same
    on_disk = json.loads((wd / "runs" / summary["run_id"] / "summary.json").read_text())
    assert on_disk["stages"]["rectify"]["per_item"][0]["figures"]["ok"] is True
    rc, text, _ = _cli(["status", "--workdir", str(wd)], capsys)
    assert sum(1 for x in text.splitlines() if x.strip().startswith(names[0])) == 3   # develop/rectify/landmark


def test_cli_failure_exits_non_zero_and_names_the_journal(tmp_path, capsys):
    survey = make_survey(tmp_path / "survey")
    wd = tmp_path / "work"
    rc, out, err = _cli(["run", "--survey", str(survey), "--workdir", str(wd), "--set", "run.until=evaluate_trajectory",
                         "--set", "run.progress=log"], capsys)
    assert rc == 1
    run_id = (wd / "runs" / "latest").read_text().strip()
    path = wd.resolve() / "runs" / run_id / "events.jsonl"
    assert f"traceback is in {path}" in err
    assert "evaluate_trajectory" in out and "skipped (upstream graph failed)" in out


def test_a_flow_level_failure_prints_its_error_and_the_fix(tmp_path, capsys, monkeypatch):
    """No stage failed (Prefect's temporary server never came up on a busy machine): the
    message gives the error and the fix, not a pointer to an empty journal."""
    from flows import reconstruct

    def failed_to_start(survey, workdir, cfg, command):
        return {"run_id": "r1", "state": "failed", "stages": {"ingest": {"state": "pending", "figures": {}}},
                "error": "RuntimeError: Timed out while attempting to connect to ephemeral Prefect API server.",
                "events": str(workdir / "runs" / "r1" / "events.jsonl")}
    monkeypatch.setattr(reconstruct, "run_reconstruction", failed_to_start)
    survey = make_survey(tmp_path / "survey")
    rc, _, err = _cli(["run", "--survey", str(survey), "--workdir", str(tmp_path / "work")], capsys)
    assert rc == 1
    assert "before any stage failed: RuntimeError: Timed out while attempting to connect" in err
    assert "PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS" in err and "reefmap server start" in err
    assert "traceback is in" not in err


def test_status_of_a_4800_frame_stage_is_fast(tmp_path):
    """Per-item records of 3 × 4,800 frames (a tektite-sized survey) in the journal."""
    from flows.runs import new_run, run_status

    ctx = new_run(tmp_path, "{}", ["develop", "rectify", "landmark"], ["test"])
    names = [f"{1_700_000_000_000_000_000 + 333_333_333 * i}.dng" for i in range(4800)]
    lines = []
    for stage in ("develop", "rectify", "landmark"):
        for i, n in enumerate(reversed(names)):       # journal order is completion order, not item order
            lines.append(json.dumps({"stage": stage, "item": n, "event": "cached", "key": f"k{i}", "wall_s": 0.0,
                                     "figures": {"ok": True, "source": "raw", "width": 3840, "height": 2160,
                                                 "wb_gains": [1.9, 1.0, 1.6], "exposure_gain": 1.2}, "t": 0.0}))
    (ctx.run_dir / "events.jsonl").write_text("\n".join(lines) + "\n")
    t0 = time.perf_counter()
    st = run_status(tmp_path, ctx.run_id)
    dt = time.perf_counter() - t0
    per = st["stages"]["landmark"]["per_item"]
    assert [r["item"] for r in per] == names and per[0]["state"] == "cached"
    assert st["stages"]["develop"]["items"]["cached"] == 4800
    print(f"run_status over {len(lines)} per-item events: {dt:.3f} s")
    assert dt < 3.0


def test_until_and_groups_come_from_stage_groups():
    from flows.config import STAGE_GROUPS, STOP_POINTS, RunSection, load_config, planned_stages
    from flows.reconstruct import GROUPS
    from storage.errors import ConfigError

    assert RunSection.model_fields["until"].annotation.__args__[0].__args__ == STOP_POINTS
    assert "evaluate_depth" in STOP_POINTS and set(GROUPS) == set(STOP_POINTS)
    assert planned_stages("monodepth")[-1] == "monodepth" and planned_stages(None)[-1] == STAGE_GROUPS[-1][-1]
    assert load_config(None, ["run.until=evaluate_depth"]).run.until == "evaluate_depth"
    with pytest.raises(ConfigError, match="evaluate_depth"):
        load_config(None, ["run.until=graph"])


def test_thread_knobs_default_to_the_machine_cores():
    """max_workers keys nothing (each frame's task is single-threaded work of its own). torch's
    CPU kernels change results in the last bits with the thread count, so torch_threads keys
    every monodepth stage: another machine recomputes them instead of mixing results."""
    import os

    from flows.config import ReefMapConfig
    from flows.nodes.monodepth import monodepth_infer, monodepth_pseudo_gt, monodepth_train
    from stages.monodepth.config import MonodepthSection

    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    cfg = ReefMapConfig()
    assert cfg.run.max_workers == cores and cfg.monodepth.torch_threads == cores
    for spec in (monodepth_pseudo_gt, monodepth_train, monodepth_infer):
        assert spec.keyed_config(MonodepthSection(torch_threads=1)) != spec.keyed_config(MonodepthSection(torch_threads=7))


def test_monodepth_inference_never_reads_truth(tmp_path):
    """The monodepth stages give the same figures and files with truth/ gone; the held-out
    metrics are evaluate_depth's, which does read truth/."""
    from test_monodepth import run_upstream

    from flows.nodes.evaluate import evaluate_depth
    from flows.nodes.monodepth import monodepth_stages
    from flows.stage import submit
    from stages.monodepth.config import MonodepthSection
    from storage import formats

    ctx, ing, rect = run_upstream(tmp_path, 8)
    cfg = MonodepthSection(max_epochs=2, random_init_hidden=48, input_width=56, split_block_frames=2)
    arts = monodepth_stages(ctx, cfg, ing, rect)
    m = arts["monodepth"]
    assert not any(k.startswith(("absrel", "delta1", "eval")) for k in m.figures), m.figures
    ev = submit(evaluate_depth, ctx, None, ingest=ing, rectify=rect, pseudo_gt=arts["monodepth.pseudo_gt"],
                train=arts["monodepth.train"], monodepth=m)
    assert ev.figures["eval_frames"] >= 1 and ev.figures["absrel_plane"] is not None
    assert ev.figures["absrel_pseudo_gt"] < 0.05 and ev.figures["absrel_model_raw"] is not None
    truth = Path(formats.read_json(ing.path("survey.json"))["root"]) / "truth"
    shutil.move(truth, tmp_path / "truth-away")
    again = tmp_path / "again"
    again.mkdir()
    from flows.nodes.monodepth import monodepth_infer

    figures = monodepth_infer.fn(again, cfg, ingest=ing, rectify=rect, pseudo_gt=arts["monodepth.pseudo_gt"],
                                 train=arts["monodepth.train"])
    drop = ("frames_per_s", "timings")    # wall times
    figures = {k: v for k, v in figures.items() if k not in drop}
    published = {k: v for k, v in m.figures.items() if k not in drop}
    assert figures == published
    d0 = formats.read_table(m.path("frames.parquet"))["depth"].iloc[0]
    assert np.array_equal(formats.read_exr(again / d0), formats.read_exr(m.path(d0)))
