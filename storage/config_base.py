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

from pydantic import BaseModel, BeforeValidator, ConfigDict, ValidationError, field_validator


class Section(BaseModel):
    """A frozen config section: unknown keys are errors, values are validated."""

    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)

    @field_validator("*", mode="after")
    @classmethod
    def _int64(cls, v):
        """No setting takes an integer past 64 bits (numpy, torch and config.yaml's dump cannot hold one:
        ``--set monodepth.torch_threads=0xfff…`` loaded, then failed writing the run's config.yaml)."""
        if _has_long_int(v):
            raise ValueError(f"an integer past 64 bits ({safe_repr(v, 80)}); use a number between -2**63 and 2**63 - 1")
        return v


def _has_long_int(v) -> bool:
    if isinstance(v, int) and not isinstance(v, bool):
        return not -(2 ** 63) <= v < 2 ** 63
    if isinstance(v, (list, tuple, set, frozenset)):
        return any(_has_long_int(x) for x in v)
    if isinstance(v, dict):
        return any(_has_long_int(x) for x in v.values())
    return False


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


def safe_repr(value, limit: int = 1000) -> str:
    """repr(value) for a message, cut at ``limit`` characters; an int of more digits than Python prints
    (sys.get_int_max_str_digits(): repr raises ValueError) is shown by its size."""
    try:
        r = repr(value)
    except ValueError:   # an int, or a container holding one, past the digit limit
        r = f"<an integer of {value.bit_length()} bits>" if isinstance(value, int) else \
            f"<a {type(value).__name__} holding an integer too long to print>"
    return r if len(r) <= limit else f"{r[:limit]}… ({len(r)} characters)"


def format_validation_error(err: ValidationError, prefix: str = "", source: str = "") -> str:
    """One readable line per problem: ``key: got VALUE; MESSAGE``."""
    lines = []
    for e in err.errors():
        key = ".".join(str(p) for p in (prefix.split(".") if prefix else []) + list(e["loc"]))
        if e["type"] == "extra_forbidden":
            msg = "unknown key (remove it or check its spelling against configs/default.yaml)"
        else:
            msg = e["msg"]
        lines.append(f"{key}: got {safe_repr(e.get('input'))}; {msg}")
    where = f" in {source}" if source else ""
    return f"invalid configuration{where}:\n" + "\n".join(f"  - {l}" for l in lines)


class YamlProblem(ValueError):
    """What :func:`load_yaml` could not load: ``reason`` and the 1-based ``line`` (None: unknown)."""

    def __init__(self, reason: str, line: int | None = None):
        super().__init__(reason if line is None else f"line {line}: {reason}")
        self.reason, self.line = reason, line


def load_yaml(text: str):
    """``yaml.safe_load(text)``; :class:`YamlProblem` for anything PyYAML cannot load: bad syntax
    (its YAMLError), nesting deeper than Python's stack (RecursionError), a value its constructors
    refuse with a plain exception (``2020-13-45``: ValueError; ``!!bool x``: KeyError; an integer of
    more than ``sys.get_int_max_str_digits()`` digits: ValueError), named by its line."""
    import yaml

    try:
        return yaml.load(text, Loader=_safe_loader())
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        raise YamlProblem(str(getattr(e, "problem", None) or e), mark.line + 1 if mark else None) from None
    except RecursionError:
        raise YamlProblem("nested too deeply (lists or mappings inside each other hundreds of levels deep); "
                          "flatten it") from None


_LOADER = None


def _safe_loader():
    """yaml.SafeLoader whose constructors' plain exceptions become a ConstructorError at the value's line."""
    global _LOADER
    if _LOADER is None:
        import sys

        import yaml

        class SafeLoader(yaml.SafeLoader):
            def construct_object(self, node, deep=False):
                try:
                    return super().construct_object(node, deep=deep)
                except (yaml.YAMLError, RecursionError):
                    raise
                except Exception as e:   # the value's text, not the loader, is wrong
                    value = node.value if isinstance(node, yaml.ScalarNode) else ""
                    shown = repr(value) if len(value) <= 40 else f"{value[:20]!r}… ({len(value)} characters)"
                    kind = node.tag.rsplit(":", 1)[-1]
                    if "integer string conversion" in str(e):
                        why = f"a number of more than {getattr(sys, 'get_int_max_str_digits', lambda: 4300)()} digits"
                    else:
                        why = f"{type(e).__name__}: {e}"
                    raise yaml.constructor.ConstructorError(
                        None, None, f"the value {shown} cannot be read as !!{kind} ({why}); "
                        "fix it, or quote it to make it a string", node.start_mark) from None

        _LOADER = SafeLoader
    return _LOADER


def read_yaml_text(path: Path, error: type[Exception], what: str) -> str:
    """The text of a YAML file; ``error`` naming the file when it cannot be read or is not UTF-8."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise error(f"{what} {path} cannot be read ({e.strerror or e})") from None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise error(f"{what} {path} is not UTF-8 text (byte 0x{data[e.start]:02x} at offset {e.start}); "
                    f"save it as UTF-8") from None


def read_yaml_mapping(path: Path, error: type[Exception], what: str, expected: str = "a mapping") -> dict:
    """The mapping in a YAML file (empty file = {}); ``error`` names the file otherwise."""
    text = read_yaml_text(path, error, what)
    try:
        loaded = load_yaml(text) or {}
    except YamlProblem as e:
        line = f" (line {e.line})" if e.line else ""
        raise error(f"{what} {path} is not valid YAML{line}: {e.reason}") from None
    if not isinstance(loaded, dict):
        raise error(f"{what} {path} must be {expected}, got {type(loaded).__name__}")
    return loaded
