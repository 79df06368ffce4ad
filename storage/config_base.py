"""Base class of every typed, frozen config section (docs/ARCHITECTURE.md "Conventions", rule 5).

Each stage module defines its own section as a subclass of :class:`Section`;
``flows/config.py`` assembles them into the run config. Unknown keys and bad values
are rejected by pydantic on load; :func:`format_validation_error` turns pydantic's
error into one message naming the key, the value and what is allowed.
"""
from __future__ import annotations

import os
from pathlib import Path

from typing import Annotated

from pydantic import BaseModel, BeforeValidator, ConfigDict, ValidationError


class Section(BaseModel):
    """A frozen config section: unknown keys are errors, values are validated."""

    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)


def machine_cores() -> int:
    """CPU cores this process may use: its affinity mask (taskset, cgroup cpusets), else
    os.cpu_count(). The default of the thread-count knobs (run.max_workers,
    monodepth.torch_threads); max_workers keys nothing, torch_threads keys the monodepth
    stages (torch's CPU sums change in the last bits with the thread count)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):   # not Linux
        return max(1, os.cpu_count() or 1)


# A thread / worker count whose default (and null in a config file) is machine_cores().
Cores = Annotated[int, BeforeValidator(lambda v: machine_cores() if v is None else v)]


def format_validation_error(err: ValidationError, prefix: str = "", source: str = "") -> str:
    """One readable line per problem: ``key: got VALUE; MESSAGE``."""
    lines = []
    for e in err.errors():
        key = ".".join(str(p) for p in (prefix.split(".") if prefix else []) + list(e["loc"]))
        if e["type"] == "extra_forbidden":
            msg = "unknown key (remove it or check its spelling against configs/default.yaml)"
        else:
            msg = e["msg"]
        val = e.get("input")
        lines.append(f"{key}: got {val!r}; {msg}")
    where = f" in {source}" if source else ""
    return f"invalid configuration{where}:\n" + "\n".join(f"  - {l}" for l in lines)


def read_yaml_mapping(path: Path, error: type[Exception], what: str, expected: str = "a mapping") -> dict:
    """The mapping in a YAML file (empty file = {}); ``error`` names the file otherwise."""
    import yaml

    try:
        loaded = yaml.safe_load(Path(path).read_text()) or {}
    except yaml.YAMLError as e:
        raise error(f"{what} {path} is not valid YAML: {e}") from e
    if not isinstance(loaded, dict):
        raise error(f"{what} {path} must be {expected}, got {type(loaded).__name__}")
    return loaded
