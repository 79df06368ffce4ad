"""The loop's re-solve of the pose graph with the 3DGS pose priors (paper Eq. 1-2, Sec. III-C).

Pure: the navigation graph comes in as a :class:`GraphProblem` (the inputs the graph stage built
it from), the priors as arrays; the solution goes out as a :class:`Resolved`. Reading the graph's
artifacts is the flow layer's (``flows.nodes.splat_io.graph_problem``).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np

from storage.errors import StageError

from . import bridge
from .config import SplatSection
from .odom_scale import ScaleFit, consider_covariance, scale_horizontal, solve_scaled

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class GraphProblem:
    """The navigation pose graph as the graph stage built it: ``build(T_odom_body)`` makes a fresh
    PoseGraph over these odometry poses (the re-solve builds one per trial odometry scale)."""

    build: Callable[[np.ndarray], "object"]   # T_odom_body [N, 4, 4] -> stages.graph.PoseGraph
    T_odom_body: np.ndarray                     # [N, 4, 4] the EKF's poses at the frames
    poses: int                                  # N
    consider_scale_sigma: float = 0.0           # graph.consider_scale_sigma: the re-solve's marginals get the
    consider_heading_sigma_rad: float = 0.0     # same consider covariance as the graph stage's (odom_scale.py)


@dataclass(frozen=True)
class Resolved:
    T_world_cam: np.ndarray        # [N, 4, 4]
    sigma_pos_m: np.ndarray        # [N] position σ of the marginals
    cov: np.ndarray                # [N, 6, 6] marginal covariances (GTSAM order: rot, trans)
    scale: Optional[ScaleFit]      # the odometry scale / heading fit (None with splat.resolve.odom_scale off)


def reopt_enabled(sp: SplatSection) -> bool:
    """Re-optimisation feeds refined poses back into the pose graph: with reference poses
    (an oracle, Table II's reference rows) there is no graph in the loop, so it is off."""
    return sp.reopt and sp.poses == "graph" and sp.schedule == "incremental"


def resolve_graph(problem: GraphProblem, estimate: np.ndarray, prior_index: np.ndarray, prior_T: np.ndarray,
                  prior_cov: np.ndarray, sp: SplatSection) -> Resolved:
    """The graph with every 3DGS prior so far (Σ_3DGS, paper Eq. 1-2; with ``splat.factors.sigma`` tracked or
    measured each its own covariance ``prior_cov`` [P, 6, 6]), warm-started from ``estimate`` [N, 4, 4], solved with
    marginals. With ``splat.resolve.odom_scale`` the odometry's horizontal scale is estimated first
    (profile likelihood, :mod:`stages.splat.odom_scale`) and the graph is solved at it."""
    if problem.poses != len(estimate):
        raise StageError(f"splat: the graph has {problem.poses} poses, the loop state {len(estimate)}; the graph "
                         "artifact changed under the loop (recompute from the rings stage)")
    if sp.factors.sigma != "fixed" and len(prior_cov) != len(prior_index):
        raise StageError(f"splat: {len(prior_index)} pose priors but {len(prior_cov)} covariances in the loop "
                         "state; it was written with splat.factors.sigma: fixed (recompute from the rings stage)")

    def add_priors(pg) -> None:
        if sp.factors.sigma != "fixed":
            pg.add_pose_priors(prior_index, prior_T, covariances=prior_cov)
        else:
            pg.add_pose_priors(prior_index, prior_T, bridge.sigma3dgs(sp.factors.sigma_rot_rad, sp.factors.sigma_m))

    sol, fit = solve_scaled(problem.build, problem.T_odom_body, estimate, add_priors, sp.resolve.odom_scale,
                            sp.resolve.odom_scale_sigma, sp.resolve.odom_scale_range, sp.resolve.odom_scale_min_chi2,
                            np.radians(sp.resolve.odom_heading_sigma_deg) if sp.resolve.odom_heading else 0.0,
                            np.radians(sp.resolve.odom_heading_range_deg))
    if fit is not None:
        logger.info("splat: odometry horizontal scale %.5f (profile minimum %.5f, χ² %.2f against 1, %s; "
                    "%d graph solves)", fit.scale, fit.minimum, fit.chi2,
                    "taken" if fit.scale == fit.minimum else
                    f"below splat.resolve.odom_scale_min_chi2 {sp.resolve.odom_scale_min_chi2:g}, kept 1", fit.evaluations)
        if sp.resolve.odom_heading:
            logger.info("splat: odometry heading %.3f deg (profile minimum %.3f deg, χ² %.2f against 0)",
                        np.degrees(fit.heading_rad), np.degrees(fit.heading_minimum_rad), fit.heading_chi2)
    cov, sigma = sol.cov, sol.sigma_pos_m
    if problem.consider_scale_sigma > 0 or problem.consider_heading_sigma_rad > 0:
        # the graph stage's consider covariance (stages.splat.odom_scale.consider_covariance), here with the
        # 3DGS priors in the graph, which damp each pose's sensitivity to the odometry's scale and heading;
        # taken about the scale / heading the profile chose (a conservative bound when it estimated them)
        def with_priors(T):
            pg = problem.build(T)
            add_priors(pg)
            return pg

        T_odom = problem.T_odom_body if fit is None else scale_horizontal(problem.T_odom_body, fit.scale,
                                                                          fit.heading_rad)
        cov, sigma = consider_covariance(with_priors, T_odom, sol, problem.consider_scale_sigma,
                                         problem.consider_heading_sigma_rad)
    return Resolved(sol.T_world_cam, sigma, cov, fit)


def scale_figures(fit: Optional[ScaleFit], sp: SplatSection) -> dict:
    """``odom_scale``: the odometry's horizontal scale of the last re-solve (1 = as the EKF had it)."""
    if fit is None:
        why = ("splat.resolve.odom_scale is off" if not sp.resolve.odom_scale
               else "no re-solve (reopt off, or no refined pose)")
        return {"odom_scale": f"n/a ({why})"}
    heading = ({"odom_heading_deg": round(float(np.degrees(fit.heading_rad)), 4),
                "odom_heading_minimum_deg": round(float(np.degrees(fit.heading_minimum_rad)), 4),
                "odom_heading_chi2": round(fit.heading_chi2, 3)} if sp.resolve.odom_heading
               else {"odom_heading_deg": "n/a (splat.resolve.odom_heading is off)"})
    return {"odom_scale": round(fit.scale, 5), "odom_scale_minimum": round(fit.minimum, 5),
            "odom_scale_chi2": round(fit.chi2, 3), "odom_scale_solves": fit.evaluations, **heading}
