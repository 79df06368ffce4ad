"""monodepth on the simulator's demo survey (issue 7 acceptance). Slow: simulate (~3 min on
2 cores) + develop/rectify + pseudo-GT + fine-tuning (train_budget_s) + inference.

Set REEFMAP_MONODEPTH_DEMO=/path/to/workdir to reuse a simulated + rectified demo between runs.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

import stages.simulate as simulate_mod  # part of the package: a broken simulator fails, never skips


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    from flows.config import IngestSection
    from flows.nodes.imaging import develop_frame, frame_plan, rectify_aggregate, rectify_frame
    from flows.nodes.ingest import ingest
    from flows.runs import new_run
    from stages.develop import DevelopSection
    from stages.rectify import RectifySection

    work = Path(os.environ.get("REEFMAP_MONODEPTH_DEMO") or tmp_path_factory.mktemp("md_demo"))
    survey = work / "survey"
    if not survey.exists():
        simulate_mod.simulate(simulate_mod.load_preset("demo"), survey, seed=0)
    ctx = new_run(work / "work", "{}", ["ingest", "develop", "rectify", "monodepth"], ["test"])
    ing = ingest.run(ctx, IngestSection(), survey=survey)
    plan = frame_plan(ing)
    dev = [develop_frame.run(ctx, DevelopSection(), item=n, frame=p, ext=e) for n, p, e in zip(plan.names, plan.paths, plan.exts)]
    rect = [rectify_frame.run(ctx, RectifySection(), item=n, developed=d, camera=plan.camera) for n, d in zip(plan.names, dev)]
    return ctx, ing, rectify_aggregate.run(ctx, RectifySection(), ingest=ing, frames=rect)


@pytest.mark.slow
def test_demo_finetuned_model_beats_the_dvl_plane(demo):
    from flows.nodes.monodepth import monodepth
    from stages.monodepth.config import MonodepthSection

    ctx, ing, rect = demo
    # the benchmark (benchmarks/bench_monodepth.py --budget 480) runs this same config: a cache hit then
    from flows.nodes.evaluate import evaluation_depth
    from flows.nodes.monodepth import monodepth_stages

    cfg = MonodepthSection(max_epochs=8)                     # configs/demo.yaml: 8 epochs; the budget is a guard
    m = monodepth(ctx, cfg, ing, rect)
    stages = monodepth_stages(ctx, cfg, ing, rect)            # cached
    f = {**m.figures, **evaluation_depth(ctx, ing, rect, stages)["evaluate_depth"].figures}
    print("monodepth figures:", json.dumps(f, indent=1))
    assert f["eval_frames"] >= 10
    assert f["absrel_pseudo_gt"] < f["absrel_plane"]
    assert f["absrel_gain_vs_plane"] >= 0.30, f        # the written maps (anchored to the reference points)
    # the network adds to its anchor: the written maps beat the DVL plane anchored the same way
    assert f["absrel_gain_vs_reference_plane"] > 0.10, f
    assert np.isfinite(f["point_error_median_m"])


@pytest.mark.slow
def test_demo_crop_intrinsics_reproject_the_reference_observations(demo):
    """The crop K of rectify maps the COLMAP observations onto the projected reference points."""
    from flows.nodes.monodepth import monodepth_pseudo_gt
    from stages.monodepth.config import MonodepthSection

    ctx, ing, rect = demo
    survey = json.loads(ing.path("survey.json").read_text())
    pg = monodepth_pseudo_gt.run(ctx, MonodepthSection(), ingest=ing, rectify=rect,
                                 reference=Path(survey["reference_sparse"]), relative_dir=None)
    assert pg.figures["frames_with_pgt"] >= 0.9 * pg.figures["frames"]
    # obs noise 0.3 px in the full frame; the crop keeps the scale -> well under 1 px
    assert pg.figures["reproj_check_px"] < 1.0, pg.figures
