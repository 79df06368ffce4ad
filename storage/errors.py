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
