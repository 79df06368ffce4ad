"""Free space on the workdir's file system: the check before a stage, and the error a write raises
when it finds none (docs/ARCHITECTURE.md "Artifacts, caching and resume": a write that fails
publishes nothing, and rerunning the same command resumes).

**When a write fails for lack of space** (an ``OSError`` with errno ENOSPC or EDQUOT, or a library
error that says "No space left on device" / "Disk quota exceeded", anywhere in its cause chain), or
when a writer only says that it failed (``cv2.imwrite`` returns False) and the file system it wrote
to has less free than the size being written (or than :data:`LOW_FREE_BYTES`), the store and the
writers of storage.formats raise :class:`storage.errors.DiskFullError`, whose message names the
path, the cause, the bytes needed and free and the fix (:func:`disk_full`).

**Before a stage runs** (flows/stage.py), the free space of the workdir's file system must be at
least the stage's estimated need, else it stops with the same error before anything of it starts
(:func:`check_free`). The estimate is deliberately simple::

    need = floor + mean size of the stage's published artifacts x the artifacts still to make

- *floor*: ``REEFMAP_MIN_FREE_BYTES`` (bytes; a suffix K, M, G, T for KiB, MiB, GiB, TiB is
  allowed; ``0`` turns the check off), default :data:`DEFAULT_MIN_FREE_BYTES` (256 MiB). It is
  also the headroom the run journal, the summary and the digest cache write into.
- *mean*: the files and manifest of up to :data:`SAMPLE` published artifacts of the same stage
  and of the same kind (per-frame artifacts for a per-frame stage, the stage's own artifact
  otherwise), read from ``artifacts/<stage>/`` once per process and updated as this process
  publishes more. A stage that has published nothing yet (its first run) is checked against the
  floor alone.
- *artifacts still to make*: for a stage mapped over frames, the frames not cached when it is
  submitted (each frame's task checks again for its own one); 1 for any other stage.

Each stage is checked against the space free when it is submitted, not net of what stages
running beside it will still write.
"""
from __future__ import annotations

import errno
import json
import logging
import os
import shutil
import threading
from dataclasses import dataclass
from pathlib import Path

from storage.errors import DiskFullError, StoreError

logger = logging.getLogger(__name__)

KiB, MiB, GiB, TiB = 1 << 10, 1 << 20, 1 << 30, 1 << 40
ENV_MIN_FREE = "REEFMAP_MIN_FREE_BYTES"
DEFAULT_MIN_FREE_BYTES = 256 * MiB
LOW_FREE_BYTES = 1 * MiB   # a write that failed without saying why, with less free than this, failed for lack of space
SAMPLE = 64                # published manifests read to size a stage's artifacts
NO_SPACE_ERRNOS = frozenset(e for e in (errno.ENOSPC, getattr(errno, "EDQUOT", None)) if e is not None)
_NO_SPACE_TEXTS = ("no space left on device", "disk quota exceeded")
_SUFFIX = {"": 1, "B": 1, "K": KiB, "KB": KiB, "KIB": KiB, "M": MiB, "MB": MiB, "MIB": MiB,
           "G": GiB, "GB": GiB, "GIB": GiB, "T": TiB, "TB": TiB, "TIB": TiB}


def min_free_bytes() -> int:
    """The floor of every stage's need: ``REEFMAP_MIN_FREE_BYTES`` or 256 MiB (see the module docstring)."""
    raw = os.environ.get(ENV_MIN_FREE, "").strip()
    if not raw:
        return DEFAULT_MIN_FREE_BYTES
    num = raw.rstrip("bBkKmMgGtTiI ")
    suffix = raw[len(num):].strip().upper()
    try:
        value = float(num) * _SUFFIX[suffix]
    except (ValueError, KeyError):
        value = -1.0
    if value < 0:
        raise StoreError(f"{ENV_MIN_FREE}={raw!r}: expected a number of bytes, optionally with K, M, G or T "
                         f"(KiB, MiB, GiB, TiB), e.g. 256M; 0 turns the free-space check off")
    return int(value)


def existing(path: str | os.PathLike) -> Path:
    """``path`` or its nearest ancestor that exists (the file system a new file would land on)."""
    p = Path(os.path.abspath(path))
    while not p.exists() and p.parent != p:
        p = p.parent
    return p


def free_bytes(path: str | os.PathLike) -> int | None:
    """Bytes this process may still write on the file system of ``path`` (statvfs f_bavail), or None."""
    try:
        return shutil.disk_usage(existing(path)).free
    except OSError:
        return None


def mount_point(path: str | os.PathLike) -> Path:
    p = existing(path)
    while not os.path.ismount(p) and p.parent != p:
        p = p.parent
    return p


def is_no_space(exc: BaseException | None) -> bool:
    """Whether ``exc`` (or an exception in its cause / context chain) says the disk or quota is full."""
    seen = 0
    while exc is not None and seen < 8:
        if isinstance(exc, OSError) and exc.errno in NO_SPACE_ERRNOS:
            return True
        if any(t in str(exc).lower() for t in _NO_SPACE_TEXTS):
            return True
        exc = exc.__cause__ or exc.__context__
        seen += 1
    return False


def looks_full(path: str | os.PathLike, needed: int | None) -> bool:
    """For a writer that only said it failed: whether the file system of ``path`` has less free
    than the size being written (or than LOW_FREE_BYTES), so that lack of space is the likely cause."""
    free = free_bytes(path)
    return free is not None and free < max(needed or 0, LOW_FREE_BYTES)


def short_bytes(n: int | float) -> str:
    """``n`` bytes in binary units, one decimal: "322.8 MiB" ("17 B" below a KiB)."""
    n = int(n)
    for unit, size in (("TiB", TiB), ("GiB", GiB), ("MiB", MiB), ("KiB", KiB)):
        if abs(n) >= size:
            return f"{n / size:.1f} {unit}"
    return f"{n} B"


def fmt_bytes(n: int | float | None) -> str:
    """``n`` bytes for an error message: short, with the exact count ("225.0 KiB (230,400 bytes)")."""
    if n is None:
        return "an unknown number of bytes"
    n = int(n)
    return f"{short_bytes(n)} ({n:,} bytes)" if abs(n) >= KiB else f"{n:,} bytes"


def _fix(extra: str = "") -> str:
    return ("Free space on that file system, or move the workdir to one with more (--workdir elsewhere); "
            f"then rerun the same command to resume: nothing finished is recomputed{extra}")


def disk_full(path: str | os.PathLike, needed: int | None, *, cause: BaseException | None = None,
              stage: str | None = None) -> DiskFullError:
    """The error for a write of ``needed`` bytes to ``path`` that found no space (raise it ``from cause``)."""
    free, mount = free_bytes(path), mount_point(path)
    said = ""
    if cause is not None and not (isinstance(cause, OSError) and cause.errno in NO_SPACE_ERRNOS):
        said = f" (the writer said: {type(cause).__name__}: {str(cause)[:200]})"
    who = f" (stage {stage})" if stage else ""
    msg = (f"no space left on device: cannot write {path}{who}: it needs {fmt_bytes(needed)}, "
           f"{fmt_bytes(free)} free on the file system mounted at {mount}{said}. " + _fix())
    return DiskFullError(msg, path=str(path), needed=needed, free=free, mount=str(mount), stage=stage)


# -- the estimate before a stage ------------------------------------------------------------------
@dataclass
class _Sizes:
    count: int = 0
    total: int = 0      # [bytes] files + manifest of the artifacts counted

    def add(self, nbytes: int) -> None:
        self.count += 1
        self.total += int(nbytes)

    @property
    def mean(self) -> float | None:
        return self.total / self.count if self.count else None


_sizes: dict[tuple[str, str, bool], _Sizes] = {}
_sizes_lock = threading.Lock()


def _sample(stage_dir: Path) -> dict[bool, _Sizes]:
    """Sizes of up to SAMPLE published artifacts under ``artifacts/<stage>/``, per-item and not."""
    out = {True: _Sizes(), False: _Sizes()}
    try:
        it = os.scandir(stage_dir)
    except OSError:
        return out
    read = 0
    with it:
        for entry in it:
            if read >= SAMPLE:
                break
            mf = Path(entry.path) / "manifest.json"
            try:
                raw = mf.read_bytes()
                body = json.loads(raw)
                size = len(raw) + sum(int(f["size"]) for f in body["files"])
            except (OSError, ValueError, TypeError, KeyError):
                continue
            read += 1
            out[body.get("item") is not None].add(size)
    return out


def stage_sizes(artifacts_root: str | os.PathLike, stage: str, per_item: bool) -> _Sizes:
    """The running size statistics of a stage's artifacts of one kind (sampled once per process)."""
    root = str(artifacts_root)
    with _sizes_lock:
        got = _sizes.get((root, stage, per_item))
    if got is not None:
        return got
    sampled = _sample(Path(root) / stage)
    with _sizes_lock:
        for kind, s in sampled.items():
            _sizes.setdefault((root, stage, kind), s)
        return _sizes[(root, stage, per_item)]


def record_published(artifacts_root: str | os.PathLike, stage: str, per_item: bool, nbytes: int) -> None:
    """Count an artifact this process just published into the stage's mean."""
    s = stage_sizes(artifacts_root, stage, per_item)
    with _sizes_lock:
        s.add(nbytes)


@dataclass(frozen=True)
class Need:
    """A stage's estimated need of free space, and how it was reached."""

    bytes: int
    floor: int
    mean: float | None
    left: int
    sampled: int

    def rule(self, stage: str, per_item: bool) -> str:
        floor = f"the floor {ENV_MIN_FREE} = {fmt_bytes(self.floor)}"
        if self.mean is None:
            return f"{floor} alone: no published artifact of {stage} to size it by yet"
        unit = "frame(s)" if per_item else "artifact(s)"
        return (f"{floor} + {self.left} {unit} left x {fmt_bytes(self.mean)}, the mean of {self.sampled} "
                f"published artifact(s) of {stage}")


def estimate(artifacts_root: str | os.PathLike, stage: str, left: int, per_item: bool) -> Need:
    """need = floor + mean published size of the stage's artifacts of this kind x ``left``."""
    floor = min_free_bytes()
    s = stage_sizes(artifacts_root, stage, per_item)
    mean = s.mean
    return Need(int(floor + (mean or 0.0) * left), floor, mean, left, s.count)


def check_free(workdir: str | os.PathLike, stage: str, left: int, per_item: bool) -> Need:
    """Raise DiskFullError when the workdir's file system has less free than the stage's estimated
    need (nothing of the stage has started); returns the estimate. A floor of 0 checks nothing."""
    artifacts_root = Path(workdir).resolve() / "artifacts"     # as ArtifactStore.root: one size table per store
    need = estimate(artifacts_root, stage, left, per_item)
    if need.floor <= 0:
        return need
    free = free_bytes(workdir)
    if free is None or free >= need.bytes:
        return need
    mount = mount_point(workdir)
    msg = (f"no space left for stage {stage} (workdir {workdir}): it needs about {fmt_bytes(need.bytes)}, "
           f"{fmt_bytes(free)} free on the file system mounted at {mount}. Nothing of {stage} was started. "
           f"The estimate: {need.rule(stage, per_item)}. "
           + _fix(f"; {ENV_MIN_FREE} sets the floor (0 turns the check off)"))
    raise DiskFullError(msg, path=str(workdir), needed=need.bytes, free=free, mount=str(mount), stage=stage)
