"""Typed config: validation messages, overrides, defaults file in sync (requirement 6)."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from conftest import ROOT
from flows.config import ReefMapConfig, apply_overrides, load_config
from storage.errors import ConfigError
from survey_factory import make_survey


def test_default_yaml_matches_section_defaults():
    """configs/default.yaml is generated from the sections (each default defined once, in its section):
    the committed file is exactly what `python -m flows.config` writes, and it loads to the defaults."""
    from flows.config import defaults_yaml

    text = (ROOT / "configs" / "default.yaml").read_text()
    assert text == defaults_yaml(), "configs/default.yaml is stale: python -m flows.config > configs/default.yaml"
    data = yaml.safe_load(text)
    assert ReefMapConfig.model_validate(data).model_dump() == ReefMapConfig().model_dump()
    # every knob is in the file: same keys as the model
    assert set(data) == set(ReefMapConfig().model_dump())
    for sec, fields in ReefMapConfig().model_dump().items():
        assert set(data[sec]) == set(fields), sec
        for sub, v in fields.items():   # nested sections (splat.track, ...) in full too
            if isinstance(v, dict):
                assert set(data[sec][sub]) == set(v), f"{sec}.{sub}"


def test_an_old_flat_splat_key_names_its_new_place(tmp_path):
    """The splat section is nested (splat.track, splat.map, ...): a config file or --set that still names a
    flat key stops with an error naming the new key, never a silent ignore."""
    from stages.splat.config import RENAMED

    with pytest.raises(ConfigError, match=r"splat\.track_iterations is now splat\.track\.iterations"):
        load_config(None, ["splat.track_iterations=5"])
    old = tmp_path / "old.yaml"
    old.write_text("splat:\n  map_iterations_per_frame: 5\n  sigma_3dgs: fixed\n")
    with pytest.raises(ConfigError, match=r"splat\.map_iterations_per_frame is now splat\.map\.iterations_per_frame.*"
                                          r"splat\.sigma_3dgs is now splat\.factors\.sigma") as e:
        load_config(old)
    assert str(old) in str(e.value)
    cfg = load_config(None, ["splat.track.iterations=5", "splat.factors.sigma=fixed"])
    assert (cfg.splat.track.iterations, cfg.splat.factors.sigma) == (5, "fixed")
    for flat, new in RENAMED.items():   # every old key has a place that exists
        sub, name = new.split(".")
        assert name in type(getattr(cfg.splat, sub)).model_fields, (flat, new)


def test_demo_and_template_configs_load():
    load_config(ROOT / "configs" / "demo.yaml")
    from storage.survey import SurveyMeta

    SurveyMeta.model_validate(yaml.safe_load((ROOT / "configs" / "survey-template.yaml").read_text()))


@pytest.mark.parametrize("override, words", [
    ("ingest.bogus=1", ["ingest.bogus", "unknown key"]),
    ("nosuchsection.x=1", ["nosuchsection", "unknown key"]),
    ("run.max_workers=0", ["run.max_workers", "0", "greater than or equal to 1"]),
    ("run.max_workers=many", ["run.max_workers", "'many'", "integer"]),
    ("run.task_runner=spark", ["run.task_runner", "'spark'", "threads", "dask"]),
])
def test_bad_override_names_key_value_and_allowed(override, words):
    with pytest.raises(ConfigError) as e:
        load_config(None, [override])
    for w in words:
        assert w in str(e.value), (w, str(e.value))


def test_override_parses_yaml_values_and_config_is_frozen():
    cfg = load_config(None, ["run.max_workers=4", "run.verify_artifacts=false"])
    assert cfg.run.max_workers == 4 and cfg.run.verify_artifacts is False
    with pytest.raises(Exception):
        cfg.run.max_workers = 3  # frozen
    with pytest.raises(ConfigError, match="section.key=value"):
        apply_overrides({}, ["run.max_workers"])


def test_bad_config_file_reports_all_problems(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("run:\n  max_workers: -1\n  colour: red\n")
    with pytest.raises(ConfigError) as e:
        load_config(p)
    msg = str(e.value)
    assert "run.max_workers" in msg and "run.colour" in msg and str(p) in msg


def test_cli_bad_config_fails_before_anything_is_written(tmp_path):
    survey = make_survey(tmp_path / "survey")
    wd = tmp_path / "work"
    for bad in ("ingest.bogus=1", "run.max_workers=zero"):
        r = subprocess.run([sys.executable, "-m", "flows.present.cli", "run", "--survey", str(survey), "--workdir", str(wd),
                            "--set", bad], capture_output=True, text=True, cwd=ROOT)
        assert r.returncode == 2, r.stderr
        assert bad.split("=")[0] in r.stderr
        assert not wd.exists()
