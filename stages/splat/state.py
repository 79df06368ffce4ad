"""The loop's state between rings (paper Sec. III-C): what ring k hands ring k+1.

Pure data: the map, the graph's current estimate with its marginals, the 3DGS pose priors so
far and the per-frame pose table. The flow layer reads it from and writes it to a ring's
artifact (``flows.nodes.splat_io``: ``map.npz``, ``graph_state.npz``, ``poses.parquet``,
``beta.npz``); here it is only built and updated.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np
import pandas as pd

from stages.geometry import matrix_to_quat_wxyz, poses_of

from .gaussians import GaussianMap
from .uncertainty import BetaModel

POSE_COLS = ["x", "y", "z", "qw", "qx", "qy", "qz"]


@dataclass
class RingState:
    """What one ring hands the next."""

    gmap: GaussianMap
    step: int                      # the map's global optimiser step
    estimate: np.ndarray           # [N, 4, 4] the graph's current T_world_cam of every frame
    sigma_pos: np.ndarray          # [N] its position σ [m]
    cov: np.ndarray                # [N, 6, 6] its marginal covariances
    prior_index: np.ndarray        # [P] frame index of each 3DGS pose prior
    prior_T: np.ndarray            # [P, 4, 4] each prior's T_world_cam
    resolves: int                  # graph re-solves so far
    poses: pd.DataFrame            # per frame: status seed | refined | rejected | pending, the pose the map uses, figures
    beta: Optional[BetaModel] = None
    # [P, 6, 6] each prior's covariance with splat.factors.sigma: tracked; [0, 6, 6] with fixed
    prior_cov: np.ndarray = field(default_factory=lambda: np.zeros((0, 6, 6)))

    def __post_init__(self):
        if self.prior_cov is None:
            self.prior_cov = np.zeros((0, 6, 6))

    def mapped_T(self) -> dict[str, np.ndarray]:
        """name -> T_world_cam the map uses, for every frame mapped so far."""
        p = self.poses[self.poses["status"] != "pending"]
        return dict(zip(p["name"].astype(str), poses_of(p)))


def initial_poses_table(rings_df: pd.DataFrame) -> pd.DataFrame:
    """The pose table before the loop: every frame pending at its rings-stage pose."""
    n = len(rings_df)
    return pd.DataFrame({
        "index": rings_df["index"].to_numpy(), "name": rings_df["name"].astype(str).to_numpy(),
        "stamp_s": rings_df["stamp_s"].to_numpy(), "ring": rings_df["ring"].to_numpy(),
        "heldout": rings_df["heldout"].to_numpy(), "status": np.full(n, "pending", object),
        **{c: rings_df[c].to_numpy(float) for c in POSE_COLS},
        "correction_m": np.full(n, np.nan), "correction_deg": np.full(n, np.nan),
        "loss_initial": np.full(n, np.nan), "loss_final": np.full(n, np.nan),
        "iterations": np.zeros(n, np.int64), "reason": np.full(n, "", object)})


def set_pose(df: pd.DataFrame, rows: np.ndarray, T: np.ndarray) -> None:
    """Write T_world_cam [R, 4, 4] into the pose columns of ``rows`` (in place)."""
    xyz, q = T[:, :3, 3], matrix_to_quat_wxyz(T[:, :3, :3])
    for j, c in enumerate(("x", "y", "z")):
        df.loc[rows, c] = xyz[:, j]
    for j, c in enumerate(("qw", "qx", "qy", "qz")):
        df.loc[rows, c] = q[:, j]


def heldout_follow(poses: pd.DataFrame, estimate: np.ndarray, ring: int) -> None:
    """After ring ``ring``'s re-solve (``map_poses: graph``): the earlier rings' held-out frames take the
    re-solved poses, as the mapped frames around them do (this ring's own frames already have them). They
    are rendered at these poses (evaluate_render), against a map that moved with the graph; left at the
    pose of their own ring they had been off by every later re-solve's shift."""
    held = poses.index[(poses["status"] != "pending") & poses["heldout"].to_numpy(bool)
                       & (poses["ring"].to_numpy() != ring)].to_numpy()
    if len(held):
        set_pose(poses, held, np.asarray(estimate)[held])
