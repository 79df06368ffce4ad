"""Artifact I/O of the ReefMapGS loop's nodes: frames, the ring state, the graph's inputs, trajectories.

Everything here reads or writes files; the algorithms these feed are in ``stages/splat/``
(``ring_step``, ``resolve``, ``evaluate``, ``rings``).

The ring state's files (one splat.seed / splat.ring artifact): ``map.npz`` (Gaussians, Adam
moments, step), ``map.ply`` (standard 3DGS PLY), ``graph_state.npz`` (the graph's current estimate
[N, 4, 4], σ_pos, cov, the 3DGS pose priors so far, re-solve count), ``poses.parquet`` (per frame:
status seed | refined | rejected | pending, the pose the map uses, the tracking figures) and, with
β on, ``beta.npz``.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

import numpy as np
import pandas as pd
import torch

from flows.nodes.features import load_features
from flows.nodes.navigation import (TAG_FRAME, associate_reference, build_pose_graph, reference_trajectories,
                                    tag_frame_error, truth_T_tag_world)
from stages import evaluate_trajectory as ev_alg
from stages.geometry import matrix_to_quat_wxyz, poses_of
from stages.graph import GraphSection, PoseGraph
from stages.splat.config import SplatSection, UncertaintySection
from stages.splat.frames import Frame
from stages.splat.gaussians import GaussianMap
from stages.splat.ply import to_ply_fields
from stages.splat.resolve import GraphProblem
from stages.splat.ring_step import beta_params
from stages.splat.state import RingState
from stages.splat.uncertainty import BetaModel
from storage import formats
from storage.errors import RenderError, StageError
from storage.store import Manifest
from storage.survey import IngestedSurvey


# -- what the splat stages' float rounding depends on besides their inputs (both keyed inputs)
def resolve_threads(cfg: SplatSection) -> int:
    """torch threads of the splat stages: the config's, else this machine's cores. The count is
    passed to the stages as a keyed input: the cpu kernels sum the pose gradient per thread,
    so another count gives another float rounding (and another artifact)."""
    if cfg.threads:
        return int(cfg.threads)
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def resolve_numerics(cfg: SplatSection) -> str:
    """The render backend ``auto`` resolves to here, the cpu kernels' ISA and torch's CPU capability.
    Each ISA sums the backward pass in its own lane order (measured, one scene: avx2 and generic give
    the same render and pose gradients up to 4e-4 apart), and the loop amplifies that (≤ 2e-7 moved the
    demo's ATE by 7 mm), so a ring resumed on a machine with other kernels would continue another run's
    trajectory. A workdir moved to such a machine recomputes the loop; to share one across machines, pin
    ``REEFMAP_RENDER_ISA`` and ``ATEN_CPU_CAPABILITY`` to an ISA they all have."""
    from stages.render import cpu as cpu_render

    cap = f"torch:{torch.backends.cpu.get_cpu_capability()}"
    if cfg.backend == "gsplat":
        return f"gsplat {cap}"
    if cfg.backend == "reference":
        return f"reference {cap}"
    try:
        return f"cpu:{cpu_render.kernel_isa()} {cap}"
    except RenderError:
        # backend cpu: the stage itself fails with the build error; auto falls back as stages.render does
        return f"{'cpu:unavailable' if cfg.backend == 'cpu' else 'reference'} {cap}"


# -- frames ---------------------------------------------------------------------------------------
def frame_table(m: Manifest) -> pd.DataFrame:
    """A per-frame stage's ``frames.parquet`` (rectify, monodepth) indexed by frame name."""
    return formats.read_table(m.path("frames.parquet")).set_index("name")


def load_frames(rings_df: pd.DataFrame, rows: np.ndarray, rectify: Manifest, monodepth: Manifest,
                features: Optional[Manifest] = None) -> list[Frame]:
    """The loop's frames of ``rows`` of the rings table: crop, metric depth, intrinsics, β features."""
    rect, dep = frame_table(rectify), frame_table(monodepth)
    feats = load_features(features, [str(rings_df.iloc[int(i)]["name"]) for i in rows])
    frames = []
    for i in rows:
        row = rings_df.iloc[int(i)]
        n = str(row["name"])
        a = Path(rect.loc[n, "artifact"])
        intr = formats.read_json(a / "intrinsics.json")["crop"]
        rgb = formats.read_png(a / "crop.png")
        scale = 65535.0 if rgb.dtype == np.uint16 else 255.0
        depth = formats.read_exr(monodepth.path(dep.loc[n, "depth"]))
        depth = np.asarray(depth, np.float32).reshape(rgb.shape[:2])
        ft = torch.as_tensor(feats[n]) if n in feats else None   # float16 as stored; β's MLP casts per use
        frames.append(Frame(int(row["index"]), n, float(row["stamp_s"]), int(row["ring"]), bool(row["heldout"]),
                            torch.as_tensor(rgb.astype(np.float32) / scale), depth, np.asarray(intr["K"], np.float64),
                            ft))
    return frames


# -- the ring state ---------------------------------------------------------------------------------
def read_state(m: Manifest, ucfg: Optional[UncertaintySection], seed: int) -> RingState:
    gmap, extra = GaussianMap.from_npz(m.path("map.npz"))
    g = np.load(m.path("graph_state.npz"))
    b = (BetaModel.from_npz(m.path("beta.npz"), beta_params(ucfg, seed))
         if ucfg is not None and m.path("beta.npz").is_file() else None)
    return RingState(gmap, int(extra["step"]), g["estimate"], g["sigma_pos"], g["cov"], g["prior_index"],
                     g["prior_T"], int(g["resolves"]), formats.read_table(m.path("poses.parquet")), b, g["prior_cov"])


def write_map(out: Path, gmap: GaussianMap, step: int, beta: Optional[BetaModel]) -> None:
    """``map.npz``, ``map.ply`` and, with β, ``beta.npz``."""
    (out / "map.npz").write_bytes(gmap.to_npz_bytes({"step": np.asarray(step, np.int64)}))
    formats.write_ply(out / "map.ply", to_ply_fields(gmap.arrays()))
    if beta is not None:
        (out / "beta.npz").write_bytes(beta.to_npz_bytes())


def write_state(out: Path, st: RingState) -> None:
    write_map(out, st.gmap, st.step, st.beta)
    with open(out / "graph_state.npz", "wb") as f:
        np.savez(f, estimate=st.estimate, sigma_pos=st.sigma_pos, cov=st.cov,
                 prior_index=st.prior_index.astype(np.int64), prior_T=st.prior_T,
                 prior_cov=st.prior_cov, resolves=np.asarray(st.resolves, np.int64))
    formats.write_table(out / "poses.parquet", st.poses)


def beta_examples(out: Path, beta: Optional[BetaModel], frames: list[Frame], n: int, tag: str) -> list[str]:
    """Frame | β side by side (β colour-mapped from beta_min to the frame's max), PNG, for
    the first ``n`` frames with features."""
    if beta is None or n <= 0:
        return []
    import matplotlib

    cmap = matplotlib.colormaps["magma"]
    (out / "beta").mkdir(exist_ok=True)
    done = []
    for f in [f for f in frames if f.feats is not None][:n]:
        b = beta.beta_image(f.feats, tuple(f.rgb.shape[:2])).numpy()
        lo, hi = float(beta.p.beta_min), max(float(b.max()), float(beta.p.beta_min) + 1e-6)
        col = cmap(np.clip((b - lo) / (hi - lo), 0, 1))[..., :3]
        img = np.concatenate([f.rgb.numpy(), col], 1)
        name = f"{tag}_{Path(f.name).stem}.png"
        formats.write_png(out / "beta" / name, (img * 255 + 0.5).astype(np.uint8))
        np.save(out / "beta" / f"{tag}_{Path(f.name).stem}.npy", b.astype(np.float16))
        done.append(f"beta/{name}")
    return done


# -- the graph's inputs, for the loop's re-solves ----------------------------------------------------
def graph_problem(graph_cfg: GraphSection, ingest: Manifest, ekf: Manifest, landmark: Manifest,
                  attitude: Manifest):
    """A loader of the :class:`GraphProblem` of this run, read from the artifacts the graph stage
    read, when (and each time) a re-solve asks for it."""
    def load() -> GraphProblem:
        pg1, odo = build_pose_graph(graph_cfg, ingest, ekf, landmark, attitude)
        rel = np.stack(odo["rel_cov_6x6"].map(lambda c: np.asarray(c, float).reshape(6, 6)))
        # each graph from the inputs build_pose_graph read, its odometry's horizontal scale the trial's
        return GraphProblem(lambda T: PoseGraph(graph_cfg, T, rel, pg1.T_body_cam, pg1.det, pg1.depth_m,
                                                pg1.up_in_body, pg1.stamp_s, pg1.segment),
                            poses_of(odo), pg1.N, graph_cfg.consider_scale_sigma,
                            float(np.radians(graph_cfg.consider_heading_sigma_deg)))
    return load


# -- survey references ------------------------------------------------------------------------------
def reference_T_world_cam(survey: IngestedSurvey, names: np.ndarray, stamps: np.ndarray,
                          T_graph: np.ndarray, max_diff_s: float) -> np.ndarray:
    """Reference poses of the frames, moved into the tag frame by the SE(3) Umeyama fit of the
    reference camera centres to the graph's (the reference may be in any world frame)."""
    from evo.core.geometry import umeyama_alignment

    refs = reference_trajectories(survey)
    if "reference" not in refs:
        raise StageError("splat.poses=reference, but the survey has no reference/trajectory.csv; "
                         "use splat.poses=graph or add the reference trajectory")
    path, df, offset = refs["reference"]
    frames = pd.DataFrame({"name": names, "stamp_s": stamps})
    a = associate_reference("reference", path, df, offset, frames, max_diff_s)
    T_ref = poses_of(df.iloc[a.ref_index])
    R, t, _ = umeyama_alignment(T_ref[:, :3, 3].T, T_graph[a.frame_index, :3, 3].T, False)
    A = np.eye(4)
    A[:3, :3], A[:3, 3] = R, t
    out = np.full((len(names), 4, 4), np.nan)
    out[a.frame_index] = A @ T_ref
    return out


def sfm_points(survey: IngestedSurvey, rdf: pd.DataFrame, T_world_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The reference sparse cloud in the tag frame: its images' camera centres fitted (SE(3)
    Umeyama) to the frames' poses, colours from the COLMAP points."""
    import pycolmap
    from evo.core.geometry import umeyama_alignment

    from stages.monodepth.reference import image_key

    sp = survey.reference_sparse
    if not sp:
        raise StageError("splat.init=sfm needs the survey's reference/sparse COLMAP model; use splat.init=monodepth")
    rec = pycolmap.Reconstruction(str(sp))
    by_key = {image_key(n): i for i, n in enumerate(rdf["name"].astype(str))}
    A, B = [], []
    for _, im in rec.images.items():
        i = by_key.get(image_key(im.name))
        if i is None or not im.has_pose:
            continue
        Tcw = np.eye(4)
        Tcw[:3, :] = np.asarray(im.cam_from_world().matrix())
        A.append(np.linalg.inv(Tcw)[:3, 3])
        B.append(T_world_cam[i, :3, 3])
    if len(A) < 3:
        raise StageError(f"splat.init=sfm: only {len(A)} images of {sp} match frames; cannot place the cloud")
    R, t, _ = umeyama_alignment(np.array(A).T, np.array(B).T, False)
    ids = sorted(rec.points3D)
    xyz = np.array([rec.points3D[i].xyz for i in ids], np.float64).reshape(-1, 3)
    rgb = np.array([rec.points3D[i].color for i in ids], np.float64).reshape(-1, 3) / 255.0
    return xyz @ R.T + t, rgb


# -- the loop's trajectory ----------------------------------------------------------------------------
def write_tum(path: Path, stamp_s: np.ndarray, T: np.ndarray) -> None:
    """TUM text: stamp tx ty tz qx qy qz qw (Sturm et al. 2012; evo's ``tum`` format)."""
    q = matrix_to_quat_wxyz(T[:, :3, :3])
    with open(path, "w") as f:
        for s, t, qq in zip(stamp_s, T[:, :3, 3], q):
            f.write(f"{s:.9f} {t[0]:.9f} {t[1]:.9f} {t[2]:.9f} {qq[1]:.9f} {qq[2]:.9f} {qq[3]:.9f} {qq[0]:.9f}\n")


def trajectory_ate(survey: IngestedSurvey, names: np.ndarray, stamps: np.ndarray, estimates: dict[str, np.ndarray],
                   max_diff_s: float) -> list[dict]:
    """ATE RMSE (SE(3) Umeyama, evo; as graph.ate_m) of each estimate [N, 4, 4] against the
    survey's reference and truth trajectories (the evaluate_trajectory association)."""
    frames = pd.DataFrame({"name": names, "stamp_s": stamps})
    rows = []
    for against, (path, df, offset) in reference_trajectories(survey).items():
        a = associate_reference(against, path, df, offset, frames, max_diff_s)
        ref = ev_alg.Traj(stamps[a.frame_index], df[["x", "y", "z"]].to_numpy(float)[a.ref_index],
                          df[["qw", "qx", "qy", "qz"]].to_numpy(float)[a.ref_index])
        T_tag_world = truth_T_tag_world(survey)[0] if against == "truth" else None
        for method, T in estimates.items():
            Tm = T[a.frame_index]
            est = ev_alg.Traj(stamps[a.frame_index], Tm[:, :3, 3], matrix_to_quat_wxyz(Tm[:, :3, :3]))
            r = ev_alg.ate(est, ref, "se3", max_diff_s)
            rows.append({"method": method, "against": against, "ate_m": r.ate_rmse_m, "matched": r.matched})
            if T_tag_world is not None:   # unaligned, in the tag frame (as graph.ate_tag_frame_truth_m)
                u = tag_frame_error(est, ref, T_tag_world, max_diff_s)
                rows.append({"method": method, "against": TAG_FRAME, "ate_m": u.ate_rmse_m, "matched": u.matched})
    return rows


def loop_nees(survey: IngestedSurvey, names: np.ndarray, stamps: np.ndarray, T: np.ndarray, cov: np.ndarray,
              max_diff_s: float) -> dict:
    """``nees_*``: the loop's final marginals ``cov`` [N, 6, 6] at ``T`` [N, 4, 4] against the truth in the tag
    frame (as ``graph.nees_*``; :func:`stages.evaluate_trajectory.nees`); n/a without truth/trajectory.csv."""
    from stages.geometry import T_from_xyz_quat

    refs = reference_trajectories(survey)
    if "truth" not in refs:
        return {"nees_pos": "n/a (the survey has no truth/trajectory.csv)"}
    path, df, offset = refs["truth"]
    a = associate_reference("truth", path, df, offset, pd.DataFrame({"name": names, "stamp_s": stamps}), max_diff_s)
    ref = ev_alg.in_frame(ev_alg.Traj(stamps[a.frame_index], df[["x", "y", "z"]].to_numpy(float)[a.ref_index],
                                      df[["qw", "qx", "qy", "qz"]].to_numpy(float)[a.ref_index]),
                          truth_T_tag_world(survey)[0])
    T_true = T_from_xyz_quat(np.asarray(ref.xyz, np.float64), np.asarray(ref.q_wxyz, np.float64))
    return ev_alg.nees(T[a.frame_index], cov[a.frame_index], T_true).figures("")
