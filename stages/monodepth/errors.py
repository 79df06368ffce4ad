"""The monodepth stage's error (docs/ARCHITECTURE.md "Conventions", rule 6: one subclass per area)."""
from __future__ import annotations

from storage.errors import ReefMapError


class DepthError(ReefMapError):
    """Metric depth cannot be computed: missing/invalid model folder, no usable frames, bad inputs."""
