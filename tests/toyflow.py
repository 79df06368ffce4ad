"""A small flow for backbone tests: three chained stages and a per-ring dynamic loop
subflow whose ring count is computed at run time. Each computed stage appends its name
to <workdir>/computed.log (the side-effect counter)."""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path

from pydantic import Field

from flows import _prefect

_prefect.configure()
from prefect import flow  # noqa: E402

from flows.runs import RunContext, finish_run, new_run  # noqa: E402
from flows.stage import stage  # noqa: E402
from storage.config_base import Section  # noqa: E402
from storage.store import ArtifactStore  # noqa: E402


class ASection(Section):
    repeat: int = Field(2, ge=1)


class BSection(Section):
    factor: int = Field(3, ge=1)


class RingSection(Section):
    width: int = Field(1, ge=1)


class ToyConfig(Section):
    a: ASection = ASection()
    b: BSection = BSection()
    ring: RingSection = RingSection()


def _count(out: Path, name: str) -> None:
    # out = <workdir>/artifacts/.tmp/<...>; the log lives in the workdir
    log = out.parents[2] / "computed.log"
    with open(log, "a") as f:
        f.write(name + "\n")


@stage("a")
def stage_a(out: Path, cfg: ASection, source: Path) -> dict:
    _count(out, "a")
    text = source.read_text() * cfg.repeat
    (out / "a.txt").write_text(text)
    return {"chars": len(text)}


@stage("b")
def stage_b(out: Path, cfg: BSection, a) -> dict:
    _count(out, "b")
    n = len(a.path("a.txt").read_text()) * cfg.factor
    (out / "b.txt").write_text(str(n))
    return {"value": n}


@stage("c")
def stage_c(out: Path, cfg, b) -> dict:
    _count(out, "c")
    hang = os.environ.get("TOY_HANG_MARKER")
    (out / "partial.txt").write_text("half written")
    if hang:
        Path(hang).write_text(str(os.getpid()))
        time.sleep(120)
    value = int(b.path("b.txt").read_text())
    (out / "c.txt").write_text(str(value + 1))
    return {"rings": 1 + value % 4}


@stage("ring")
def stage_ring(out: Path, cfg: RingSection, prev, ring: int) -> dict:
    _count(out, f"ring{ring}")
    if os.environ.get("TOY_FAIL_RING") == str(ring):
        raise RuntimeError(f"ring {ring} failed on purpose")
    base = int(prev.path("c.txt" if prev.stage == "c" else "ring.txt").read_text())
    (out / "ring.txt").write_text(str(base + ring * cfg.width))
    return {"ring": ring}


@flow(name="toy-rings", validate_parameters=False)
def rings_flow(ctx: RunContext, cfg: RingSection, seed, n: int):
    """The per-ring dynamic loop: ring r starts from ring r-1's artifact."""
    prev = seed
    for r in range(n):
        prev = stage_ring.task(ctx, cfg, prev=prev, ring=r)
    return prev


@flow(name="toy", validate_parameters=False)
def toy_flow(ctx: RunContext, cfg: ToyConfig, source: str):
    a = stage_a.task(ctx, cfg.a, source=Path(source))
    b = stage_b.task(ctx, cfg.b, a=a)
    c = stage_c.task(ctx, None, b=b)
    n = int(c.figures["rings"])            # known only at run time
    last = rings_flow(ctx, cfg.ring, c, n)
    return {"a": a, "b": b, "c": c, "last": last, "rings": n}


def run_toy(workdir: Path, source: Path, cfg: ToyConfig | None = None):
    cfg = cfg or ToyConfig()
    _prefect.reap_orphaned_servers()
    ArtifactStore(workdir).clean_stale_tmp()
    ctx = new_run(workdir, cfg.model_dump_json(), ["a", "b", "c", "ring"], ["toy"])
    t0 = time.perf_counter()
    try:
        out = toy_flow(ctx, cfg, str(source))
    except Exception as e:
        finish_run(ctx, "failed", time.perf_counter() - t0, error=str(e))
        raise
    finish_run(ctx, "done", time.perf_counter() - t0)
    return ctx, out


def computed(workdir: Path) -> list[str]:
    p = Path(workdir) / "computed.log"
    return p.read_text().split() if p.exists() else []


def main():
    """python -c 'import toyflow; toyflow.main()' WORKDIR SOURCE [b.factor]"""
    wd, src = Path(sys.argv[1]), Path(sys.argv[2])
    cfg = ToyConfig(b=BSection(factor=int(sys.argv[3]))) if len(sys.argv) > 3 else None
    run_toy(wd, src, cfg)
