"""Content digests and code fingerprints for cache keys (docs/ARCHITECTURE.md "Artifacts, caching and resume").

A stage's key = stage name + stage version + code fingerprint + config section + the
content digests of its inputs. Paths are never hashed as strings: a file is hashed by
its bytes (memoised on (path, size, mtime_ns) so an unchanged 80 GB survey is read
once), a folder by the sorted (relative path, file digest) pairs.
"""
from __future__ import annotations

import ast
import hashlib
import importlib.machinery
import importlib.util
import inspect
import json
import os
import sys
import threading
import time
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, Callable, Iterable

from storage.errors import StoreError

_CHUNK = 1 << 20
PROJECT_PACKAGES = ("flows", "stages", "storage")
# The caching and orchestration machinery: it decides *whether* a stage runs, never what
# the stage computes, so a change in it must not invalidate every artifact of a survey.
INFRASTRUCTURE = frozenset({
    "flows", "flows.stage", "flows._prefect", "flows.runs", "flows.progress", "flows.pipeline",
    "storage", "storage.store", "storage.hashing", "storage.errors", "storage.config_base",
})


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            chunk = f.read(_CHUNK)
            if not chunk:
                break
            h.update(chunk)
    return h.hexdigest()


class FileDigestCache:
    """Memoises file digests on (resolved path, size, mtime_ns); persisted as JSON.

    The same idea as git's index or make's timestamps, but the key still ends in a
    content digest, so a touched-but-identical file gives the same cache key.

    The table is saved while a run hashes, not only when it ends: after every
    ``flush_every`` newly hashed files or ``flush_every_s`` seconds since the last save,
    whichever comes first, so a run killed with kill -9 (or an OOM, a power loss) leaves
    every digest but the last few behind and the next run does not re-hash the survey.
    Each save writes a temporary file, fsyncs it and renames it over the table (then
    fsyncs the folder): a reader sees the old table or the new one, never half of one.
    Neither threshold can change a digest, hence no cache key and no result: they only
    decide when the table is written."""

    def __init__(self, path: Path | None = None, flush_every: int = 200, flush_every_s: float = 10.0):
        self.path = Path(path) if path else None
        self.flush_every = max(1, int(flush_every))
        self.flush_every_s = float(flush_every_s)
        self._lock = threading.Lock()           # guards the table
        self._save_lock = threading.Lock()      # one writer of the file at a time
        self._table: dict[str, list] = {}
        self._pending = 0                       # entries hashed since the last save
        self._last_save = time.monotonic()
        if self.path and self.path.exists():
            try:
                table = json.loads(self.path.read_text())
                self._table = table if isinstance(table, dict) else {}
            except (OSError, ValueError):
                self._table = {}

    def digest(self, path: str | os.PathLike) -> str:
        p = Path(path).resolve()
        st = p.stat()
        k = str(p)
        with self._lock:
            hit = self._table.get(k)
        if hit and hit[0] == st.st_size and hit[1] == st.st_mtime_ns:
            return hit[2]
        d = sha256_file(p)
        with self._lock:
            self._table[k] = [st.st_size, st.st_mtime_ns, d]
            self._pending += 1
            due = self.path is not None and (
                self._pending >= self.flush_every
                or time.monotonic() - self._last_save >= self.flush_every_s)
        if due:
            self.save()
        return d

    def __len__(self) -> int:
        return len(self._table)

    def save(self) -> None:
        """Write the table atomically (temporary file, fsync, rename, fsync of the folder)."""
        if self.path is None:
            return
        with self._save_lock:
            with self._lock:
                if not self._pending:
                    return
                snapshot = dict(self._table)
                n = self._pending
                self._pending = 0
                self._last_save = time.monotonic()
            try:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                tmp = self.path.with_name(f"{self.path.name}.tmp{os.getpid()}")
                with open(tmp, "w") as f:
                    json.dump(snapshot, f, separators=(",", ":"))
                    f.flush()
                    os.fsync(f.fileno())
                os.replace(tmp, self.path)
                fsync_dir(self.path.parent)
            except BaseException:
                with self._lock:
                    self._pending += n           # not written: still due
                raise


def fsync_dir(path: str | os.PathLike) -> None:
    """fsync a folder, so that a rename or a new entry in it survives a power loss
    (POSIX: a file's fsync does not cover the directory entry that names it)."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return                                   # e.g. a platform without directory fds
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


_default_cache = FileDigestCache()


def use_digest_cache(path: Path, **flush: Any) -> FileDigestCache:
    """Persist file digests at ``path`` (a run's workdir): an unchanged survey is hashed once.
    ``flush``: ``flush_every`` / ``flush_every_s`` of :class:`FileDigestCache`."""
    global _default_cache
    if _default_cache.path != Path(path) or flush:
        _default_cache.save()
        _default_cache = FileDigestCache(path, **flush)
    return _default_cache


def digest_path(path: str | os.PathLike, cache: FileDigestCache | None = None) -> str:
    """Content digest of a file, or of a folder's whole tree."""
    cache = cache or _default_cache
    p = Path(path)
    if p.is_dir():
        h = hashlib.sha256()
        for f in sorted(q for q in p.rglob("*") if q.is_file()):
            h.update(f.relative_to(p).as_posix().encode())
            h.update(b"\0")
            h.update(cache.digest(f).encode())
            h.update(b"\n")
        return "tree:" + h.hexdigest()
    return "file:" + cache.digest(p)


def canonical_json(value: Any) -> str:
    return json.dumps(value, sort_keys=True, separators=(",", ":"), default=_json_default)


def _json_default(o: Any):
    if isinstance(o, Path):
        raise TypeError(
            f"a Path ({o}) cannot go into a cache key as a string; "
            "pass it through digest_path() so its content is hashed"
        )
    if hasattr(o, "model_dump"):
        return o.model_dump(mode="json")
    if isinstance(o, (set, frozenset)):
        raise TypeError("a set has no stable order; pass a sorted list")
    if hasattr(o, "tolist"):
        return o.tolist()
    raise TypeError(f"cannot hash a {type(o).__name__} into a cache key")


# ---------------------------------------------------------------------------
# Code fingerprints: the source of a stage and of every project module it reaches,
# plus the non-Python sources those modules declare (C++ kernels).
# Prefect's TASK_SOURCE hashes only the task body and misses helper changes
# (docs/ARCHITECTURE.md "Prefect notes"); this walks the module graph instead.
#
# The walk is static: each module file is parsed and every import statement in it counts,
# including the lazy ones inside function bodies (``from .cpu import rasterize_cpu`` in
# ``render()``); an imported name is resolved to its file with importlib's finders
# without importing it. Nothing is read from ``sys.modules``, so the fingerprint is the
# same whatever the process happened to import before (docs/ARCHITECTURE.md "Artifacts, caching and resume").
# ---------------------------------------------------------------------------

FINGERPRINT_FILES = "__fingerprint_files__"


@dataclass(frozen=True)
class _ModuleSource:
    file: str | None                 # the .py file; None for a namespace package
    search: tuple[str, ...]          # where its submodules are (packages only)

    @property
    def is_package(self) -> bool:
        return bool(self.search)


@lru_cache(maxsize=None)
def _locate(name: str) -> _ModuleSource | None:
    """Where module ``name`` lives, found without importing it or its parent packages.

    A top-level name goes through ``importlib.util.find_spec`` (every finder of
    ``sys.meta_path``, editable installs included; for a top-level name it imports
    nothing); a submodule is looked up with ``PathFinder`` in its parent's search
    locations, found the same way (``importlib.util.find_spec("a.b")`` would import ``a``)."""
    parent, _, _leaf = name.rpartition(".")
    try:
        if parent:
            p = _locate(parent)
            if p is None or not p.search:
                return None
            spec = importlib.machinery.PathFinder.find_spec(name, list(p.search))
        else:
            spec = importlib.util.find_spec(name)
    except (ImportError, ValueError):
        return None
    if spec is None:
        return None
    origin = spec.origin if spec.has_location and spec.origin and spec.origin.endswith(".py") else None
    search = tuple(spec.submodule_search_locations or ())
    if origin is None and not search:
        return None                  # an extension module or a frozen one: no source to hash
    return _ModuleSource(origin, search)


_TREES: dict[tuple[str, bytes], ast.Module] = {}   # (file, sha256 of its bytes) -> tree


def _parse(file: str, attempts: int = 5) -> ast.Module | None:
    """``file``'s syntax tree, or None when it cannot be read or parsed.

    CPython < 3.13 keeps ast.parse's recursion-depth counter per interpreter, not per thread
    (python/cpython#106905): a parse in another thread at the same moment (a Dask worker's
    event loop calls inspect.signature, which parses) makes this one raise a spurious
    ``SystemError: AST constructor recursion depth mismatch``. The result does not depend on
    it, so parse again, after a pause that outlasts the other thread's burst of parses."""
    import time

    try:
        data = Path(file).read_bytes()
    except OSError:
        return None
    key = (file, hashlib.sha256(data).digest())     # by content: an edited file is parsed again
    if key in _TREES:
        return _TREES[key]
    for attempt in range(attempts):
        try:
            tree = ast.parse(data, filename=file)
            _TREES[key] = tree
            return tree
        except (SyntaxError, ValueError):
            return None
        except SystemError as e:
            if "recursion depth mismatch" not in str(e) or attempt == attempts - 1:
                raise
            time.sleep(0.02 * 2 ** attempt)      # 20, 40, 80, 160 ms
    return None


def _with_parents(name: str) -> list[str]:
    parts = name.split(".")
    return [".".join(parts[:i]) for i in range(1, len(parts) + 1)]


def _imported_names(tree: ast.Module, name: str, is_package: bool) -> set[str]:
    """Every module an import statement anywhere in ``tree`` may load (its parent packages
    too: importing ``a.b`` runs ``a/__init__.py``). Candidates that are not modules
    (``from m import function``) are dropped later, when they do not resolve."""
    pkg = name if is_package else name.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(tree):        # ast.walk enters function bodies: lazy imports count
        if isinstance(node, ast.Import):
            for a in node.names:
                out.update(_with_parents(a.name))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".") if pkg else []
                base = base[: len(base) - node.level + 1] if node.level > 1 else base
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if not target:
                continue
            out.update(_with_parents(target))
            out.update(f"{target}.{a.name}" for a in node.names if a.name != "*")
    return out


def declared_files(tree: ast.Module, file: str) -> list[Path]:
    """The non-Python sources a module declares with a module-level
    ``__fingerprint_files__ = ("csrc/*.cpp", ...)`` (glob patterns relative to the module's
    folder), sorted. A pattern that matches no file is an error: it would silently leave the
    kernel it meant out of every cache key."""
    patterns: list[str] = []
    for node in tree.body:
        targets = node.targets if isinstance(node, ast.Assign) else \
            [node.target] if isinstance(node, ast.AnnAssign) and node.value is not None else []
        if not any(isinstance(t, ast.Name) and t.id == FINGERPRINT_FILES for t in targets):
            continue
        try:
            value = ast.literal_eval(node.value)
        except ValueError:
            value = None
        if not (isinstance(value, (tuple, list)) and all(isinstance(v, str) for v in value)):
            raise StoreError(f"{file}: {FINGERPRINT_FILES} must be a literal tuple of glob patterns "
                             f"relative to the module, e.g. (\"csrc/*.cpp\", \"csrc/*.h\")")
        patterns.extend(value)
    base = Path(file).parent
    out: set[Path] = set()
    for pat in patterns:
        hits = [p for p in base.glob(pat) if p.is_file()]
        if not hits:
            raise StoreError(f"{file}: {FINGERPRINT_FILES} pattern {pat!r} matches no file under {base}; "
                             f"fix the pattern or remove it")
        out.update(hits)
    return sorted(out)


@lru_cache(maxsize=None)
def _module_closure(name: str, roots: tuple[str, ...], start_file: str | None = None) -> tuple[str, ...]:
    """The project modules ``name`` reaches through import statements, found statically;
    INFRASTRUCTURE modules are neither counted nor followed (``name`` itself always is).
    ``start_file``: the file of ``name`` when no finder locates it (a ``__main__``)."""
    seen: dict[str, _ModuleSource] = {}
    todo = [name]
    while todo:
        n = todo.pop()
        if n in seen or n.split(".")[0] not in roots or (n in INFRASTRUCTURE and n != name):
            continue
        src = _locate(n)
        if src is None and n == name and start_file:
            src = _ModuleSource(start_file, ())
        if src is None:
            continue
        seen[n] = src
        if src.file:
            tree = _parse(src.file)
            if tree is not None:
                todo.extend(_imported_names(tree, n, src.is_package) - set(seen))
    return tuple(sorted(seen))


def fingerprint_sources(fn: Callable, extra_roots: Iterable[str] = ()) -> list[tuple[str, Path]]:
    """(label, file) of every source that enters ``fn``'s code fingerprint, in hashing order:
    each module's .py file, followed by the files it declares in ``__fingerprint_files__``."""
    mod_name = getattr(fn, "__module__", None) or inspect.getmodule(fn).__name__
    # fn's own module is loaded by definition; its __file__ is used only when no finder
    # locates it by name (a __main__, a test module imported by path)
    start_file = getattr(sys.modules.get(mod_name), "__file__", None)
    roots = tuple(sorted(set(PROJECT_PACKAGES) | set(extra_roots) | {mod_name.split(".")[0]}))
    out: list[tuple[str, Path]] = []
    for name in _module_closure(mod_name, roots, start_file):
        src = _locate(name)
        file = src.file if src is not None else start_file
        if not file:
            continue
        out.append((name, Path(file)))
        tree = _parse(file)
        if tree is not None:
            base = Path(file).parent
            out.extend((f"{name}:{p.relative_to(base).as_posix()}", p) for p in declared_files(tree, file))
    return out


def code_fingerprint(fn: Callable, extra_roots: Iterable[str] = (),
                     contents: dict[str, bytes] | None = None) -> str:
    """sha256 over the source files of ``fn``'s module, of every project module it
    transitively imports (lazily or not) and of the non-Python files they declare.
    ``extra_roots`` adds top-level packages counted as "project" (a user's own stage package).
    ``contents``: file -> bytes already read (filled in with what this reads)."""
    h = hashlib.sha256()
    for label, path in fingerprint_sources(fn, extra_roots):
        if contents is None:
            data = path.read_bytes()
        else:
            data = contents.get(str(path))
            if data is None:
                data = contents[str(path)] = path.read_bytes()
        h.update(label.encode())
        h.update(b"\0")
        h.update(data)
        h.update(b"\0")
    return h.hexdigest()[:16]
