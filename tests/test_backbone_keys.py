"""Cache keys are exact (issue 13): the code fingerprint covers lazily imported modules and
declared non-Python sources whatever was imported before; timings never key downstream
stages; the monodepth time budget never changes what is published under a key."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from conftest import ROOT
from flows.runs import new_run, read_events, run_status
from flows.stage import stage
from storage.errors import StageError, StoreError

# -- code fingerprint -------------------------------------------------------------------------
FINGERPRINT = textwrap.dedent("""\
    import sys
    for name in sys.argv[1:]:
        __import__(name)                       # the import history under test
    from storage.hashing import code_fingerprint, fingerprint_sources
    import userpkg.pipeline as p
    print(code_fingerprint(p.run_me))
    print(" ".join(label for label, _ in fingerprint_sources(p.run_me)))
""")


def _user_package(root: Path) -> Path:
    pkg = root / "userpkg"
    (pkg / "csrc").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "csrc" / "kernel.cpp").write_text("int twice(int x) { return 2 * x; }\n")
    (pkg / "csrc" / "kernel.h").write_text("int twice(int x);\n")
    (pkg / "backend.py").write_text('__fingerprint_files__ = ("csrc/*.cpp", "csrc/*.h")\n'
                                    "def go(x):\n    return 2 * x\n")
    (pkg / "unrelated.py").write_text("X = 1\n")
    (pkg / "pipeline.py").write_text(
        "def run_me(x):\n"
        "    from userpkg.backend import go   # lazy: only imported when called\n"
        "    return go(x)\n")
    return pkg


def _fingerprint(root: Path, *preimports: str) -> tuple[str, list[str]]:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(root), str(ROOT)]))
    out = subprocess.run([sys.executable, "-c", FINGERPRINT, *preimports], env=env, capture_output=True,
                         text=True, check=True).stdout.split("\n")
    return out[0], out[1].split()


def test_fingerprint_follows_lazy_imports_and_declared_sources_whatever_was_imported(tmp_path):
    pkg = _user_package(tmp_path)
    fp, labels = _fingerprint(tmp_path)
    assert "userpkg.backend" in labels                         # found in the function body, never imported
    assert {"userpkg.backend:csrc/kernel.cpp", "userpkg.backend:csrc/kernel.h"} <= set(labels)
    assert "userpkg.unrelated" not in labels
    # the same fingerprint whatever the process imported first, in any order
    assert _fingerprint(tmp_path, "userpkg.backend", "userpkg.unrelated")[0] == fp
    assert _fingerprint(tmp_path, "userpkg.unrelated", "flows.config", "stages.render")[0] == fp
    # a kernel change, a header change and a change of the lazily imported module each change it
    (pkg / "csrc" / "kernel.cpp").write_text("int twice(int x) { return x + x; }\n")
    fp2 = _fingerprint(tmp_path)[0]
    (pkg / "csrc" / "kernel.h").write_text("int twice(int);\n")
    fp3 = _fingerprint(tmp_path)[0]
    (pkg / "backend.py").write_text(pkg.joinpath("backend.py").read_text() + "# edited\n")
    fp4 = _fingerprint(tmp_path)[0]
    assert len({fp, fp2, fp3, fp4}) == 4
    (pkg / "unrelated.py").write_text("X = 2\n")
    assert _fingerprint(tmp_path)[0] == fp4                    # a module it does not reach: no change


def test_the_render_stage_modules_fingerprint_their_cpp_kernels():
    from storage.hashing import fingerprint_sources

    def fn():
        pass

    fn.__module__ = "stages.render"                            # whatever calls render() reaches this
    labels = [label for label, _ in fingerprint_sources(fn)]
    assert "stages.render.cpu" in labels                       # imported only inside render()
    kernels = {p.name for p in (ROOT / "stages" / "render" / "csrc").iterdir()
               if p.suffix in (".cpp", ".inc", ".h")}
    assert kernels and {f"stages.render.cpu:csrc/{k}" for k in kernels} <= set(labels)
    assert not any(label.startswith(("flows.stage", "storage.store")) for label in labels)


def test_a_declared_pattern_that_matches_nothing_is_an_error_naming_the_file(tmp_path):
    from storage.hashing import declared_files
    import ast

    f = tmp_path / "m.py"
    f.write_text('__fingerprint_files__ = ("csrc/*.cu",)\n')
    with pytest.raises(StoreError, match=r"m\.py.*'csrc/\*\.cu' matches no file"):
        declared_files(ast.parse(f.read_text()), str(f))
    f.write_text("__fingerprint_files__ = tuple(['a' + 'b'])\n")
    with pytest.raises(StoreError, match="literal tuple"):
        declared_files(ast.parse(f.read_text()), str(f))


# -- timings never key downstream ---------------------------------------------------------------
COUNT: list[str] = []


@stage("keys_up")
def up(out: Path, cfg, x: int) -> dict:
    import time

    COUNT.append("up")
    (out / "v.txt").write_text(str(2 * x))
    return {"v": 2 * x, "timings": {"compute_s": time.perf_counter()}}   # differs on every run


@stage("keys_down")
def down(out: Path, cfg, up) -> dict:
    COUNT.append("down")
    (out / "w.txt").write_text(up.path("v.txt").read_text() + "!")
    return {"w": 1, "timings": {"up_compute_s": up.timings["compute_s"]}}


def test_recomputing_a_stage_with_identical_files_leaves_downstream_cached(tmp_path):
    import shutil

    ctx = new_run(tmp_path, "{}", ["keys_up", "keys_down"], ["test"])
    COUNT.clear()
    u1 = up.run(ctx, None, x=4)
    d1 = down.run(ctx, None, up=u1)
    assert "timings" not in u1.figures and set(u1.timings) == {"compute_s"}
    shutil.rmtree(u1.path())                                   # the artifact is gone: recomputed
    u2 = up.run(ctx, None, x=4)
    assert COUNT == ["up", "down", "up"] and u2.timings != u1.timings
    assert u2.digest == u1.digest                              # timings are not content
    d2 = down.run(ctx, None, up=u2)
    assert COUNT == ["up", "down", "up"] and d2.key == d1.key  # downstream: cached, same key
    # status shows the timings beside the figures
    st = run_status(tmp_path, ctx.run_id)["stages"]
    assert st["keys_up"]["figures"] == {"v": 8} and "compute_s" in st["keys_up"]["timings"]
    assert set(st["keys_down"]["timings"]) == {"up_compute_s"}
    # the manifest records them apart
    mf = json.loads((u2.path() / "manifest.json").read_text())
    assert "compute_s" in mf["timings"] and "timings" not in mf["figures"]


def test_timings_must_be_a_dict(tmp_path):
    @stage("keys_bad_timings")
    def bad(out, cfg):
        return {"n": 1, "timings": 0.3}

    ctx = new_run(tmp_path, "{}", ["keys_bad_timings"], ["test"])
    with pytest.raises(StageError, match="'timings' must be a dict"):
        bad.run(ctx, None)


def test_a_recomputed_graph_solve_leaves_evaluate_trajectory_cached(tmp_path):
    """The real stages: the graph's solve time was a figure, so its digest changed on every
    solve and evaluate_trajectory (and everything after it) was recomputed."""
    import shutil

    from flows.nodes.navigation import attitude, ekf, evaluate_trajectory, graph
    from stages.attitude import AttitudeSection
    from stages.ekf import EkfSection
    from stages.evaluate_trajectory import EvaluateTrajectorySection
    from stages.graph import GraphSection
    from test_navigation_nodes import synthetic_nav_artifacts

    ctx, _work, ing, lm = synthetic_nav_artifacts(tmp_path)
    a = attitude.run(ctx, AttitudeSection(), ingest=ing)
    e = ekf.run(ctx, EkfSection(), ingest=ing, attitude=a)
    g = graph.run(ctx, GraphSection(), ingest=ing, ekf=e, landmark=lm, attitude=a)
    v = evaluate_trajectory.run(ctx, EvaluateTrajectorySection(), ingest=ing, ekf=e, graph=g)
    assert "solve_s" in g.timings and "solve_s" not in g.figures
    assert "graph.solve_s" in v.timings and "graph.solve_s" not in v.figures
    assert "solve_s" not in v.path("metrics.json").read_text()      # no wall time in a file either
    shutil.rmtree(g.path())
    g2 = graph.run(ctx, GraphSection(), ingest=ing, ekf=e, landmark=lm, attitude=a)
    assert g2.digest == g.digest
    v2 = evaluate_trajectory.run(ctx, EvaluateTrajectorySection(), ingest=ing, ekf=e, graph=g2)
    assert v2.key == v.key
    events = [(ev["stage"], ev["event"]) for ev in read_events(ctx.run_dir)]
    assert events.count(("graph", "done")) == 2 and events.count(("evaluate_trajectory", "done")) == 1


# -- the monodepth time budget is a guard ---------------------------------------------------------
def _tiny_training(budget_s: float, clock=None, monkeypatch=None):
    import stages.monodepth.train as train_mod
    from stages.monodepth import model as mdl

    rng = np.random.default_rng(0)
    n, h, w = 6, 28, 42
    X = rng.normal(size=(n, 3, h, w)).astype(np.float32)
    D = (1.5 + 0.3 * rng.random((n, h, w))).astype(np.float32)
    M = rng.random((n, h, w)) > 0.3
    val = np.zeros(n, bool)
    val[:2] = True
    if clock is not None:
        monkeypatch.setattr(train_mod.time, "perf_counter", lambda: next(clock))
    return train_mod.finetune(mdl.build_random(24, 4, 1, 10, 0), X, D, M, val, pretrained=False,
                              budget_s=budget_s, max_epochs=3, patience=10, batch_size=2, lr_encoder=5e-6,
                              lr_head_factor=10, lr_random_init=1e-4, weight_decay=0.01, silog_lambda=0.5,
                              flip=True, seed=0)


def test_the_training_budget_fails_loudly_instead_of_publishing_a_shorter_model(monkeypatch):
    import itertools

    from stages.monodepth.train import TrainingBudgetExceeded

    normal = _tiny_training(1e4)
    assert normal.epochs == 3 and normal.stopped == "max-epochs"
    assert all(set(e) == {"epoch", "train_silog", "val_silog", "lr"} for e in normal.history)  # no wall times
    # a slow machine within the budget: the same model, epoch for epoch
    slow = _tiny_training(1e4, itertools.count(0.0, 100.0), monkeypatch)
    assert [tuple(e.values()) for e in slow.history] == [tuple(e.values()) for e in normal.history]
    # a machine too slow for the budget: an error naming the epochs done and the two fixes
    with pytest.raises(TrainingBudgetExceeded) as err:
        _tiny_training(1e4, itertools.count(0.0, 1500.0), monkeypatch)
    msg = str(err.value)
    import re

    done = re.search(r"after (\d+) of monodepth\.max_epochs = 3 epochs", msg)
    assert done and int(done.group(1)) < 3, msg
    assert "monodepth.train_budget_s" in msg and "monodepth.max_epochs" in msg
    assert isinstance(err.value, StageError)


def test_the_training_budget_keys_no_artifact():
    from flows.nodes.monodepth import monodepth_train
    from stages.monodepth.config import MonodepthSection

    base = MonodepthSection()
    assert monodepth_train.key(base.model_copy(update={"train_budget_s": 10.0}), {}) == monodepth_train.key(base, {})
    assert monodepth_train.key(base.model_copy(update={"max_epochs": 7}), {}) != monodepth_train.key(base, {})


def test_the_demo_and_default_configs_leave_training_room_within_the_budget():
    """The demo must finish: its epochs x the slowest epoch measured on the 2-core machine
    (see configs/demo.yaml) stay under the budget."""
    from flows.config import CONFIG_DIR, load_config

    for name in ("default.yaml", "demo.yaml"):
        cfg = load_config(CONFIG_DIR / name).monodepth
        assert cfg.train_budget_s >= 3600.0, name
    demo = load_config(CONFIG_DIR / "demo.yaml").monodepth
    assert demo.max_epochs * 40.0 <= demo.train_budget_s   # 40 s: the slowest demo epoch measured under load


FREEZE = textwrap.dedent("""\
    import sys
    from pathlib import Path
    from flows.stage import stage, freeze_code_versions, changed_sources
    import userpkg.pipeline as p
    spec = stage("user.run_me", extra_roots=("userpkg",))(p.run_me)
    snap = freeze_code_versions()                    # what a run does before its first stage
    before = spec.code_version
    backend = Path(sys.argv[1])
    backend.write_text(backend.read_text() + "# edited during the run\\n")
    print(before == spec.code_version)               # the key of this run's artifacts: unchanged
    print(" ".join(Path(f).name for f in changed_sources(snap)))
    spec.__dict__.pop("code_version")                # a fresh process would key the edit
    print(before != spec.code_version)
""")


def test_a_run_keys_the_code_it_started_with_and_names_files_edited_during_it(tmp_path):
    """The fingerprints are taken when the run starts: a stage first keyed after a source edit
    (the ring loop's rings, an hour into a run) keeps the fingerprint of the code the process
    loaded, and the run names the edited file."""
    pkg = _user_package(tmp_path)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path), str(ROOT)]))
    out = subprocess.run([sys.executable, "-c", FREEZE, str(pkg / "backend.py")], env=env, capture_output=True,
                         text=True, check=True).stdout.split("\n")
    assert out[0] == "True" and out[1] == "backend.py" and out[2] == "True"
