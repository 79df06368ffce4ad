"""Typed handles of the artifacts later stages read (docs/ARCHITECTURE.md "Stage graph").

A handle wraps a :class:`storage.store.Manifest` and reads its files on demand; the stages
keep taking manifests (the cache keys them by digest) and wrap the ones they read.
"""
from __future__ import annotations

from functools import cached_property
from pathlib import Path

from storage import formats
from storage.store import Manifest
from storage.survey import IngestedSurvey, read_ingested


class IngestArtifact:
    """The ingest artifact (flows/nodes/ingest.py): ``survey.json``, ``frames.parquet``,
    ``sensors/<stream>.parquet``."""

    def __init__(self, manifest: Manifest):
        self.manifest = manifest

    def path(self, rel: str = "") -> Path:
        return self.manifest.path(rel)

    @cached_property
    def survey(self) -> IngestedSurvey:
        """survey.json, read once per handle (StoreError naming the field and the fix when broken)."""
        return read_ingested(self.path("survey.json"))

    def frames(self):
        """frames.parquet: stamp_s (common clock), stamp_raw_s, file, name, digest."""
        return formats.read_table(self.path("frames.parquet"))

    def sensor_path(self, stream: str) -> Path:
        return self.path(f"sensors/{stream}.parquet")

    def has_sensor(self, stream: str) -> bool:
        return self.sensor_path(stream).is_file()

    def sensor(self, stream: str):
        """sensors/<stream>.parquet (stamps on the common clock; pressure with depth_m)."""
        return formats.read_table(self.sensor_path(stream))
