"""Benchmark of the ReefMapGS loop's two inner steps on this machine: one mapping step
(render + paper Eq. 3 loss + backward + Adam) and one tracked frame (Levenberg-Marquardt,
coarse to fine), at a crop size and map sizes you choose, on a synthetic textured floor.

    python benchmarks/bench_splat.py [--width 320 --height 180] [--gaussians 50000,150000]
                                     [--jacobian render,image] [--json]

Prints medians over repeats; the figures depend on the machine and its load (say which
when you quote them). A whole run's per-ring phases are in `reefmap status --json`
(``splat.ring`` timings: track_s, grow_s, map_s, resolve_s).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stages.render import Camera  # noqa: E402
from stages.splat.frames import Frame  # noqa: E402
from stages.splat.gaussians import GaussianMap, LearningRates, init_arrays  # noqa: E402
from stages.splat.mapping import MapParams, optimise  # noqa: E402
from stages.splat.track import TrackParams, _pose, track_frame  # noqa: E402


def scene(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    """n Gaussians on a 4 x 2.4 m textured floor at z = 0 (the view of a camera 2 m above)."""
    rng = np.random.default_rng(seed)
    pts = np.c_[rng.uniform(-2.0, 2.0, n), rng.uniform(-1.2, 1.2, n), rng.normal(0, 0.02, n)]
    col = 0.5 + 0.2 * np.sin(pts[:, :1] * 17 + np.array([0.0, 1.0, 2.0])) * np.cos(pts[:, 1:2] * 13)
    return init_arrays(pts, col, 0.6, 3)


def floor_view(width: int, height: int) -> tuple[np.ndarray, np.ndarray, Camera]:
    """(K, T_world_cam, Camera) of a camera 2 m above the floor of :func:`scene`, looking down."""
    fx = 0.9 * width
    K = np.array([[fx, 0, width / 2 - 0.5], [0, fx, height / 2 - 0.5], [0, 0, 1]])
    T_wc = np.eye(4)
    T_wc[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T_wc[:3, 3] = [0.0, 0.0, 2.0]
    return K, T_wc, Camera(fx, fx, width / 2, height / 2, width, height)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=180)
    ap.add_argument("--gaussians", default="50000,150000")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--threads", type=int, default=len(os.sched_getaffinity(0)))
    ap.add_argument("--jacobian", default="render,image", help="splat.track.jacobian values to time tracking with")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    K, T_wc, cam = floor_view(a.width, a.height)
    rows = []
    for n in [int(x) for x in a.gaussians.split(",")]:
        arr = scene(n)
        gmap = GaussianMap(arr, LearningRates(1.6e-4 * 4, 5e-3, 5e-2, 2.5e-3))
        from stages.render import render

        with torch.no_grad():
            tgt = render(gmap.detached(), cam, torch.as_tensor(np.linalg.inv(T_wc), dtype=torch.float32),
                         torch.zeros(3)).color.clone()
        f = Frame(0, "f", 0.0, 0, False, tgt, np.full((a.height, a.width), 2.0, np.float32), K)
        p = MapParams(densify_every=10**9, extent=4.0)           # no densification: a fixed N
        optimise(gmap, [f], {"f": np.linalg.inv(T_wc)}, 2, p, np.random.default_rng(0), 0, torch.zeros(3))  # warm-up
        t0 = time.perf_counter()
        optimise(gmap, [f], {"f": np.linalg.inv(T_wc)}, a.steps, p, np.random.default_rng(0), 0, torch.zeros(3))
        map_step = (time.perf_counter() - t0) / a.steps
        g = gmap.detached()
        for jac in a.jacobian.split(","):
            ts, its = [], []
            for k in range(a.frames):
                T0 = _pose(T_wc, np.array([0.04, -0.03, 0.01, 0.01 * (k + 1)]), "xyz_yaw")
                t0 = time.perf_counter()
                r = track_frame(g, cam, T0, tgt, torch.zeros(3), TrackParams(jacobian=jac))
                ts.append(time.perf_counter() - t0)
                its.append(r.iterations)
            rows.append({"width": a.width, "height": a.height, "gaussians": n, "threads": a.threads,
                         "map_step_ms": round(1e3 * map_step, 1), "jacobian": jac,
                         "track_frame_s": round(float(np.median(ts)), 3), "track_iterations": int(np.median(its))})
    if a.json:
        print(json.dumps(rows, indent=1))
    else:
        print(f"{'size':>9} {'gaussians':>9} {'threads':>7} {'map step ms':>11} {'jacobian':>8} {'track frame s':>13} "
              f"{'LM its':>6}")
        for r in rows:
            print(f"{r['width']}x{r['height']:<5} {r['gaussians']:>9} {r['threads']:>7} {r['map_step_ms']:>11} "
                  f"{r['jacobian']:>8} {r['track_frame_s']:>13} {r['track_iterations']:>6}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
