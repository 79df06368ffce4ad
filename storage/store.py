"""Content-addressed artifact store with atomic publish (docs/ARCHITECTURE.md "Artifacts, caching and resume").

Layout under the workdir::

    artifacts/<stage>/<key>/           one finished artifact: its files + manifest.json
    artifacts/.tmp/<stage>-<key>-<pid>-<n>/   work in progress; never read

A stage writes into a fresh temporary folder; :meth:`ArtifactStore.publish` writes the
manifest (files with size, mtime_ns and sha256, figures, timings) last and moves the
folder into place with one rename. :meth:`ArtifactStore.lookup` returns a manifest only
when every file it lists is intact; a damaged artifact is moved aside to
``artifacts/.damaged/`` and reported as a miss, so it is recomputed, never used.

What "intact" means is the verification mode (``run.verify_artifacts``):

- ``full``: every file is re-hashed (sha256) and compared with the manifest. Catches
  everything, and reads every byte of every cached artifact on every resume.
- ``fast`` (what ``true`` means): every file's size and mtime_ns are compared with the
  manifest; a file whose size or mtime differs, or whose recorded mtime is not older than
  the manifest itself (git's "racily clean" rule: a rewrite within the same timestamp tick
  would keep the mtime), is re-hashed in full. Catches deletion, truncation and any later
  rewrite; not a same-size rewrite that restores the mtime (``touch -r``, ``rsync -t``) nor
  silent bit rot: use ``full`` for those. An old manifest without mtimes is checked in full.
- ``off``: only the manifest must be there.

The fully cached resume of a tektite-sized workdir (4,800 frames x 3 per-frame stages):
see benchmarks/bench_resume.py for the measured figures of each mode.

What survives a power loss (or a kernel panic; a kill -9 or an OOM keeps even more, since
the page cache survives those):

- A published artifact: publish fsyncs every file as it hashes it, then the manifest,
  renames the folder into place and fsyncs the stage folder that holds the new name. Once
  publish returns, the artifact is durable. A power loss before that leaves either no
  artifact (recomputed) or a complete one, never one that lookup would accept half-written.
- ``artifacts/.tmp/``: whatever was in progress; removed by the next run (clean_stale_tmp).
- ``cache/file-digests.json`` (storage.hashing.FileDigestCache): saved atomically and
  fsynced every few hundred files / seconds; a power loss loses at most the digests since
  the last save (those files are re-hashed, results unchanged).
- The run journal (``runs/<id>/events.jsonl``, summary, ``runs/latest``) is not fsynced:
  its last lines can be lost, so ``status`` may show finished stages as interrupted. The
  store, not the journal, decides what a resume recomputes.

A full disk (storage.diskspace): a write in the staging folder (the stage's own, or the manifest's
in publish) that fails for lack of space raises storage.errors.DiskFullError, naming the path,
the bytes needed and free and the fix. The staging folder is removed (that frees what it held),
nothing is published, and the rerun recomputes only the artifacts that were not published.
"""
from __future__ import annotations

import hashlib
import itertools
import json
import logging
import os
import shutil
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterator, Literal

from storage import diskspace
from storage.errors import DiskFullError, StoreError
from storage.hashing import fsync_dir, sha256_bytes

VerifyMode = Literal["full", "fast", "off"]

logger = logging.getLogger(__name__)

MANIFEST = "manifest.json"
_counter = itertools.count()


@dataclass(frozen=True)
class FileEntry:
    path: str          # relative to the artifact folder, POSIX separators
    size: int          # [bytes]
    sha256: str
    mtime_ns: int | None = None   # [ns] st_mtime_ns at publish (for "fast" verification); None in old manifests


def verify_mode(value: bool | str | None) -> VerifyMode:
    """run.verify_artifacts as a mode: true -> "fast", false -> "off", or the mode itself."""
    if value is True or value is None:
        return "fast"
    if value is False:
        return "off"
    if value in ("full", "fast", "off"):
        return value
    raise StoreError(f"verify_artifacts={value!r}: expected full, fast, off, true (= fast) or false (= off)")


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
    figures: dict[str, Any]            # deterministic results: part of the digest
    created_s: float
    wall_s: float
    item: str | None = None            # per-frame stages: the frame this is for
    digest: str = ""                   # content digest of the artifact (its files + figures)
    timings: dict[str, Any] = field(default_factory=dict)  # wall times the stage measured [s]: never in the digest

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
        d["timings"] = d.get("timings") or {}
        return cls(root=str(root), **d)


def content_digest(files: tuple[FileEntry, ...], figures: dict[str, Any]) -> str:
    """What keys the stages downstream: the files' bytes and the deterministic figures;
    never timings, mtimes, creation times or wall times (a stage recomputed with identical
    files leaves everything downstream cached)."""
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
    def lookup(self, stage: str, key: str, verify: bool | str = True) -> Manifest | None:
        """The manifest of an intact artifact, or None (missing or damaged).

        ``verify``: "full" | "fast" | "off", or true (= "fast") / false (= "off"); see the
        module docstring."""
        mode = verify_mode(verify)
        d = self.artifact_dir(stage, key)
        mf = d / MANIFEST
        try:
            raw = mf.read_bytes()
            mf_mtime_ns = os.stat(mf).st_mtime_ns
        except FileNotFoundError:
            return None
        except OSError as e:
            if not mf.is_file():
                return None
            self._quarantine(d, f"unreadable manifest ({e})")
            return None
        try:
            m = Manifest.from_json(json.loads(raw), d)
        except (ValueError, TypeError, KeyError) as e:
            self._quarantine(d, f"unreadable manifest ({e})")
            return None
        if mode != "off":
            problem = self._verify(m, mode, mf_mtime_ns)
            if problem:
                self._quarantine(d, problem)
                return None
        return m

    def _verify(self, m: Manifest, mode: VerifyMode = "full", manifest_mtime_ns: int | None = None) -> str | None:
        for f in m.files:
            p = m.path(f.path)
            try:
                st = p.stat()
            except OSError:
                return f"file {f.path} is missing"
            if st.st_size != f.size:
                return f"file {f.path} has {st.st_size} bytes, manifest says {f.size}"
            if (mode == "fast" and f.mtime_ns is not None and st.st_mtime_ns == f.mtime_ns
                    and manifest_mtime_ns is not None and f.mtime_ns < manifest_mtime_ns):
                continue                 # unchanged since publish (and not racily clean)
            if _sha256(p) != f.sha256:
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
    def staging(self, stage: str, key: str, need_bytes: int | None = None) -> Iterator[Path]:
        """A fresh, empty temporary folder; removed if the body raises.

        A failure for lack of space (creating the folder, or in the body: a stage's own writes,
        publish) is raised as DiskFullError; ``need_bytes`` is what it says was needed when the
        failing write does not know its own size (the stage's estimate, storage.diskspace)."""
        d = self.tmp / f"{stage}-{key}-{os.getpid()}-{next(_counter)}"
        try:
            self.tmp.mkdir(parents=True, exist_ok=True)
            d.mkdir()
        except OSError as e:
            if diskspace.is_no_space(e):
                raise diskspace.disk_full(d, need_bytes, cause=e, stage=stage) from e
            raise
        try:
            yield d
        except BaseException as e:
            shutil.rmtree(d, ignore_errors=True)
            if isinstance(e, Exception) and not isinstance(e, DiskFullError) and diskspace.is_no_space(e):
                where = getattr(e, "filename", None) or d
                raise diskspace.disk_full(where, need_bytes, cause=e, stage=stage) from e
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
        timings: dict[str, Any] | None = None,
    ) -> Manifest:
        """Write the manifest last, then move ``tmp_dir`` into place in one rename.

        ``figures`` key the stages downstream (they enter the content digest); ``timings``
        (wall times) are recorded beside them and never do. A write (or fsync) that fails for
        lack of space raises DiskFullError and publishes nothing (``tmp_dir`` stays, for
        staging to remove)."""
        try:
            return self._publish(tmp_dir, stage=stage, key=key, inputs=inputs, config=config,
                                 code_version=code_version, figures=figures, wall_s=wall_s, item=item,
                                 timings=timings)
        except OSError as e:   # an fsync, a folder or the rename (the manifest's write says its own size)
            if diskspace.is_no_space(e):
                raise diskspace.disk_full(e.filename or tmp_dir, _held_bytes(tmp_dir), cause=e, stage=stage) from e
            raise

    def _publish(self, tmp_dir: Path, *, stage: str, key: str, inputs: dict[str, Any], config: dict[str, Any],
                 code_version: str, figures: dict[str, Any], wall_s: float, item: str | None,
                 timings: dict[str, Any] | None) -> Manifest:
        if (tmp_dir / MANIFEST).exists():
            raise StoreError(f"stage {stage} wrote a file named {MANIFEST}; that name is the store's")
        entries = []
        for p in sorted(q for q in tmp_dir.rglob("*") if q.is_file()):
            digest = _sha256(p, fsync=True)    # durable before the manifest that vouches for it
            st = p.stat()
            entries.append(FileEntry(p.relative_to(tmp_dir).as_posix(), st.st_size, digest, st.st_mtime_ns))
        files = tuple(entries)
        figures = json.loads(json.dumps(figures, default=_figure_default))
        timings = json.loads(json.dumps(timings or {}, default=_figure_default))
        body = {
            "stage": stage, "key": key, "inputs": inputs, "config": config,
            "code_version": code_version, "files": [asdict(f) for f in files],
            "figures": figures, "timings": timings, "created_s": time.time(), "wall_s": wall_s,
            "item": item, "digest": content_digest(files, figures),
        }
        text = json.dumps(body, indent=1, sort_keys=True).encode()
        try:
            with open(tmp_dir / MANIFEST, "wb") as f:
                f.write(text)
                f.flush()
                os.fsync(f.fileno())
        except OSError as e:
            if diskspace.is_no_space(e):
                raise diskspace.disk_full(tmp_dir / MANIFEST, len(text), cause=e, stage=stage) from e
            raise
        for q in sorted(q for q in tmp_dir.rglob("*") if q.is_dir()):
            fsync_dir(q)                       # the entries of subfolders (depth/, mask/ ...)
        fsync_dir(tmp_dir)
        dest = self.artifact_dir(stage, key)
        dest.parent.mkdir(parents=True, exist_ok=True)
        if dest.exists():
            # Another worker published the same key first, or a damaged copy is here.
            if self.lookup(stage, key, verify="full") is not None:
                shutil.rmtree(tmp_dir, ignore_errors=True)
                return self.lookup(stage, key, verify="off")
        try:
            os.replace(tmp_dir, dest)
        except OSError as e:
            # Lost a race: another attempt of the same key (a Dask worker declared dead that
            # was still running, a second run of the workdir) renamed its copy in between.
            won = self.lookup(stage, key, verify="full")
            if won is None:
                if diskspace.is_no_space(e):
                    raise
                raise StoreError(f"cannot publish {stage} artifact {key} at {dest}: {e}") from e
            shutil.rmtree(tmp_dir, ignore_errors=True)
            return won
        fsync_dir(dest.parent)                 # the rename itself survives a power loss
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
            if pid != os.getpid() and not pid_alive(pid):
                shutil.rmtree(d, ignore_errors=True)
                n += 1
        if n:
            logger.info("removed %d half-written artifact folder(s) left by an earlier run", n)
        return n


def pid_alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _held_bytes(folder: Path) -> int | None:
    """Bytes of the files under ``folder`` (what publishing it writes out), None if unreadable."""
    try:
        return sum(q.stat().st_size for q in folder.rglob("*") if q.is_file())
    except OSError:
        return None


def _sha256(path: Path, fsync: bool = False) -> str:
    """sha256 of a file; with ``fsync`` the file is also flushed to disk (same open)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            chunk = f.read(1 << 20)
            if not chunk:
                break
            h.update(chunk)
        if fsync:
            os.fsync(f.fileno())
    return h.hexdigest()


def _figure_default(o: Any):
    if hasattr(o, "item"):
        return o.item()
    if hasattr(o, "tolist"):
        return o.tolist()
    return str(o)
