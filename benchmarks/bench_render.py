"""Benchmark of the render backends (``reefmap bench render``).

Each case times one training step of the renderer: forward (projection + binning +
rasterising) and forward + L1-loss backward, median over ``repeats`` after a warm-up.
Peak memory (peak_mb): each case runs in a fresh subprocess; peak_mb is its peak resident
set (``VmHWM`` from /proc/self/status, Linux) at the end minus its resident set
(``VmRSS``) just before the first render (scene built, extension loaded). It counts every
allocation the renderer makes (torch's CPU allocator, C++ std::vector scratch), which
tracemalloc cannot see.

Scenes: a textured seafloor patch ~2 m below a downward camera, as in the reef survey,
with Gaussian sizes chosen so that ~25 Gaussians composite per pixel at 30k / 320x180.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

if __package__ in (None, ""):  # `python benchmarks/bench_render.py`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stages.render import Camera, Gaussians, render  # noqa: E402

SIZES = {
    "quick": [(160, 90, 5_000), (320, 180, 30_000)],
    "full": [(160, 90, 5_000), (320, 180, 30_000), (640, 360, 100_000)],
}
BACKENDS = ("reference", "cpu")
# The reference takes ~6 s per forward+backward at 100k / 640x360 (4.4 GB peak): above
# this many Gaussians it is timed over at most REFERENCE_BIG_REPEATS repeats.
REFERENCE_BIG_GAUSSIANS = 50_000
REFERENCE_BIG_REPEATS = 3


def make_scene(width: int, height: int, n: int, seed: int = 0):
    """Gaussians on a bumpy textured plane ~2 m in front of the camera (z forward).

    Returns (gaussians, camera, T_cam_world, background). Mean footprint ~1.3 px sigma at
    320x180 (scaled with the image width so the per-pixel overlap stays similar)."""
    g = torch.Generator().manual_seed(seed)
    fx = 0.8 * width  # ~64 deg horizontal FOV (rectified, centre-cropped frame)
    cam = Camera(fx=fx, fy=fx, cx=width / 2, cy=height / 2, width=width, height=height)
    z0 = 2.0
    half_w, half_h = 0.55 * width / fx * z0, 0.55 * height / fx * z0  # 10 % past the edges
    x = (torch.rand(n, generator=g) * 2 - 1) * half_w
    y = (torch.rand(n, generator=g) * 2 - 1) * half_h
    z = z0 + 0.08 * torch.sin(7 * x) * torch.cos(5 * y) + 0.02 * torch.randn(n, generator=g)
    means = torch.stack([x, y, z], -1)  # [N, 3]
    sigma_px = 1.15 * math.sqrt(30_000 / n * (width * height) / (320 * 180))
    log_scales = (math.log(sigma_px * z0 / fx) + 0.3 * torch.randn(n, 1, generator=g))
    opacity_logits = 0.5 + 1.0 * torch.randn(n, 1, generator=g)
    tex = 0.5 + 0.5 * torch.stack([torch.sin(23 * x + 3 * y), torch.sin(17 * y - 5 * x + 1),
                                   torch.cos(11 * x * y + 13 * x)], -1)
    colors = (0.8 * tex + 0.2 * torch.rand(n, 3, generator=g)).clamp(0, 1)  # [N, 3]
    gs = Gaussians(means.float(), log_scales.float(), opacity_logits.float(), colors.float())
    return gs, cam, torch.eye(4), torch.tensor([0.05, 0.25, 0.35])


def _proc_status_kb(field: str) -> int:
    """A memory figure of this process from /proc/self/status (VmHWM, VmRSS) [kB]."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    return 0


def time_case(backend: str, width: int, height: int, n: int, repeats: int) -> dict:
    """Times one case in this process. Returns the row (peak_mb from VmHWM growth)."""
    gs, cam, T, bg = make_scene(width, height, n)
    if backend == "cpu":
        from stages.render.cpu import load_extension

        load_extension()
    # Target: the same scene seen from a camera moved by 1 cm (a realistic L1 residual).
    T_target = T.clone()
    T_target[0, 3] += 0.01
    with torch.no_grad():
        target = render(gs, cam, T_target, bg, backend=backend).color
    base = _proc_status_kb("VmRSS")
    params = [t.clone().requires_grad_(True) for t in gs]
    pose = torch.zeros(6, requires_grad=True)

    def fwd():
        with torch.no_grad():
            return render(Gaussians(*params), cam, T, bg, backend=backend, pose_delta=pose)

    def fwd_bwd():
        out = render(Gaussians(*params), cam, T, bg, backend=backend, pose_delta=pose)
        loss = (out.color - target).abs().mean()
        loss.backward()
        for p in (*params, pose):
            p.grad = None

    fwd_bwd()  # warm-up
    f_ms, fb_ms = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fwd()
        f_ms.append(1e3 * (time.perf_counter() - t0))
        t0 = time.perf_counter()
        fwd_bwd()
        fb_ms.append(1e3 * (time.perf_counter() - t0))
    peak = _proc_status_kb("VmHWM") - base
    return {
        "backend": backend, "width": width, "height": height, "gaussians": n,
        "forward_ms": round(statistics.median(f_ms), 2),
        "forward_backward_ms": round(statistics.median(fb_ms), 2),
        "peak_mb": round(peak / 1024, 1),
        "threads": torch.get_num_threads(),
    }


def _case_in_subprocess(backend: str, width: int, height: int, n: int, repeats: int) -> dict:
    code = (
        "import json, sys; sys.path.insert(0, %r); from benchmarks.bench_render import time_case;"
        "print('ROW' + json.dumps(time_case(%r, %d, %d, %d, %d)))"
        % (str(Path(__file__).resolve().parents[1]), backend, width, height, n, repeats)
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env=dict(os.environ))
    for line in proc.stdout.splitlines():
        if line.startswith("ROW"):
            return json.loads(line[3:])
    raise RuntimeError(f"benchmark case {backend} {width}x{height} {n} failed:\n{proc.stderr[-2000:]}")


def run_benchmark(sizes="quick", backends=BACKENDS, repeats: int = 5, as_json: bool = False,
                  subprocess_per_case: bool = True) -> list[dict]:
    """Run every (size, backend) case. ``sizes``: 'quick' | 'full' | list of (W, H, N).
    Returns one dict per case; speedup_vs_reference is computed within this run (the
    reference runs at most REFERENCE_BIG_REPEATS repeats above REFERENCE_BIG_GAUSSIANS)."""
    cases = SIZES[sizes] if isinstance(sizes, str) else list(sizes)
    rows = []
    for width, height, n in cases:
        by_backend = {}
        for backend in backends:
            reps = repeats
            if backend == "reference" and n > REFERENCE_BIG_GAUSSIANS:
                reps = min(repeats, REFERENCE_BIG_REPEATS)
            if subprocess_per_case:
                row = _case_in_subprocess(backend, width, height, n, reps)
            else:
                row = time_case(backend, width, height, n, reps)
            row["repeats"] = reps
            by_backend[backend] = row
            rows.append(row)
        ref = by_backend.get("reference")
        for backend, row in by_backend.items():
            if ref is not None:
                row["speedup_vs_reference"] = round(
                    ref["forward_backward_ms"] / row["forward_backward_ms"], 1)
            else:
                row["speedup_vs_reference"] = None
                row.setdefault("note", "speed-up n/a: the reference was not run at this size")
    return rows


def format_table(rows: list[dict]) -> str:
    head = ["backend", "width", "height", "gaussians", "forward_ms", "forward_backward_ms",
            "speedup_vs_reference", "peak_mb", "repeats"]
    fmt = lambda v: "n/a" if v is None else str(v)  # noqa: E731
    lines = [" | ".join(head), " | ".join("---" for _ in head)]
    for r in rows:
        lines.append(" | ".join(fmt(r.get(k)) for k in head) +
                     (f"  ({r['note']})" if r.get("note") else ""))
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="reefmap bench render", description=__doc__.split("\n")[0])
    p.add_argument("--json", action="store_true", help="print a JSON list instead of a table")
    p.add_argument("--repeats", type=int, default=5, help="timed repeats per case (median)")
    p.add_argument("--sizes", choices=sorted(SIZES), default="quick")
    p.add_argument("--backends", default=",".join(BACKENDS), help="comma separated")
    args = p.parse_args(argv)
    rows = run_benchmark(args.sizes, tuple(args.backends.split(",")), args.repeats, args.json)
    if args.json:
        print(json.dumps(rows, indent=1))
    else:
        from stages.render.cpu import kernel_isa

        print(f"render benchmark, {torch.get_num_threads()} threads, cpu kernels: "
              f"{kernel_isa() if 'cpu' in args.backends else 'n/a'}; peak_mb = VmHWM growth "
              "in a fresh process per case")
        print(format_table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
