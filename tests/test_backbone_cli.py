"""The CLI end to end on a tiny survey: run, rerun (cached), status --json, summary.json."""
from __future__ import annotations

import json
import os
import subprocess
import sys

from conftest import ROOT
from storage.config_base import machine_cores
from survey_factory import make_survey


def _cli(*args, cwd=ROOT):
    return subprocess.run([sys.executable, "-m", "flows.present.cli", *args], capture_output=True, text=True, cwd=cwd,
                          env=dict(os.environ, PREFECT_HOME=""))


def test_run_status_and_summary(tmp_path):
    survey = make_survey(tmp_path / "survey")
    wd = tmp_path / "work"
    env_home = os.environ.pop("REEFMAP_PREFECT_HOME", None)
    try:
        r = _cli("run", "--survey", str(survey), "--workdir", str(wd), "--set", "run.progress=log",
                 "--set", "graph.on_no_tag=odometry")   # the tiny survey has no tag in view
        assert r.returncode == 0, r.stderr
        assert "ingest" in r.stdout and "done" in r.stdout
        assert (wd / ".prefect").is_dir()                 # PREFECT_HOME set by the product
        r2 = _cli("run", "--survey", str(survey), "--workdir", str(wd), "--set", "graph.on_no_tag=odometry")
        assert r2.returncode == 0 and "cached" in r2.stdout
        assert "ingest: cached" in r2.stderr              # the log says the stage was skipped
    finally:
        if env_home:
            os.environ["REEFMAP_PREFECT_HOME"] = env_home
    st = json.loads(_cli("status", "--workdir", str(wd), "--json").stdout)
    ing = st["stages"]["ingest"]
    assert st["state"] == "done" and ing["state"] == "cached"
    assert ing["figures"]["frames"] == 4 and ing["figures"]["imu_rate_hz"] == 100.0
    run_dir = wd / "runs" / st["run_id"]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["config"]["run"]["max_workers"] == machine_cores()   # the default: this machine's cores
    assert summary["versions"]["prefect"].startswith("3.")
    assert (run_dir / "config.yaml").is_file()
    assert "Traceback" not in r.stderr + r2.stderr
    human = _cli("status", "--workdir", str(wd)).stdout
    assert "ingest" in human and "cached" in human
    # a reader that stops early (`reefmap status | head -1`) ends it quietly with 141, no traceback
    from flows.present.cli import main

    class ClosedPipe:
        def __init__(self, f):
            self.f = f

        def write(self, text):
            raise BrokenPipeError(32, "Broken pipe")

        def fileno(self):
            return self.f.fileno()

        def flush(self):
            pass

    with open(tmp_path / "devnull-target", "w") as f:
        saved, sys.stdout = sys.stdout, ClosedPipe(f)      # (the fix points this one's fd at devnull)
        try:
            assert main(["status", "--workdir", str(wd)]) == 141
        finally:
            sys.stdout = saved


def test_run_until_stops_after_a_stage_group_and_resumes_from_there(tmp_path):
    survey = make_survey(tmp_path / "survey")
    wd = tmp_path / "work"
    bad = _cli("run", "--survey", str(survey), "--workdir", str(wd), "--set", "run.until=graph")
    assert bad.returncode == 2 and "run.until" in bad.stderr and "evaluate_trajectory" in bad.stderr
    assert not wd.exists()                                # refused before anything was written
    r = _cli("run", "--survey", str(survey), "--workdir", str(wd), "--set", "run.until=landmark",
             "--set", "graph.on_no_tag=odometry")
    assert r.returncode == 0, r.stderr
    st = json.loads(_cli("status", "--workdir", str(wd), "--json").stdout)
    assert st["state"] == "done"
    assert list(st["stages"]) == ["ingest", "develop", "rectify", "landmark"]
    assert all(v["state"] == "done" for v in st["stages"].values())
    assert not (wd / "artifacts" / "attitude").exists()
    r2 = _cli("run", "--survey", str(survey), "--workdir", str(wd),
              "--set", "run.until=evaluate_trajectory", "--set", "graph.on_no_tag=odometry")
    assert r2.returncode == 0, r2.stderr
    st2 = json.loads(_cli("status", "--workdir", str(wd), "--json").stdout)
    states = {k: v["state"] for k, v in st2["stages"].items()}
    assert [states[k] for k in ("ingest", "develop", "rectify", "landmark")] == ["cached"] * 4
    assert states["graph"] == "done" and "monodepth" not in states


def test_status_lines_lead_with_each_stage_s_headline_figures():
    """A stage's terminal line shows HEADLINE's figures first (the loop's refined / rejected and why),
    then the others in their order, six in all; short dicts read k:v."""
    from flows.present.cli import _fmt, _line

    ring = {"abandoned": 0, "added": 5, "cloned": 0, "frames": 86, "gaussians": 9, "refined": 24, "rejected": 62,
            "rejected_by": {"coverage": 60, "gate": 2}, "resolved": False}
    assert _line("splat.ring", ring) == ("frames=86 refined=24 rejected=62 rejected_by=coverage:60,gate:2 "
                                         "resolved=False gaussians=9")
    assert _line("graph", {"b": 1, "a": 2, "c": None}) == "b=1 a=2 c=n/a"          # no headline: as stored
    assert _line("splat.ring", {"added": 1}) == "added=1"
    # the loop's headline has seven: all shown, the error in the tag frame beside the aligned one
    loop = {"wall_s": 1.0, "gaussians": 7, "rejected_by": {}, "frames_rejected": 3, "frames_refined": 4, "ate_m": 0.03,
            "ate_tag_frame_truth_m": 0.12, "ate_truth_m": 0.02}
    assert _line("splat", loop) == ("ate_truth_m=0.02 ate_tag_frame_truth_m=0.12 ate_m=0.03 frames_refined=4 "
                                    "frames_rejected=3 rejected_by=none gaussians=7")
    assert _fmt({}) == "none" and _fmt({"x": list(range(30))}) == "[1 entries]"


_FROZEN_AT_EXIT = (
    "import atexit, gc, sys\n"
    "from flows.present.cli import main\n"
    "atexit.register(lambda: print('frozen', gc.get_freeze_count(), flush=True))\n"
    "sys.argv = ['reefmap', 'status', '--workdir', sys.argv[1]]\n"
    "sys.exit(main())\n")


def test_a_command_leaves_its_heap_out_of_the_exit_collection_and_a_caller_s_heap_alone(tmp_path):
    """The process's own command (argv None) freezes the heap after it finished, so the interpreter's
    shutdown collections skip it (seconds on a run's exit); main([...]) from a caller never does."""
    import gc

    r = subprocess.run([sys.executable, "-c", _FROZEN_AT_EXIT, str(tmp_path / "none")], capture_output=True,
                       text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 0, r.stderr
    frozen = int(r.stdout.split("frozen")[-1].split()[0])
    assert frozen > 10_000, r.stdout          # the whole heap: imports alone leave tens of thousands of objects

    from flows.present.cli import main

    before = gc.get_freeze_count()
    assert main(["status", "--workdir", str(tmp_path / "none")]) == 0
    assert gc.get_freeze_count() == before
