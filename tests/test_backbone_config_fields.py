"""@stage(config_fields=...): only the fields a stage reads key its cache."""
from __future__ import annotations

import pytest
from pydantic import BaseModel

from flows.runs import new_run
from flows.stage import stage
from storage.errors import StageError

CALLS: list[int] = []


class Section(BaseModel, frozen=True):
    a: int = 1
    b: int = 2
    threads: int = 1


@stage("fields_toy", config_fields=("a",), config_unkeyed=("threads",))
def toy(out, cfg, x):
    CALLS.append(cfg.a)
    (out / "v.txt").write_text(str(cfg.a * x + 0 * cfg.threads))
    return {"a": cfg.a}


@stage("fields_sneaky", config_fields=("a",))
def sneaky(out, cfg, x):
    return {"b": cfg.b}  # reads a field it does not key on


def test_only_listed_fields_key_the_cache(tmp_path):
    ctx = new_run(tmp_path, "{}", ["fields_toy"], ["test"])
    CALLS.clear()
    m1 = toy.run(ctx, Section(), x=3)
    m2 = toy.run(ctx, Section(b=99, threads=4), x=3)  # unkeyed / unread fields: cached
    assert CALLS == [1] and m1.key == m2.key
    assert m2.config == {"a": 1}  # the manifest records the keyed part
    m3 = toy.run(ctx, Section(a=5), x=3)
    assert CALLS == [1, 5] and m3.key != m1.key
    assert (m3.path("v.txt")).read_text() == "15"


def test_reading_an_unlisted_field_is_an_error_that_names_the_fix(tmp_path):
    ctx = new_run(tmp_path, "{}", ["fields_sneaky"], ["test"])
    with pytest.raises(StageError, match=r"read config field 'b'.*config_fields"):
        sneaky.run(ctx, Section(), x=1)
    # nothing was published
    assert not any((tmp_path / "artifacts" / "fields_sneaky").glob("*/manifest.json"))


def test_a_listed_field_missing_from_the_section_is_an_error(tmp_path):
    @stage("fields_typo", config_fields=("a", "nope"))
    def typo(out, cfg):
        return {}

    with pytest.raises(StageError, match=r"\['nope'\] are not fields"):
        typo.key(Section(), {})


def test_monodepth_training_knobs_do_not_key_the_pseudo_ground_truth():
    from flows.nodes.monodepth import monodepth_pseudo_gt
    from stages.monodepth.config import MonodepthSection

    base = MonodepthSection()
    k = monodepth_pseudo_gt.key(base, {})
    for change in ({"max_epochs": 3}, {"lr_random_init": 3e-4}, {"batch_size": 2},
                   {"dvl_anchor": False}):
        assert monodepth_pseudo_gt.key(base.model_copy(update=change), {}) == k, change
    # torch_threads keys it: a relative model's output changes in the last bits with the thread count
    for change in ({"min_sparse_points": 30}, {"pseudo_gt": "interpolate"}, {"seed": 1}, {"torch_threads": 1}):
        assert monodepth_pseudo_gt.key(base.model_copy(update=change), {}) != k, change


def test_how_the_written_maps_are_anchored_does_not_key_training():
    from flows.nodes.monodepth import monodepth_infer, monodepth_train
    from stages.monodepth.config import MonodepthSection

    base = MonodepthSection()
    k_train, k_infer = monodepth_train.key(base, {}), monodepth_infer.key(base, {})
    for change in ({"reference_anchor": "off"}, {"reference_anchor_min_points": 50}, {"dvl_anchor": False},
                   {"reference_anchor_max_ratio": 2.0}):
        assert monodepth_train.key(base.model_copy(update=change), {}) == k_train, change
        assert monodepth_infer.key(base.model_copy(update=change), {}) != k_infer, change
    assert monodepth_train.key(base.model_copy(update={"max_epochs": 3}), {}) != k_train


def test_the_loop_s_factor_and_tracking_knobs_do_not_key_the_seed():
    """A Table II reopt run, or another Σ_3DGS, reuses the seed map; what shapes it keys it."""
    from flows.nodes.splat import splat_seed
    from stages.splat.config import SplatSection

    base = SplatSection()
    k = splat_seed.key(base, {})

    def changed(key: str, value) -> SplatSection:   # "track.min_coverage" -> a section with that one change
        data = base.model_dump()
        *path, last = key.split(".")
        node = data
        for p in path:
            node = node[p]
        node[last] = value
        return SplatSection.model_validate(data)

    for key, v in (("reopt", False), ("factors.sigma", "fixed"), ("factors.sigma_m", 0.05),
                   ("resolve.sigma", "initial"), ("resolve.map_poses", "refined"), ("track.min_coverage", 0.5),
                   ("final.iterations_per_frame", 1), ("resolve.odom_scale", False),
                   ("resolve.odom_scale_sigma", 0.01), ("resolve.odom_scale_range", 0.1),
                   ("resolve.odom_scale_min_chi2", 0.0)):
        assert splat_seed.key(changed(key, v), {}) == k, key
    for key, v in (("schedule", "batch"), ("init", "sfm"), ("poses", "reference"), ("grow.voxel_m", 0.03),
                   ("seed", 1), ("densify.max_gaussians", 5000), ("map.min_iterations", 50),
                   ("map.lr_means", 1e-4)):
        assert splat_seed.key(changed(key, v), {}) != k, key
