"""Benchmark of the ReefMapGS ring loop on a finished run: replays its rings in this process
with the pipeline's own code (``stages.splat.ring_step.ring_step`` on the artifacts the run
read, the run's config and thread count) and prints, per ring: the ring's size (new frames
tracked, frames mapped, Gaussians before / after), the phases' wall times, tracking
iterations per second, mapping steps per second and the peak resident memory; then a fit
of the per-ring wall time against the ring's frames and the whole replay's peak RSS.

    python benchmarks/bench_loop.py --workdir W [--rings K] [--threads N] [--stored] [--json]

- The replay starts from the run's ``splat.seed`` artifact and hands each ring's state to
  the next, exactly as the pipeline does; it writes nothing to the store. ``--rings K``
  replays the first K rings only. With the run's thread count the replayed rings give the
  poses the run stored (the loop depends only on its inputs): the table's ``same`` column
  says whether each ring's poses equal the stored ring artifact's, to the bit.
- ``--stored`` replays nothing: it tabulates the timings the run itself recorded (its
  ``splat.ring`` manifests), with no RSS.
- RSS is sampled from /proc/self/status every 20 ms (Linux); the process's own peak
  (``ru_maxrss``) is printed as well.

The figures depend on the machine and its load: compare runs only back to back, and say
which machine and load when you quote them.
"""
from __future__ import annotations

import argparse
import json
import resource
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from flows.nodes import splat_io as io  # noqa: E402
from flows.runs import run_status  # noqa: E402
from stages.graph import GraphSection  # noqa: E402
from stages.splat.config import SplatSection, UncertaintySection  # noqa: E402
from stages.splat.ring_step import ring_rows, ring_step  # noqa: E402
from storage import formats  # noqa: E402
from storage.store import ArtifactStore, Manifest  # noqa: E402

READS = ("rings", "splat.seed", "rectify", "monodepth", "ingest", "ekf", "landmark", "attitude", "features")


class RssSampler:
    """Peak VmRSS [bytes] of this process between start() and stop()."""

    def __init__(self, every_s: float = 0.02):
        self.every_s, self.peak, self._stop = every_s, 0, threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    @staticmethod
    def rss() -> int:
        try:
            for line in Path("/proc/self/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024
        except OSError:
            pass
        return 0

    def _run(self):
        while not self._stop.is_set():
            self.peak = max(self.peak, self.rss())
            self._stop.wait(self.every_s)

    def __enter__(self):
        self.peak = self.rss()
        self._t.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._t.join()
        self.peak = max(self.peak, self.rss())


def run_manifests(workdir: Path) -> tuple[dict[str, Manifest], list[Manifest]]:
    """The run's artifacts the loop reads, and its splat.ring artifacts in ring order."""
    st = run_status(workdir)
    if st.get("run_id") is None:
        sys.exit(f"bench_loop: no run in {workdir} (runs/latest is missing): run `reefmap run` first")
    store = ArtifactStore(workdir)
    found: dict[str, Manifest] = {}
    for name in READS:
        s = st["stages"].get(name)
        if s and s.get("key"):
            m = store.lookup(name, s["key"], verify="off")
            if m is not None:
                found[name] = m
    missing = [n for n in READS if n not in found and n != "features"]
    if missing:
        sys.exit(f"bench_loop: the latest run of {workdir} has no {', '.join(missing)} artifact: run the pipeline "
                 f"through the splat stages first (reefmap run --workdir {workdir})")
    rings = []
    for it in (st["stages"].get("splat.ring") or {}).get("per_item", []):
        m = store.lookup("splat.ring", it["key"], verify="off") if it.get("key") else None
        if m is not None:
            rings.append(m)
    if not rings:
        sys.exit(f"bench_loop: the latest run of {workdir} has no finished splat.ring artifact (a batch schedule, "
                 f"or the run stopped before ring 1)")
    return found, rings


def _size(m: Manifest) -> int:
    return int(m.figures.get("gaussians", 0))


def stored_rows(rings: list[Manifest]) -> list[dict]:
    rows, prev_g = [], None
    for m in rings:
        f, t = m.figures, m.timings
        rows.append({"ring": f.get("ring"), "frames": f.get("frames"), "mapped": None,
                     "gaussians_in": prev_g, "gaussians": f.get("gaussians"), "track_s": t.get("track_s"),
                     "map_s": t.get("map_s"), "grow_s": t.get("grow_s"), "resolve_s": t.get("resolve_s", 0.0),
                     "wall_s": round(float(m.wall_s), 3), "track_it_per_s": None,
                     "map_steps_per_s": (round(f["steps"] / t["map_s"], 2) if t.get("map_s") else None),
                     "peak_rss_mib": None, "same": None})
        prev_g = f.get("gaussians")
    return rows


def replay(workdir: Path, found: dict[str, Manifest], rings: list[Manifest], count: int | None,
           threads: int | None) -> list[dict]:
    import torch

    first = rings[0]
    cfg = SplatSection.model_validate(first.config)
    graph_cfg = GraphSection.model_validate(first.inputs["graph_cfg"])
    ucfg = UncertaintySection.model_validate(first.inputs["ucfg"]) if first.inputs.get("ucfg") else None
    torch.set_num_threads(int(threads or first.inputs.get("threads") or io.resolve_threads(cfg)))
    rdf = formats.read_table(found["rings"].path("rings.parquet"))
    extent = float(formats.read_json(found["rings"].path("rings.json"))["extent_m"])
    graph = io.graph_problem(graph_cfg, found["ingest"], found["ekf"], found["landmark"], found["attitude"])
    st = io.read_state(found["splat.seed"], ucfg, cfg.seed)
    rows = []
    for m in rings[:count] if count else rings:
        k = int(m.figures["ring"])
        g_in = st.gmap.num
        new_rows, mapped_rows = ring_rows(st, rdf, k)
        loaded = io.load_frames(rdf, np.concatenate([new_rows, mapped_rows]), found["rectify"], found["monodepth"],
                                found.get("features"))
        new, mapped = loaded[:len(new_rows)], loaded[len(new_rows):]
        t0 = time.perf_counter()
        with RssSampler() as rss:
            res = ring_step(st, k, rdf, new, mapped, cfg, extent, graph, ucfg)
        wall = time.perf_counter() - t0
        t, f = res.timings, res.figures
        iters = int(res.tracks["iterations"].sum()) if "iterations" in res.tracks else 0
        stored = formats.read_table(m.path("poses.parquet"))
        mine = res.state.poses
        cols = [c for c in ("x", "y", "z", "qw", "qx", "qy", "qz") if c in stored.columns]
        same = bool(len(stored) == len(mine) and np.array_equal(stored[cols].to_numpy(float),
                                                               mine[cols].to_numpy(float), equal_nan=True))
        rows.append({"ring": k, "frames": len(new), "mapped": len(mapped), "gaussians_in": g_in,
                     "gaussians": f.get("gaussians"), "track_s": t.get("track_s"), "map_s": t.get("map_s"),
                     "grow_s": t.get("grow_s"), "resolve_s": t.get("resolve_s", 0.0), "wall_s": round(wall, 3),
                     "track_it_per_s": round(iters / t["track_s"], 2) if t.get("track_s") else None,
                     "map_steps_per_s": round(f["steps"] / t["map_s"], 2) if t.get("map_s") else None,
                     "peak_rss_mib": round(rss.peak / 2**20, 1), "same": same})
        st = res.state
    return rows


def linearity(rows: list[dict]) -> dict:
    """Least-squares wall_s = a + b·frames over the rings, and the spread of seconds per frame:
    "at most linear" growth shows as a stable s/frame (max/min ratio near 1 once the ring has
    more than a few frames) rather than one that grows with the ring."""
    fr = np.array([r["frames"] or 0 for r in rows], float)
    w = np.array([r["wall_s"] or 0 for r in rows], float)
    ok = fr > 0
    out = {"rings": int(ok.sum())}
    if ok.sum() >= 2 and np.ptp(fr[ok]) > 0:
        b, a = np.polyfit(fr[ok], w[ok], 1)
        out.update(intercept_s=round(float(a), 3), s_per_frame=round(float(b), 4))
    if ok.any():
        spf = w[ok] / fr[ok]
        out.update(s_per_frame_min=round(float(spf.min()), 4), s_per_frame_max=round(float(spf.max()), 4))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--workdir", required=True, type=Path)
    ap.add_argument("--rings", type=int, default=None, help="replay the first K rings only")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: the run's)")
    ap.add_argument("--stored", action="store_true", help="tabulate the run's recorded timings; replay nothing")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    found, rings = run_manifests(a.workdir)
    t0 = time.perf_counter()
    rows = stored_rows(rings) if a.stored else replay(a.workdir, found, rings, a.rings, a.threads)
    out = {"workdir": str(a.workdir), "mode": "stored" if a.stored else "replay", "rows": rows,
           "fit": linearity(rows), "wall_s": round(time.perf_counter() - t0, 2),
           "peak_rss_mib": (round(max(r["peak_rss_mib"] for r in rows), 1) if not a.stored else None),
           "ru_maxrss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)}
    if a.json:
        print(json.dumps(out, indent=1))
        return 0
    cols = ["ring", "frames", "mapped", "gaussians_in", "gaussians", "track_s", "map_s", "grow_s", "resolve_s",
            "wall_s", "track_it_per_s", "map_steps_per_s", "peak_rss_mib", "same"]
    print(f"bench_loop {out['mode']} of {a.workdir}")
    print("  ".join(f"{c:>{max(len(c), 7)}}" for c in cols))
    for r in rows:
        print("  ".join(f"{('-' if r[c] is None else r[c])!s:>{max(len(c), 7)}}" for c in cols))
    f = out["fit"]
    print(f"fit over {f['rings']} rings: wall_s = {f.get('intercept_s', 'n/a')} + {f.get('s_per_frame', 'n/a')}"
          f" x frames; s/frame {f.get('s_per_frame_min', 'n/a')} .. {f.get('s_per_frame_max', 'n/a')}")
    print(f"peak RSS (sampled) {out['peak_rss_mib'] if out['peak_rss_mib'] is not None else 'n/a (--stored)'} MiB, "
          f"ru_maxrss {out['ru_maxrss_mib']} MiB, bench wall {out['wall_s']} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
