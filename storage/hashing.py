"""Content digests and code fingerprints for cache keys (DESIGN.md "Caching and resume").

A stage's key = stage name + stage version + code fingerprint + config section + the
content digests of its inputs. Paths are never hashed as strings: a file is hashed by
its bytes (memoised on (path, size, mtime_ns) so an unchanged 80 GB survey is read
once), a folder by the sorted (relative path, file digest) pairs.
"""
from __future__ import annotations

import ast
import hashlib
import inspect
import json
import os
import sys
import threading
import types
from functools import lru_cache
from pathlib import Path
from typing import Any, Callable, Iterable

_CHUNK = 1 << 20
PROJECT_PACKAGES = ("flows", "stages", "storage")
# The caching and orchestration machinery: it decides *whether* a stage runs, never what
# the stage computes, so a change in it must not invalidate every artifact of a survey.
INFRASTRUCTURE = frozenset({
    "flows", "flows.stage", "flows._prefect", "flows.runs", "flows.progress",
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
    """

    def __init__(self, path: Path | None = None):
        self.path = Path(path) if path else None
        self._lock = threading.Lock()
        self._table: dict[str, list] = {}
        self._dirty = False
        if self.path and self.path.exists():
            try:
                self._table = json.loads(self.path.read_text())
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
            self._dirty = True
        return d

    def save(self) -> None:
        if not (self.path and self._dirty):
            return
        with self._lock:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            tmp = self.path.with_suffix(f".tmp{os.getpid()}")
            tmp.write_text(json.dumps(self._table))
            os.replace(tmp, self.path)
            self._dirty = False


_default_cache = FileDigestCache()


def use_digest_cache(path: Path) -> FileDigestCache:
    """Persist file digests at ``path`` (a run's workdir): an unchanged survey is hashed once."""
    global _default_cache
    if _default_cache.path != Path(path):
        _default_cache = FileDigestCache(path)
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
# Code fingerprints: the source of a stage and of every project module it reaches.
# Prefect's TASK_SOURCE hashes only the task body and misses helper changes
# (DESIGN.md "Prefect, as measured here"); this walks the module graph instead.
# ---------------------------------------------------------------------------

def _is_project_module(mod: types.ModuleType, roots: tuple[str, ...]) -> bool:
    name = getattr(mod, "__name__", "")
    return name.split(".")[0] in roots and getattr(mod, "__file__", None) is not None


def _referenced_modules(mod: types.ModuleType, roots: tuple[str, ...]) -> set[str]:
    """Project modules a module uses: its imports (static, from the AST) and the
    modules of the functions/classes bound in its globals."""
    out: set[str] = set()
    src_file = getattr(mod, "__file__", None)
    if src_file and src_file.endswith(".py"):
        try:
            tree = ast.parse(Path(src_file).read_text())
        except (OSError, SyntaxError):
            tree = None
        if tree is not None:
            pkg = mod.__name__ if src_file.endswith("__init__.py") else mod.__name__.rpartition(".")[0]
            for node in ast.walk(tree):
                if isinstance(node, ast.Import):
                    out.update(a.name for a in node.names)
                elif isinstance(node, ast.ImportFrom):
                    if node.level:
                        base = pkg.split(".")
                        base = base[: len(base) - node.level + 1] if node.level > 1 else base
                        target = ".".join(base + ([node.module] if node.module else []))
                    else:
                        target = node.module or ""
                    out.add(target)
                    out.update(f"{target}.{a.name}" for a in node.names)
    # Functions and classes bound in the module's globals lead to their defining module.
    # Module objects are not followed: a package's namespace holds every submodule that
    # happens to be imported, which would make the fingerprint depend on import history.
    for v in vars(mod).values():
        if isinstance(v, types.ModuleType):
            continue
        m = sys.modules.get(getattr(v, "__module__", "") or "")
        if m is not None and m is not mod:
            out.add(m.__name__)
    return {n for n in out if n.split(".")[0] in roots}


@lru_cache(maxsize=None)
def _module_closure(name: str, roots: tuple[str, ...]) -> tuple[str, ...]:
    seen: set[str] = set()
    todo = [name]
    while todo:
        n = todo.pop()
        if n in seen:
            continue
        mod = sys.modules.get(n)
        if mod is None or not _is_project_module(mod, roots) or (n in INFRASTRUCTURE and n != name):
            continue
        seen.add(n)
        todo.extend(_referenced_modules(mod, roots) - seen)
    return tuple(sorted(seen))


def code_fingerprint(fn: Callable, extra_roots: Iterable[str] = ()) -> str:
    """sha256 over the source files of ``fn``'s module and every project module it
    transitively references. ``extra_roots`` adds top-level packages counted as
    "project" (a user's own stage package)."""
    fn_mod = inspect.getmodule(fn)
    roots = tuple(sorted(set(PROJECT_PACKAGES) | set(extra_roots) | {fn_mod.__name__.split(".")[0]}))
    h = hashlib.sha256()
    for name in _module_closure(fn_mod.__name__, roots):
        f = sys.modules[name].__file__
        h.update(name.encode())
        h.update(b"\0")
        try:
            h.update(Path(f).read_bytes())
        except OSError:
            h.update(inspect.getsource(sys.modules[name]).encode())
    return h.hexdigest()[:16]
