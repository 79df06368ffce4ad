"""Content-addressed artifact store with atomic publish (DESIGN.md "Caching and resume").

Layout under the workdir::

    artifacts/<stage>/<key>/           one finished artifact: its files + manifest.json
    artifacts/.tmp/<stage>-<key>-<pid>-<n>/   work in progress; never read

A stage writes into a fresh temporary folder; :meth:`ArtifactStore.publish` writes the
manifest (files with size and sha256, figures) last and moves the folder into place
with one rename. :meth:`ArtifactStore.lookup` returns a manifest only when every file
it lists is present with the recorded size and digest; a damaged artifact is moved
aside to ``artifacts/.damaged/`` and reported as a miss, so it is recomputed, never used.
"""
from __future__ import annotations

import itertools
import json
import logging
import os
import shutil
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterator

from storage.errors import StoreError
from storage.hashing import sha256_bytes, sha256_file

logger = logging.getLogger(__name__)

MANIFEST = "manifest.json"
_counter = itertools.count()


@dataclass(frozen=True)
class FileEntry:
    path: str          # relative to the artifact folder, POSIX separators
    size: int          # [bytes]
    sha256: str


@dataclass(frozen=True)
class Manifest:
    """What a stage produced. Small: tasks pass these, never big arrays."""

    stage: str
    key: str
    root: str                          # absolute path of the artifact folder
    inputs: dict[str, Any]             # input name -> content digest
    config: dict[str, Any]             # the stage's config section
    code_version: str                  # stage version + code fingerprint
    files: tuple[FileEntry, ...]
    figures: dict[str, Any]
    created_s: float
    wall_s: float
    item: str | None = None            # per-frame stages: the frame this is for
    digest: str = ""                   # content digest of the artifact (its files)

    def path(self, rel: str = "") -> Path:
        return Path(self.root) / rel if rel else Path(self.root)

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d.pop("root")
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any], root: Path) -> "Manifest":
        d = dict(d)
        d["files"] = tuple(FileEntry(**f) for f in d["files"])
        return cls(root=str(root), **d)


def content_digest(files: tuple[FileEntry, ...], figures: dict[str, Any]) -> str:
    body = json.dumps(
        {"files": [[f.path, f.sha256] for f in files], "figures": figures},
        sort_keys=True, default=str,
    )
    return "art:" + sha256_bytes(body.encode())[:32]


class ArtifactStore:
    """The store rooted at ``<workdir>/artifacts``."""

    def __init__(self, workdir: str | os.PathLike):
        self.workdir = Path(workdir).resolve()
        self.root = self.workdir / "artifacts"
        self.tmp = self.root / ".tmp"

    def artifact_dir(self, stage: str, key: str) -> Path:
        return self.root / stage / key

    # -- reading ----------------------------------------------------------------
    def lookup(self, stage: str, key: str, verify: bool = True) -> Manifest | None:
        """The manifest of an intact artifact, or None (missing or damaged)."""
        d = self.artifact_dir(stage, key)
        mf = d / MANIFEST
        if not mf.is_file():
            return None
        try:
            m = Manifest.from_json(json.loads(mf.read_text()), d)
        except (OSError, ValueError, TypeError, KeyError) as e:
            self._quarantine(d, f"unreadable manifest ({e})")
            return None
        if verify:
            problem = self._verify(m)
            if problem:
                self._quarantine(d, problem)
                return None
        return m

    def _verify(self, m: Manifest) -> str | None:
        for f in m.files:
            p = m.path(f.path)
            try:
                size = p.stat().st_size
            except OSError:
                return f"file {f.path} is missing"
            if size != f.size:
                return f"file {f.path} has {size} bytes, manifest says {f.size}"
            if sha256_file(p) != f.sha256:
                return f"file {f.path} does not match its sha256"
        return None

    def _quarantine(self, d: Path, why: str) -> None:
        logger.warning("artifact %s is damaged (%s): it will be recomputed", d, why)
        dest = self.root / ".damaged" / f"{d.parent.name}-{d.name}-{int(time.time() * 1e3)}"
        dest.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.replace(d, dest)
        except OSError:
            shutil.rmtree(d, ignore_errors=True)

    # -- writing ----------------------------------------------------------------
    @contextmanager
    def staging(self, stage: str, key: str) -> Iterator[Path]:
        """A fresh, empty temporary folder; removed if the body raises."""
        self.tmp.mkdir(parents=True, exist_ok=True)
        d = self.tmp / f"{stage}-{key}-{os.getpid()}-{next(_counter)}"
        d.mkdir()
        try:
            yield d
        except BaseException:
            shutil.rmtree(d, ignore_errors=True)
            raise

    def publish(
        self,
        tmp_dir: Path,
        *,
        stage: str,
        key: str,
        inputs: dict[str, Any],
        config: dict[str, Any],
        code_version: str,
        figures: dict[str, Any],
        wall_s: float,
        item: str | None = None,
    ) -> Manifest:
        """Write the manifest last, then move ``tmp_dir`` into place in one rename."""
        if (tmp_dir / MANIFEST).exists():
            raise StoreError(f"stage {stage} wrote a file named {MANIFEST}; that name is the store's")
        entries = []
        for p in sorted(q for q in tmp_dir.rglob("*") if q.is_file()):
            entries.append(FileEntry(p.relative_to(tmp_dir).as_posix(), p.stat().st_size, sha256_file(p)))
        files = tuple(entries)
        figures = json.loads(json.dumps(figures, default=_figure_default))
        body = {
            "stage": stage, "key": key, "inputs": inputs, "config": config,
            "code_version": code_version, "files": [asdict(f) for f in files],
            "figures": figures, "created_s": time.time(), "wall_s": wall_s, "item": item,
            "digest": content_digest(files, figures),
        }
        with open(tmp_dir / MANIFEST, "w") as f:
            json.dump(body, f, indent=1, sort_keys=True)
            f.flush()
            os.fsync(f.fileno())
        dest = self.artifact_dir(stage, key)
        dest.parent.mkdir(parents=True, exist_ok=True)
        if dest.exists():
            # Another worker published the same key first, or a damaged copy is here.
            if self.lookup(stage, key) is not None:
                shutil.rmtree(tmp_dir, ignore_errors=True)
                return self.lookup(stage, key, verify=False)
        os.replace(tmp_dir, dest)
        return Manifest.from_json(body, dest)

    def clean_stale_tmp(self) -> int:
        """Remove temporary folders left by processes that are gone (a kill -9)."""
        if not self.tmp.is_dir():
            return 0
        n = 0
        for d in self.tmp.iterdir():
            try:
                pid = int(d.name.rsplit("-", 2)[-2])
            except (ValueError, IndexError):
                pid = -1
            if pid != os.getpid() and not _pid_alive(pid):
                shutil.rmtree(d, ignore_errors=True)
                n += 1
        if n:
            logger.info("removed %d half-written artifact folder(s) left by an earlier run", n)
        return n


def _pid_alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _figure_default(o: Any):
    if hasattr(o, "item"):
        return o.item()
    if hasattr(o, "tolist"):
        return o.tolist()
    return str(o)
