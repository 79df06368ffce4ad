"""One error base for the product, one subclass per area (docs/ARCHITECTURE.md "Conventions", rule 6).

Messages name the offending file / key / value and what the user can do.
"""
from __future__ import annotations


class ReefMapError(Exception):
    """Base of every error the product raises on purpose."""


class ConfigError(ReefMapError):
    """A config file or a ``--set`` override is invalid."""


class SurveyError(ReefMapError):
    """A survey folder breaks the input contract (docs/ARCHITECTURE.md "Survey folder")."""

    def __init__(self, root, problems):
        self.root = str(root)
        self.problems = list(problems)
        lines = "\n".join(f"  - {p}" for p in self.problems)
        super().__init__(
            f"survey folder {self.root} has {len(self.problems)} problem(s):\n{lines}"
        )


class StoreError(ReefMapError):
    """The artifact store is damaged or was used wrongly."""


class StageError(ReefMapError):
    """A stage cannot run on the inputs it was given."""


class RenderError(ReefMapError):
    """The Gaussian renderer cannot run (bad inputs, missing compiler, no CUDA)."""


class SimulationError(ReefMapError):
    """A simulator preset or parameter is invalid."""


class DiskFullError(StoreError):
    """A write failed, or a stage would not fit, for lack of space on the workdir's file system.

    The message (built by storage.diskspace) names the path, the cause, the bytes needed and free
    and the fix; the numbers are also attributes (``None`` where unknown). ``args`` is the message
    alone, so the error pickles (a Dask worker sends it back) with its attributes."""

    def __init__(self, message: str, *, path: str | None = None, needed: int | None = None,
                 free: int | None = None, mount: str | None = None, stage: str | None = None):
        super().__init__(message)
        self.path, self.needed, self.free, self.mount, self.stage = path, needed, free, mount, stage
