"""The run configuration: one typed, frozen section per stage (docs/ARCHITECTURE.md "Conventions", rule 5).

Sources, later wins: the section defaults (which ``configs/default.yaml`` repeats with
comments), an optional ``--config FILE``, then ``--set section.key=value`` overrides.
Every problem (unknown key, wrong type, out-of-range value) is reported before any
stage runs, naming the key, the value and what is allowed.
"""
from __future__ import annotations

import copy
from pathlib import Path
from typing import Any, Iterable, Literal, Optional

import yaml
from pydantic import Field, ValidationError

from stages.attitude import AttitudeSection
from stages.baseline_colmap import BaselineSection
from stages.develop import DevelopSection
from stages.landmark import LandmarkSection
from stages.monodepth.config import MonodepthSection
from stages.products.config import ProductsSection
from stages.rectify import RectifySection
from stages.splat.config import EvaluateRenderSection, RingsSection, SplatSection, UncertaintySection
from stages.ekf import EkfSection
from stages.evaluate_trajectory import EvaluateTrajectorySection
from stages.graph import GraphSection
from flows import pipeline
from storage.config_base import Cores, Section, YamlProblem, format_validation_error, load_yaml, machine_cores, read_yaml_mapping
from storage.errors import ConfigError
from storage.paths import data_dir

CONFIG_DIR = data_dir("configs")   # the checkout's configs/, or the wheel's copy (storage.paths)

# The stage graph is declared once, in flows/pipeline.py; these names are its, re-exported for the
# readers of the config (run.until's choices are its groups' last stages).
STAGE_GROUPS, STAGES, STOP_POINTS = pipeline.STAGE_GROUPS, pipeline.STAGES, pipeline.STOP_POINTS
GROUP_SWITCHES, planned_stages = pipeline.GROUP_SWITCHES, pipeline.planned_stages
UNTIL = Literal[STOP_POINTS]  # type: ignore[valid-type]  # read from flows.pipeline, never re-spelled


DASK_ADDRESS = r"^(tcp|tls|ucx)://[^\s/:]+(:\d{1,5})?$"   # a Dask scheduler address (distributed.Client's)


class RunSection(Section):
    """How the run is executed (does not change any result, so no stage keys on it)."""

    task_runner: Literal["threads", "dask"] = "threads"   # Prefect task runner for per-frame stages
    dask_address: Optional[str] = Field(None, pattern=DASK_ADDRESS)  # task_runner=dask: an existing scheduler, tcp://host:port; null: a LocalCluster of max_workers worker processes
    prefect_api: Optional[str] = Field(None, pattern=r"^https?://\S+/api/?$")  # a persistent Prefect server (reefmap server start), e.g. http://127.0.0.1:4200/api; null: $PREFECT_API_URL, else a temporary server per run
    notify: Optional[str] = None                          # at the end of a run: an http(s):// URL (the summary is POSTed as JSON) or a shell command (the summary's path in $REEFMAP_SUMMARY); null: none
    max_workers: Cores = Field(default_factory=machine_cores, ge=1, le=512)  # threads (or Dask workers) for mapped stages; null / default: the machine's cores
    on_bad_frame: Literal["skip", "fail"] = "skip"        # unreadable frame: record and go on, or stop
    progress: Literal["auto", "bar", "log", "off"] = "auto"  # auto: bar on a terminal, log lines when piped
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"
    verify_artifacts: Literal["full", "fast", "off"] | bool = True  # check of a cached artifact before reuse: full (re-hash every file) | fast (size + mtime, re-hash what changed) | off; true = fast, false = off
    until: UNTIL | None = None                            # stop after this stage (see STOP_POINTS); null: every stage


class IngestSection(Section):
    """Reading the survey folder into sensor tables."""

    max_gap_warn_s: float = Field(1.0, gt=0)   # [s] warn about gaps longer than this in IMU/DVL/pressure


class ReefMapConfig(Section):
    run: RunSection = RunSection()
    ingest: IngestSection = IngestSection()
    develop: DevelopSection = DevelopSection()
    rectify: RectifySection = RectifySection()
    landmark: LandmarkSection = LandmarkSection()
    attitude: AttitudeSection = AttitudeSection()
    ekf: EkfSection = EkfSection()
    graph: GraphSection = GraphSection()
    evaluate_trajectory: EvaluateTrajectorySection = EvaluateTrajectorySection()
    monodepth: MonodepthSection = MonodepthSection()
    rings: RingsSection = RingsSection()
    splat: SplatSection = SplatSection()
    evaluate_render: EvaluateRenderSection = EvaluateRenderSection()
    uncertainty: UncertaintySection = UncertaintySection()
    products: ProductsSection = ProductsSection()
    baseline: BaselineSection = BaselineSection()


def load_config(path: str | Path | None = None, overrides: Iterable[str] = ()) -> ReefMapConfig:
    """Load and validate; raise ConfigError naming every bad key before anything runs."""
    data: dict[str, Any] = {}
    source = "defaults"
    if path is not None:
        path = Path(path)
        source = str(path)
        if not path.is_file():
            raise ConfigError(f"config file {path} not found (see configs/default.yaml for every knob)")
        data = read_yaml_mapping(path, ConfigError, "config file", "a mapping of sections")
        data.pop("tables", None)   # the matrix of `reefmap tables` (flows/present/tables.py); no run reads it
    overrides = list(overrides)
    data = apply_overrides(data, overrides)
    if overrides:
        source = f"{source} + --set {' '.join(overrides)}" if path is not None else \
            f"--set {' '.join(overrides)}"
    try:
        return ReefMapConfig.model_validate(data)
    except ValidationError as e:
        raise ConfigError(format_validation_error(e, source=source)) from None


def apply_overrides(data: dict[str, Any], overrides: Iterable[str]) -> dict[str, Any]:
    """``section.key=value`` strings (value parsed as YAML) merged into ``data``."""
    out = copy.deepcopy(data)
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected section.key=value")
        dotted, raw = item.split("=", 1)
        keys = [k.strip() for k in dotted.split(".") if k.strip()]   # "run . max_workers" names run.max_workers
        if len(keys) < 2:
            raise ConfigError(f"--set {item!r}: the key must name a section and a field, e.g. run.max_workers=4")
        try:
            value = load_yaml(raw)
        except YamlProblem:   # not YAML (bad syntax, nested too deeply, a number too long): the string as typed
            value = raw
        node = out
        for k in keys[:-1]:
            node = node.setdefault(k, {})
            if not isinstance(node, dict):
                raise ConfigError(f"--set {item!r}: {k} is not a section")
        node[keys[-1]] = value
    return out


def dump_config(cfg: ReefMapConfig) -> str:
    return yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False)


# -- configs/default.yaml is generated from the sections: every default is defined once, in its section
DEFAULTS_HEADER = """\
# ReefMapGS run configuration: every knob, with its meaning and unit.
# One section per stage. Unknown keys and bad values are errors that name the key.
# Override any value from the command line: reefmap run ... --set section.key=value
# (a nested key too: --set splat.track.iterations=50).
# Generated from the config sections (their defaults and comments) by `python -m flows.config`:
# edit the sections in the code, not this file; a test checks the two agree.
"""


def _field_comments(cls: type) -> dict[str, str]:
    """field name -> the trailing comment of its line in the class body (tokenised: a '#' inside
    a string is not a comment)."""
    import inspect
    import io
    import tokenize

    src = inspect.getsource(cls)
    out: dict[str, str] = {}
    pending: str | None = None
    for tok in tokenize.generate_tokens(io.StringIO(src).readline):
        if tok.type == tokenize.NAME and tok.start[1] == 4 and tok.string in cls.model_fields:
            pending = tok.string
        elif tok.type == tokenize.COMMENT and pending is not None:
            out[pending] = tok.string.lstrip("#").strip()
            pending = None
        elif tok.type == tokenize.NEWLINE:
            pending = None
    return out


def _yaml_value(section: type, name: str) -> str:
    import json

    f = section.model_fields[name]
    if f.default_factory is not None:   # the machine's cores (Cores): null means that
        return "null"
    v = f.default.model_dump(mode="json") if isinstance(f.default, Section) else f.default
    return json.dumps(list(v) if isinstance(v, tuple) else v, ensure_ascii=False)


def _doc(section: type) -> str:
    """The first paragraph of a section's docstring, on one line."""
    return " ".join((section.__doc__ or "").strip().split("\n\n")[0].split())


def _section_yaml(section: type, indent: int) -> list[str]:
    comments = _field_comments(section)
    pad = " " * indent
    lines = []
    for name, f in section.model_fields.items():
        sub = f.annotation if isinstance(f.annotation, type) and issubclass(f.annotation, Section) else None
        if sub is not None:
            doc = _doc(sub)
            lines.append(f"{pad}{name}:".ljust(indent + 26) + (f"# {doc}" if doc else "").rstrip())
            lines.extend(_section_yaml(sub, indent + 2))
            continue
        head = f"{pad}{name}: {_yaml_value(section, name)}"
        c = comments.get(name)
        lines.append((head.ljust(indent + 26) + f"  # {c}") if c else head)
    return lines


def defaults_yaml() -> str:
    """configs/default.yaml: every section, field, default and comment of :class:`ReefMapConfig`."""
    out = [DEFAULTS_HEADER]
    for name, f in ReefMapConfig.model_fields.items():
        out.append(f"{name}:".ljust(26) + f"# {_doc(f.annotation)}")
        out.extend(_section_yaml(f.annotation, 2))
        out.append("")
    return "\n".join(out)


if __name__ == "__main__":   # python -m flows.config > configs/default.yaml
    print(defaults_yaml(), end="")
