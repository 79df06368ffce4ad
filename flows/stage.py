"""The one mechanism that turns a stage function into a cached Prefect task.

A *stage function* has the signature ``fn(out: Path, cfg, **inputs) -> dict`` : it
writes its files into ``out`` (a fresh temporary folder) and returns its figures. It
reads its inputs from the manifests / paths it is given and touches nothing else.
Figures are deterministic results and enter the artifact's content digest (so they key
the stages downstream); wall times the stage measured go under the key ``"timings"`` of
the returned dict, ``{"poses": 10, "timings": {"solve_s": 0.4}}``, which is taken out into
``Manifest.timings``: recorded and shown by ``status``, never part of any key. Files
must be deterministic too (no wall times, dates or host names in them).

``@stage("name", version="1")`` wraps it into a Prefect task ``(ctx, cfg, **inputs)
-> Manifest``. The cache key (docs/ARCHITECTURE.md "Artifacts, caching and resume") is

    sha256(stage name, stage version, code fingerprint of the stage's module and every
           project module it reaches, the config section as JSON,
           the content digest of every input)

where an input Manifest contributes the digest of its files, a Path the digest of its
bytes (a folder: of its tree), and plain values their canonical JSON. Prefect's own
cache is off for these tasks (``NO_CACHE``): the store is the single source of truth,
because only it can tell that a cached artifact's files are still intact. Prefect
still orchestrates: the DAG, mapping over frames, task runners, retries, states, logs.

A stage that reads only part of its config section names those fields,
``@stage("monodepth.pseudo_gt", config_fields=(...), config_unkeyed=("torch_threads",))``:
only ``config_fields`` enter the key (a training knob then no longer recomputes the
pseudo ground truth), ``config_unkeyed`` are performance knobs it may read without keying
on them, and the function gets a view of the section that raises StageError on any other
field, so a field read but not keyed cannot go unnoticed.

Free space (storage.diskspace, whose docstring has the estimate's rule): before a stage starts,
the workdir's file system must have the stage's estimated need free (the floor
``REEFMAP_MIN_FREE_BYTES``, 256 MiB by default, plus the mean size of its published artifacts
times those still to make), else it stops with storage.errors.DiskFullError before anything of
it starts; a write that finds the disk full raises the same error. Either is journalled as the
stage's ``failed`` event (with its traceback, in events.jsonl); on the console Prefect's log
line of it carries the message without the traceback (:class:`_DiskFullWithoutTraceback`).
"""
from __future__ import annotations

import functools
import logging
import time
import traceback
from pathlib import Path
from typing import Any, Callable

from storage import diskspace
from storage.errors import DiskFullError, StageError
from storage.hashing import canonical_json, code_fingerprint, digest_path, sha256_bytes
from storage.store import ArtifactStore, Manifest

from flows import _prefect, pipeline

_prefect.configure()
from prefect import task  # noqa: E402
from prefect.cache_policies import NO_CACHE  # noqa: E402

from flows.runs import RunContext  # noqa: E402

logger = logging.getLogger("reefmap.stage")


def is_disk_full(exc: BaseException | None) -> bool:
    """A DiskFullError, or the flow's error naming one (flows/reconstruct.py joins the failed
    stages' errors, ``"develop failed: DiskFullError: ..."``, into one StageError)."""
    return isinstance(exc, DiskFullError) or (isinstance(exc, StageError) and "DiskFullError: " in str(exc))


class _DiskFullWithoutTraceback(logging.Filter):
    """Prefect logs a failed task (and flow) with its traceback; for a full disk the message says
    all there is (where, how much, the fix), so the console gets it without the traceback, which
    stays in the stage's ``failed`` event of events.jsonl."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.exc_info and is_disk_full(record.exc_info[1]):
            record.exc_info = None
            record.exc_text = None
        return True


_NO_TRACEBACK = _DiskFullWithoutTraceback()
for _name in ("prefect.task_runs", "prefect.flow_runs"):
    if _NO_TRACEBACK not in logging.getLogger(_name).filters:
        logging.getLogger(_name).addFilter(_NO_TRACEBACK)


def input_digest(value: Any) -> Any:
    """What an input contributes to a cache key (never a path string)."""
    if isinstance(value, Manifest):
        return value.digest
    if isinstance(value, Path):
        return digest_path(value)
    if isinstance(value, (list, tuple)):
        return [input_digest(v) for v in value]
    if isinstance(value, dict):
        return {str(k): input_digest(v) for k, v in sorted(value.items())}
    if hasattr(value, "model_dump"):
        return value.model_dump(mode="json")
    return value


def config_payload(cfg: Any) -> Any:
    if cfg is None:
        return None
    if hasattr(cfg, "model_dump"):
        return cfg.model_dump(mode="json")
    if isinstance(cfg, dict):
        return {k: config_payload(v) for k, v in cfg.items()}
    return cfg


def cache_key(name: str, version: str, code: str, cfg: Any, inputs: dict[str, Any]) -> tuple[str, dict]:
    digests = {k: input_digest(v) for k, v in inputs.items()}
    body = canonical_json({"stage": name, "version": version, "code": code,
                           "config": config_payload(cfg), "inputs": digests})
    return sha256_bytes(body.encode())[:24], digests


class SectionView:
    """Read-only view of a config section that allows only the named fields."""

    __slots__ = ("_cfg", "_allowed", "_stage")

    def __init__(self, cfg: Any, allowed: frozenset[str], stage: str):
        object.__setattr__(self, "_cfg", cfg)
        object.__setattr__(self, "_allowed", allowed)
        object.__setattr__(self, "_stage", stage)

    def __getattr__(self, name: str) -> Any:
        if name in self._allowed:
            return getattr(self._cfg, name)
        if name.startswith("__"):
            raise AttributeError(name)
        raise StageError(
            f"stage {self._stage} read config field {name!r}, which is not among its "
            f"config_fields: add it to @stage(..., config_fields=...) so that it keys the "
            f"cache (or to config_unkeyed if it cannot change the result)")

    def __setattr__(self, name: str, value: Any) -> None:
        raise StageError(f"stage {self._stage}: the config section is read-only")

    def __repr__(self) -> str:
        return f"SectionView({sorted(self._allowed)})"


def split_timings(stage: str, result: dict | None) -> tuple[dict, dict]:
    """(figures, timings) of what a stage function returned: ``result["timings"]`` (wall
    times, never keyed) apart from the rest (figures, in the content digest)."""
    if result is None:
        return {}, {}
    if not isinstance(result, dict):
        raise StageError(f"stage {stage} returned a {type(result).__name__}; a stage function "
                         f"returns its figures as a dict (wall times under the key 'timings')")
    figures = dict(result)
    timings = figures.pop("timings", None) or {}
    if not isinstance(timings, dict):
        raise StageError(f"stage {stage}: 'timings' must be a dict of wall times, e.g. "
                         f"{{'solve_s': 0.4}}, got a {type(timings).__name__}")
    return figures, timings


class StageSpec:
    """A stage function plus its name and version; call ``.task`` from flows."""

    def __init__(self, fn: Callable[..., dict], name: str, version: str, extra_roots: tuple[str, ...],
                 retries: int, config_fields: tuple[str, ...] | None = None,
                 config_unkeyed: tuple[str, ...] = ()):
        self.fn = fn
        self.name = name
        self.version = version
        self.extra_roots = extra_roots
        self.config_fields = tuple(config_fields) if config_fields is not None else None
        self.config_unkeyed = tuple(config_unkeyed)
        functools.update_wrapper(self, fn)
        spec = self
        _SPECS.append(self)

        def run_stage(ctx: RunContext, cfg: Any = None, item: str | None = None, **inputs: Any) -> Manifest:
            # a long list input travels wrapped (_untracked): unwrap it here, where the stage runs
            return spec.run(ctx, cfg, item=item, **{k: unwrapped(v) for k, v in inputs.items()})

        run_stage.__name__ = run_stage.__qualname__ = f"stage_{name.replace('.', '_')}"
        self.task = task(
            name=name, cache_policy=NO_CACHE, retries=retries, persist_result=False,
            task_run_name=lambda: _run_name(name),
        )(run_stage)

    @functools.cached_property
    def code_version(self) -> str:
        # taken once per process, at the latest when the stage is first keyed; freeze_code_versions()
        # takes every stage's at the start of a run, so that an edit during a run keys nothing
        return f"{self.version}+{code_fingerprint(self.fn, self.extra_roots)}"

    def keyed_config(self, cfg: Any) -> Any:
        """The part of ``cfg`` that keys this stage (all of it without config_fields)."""
        payload = config_payload(cfg)
        if self.config_fields is None or cfg is None:
            return payload
        missing = [f for f in (*self.config_fields, *self.config_unkeyed) if f not in payload]
        if missing:
            raise StageError(f"stage {self.name}: config_fields {missing} are not fields of "
                             f"its config section {type(cfg).__name__}")
        return {f: payload[f] for f in self.config_fields}

    def _view(self, cfg: Any) -> Any:
        if self.config_fields is None or cfg is None:
            return cfg
        return SectionView(cfg, frozenset((*self.config_fields, *self.config_unkeyed)), self.name)

    def key(self, cfg: Any, inputs: dict[str, Any]) -> str:
        return cache_key(self.name, self.version, self.code_version, self.keyed_config(cfg),
                         inputs)[0]

    def check_space(self, ctx: RunContext, left: int, per_item: bool, item: str | None = None,
                    key: str | None = None, log: bool = False) -> int:
        """Stop before this stage starts when the workdir's file system has less free than its
        estimated need for ``left`` artifacts still to make (storage.diskspace.check_free):
        journalled as the stage's failed event, then DiskFullError. Returns the need [bytes].
        ``log``: log the error too (where no Prefect task does: the check before a mapped stage)."""
        try:
            return diskspace.check_free(ctx.workdir, self.name, left, per_item).bytes
        except DiskFullError as e:
            if log:
                logger.error("%s: %s", self.name, e)
            _journal_failed(ctx, self.name, item, key, 0.0, e)
            raise

    def lookup(self, ctx: RunContext, cfg: Any = None, item: str | None = None,
               **inputs: Any) -> Manifest | None:
        """The published artifact of these inputs (journalled as cached), or None."""
        store = ArtifactStore(ctx.workdir)
        key = cache_key(self.name, self.version, self.code_version, self.keyed_config(cfg),
                        inputs)[0]
        hit = store.lookup(self.name, key, verify=ctx.verify_artifacts)
        return None if hit is None else self._journal_hit(ctx, item, key, hit)

    def _journal_hit(self, ctx: RunContext, item: str | None, key: str, hit: Manifest) -> Manifest:
        label = f"{self.name}[{item}]" if item is not None else self.name
        logger.log(logging.DEBUG if item is not None else logging.INFO,
                   "%s: cached (artifact %s)", label, key)
        ctx.log_event(stage=self.name, item=item, event="cached", key=key, wall_s=0.0,
                      figures=hit.figures,   # per-item figures too: status --json lists them
                      timings=hit.timings if item is None else {})
        return hit

    def map_cached(self, ctx: RunContext, cfg: Any, items: list[str], mapped: dict[str, list],
                   fixed: dict[str, Any] | None = None) -> list:
        """Inside a flow: per item, its cached Manifest when the store already has it
        (looked up here, with no Prefect task), else a future of ``.task`` mapped over the
        misses only. An item whose mapped input is still a future counts as a miss.

        A Prefect task costs ~9 ms even when the store has its artifact (measured on a
        4,794-frame resume: 14,382 cached per-frame tasks took 134.9 s); a lookup here
        costs a key and a manifest check."""
        from prefect import unmapped
        from prefect.futures import PrefectFuture

        fixed = fixed or {}
        self.code_version  # noqa: B018 - taken here, it travels with the tasks (see submit)
        results: list[Any] = [None] * len(items)
        miss: list[int] = []
        for i, item in enumerate(items):
            ins = {k: v[i] for k, v in mapped.items()}
            if any(isinstance(v, PrefectFuture) for v in ins.values()):
                miss.append(i)
                continue
            try:
                hit = self.lookup(ctx, cfg, item=item, **ins, **fixed)
            except Exception:  # e.g. an input file gone: the task raises it where it is handled
                hit = None
            if hit is None:
                miss.append(i)
            else:
                results[i] = hit
        if miss:   # room for all of them, before any starts (each task checks for its own again)
            self.check_space(ctx, len(miss), per_item=True, log=True)
            futures = self.task.map(ctx=unmapped(ctx), cfg=unmapped(cfg),
                                    item=[items[i] for i in miss],
                                    **{k: [v[i] for i in miss] for k, v in mapped.items()},
                                    **{k: unmapped(v) for k, v in fixed.items()})
            for i, f in zip(miss, futures):
                results[i] = f
        return results

    def run(self, ctx: RunContext, cfg: Any = None, item: str | None = None, **inputs: Any) -> Manifest:
        """Look up the artifact; compute and publish it on a miss. Usable without Prefect."""
        why = pipeline.check_reads(self.name, stages_read(inputs))
        if why:   # the wiring and flows/pipeline.py disagree: a bug of the flow, caught before any work
            raise StageError(why)
        store = ArtifactStore(ctx.workdir)
        keyed = self.keyed_config(cfg)
        key, digests = cache_key(self.name, self.version, self.code_version, keyed, inputs)
        label = f"{self.name}[{item}]" if item is not None else self.name
        hit = store.lookup(self.name, key, verify=ctx.verify_artifacts)
        if hit is not None:
            return self._journal_hit(ctx, item, key, hit)
        need = self.check_space(ctx, 1, per_item=item is not None, item=item, key=key)
        ctx.log_event(stage=self.name, item=item, event="start", key=key)
        t0 = time.perf_counter()
        try:
            with store.staging(self.name, key, need_bytes=need) as tmp:
                figures, timings = split_timings(self.name, self.fn(tmp, self._view(cfg), **inputs))
                wall = time.perf_counter() - t0
                m = store.publish(tmp, stage=self.name, key=key, inputs=digests,
                                  config=keyed, code_version=self.code_version,
                                  figures=figures, wall_s=wall, item=item, timings=timings)
        except BaseException as e:
            _journal_failed(ctx, self.name, item, key, time.perf_counter() - t0, e)
            raise
        diskspace.record_published(store.root, self.name, item is not None, _artifact_bytes(m))
        logger.log(logging.DEBUG if item is not None else logging.INFO,
                   "%s: computed in %.2f s", label, wall)
        ctx.log_event(stage=self.name, item=item, event="done", key=key, wall_s=wall,
                      figures=m.figures,
                      timings=m.timings if item is None else {})
        return m

    def __call__(self, *args, **kwargs):
        return self.fn(*args, **kwargs)


def _artifact_bytes(m: Manifest) -> int:
    """What an artifact holds on disk: its files and its manifest [bytes]."""
    try:
        manifest = m.path("manifest.json").stat().st_size
    except OSError:
        manifest = 0
    return manifest + sum(f.size for f in m.files)


def _journal_failed(ctx: RunContext, stage: str, item: str | None, key: str | None, wall: float,
                    e: BaseException) -> None:
    """The stage's failed event with its traceback. A journal that cannot be written (the disk
    that just filled up) is logged, and the stage's own error is what propagates."""
    try:
        ctx.log_event(stage=stage, item=item, event="failed", key=key, wall_s=wall,
                      error=f"{type(e).__name__}: {e}",
                      traceback="".join(traceback.format_exception(e))[-4000:])
    except OSError as journal_error:
        logger.error("%s: cannot journal its failure in %s (%s)", stage, ctx.run_dir / "events.jsonl",
                     journal_error)


def _run_name(name: str) -> str:
    from prefect.runtime import task_run

    item = (task_run.parameters or {}).get("item")
    return f"{name}[{item}]" if item is not None else name


def stage(name: str, *, version: str = "1", extra_roots: tuple[str, ...] = (), retries: int = 0,
          config_fields: tuple[str, ...] | None = None, config_unkeyed: tuple[str, ...] = ()):
    """Decorator: ``@stage("develop", version="2")`` over ``fn(out, cfg, **inputs) -> figures``.

    ``config_fields``: the only fields of the section that key the cache (default: all);
    ``config_unkeyed``: fields it may also read that cannot change its result."""

    def deco(fn: Callable[..., dict]) -> StageSpec:
        return StageSpec(fn, name, version, extra_roots, retries, config_fields, config_unkeyed)

    return deco


# -- one idiom for "inside a Prefect flow or not" -----------------------------------------
# Every node module wires its stages with ``submit`` (and ``submit_map`` / ``resolve``):
# outside a flow run (tests, notebooks) they run the stage in this thread and return its
# Manifest; inside one they submit a Prefect task and return its future. An input that is
# a future is waited for *here*, in the calling thread, before the task is submitted, so a
# task never holds a worker of the task runner while it waits for another (with bounded
# max_workers that wait could deadlock the pool). An input that failed, or was skipped,
# makes the stage :class:`Skipped` without running it: a failed stage stops only what
# depends on it (docs/ARCHITECTURE.md "Artifacts, caching and resume").
class UpstreamFailed(StageError):
    """A stage (or a wiring function) needed an artifact whose stage failed or was skipped."""

    def __init__(self, upstream: list[str]):
        self.upstream = sorted(set(upstream))
        super().__init__(f"upstream {', '.join(self.upstream)} failed")


class Skipped:
    """A stage that did not run because ``upstream`` (the stages that failed) did not finish."""

    def __init__(self, stage: str, upstream: list[str]):
        self.stage, self.upstream = stage, sorted(set(upstream))

    def __repr__(self) -> str:
        return f"Skipped({self.stage!r}, upstream={self.upstream})"


class Failed:
    """A stage that failed (its error and traceback are in the run journal)."""

    def __init__(self, stage: str, error: str = ""):
        self.stage, self.error = stage, error

    def __repr__(self) -> str:
        return f"Failed({self.stage!r})"


def in_flow() -> bool:
    """Whether this thread runs inside a Prefect flow run."""
    from prefect.context import FlowRunContext

    return FlowRunContext.get() is not None


def _is_future(value: Any) -> bool:
    from prefect.futures import PrefectFuture

    return isinstance(value, PrefectFuture)


def outcome(value: Any) -> Manifest | Skipped | Failed:
    """Wait for ``value`` and say what became of it: its Manifest, Skipped or Failed."""
    if isinstance(value, (Manifest, Skipped, Failed)):
        return value
    if _is_future(value):
        value.wait()
        state = value.state
        name = getattr(value, "reefmap_stage", "?")
        if state.is_completed():
            return value.result()
        try:
            value.result()
        except BaseException as e:  # noqa: BLE001 - the state's exception is the stage's error
            return Failed(name, f"{type(e).__name__}: {e}")
        return Failed(name, f"Prefect state {state.type.value} {state.name}")
    raise TypeError(f"not a stage result: {value!r}")


def resolve(value: Any) -> Any:
    """The Manifest of a stage result (waiting for a future); UpstreamFailed when that stage
    failed or was skipped. Lists are resolved element-wise; other values pass through."""
    if isinstance(value, (list, tuple)):
        return type(value)(resolve(v) for v in value)
    if not (_is_future(value) or isinstance(value, (Skipped, Failed))):
        return value
    o = outcome(value)
    if isinstance(o, Skipped):
        raise UpstreamFailed(o.upstream)
    if isinstance(o, Failed):
        raise UpstreamFailed([o.stage])
    return o


# Prefect links every input object it saw returned by a task (by identity) as an upstream edge
# of the task run, and each state-change event carries all of them: an aggregate over 7,365
# per-frame Manifests made a 1.55 MB event, over Prefect's 1.5 MB limit (EventTooLarge; the
# yawzi preset at 240x136). Above this many, list inputs go wrapped (Opaque): the same content
# (keys and artifacts are unchanged), without the per-frame edges in Prefect's UI.
MAX_TRACKED_LIST_INPUTS = 256


class Opaque:
    """A long list input in a wrapper Prefect does not look into: no edge per element (copies
    would not do: Prefect links a result's fields too, and a copy shares its strings). Not
    Prefect's own ``quote``: that is a NamedTuple, and on a Dask worker it arrived as a plain
    1-tuple, the list inside it. The stage's task unwraps it (``unwrapped``)."""

    __slots__ = ("items",)

    def __init__(self, items):
        self.items = items

    def __getstate__(self):
        return self.items

    def __setstate__(self, items):
        self.items = items


def _untracked(value: Any) -> Any:
    if isinstance(value, (list, tuple)) and len(value) > MAX_TRACKED_LIST_INPUTS:
        return Opaque(value)
    return value


def stages_read(inputs: dict[str, Any]) -> set[str]:
    """The stages whose artifacts (Manifests, or lists of them) are among ``inputs``."""
    out = set()
    for v in inputs.values():
        for m in (v if isinstance(v, (list, tuple)) else (v,)):
            if isinstance(m, Manifest):
                out.add(m.stage)
    return out


def unwrapped(value: Any) -> Any:
    """A list input that travelled wrapped (:class:`Opaque`) as the list; anything else as it is."""
    return value.items if isinstance(value, Opaque) else value


def _resolve_inputs(inputs: dict[str, Any]) -> tuple[dict[str, Any], list[str]]:
    """(inputs with futures replaced by Manifests, the failed stages upstream of them)."""
    out, failed = {}, []
    for k, v in inputs.items():
        try:
            out[k] = resolve(v)
        except UpstreamFailed as e:
            failed.extend(e.upstream)
    return out, failed


_SPECS: list["StageSpec"] = []   # every stage defined in this process


def freeze_code_versions() -> dict[str, str]:
    """Takes every defined stage's code fingerprint now and returns {source file: sha256} of the
    files they cover. A run calls it before its first stage: a fingerprint taken lazily, when a
    stage is first keyed, would read source files edited after the process imported them, and
    key an artifact made by the old code under the new code's fingerprint (a later run of the
    new code would then take it from the cache)."""
    contents: dict[str, bytes] = {}
    stale = []
    for spec in list(_SPECS):
        now = f"{spec.version}+{code_fingerprint(spec.fn, spec.extra_roots, contents)}"
        if "code_version" not in spec.__dict__:     # the cached property, filled from the same reads
            spec.__dict__["code_version"] = now
        elif spec.__dict__["code_version"] != now:  # a long-lived process (a worker) runs older code
            stale.append(spec.name)
    if stale:
        logger.warning("the source of %s changed since this process first keyed them: it keeps running and keying "
                       "the code it loaded; restart it to run the new code", ", ".join(stale))
    return {f: sha256_bytes(b) for f, b in contents.items()}


def changed_sources(snapshot: dict[str, str]) -> list[str]:
    """The files of a :func:`freeze_code_versions` snapshot whose content differs now."""
    out = []
    for f, h in snapshot.items():
        p = Path(f)
        now = sha256_bytes(p.read_bytes()) if p.is_file() else "missing"
        if now != h:
            out.append(f)
    return sorted(out)


def submit(spec: StageSpec, ctx: RunContext, cfg: Any = None, **inputs: Any) -> Any:
    """Run ``spec`` on ``inputs``: a Manifest outside a flow run, a future inside one, or
    :class:`Skipped` (journalled) when an input's stage failed or was skipped."""
    if not in_flow():
        return spec.run(ctx, cfg, **inputs)
    ready, failed = _resolve_inputs(inputs)
    if failed:
        return skip(ctx, spec.name, failed)
    # The code fingerprint is taken here, in the flow's process, and travels with the task
    # (a cached property of the pickled spec): a Dask worker then keys the artifact by the
    # code the flow looks up with, and parses no source (see storage.hashing._parse).
    spec.code_version  # noqa: B018
    future = spec.task.submit(ctx, cfg, **{k: _untracked(v) for k, v in ready.items()})
    future.reefmap_stage = spec.name  # what outcome() reports when it fails
    return future


def submit_map(spec: StageSpec, ctx: RunContext, cfg: Any, items: list[str], mapped: dict[str, list],
               fixed: dict[str, Any] | None = None) -> list:
    """``spec`` per item: inside a flow run StageSpec.map_cached (cached items looked up
    here, futures for the misses); outside one, the Manifests, computed in this thread."""
    fixed = fixed or {}
    if in_flow():
        return spec.map_cached(ctx, cfg, items, mapped, fixed)
    hits: list[Manifest | None] = []
    for i, item in enumerate(items):     # the cached ones first, so that the space check counts the rest
        try:
            hits.append(spec.lookup(ctx, cfg, item=item, **{k: v[i] for k, v in mapped.items()}, **fixed))
        except Exception:  # noqa: BLE001 - e.g. an input file gone: spec.run raises it below
            hits.append(None)
    left = sum(h is None for h in hits)
    if left:
        spec.check_space(ctx, left, per_item=True, log=True)
    return [h if h is not None else spec.run(ctx, cfg, item=item, **{k: v[i] for k, v in mapped.items()}, **fixed)
            for i, (item, h) in enumerate(zip(items, hits))]


def skip(ctx: RunContext, stage: str, upstream: list[str]) -> Skipped:
    """Journal ``stage`` as skipped because ``upstream`` failed; the Skipped marker."""
    s = Skipped(stage, upstream)
    logger.warning("%s: skipped (upstream %s failed)", stage, ", ".join(s.upstream))
    ctx.log_event(stage=stage, event="skipped", upstream=s.upstream, wall_s=0.0)
    return s
