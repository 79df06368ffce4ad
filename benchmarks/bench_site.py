"""COLMAP against ReefMapGS on one survey's frames (issue 14's Table III comparison, issue 11's
site-sized benchmark), read from a finished ``reefmap run`` with ``baseline.colmap=true``.

    .venv/bin/python benchmarks/bench_site.py --workdir W [--run ID] [--json]
    (or: reefmap bench site --workdir W)

Prints, for the run (default: the latest), the wall time each stage's artifact took when it was
computed (its manifest's ``wall_s``, summed over the items of a mapped stage), the phases they
timed, and the figures the comparison needs: frames registered by COLMAP, frames refined by the
loop, ATE of each against truth / the reference, render PSNR and map coverage. Nothing is
estimated: a stage the run does not have is "n/a" with the reason. The paper's figures (Tektite:
COLMAP 10:40 h against ReefMapGS 2:30 h, ratio 0.23) come from a GPU and the real frames; a
ratio from this machine's CPU renderer is not that ratio.
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

LOOP = ("rings", "splat.seed", "splat.ring", "splat", "evaluate_render")
SHARED = ("monodepth.pseudo_gt", "monodepth.train", "monodepth")


def site_figures(workdir: Path, run: str | None = None) -> dict:
    from flows.present.report import computed_wall_s
    from flows.runs import run_status
    from storage.store import ArtifactStore

    st = run_status(workdir, run)
    stages = st["stages"]
    store = ArtifactStore(workdir)

    def stage(name: str) -> dict:
        s = stages.get(name)
        if s is None:
            return {"wall_s": None, "why": f"run {st.get('run_id')} has no {name} stage"}
        return {"wall_s": computed_wall_s(store, name, s), "timings": s.get("timings") or {},
                "figures": s.get("figures") or {}, "state": s.get("state")}

    out = {"run": st.get("run_id"), "machine": _machine(),
           "colmap": stage("baseline.colmap"), "loop": {n: stage(n) for n in LOOP},
           "shared": {n: stage(n) for n in SHARED}}
    lw = [v["wall_s"] for v in out["loop"].values()]
    out["loop_wall_s"] = round(sum(lw), 1) if all(w is not None for w in lw) else None
    cw = out["colmap"]["wall_s"]
    out["colmap_over_loop"] = round(cw / out["loop_wall_s"], 3) if cw and out["loop_wall_s"] else None
    return out


def _machine() -> str:
    import os

    model = platform.processor() or platform.machine()
    try:
        model = next(ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                     if ln.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return f"{model}, {os.cpu_count()} cores, " + ("a CUDA GPU" if _has_cuda() else "no GPU")


def _has_cuda() -> bool:
    try:
        import torch

        return bool(torch.cuda.is_available())
    except ImportError:
        return False


def _fig(s: dict, k: str):
    return (s.get("figures") or {}).get(k, "n/a")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--workdir", required=True, type=Path)
    ap.add_argument("--run", default=None)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    f = site_figures(a.workdir, a.run)
    if a.json:
        print(json.dumps(f, indent=1, default=str))
        return 0
    c, lp = f["colmap"], f["loop"]
    print(f"run {f['run']} on {f['machine']}")
    print("COLMAP (baseline.colmap):", "n/a: " + c["why"] if "why" in c else
          f"{c['wall_s']} s ({', '.join(f'{k} {v:.0f} s' for k, v in c['timings'].items())}); "
          f"{_fig(c, 'frames_registered')} of {_fig(c, 'frames')} frames registered; "
          f"ATE {_fig(c, 'ate_m')} m (reference), {_fig(c, 'ate_truth_m')} m (truth), Sim(3)-aligned")
    for name, s in {**f["shared"], **lp}.items():
        print(f"  {name:20s} {'n/a: ' + s['why'] if 'why' in s else str(s['wall_s']) + ' s'}"
              + (f"  [{', '.join(f'{k}={v}' for k, v in s.get('timings', {}).items())}]" if s.get("timings") else ""))
    sp, ev = lp["splat"], lp["evaluate_render"]
    print(f"ReefMapGS loop (rings .. evaluate_render): {f['loop_wall_s']} s; frames refined "
          f"{_fig(sp, 'frames_refined')}, rejected {_fig(sp, 'frames_rejected')}; ATE {_fig(sp, 'ate_m')} m "
          f"(reference), {_fig(sp, 'ate_truth_m')} m (truth); PSNR {_fig(ev, 'psnr_db')} dB train, "
          f"{_fig(ev, 'psnr_heldout_db')} dB held-out ({_fig(ev, 'psnr_heldout_tracked_db')} dB tracked); "
          f"coverage {_fig(ev, 'coverage')}")
    print(f"COLMAP / loop wall time: {f['colmap_over_loop'] if f['colmap_over_loop'] is not None else 'n/a'}"
          " (the loop's shared monodepth stages are listed above and not counted)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
