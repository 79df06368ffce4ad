"""Frames per second of develop + rectify (one frame: DNG bytes -> sRGB -> undistorted full
frame + centre crop), at the demo resolution and at 4K, serial vs threads vs processes.

    .venv/bin/python benchmarks/bench_imaging.py [--workers 2] [--demosaic AHD]

Frames are synthetic RGGB DNGs (tests/test_imaging_synth.py). Threads help only where
LibRaw / OpenCV release the GIL; processes pay for pickling the decoded frames back (here
only sizes are returned) and for one import of rawpy/cv2/colour per worker (warmed up
before timing).
"""
from __future__ import annotations

import argparse
import multiprocessing
import os
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

import numpy as np  # noqa: E402

_CFG = {}


def _frame(path: str) -> tuple[int, int]:
    from stages import develop as dev
    from stages import rectify as rect

    cam, dcfg, rcfg = _CFG["cam"], _CFG["dev"], _CFG["rect"]
    data = Path(path).read_bytes()
    d = dev.develop_bytes(data, Path(path).name, dcfg)
    r = rect.rectify(d.srgb8, rect.make_rectifier(cam, rcfg))
    return r.crop.shape[:2]


def _init(cam, dcfg, rcfg):
    import cv2

    cv2.setNumThreads(1)   # one OpenCV thread per worker: the pool is the parallelism
    _CFG.update(cam=cam, dev=dcfg, rect=rcfg)


def _make_frames(folder: Path, w: int, h: int, n: int) -> list[str]:
    import cv2

    from test_imaging_synth import write_bayer_dng

    rng = np.random.default_rng(0)
    paths = []
    small = rng.uniform(0.05, 0.8, (h // 16 + 1, w // 16 + 1, 3)).astype(np.float32)
    img = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC).clip(0, 1)
    for i in range(n):
        paths.append(str(write_bayer_dng(folder / f"{w}_{i}.dng", np.roll(img, i * 7, axis=1) * [0.35, 1, 0.75], seed=i)))
    return paths


def _time(mode: str, workers: int, paths: list[str], cam, dcfg, rcfg) -> float:
    if mode == "serial":
        _init(cam, dcfg, rcfg)
        _frame(paths[0])                    # warm-up: maps, LUTs, imports
        t = time.perf_counter()
        for p in paths:
            _frame(p)
        return len(paths) / (time.perf_counter() - t)
    pool_cls = ThreadPoolExecutor if mode == "threads" else ProcessPoolExecutor
    kw = {"initializer": _init, "initargs": (cam, dcfg, rcfg)}
    if mode == "processes":   # spawn: rawpy's OpenMP build can deadlock in forked children
        kw["mp_context"] = multiprocessing.get_context("spawn")
    with pool_cls(max_workers=workers, **kw) as pool:
        list(pool.map(_frame, paths[:workers]))   # warm-up every worker
        t = time.perf_counter()
        list(pool.map(_frame, paths))
        return len(paths) / (time.perf_counter() - t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--demosaic", default="AHD")
    args = ap.parse_args()
    from stages.develop import DevelopSection
    from stages.rectify import RectifySection

    dcfg = DevelopSection(demosaic=args.demosaic)
    print(f"develop + rectify, demosaic {args.demosaic}, {args.workers} workers, {os.cpu_count()} CPUs")
    print(f"{'input':>11} | {'crop out':>9} | {'serial f/s':>10} | {'threads f/s':>11} | {'processes f/s':>13}")
    with tempfile.TemporaryDirectory() as tmp:
        for (w, h, n, ww) in ((640, 360, 16, None), (3840, 2160, 4, 1280)):
            cam = {"model": "opencv", "width": w, "height": h, "fx": 0.45 * w, "fy": 0.45 * w,
                   "cx": w / 2, "cy": h / 2, "distortion": [-0.12, 0.02, 0.0, 0.0, 0.0]}
            rcfg = RectifySection(working_width=ww)
            paths = _make_frames(Path(tmp), w, h, n)
            fps = {m: _time(m, args.workers, paths, cam, dcfg, rcfg) for m in ("serial", "threads", "processes")}
            crop = rcfg.working_width or int(round(w * rcfg.crop_fraction))
            print(f"{w:>5}x{h:<5} | {crop:>9} | {fps['serial']:>10.2f} | {fps['threads']:>11.2f} | {fps['processes']:>13.2f}",
                  flush=True)


if __name__ == "__main__":
    main()
