"""Benchmark of the ``products`` stage (orthomosaic, DEM, slope, rugosity as COGs) at a map size
you choose: a synthetic reef of N Gaussians (a rippled, sloped floor with coral-head bumps)
over a square of side L, cameras 2 m above it with the fx that gives the ground pixel you ask
for, run through the stage itself (``flows.nodes.products.products``) in a temporary workdir.

    python benchmarks/bench_products.py [--gaussians 2000000] [--side-m 28] [--gsd-mm 14.4] [--json]

The defaults are the paper-scale Tektite preset's: R = 10 m rosette with 4 m margin (about
28 m across), 480 x 270 crops of a 120° lens 2 m above the reef (fx 138.6 px: ground pixel
about 14.4 mm), and the map size the loop reaches there (its densify cap, 2 M Gaussians).
Prints the stage's phases (gsd, render, terrain, write), its wall time, the grid, and the
process's peak RSS. Figures depend on the machine and its load.
"""
from __future__ import annotations

import argparse
import json
import math
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))


def synthetic_artifacts(root: Path, n: int, side_m: float, gsd_m: float, seed: int = 0):
    """splat / rectify / ingest artifacts of an n-Gaussian synthetic reef (the stage's inputs)."""
    import pandas as pd

    from stages.splat.gaussians import GaussianMap, LearningRates, logit, rgb_to_sh
    from storage import formats
    from storage.store import Manifest
    from storage.survey import IngestedSurvey, SurveyMeta
    from survey_factory import SURVEY_YAML

    rng = np.random.default_rng(seed)
    xy = rng.uniform(-side_m / 2, side_m / 2, (n, 2))
    bumps = rng.uniform(-side_m / 2, side_m / 2, (60, 2))
    z = 0.02 * xy[:, 0] + 0.05 * np.sin(3 * xy[:, 1]) + 0.01 * np.sin(25 * xy[:, 0])
    for b in bumps:   # coral heads: 0.3 m Gaussian bumps
        z += 0.3 * np.exp(-((xy - b) ** 2).sum(1) / (2 * 0.4 ** 2))
    means = np.c_[xy, z + rng.normal(0, 0.005, n)].astype(np.float32)
    spacing = side_m / math.sqrt(n)
    rgb = np.clip(np.c_[0.5 + 0.3 * np.sin(7 * xy[:, 0]), 0.45 + 0.2 * np.cos(5 * xy[:, 1]),
                        np.full(n, 0.55)], 0, 1)
    g = GaussianMap({"means": means, "log_scales": np.full((n, 1), np.log(spacing), np.float32),
                     "opacity_logits": np.full((n, 1), logit(0.8), np.float32),
                     "sh_dc": rgb_to_sh(rgb).astype(np.float32)}, LearningRates(1e-4, 1e-3, 1e-2, 1e-3))
    sp, rc, ig = (root / k for k in ("splat", "rectify", "ingest"))
    for d in (sp, rc, ig):
        d.mkdir(parents=True)
    (sp / "map.npz").write_bytes(g.to_npz_bytes())
    k = 24
    cx = np.linspace(-side_m / 2 + 1, side_m / 2 - 1, k)
    names = [f"{i}.png" for i in range(k)]
    traj = pd.DataFrame({"stamp_s": np.arange(float(k)), "name": names, "x": cx, "y": cx[::-1],
                         "z": np.full(k, 2.0), "qw": 1.0, "qx": 0.0, "qy": 0.0, "qz": 0.0})
    formats.write_table(sp / "trajectory_map.parquet", traj)
    fx = 2.0 / gsd_m
    rows = []
    for nm in names:
        fd = rc / nm
        fd.mkdir()
        formats.write_json(fd / "intrinsics.json", {"crop": {"K": [[fx, 0, 240], [0, fx, 135], [0, 0, 1]],
                                                              "width": 480, "height": 270}})
        rows.append({"stamp_s": 0.0, "name": nm, "ok": True, "reason": "", "artifact": str(fd)})
    formats.write_table(rc / "frames.parquet", pd.DataFrame(rows))
    rec = IngestedSurvey(SurveyMeta.model_validate(SURVEY_YAML), root / "survey")
    formats.write_json(ig / "survey.json", rec.to_json())

    def art(stage, d):
        return Manifest(stage=stage, key="bench", root=str(d), inputs={}, config={}, code_version="", files=(),
                        figures={}, created_s=0.0, wall_s=0.0, digest=f"art:{stage}")
    return art("splat", sp), art("rectify", rc), art("ingest", ig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--gaussians", type=int, default=2_000_000)
    ap.add_argument("--side-m", type=float, default=28.0)
    ap.add_argument("--gsd-mm", type=float, default=14.4)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    import torch

    from flows.nodes.products import products, resolve_backend
    from flows.runs import new_run
    from stages.products.config import ProductsSection

    if a.threads:
        torch.set_num_threads(a.threads)
    cfg = ProductsSection()
    with tempfile.TemporaryDirectory(prefix="bench-products-") as tmp:
        t0 = time.perf_counter()
        splat, rect, ing = synthetic_artifacts(Path(tmp) / "in", a.gaussians, a.side_m, a.gsd_mm / 1000)
        t_make = time.perf_counter() - t0
        ctx = new_run(Path(tmp) / "work", "{}", ["products"], ["bench"])
        t1 = time.perf_counter()
        m = products.run(ctx, cfg, splat=splat, ingest=ing, rectify=rect, backend=resolve_backend(cfg))
        wall = time.perf_counter() - t1
    f = m.figures
    out = {"gaussians": a.gaussians, "side_m": a.side_m, "gsd_m": f["gsd_m"], "grid": [f["width"], f["height"]],
           "valid_fraction": f["valid_fraction"], "timings": m.timings or f.get("timings"),
           "stage_wall_s": round(wall, 2), "synthesis_s": round(t_make, 2), "threads": torch.get_num_threads(),
           "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)}
    if a.json:
        print(json.dumps(out, indent=1))
        return 0
    print(f"products on {a.gaussians:,} Gaussians over {a.side_m:g} m: grid {f['width']} x {f['height']} at "
          f"{f['gsd_m'] * 1000:.2f} mm, valid {f['valid_fraction']:.3f}")
    print(f"phases {out['timings']}; stage wall {out['stage_wall_s']} s on {out['threads']} threads "
          f"(synthesis {out['synthesis_s']} s, not counted); peak RSS {out['peak_rss_mib']} MiB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
