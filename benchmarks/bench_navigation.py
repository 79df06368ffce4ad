"""Navigation benchmark: pose-graph build + solve + marginals for 5,000 frames (goal < 30 s on
2 cores), EKF / attitude throughput (samples per second), and the issue-17 survey (one 30 s IMU
gap, moving start): graph build + solve time and ATE with and without the gap.

    .venv/bin/python benchmarks/bench_navigation.py [--frames 5000]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from nav_synth import T_BODY_CAM, T_BODY_DVL, TAG_COV, SynthConfig, kinematics, make_nav_data  # noqa: E402
from stages.attitude import AttitudeSection, estimate_attitude  # noqa: E402
from stages.ekf import EkfInputs, EkfSection, run_ekf  # noqa: E402
from stages.geometry import invert_T, make_T, se3_exp  # noqa: E402
from stages.graph import GraphSection, PoseGraph, TagDetections  # noqa: E402


def bench_graph(n_frames: int, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    cfg = SynthConfig(petals=8.0, radius_m=8.0)
    w = cfg.speed_mps / (cfg.radius_m * cfg.k)
    t = np.linspace(cfg.static_s + 1, cfg.static_s + 8 * np.pi / (cfg.k * w), n_frames)
    p, _, _, R, _ = kinematics(cfg, t)
    T_wb = make_T(R, p)
    sig_rel = np.array([1e-3, 1e-3, 1e-3, 3e-3, 3e-3, 3e-3])     # per-frame odometry noise [rad, m]
    rel_cov = np.tile(np.diag(sig_rel**2), (n_frames, 1, 1))
    T_odom = [T_wb[0]]
    for i in range(1, n_frames):
        T_rel = invert_T(T_wb[i - 1]) @ T_wb[i] @ se3_exp(sig_rel * rng.normal(size=6))
        T_odom.append(T_odom[-1] @ T_rel)
    T_odom = np.stack(T_odom)
    T_wc = T_wb @ T_BODY_CAM
    idx, Tm = [], []
    L = np.linalg.cholesky(TAG_COV)
    for i, T in enumerate(T_wc):
        pc = invert_T(T)[:3, 3]
        if pc[2] > 0.3 and abs(pc[0] / pc[2]) < 1.0 and abs(pc[1] / pc[2]) < 0.45:
            idx.append(i)
            Tm.append(invert_T(T) @ se3_exp(L @ rng.normal(size=6)))
    det = TagDetections(np.array(idx), np.stack(Tm), np.tile(TAG_COV, (len(idx), 1, 1)))
    t0 = time.perf_counter()
    pg = PoseGraph(GraphSection(), T_odom, rel_cov, T_BODY_CAM, det)
    t_build = time.perf_counter() - t0
    sol = pg.solve(marginals=False)
    t_solve = time.perf_counter() - t0 - t_build
    sol = pg.solve(warm_start=True, marginals=True)
    t_total = time.perf_counter() - t0
    err = np.sqrt(((sol.T_world_cam[:, :3, 3] - T_wc[:, :3, 3]) ** 2).sum(1).mean())
    # re-solve after adding 3DGS-like pose priors (warm start)
    t1 = time.perf_counter()
    far = np.arange(0, n_frames, 10)
    pg.add_pose_priors(far, T_wc[far], [0.002] * 3 + [0.01] * 3)
    pg.solve(warm_start=True, marginals=False)
    t_resolve = time.perf_counter() - t1
    return {"frames": n_frames, "tag_factors": len(idx), "build_s": round(t_build, 3), "solve_s": round(t_solve, 3),
            "build_solve_marginals_s": round(t_total, 3), "resolve_with_priors_s": round(t_resolve, 3),
            "iterations": sol.iterations, "rmse_m": round(float(err), 4)}


def bench_filters(seconds_of_data: float = 300.0) -> dict:
    petals = seconds_of_data / 65.0
    d = make_nav_data(SynthConfig(petals=petals, seed=1))
    st = d.imu["stamp_s"].to_numpy()
    g = d.imu[["gyro_x", "gyro_y", "gyro_z"]].to_numpy()
    a = d.imu[["acc_x", "acc_y", "acc_z"]].to_numpy()
    out = {"imu_samples": len(st)}
    for f in ("aqua", "complementary"):
        t0 = time.perf_counter()
        att = estimate_attitude(st, g, a, AttitudeSection(filter=f))
        out[f"attitude_{f}_samples_per_s"] = round(len(st) / (time.perf_counter() - t0))
    inp = EkfInputs(att.stamp_s, att.q_odom_body, att.omega_body, att.gap, d.dvl["stamp_s"].to_numpy(),
                    d.dvl[["vel_x", "vel_y", "vel_z"]].to_numpy(), d.dvl["valid"].to_numpy(bool),
                    d.pressure["stamp_s"].to_numpy(), d.pressure["depth_m"].to_numpy(),
                    d.frames["stamp_s"].to_numpy(), T_BODY_DVL)
    t0 = time.perf_counter()
    run_ekf(inp, EkfSection())
    dt = time.perf_counter() - t0
    out["ekf_imu_samples_per_s"] = round(len(st) / dt)
    out["ekf_s_per_1000s_of_survey"] = round(dt / (st[-1] - st[0]) * 1000, 2)
    return out


def bench_gap() -> dict:
    """Issue 17's survey (tests/test_navigation_gaps.py) with and without its IMU gap."""
    from test_navigation_gaps import chain, graph_ate, solve, survey

    out = {}
    for gap in (False, True):
        d, _, r = chain(survey(gap))
        t0 = time.perf_counter()
        sol = solve(d, r)
        out["gap" if gap else "no_gap"] = {"build_solve_marginals_s": round(time.perf_counter() - t0, 3),
                                           "iterations": sol.iterations, "graph_ate_m": round(graph_ate(d, sol.T_world_cam), 4),
                                           "rejected": int(sol.outliers.sum()), "segments": int(r.imu_segment.max()) + 1}
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=5000)
    ap.add_argument("--seconds", type=float, default=300.0)
    args = ap.parse_args()
    res = {"graph": bench_graph(args.frames), "filters": bench_filters(args.seconds), "imu_gap": bench_gap()}
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
