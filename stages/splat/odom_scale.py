"""The odometry's horizontal scale, estimated in the loop's re-solve.

A DVL's velocities carry a scale-factor error: its datasheet accuracy (Teledyne RDI Pathfinder
±0.4 %) plus, for a piston-transducer DVL, the error of the sound speed it assumes (a fixed
1500 m/s in 28 °C sea water is 2.7 % off; Medwin 1975). The EKF integrates them, so its horizontal
odometry is too long or too short by that fraction, and the tag (seen only near the centre of a
survey) does not observe it: the graph's error then grows linearly with the distance from the
tag (tektite at 240×136: a Sim(3) fit to truth has scale 0.975 and ATE 0.077 m, the SE(3) fit
0.188 m). Refined poses do observe it: tracking against a map built from metric depth measures
metric baselines. DVL-aided navigation estimates this scale factor online (Kinsey & Whitcomb
2007, "In situ alignment calibration of attitude and Doppler sensors for precision underwater
vehicle navigation", IEEE J. Oceanic Eng. 32(2)); here it is one scalar s of the re-solve.

    T_odom_body(s): every horizontal odometry displacement multiplied by s (z, from pressure, kept)

and s is the maximum of the profile likelihood: the graph with every 3DGS prior is solved at
each trial s, and s minimises (GTSAM's error = ½ Σ whitened², so the same units)

    f(s) = graph.error(solution(s)) + ½ ((s − 1) / σ_s)²

over [1 − r, 1 + r], with Brent's bounded search (scipy.optimize.minimize_scalar). The prior
σ_s keeps s near 1 when the priors say little about it, and s is taken only when the
likelihood-ratio statistic 2 (f(1) − f(s)) passes a χ²₁ threshold (Wilks 1938; 3.84 = 95 %):
on the demo (no DVL scale error) 12 priors put the minimum at 0.996 with a statistic of 1.4,
and taking it moved the loop's ATE from 0.0273 to 0.0320 m.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Callable

import numpy as np

if TYPE_CHECKING:
    from stages.graph import GraphSolution, PoseGraph


def scale_horizontal(T_odom_body: np.ndarray, s: float, heading_rad: float = 0.0) -> np.ndarray:
    """[N, 4, 4] odometry poses with every horizontal displacement from the first pose times s and
    turned by ``heading_rad`` about z (odom frame z up: x, y change, z and the rotations do not). The
    centre does not matter: the graph's tag anchor absorbs a translation of the odometry frame. The
    turn is a DVL's yaw misalignment (Kinsey & Whitcomb 2007 calibrate it with the scale): the
    velocities it measures are turned by it in the body frame, so, the vehicle near level, every
    displacement is turned by it in the odometry frame while the attitude (from the AHRS) is not."""
    T = np.array(T_odom_body, np.float64, copy=True)
    if len(T):
        p0 = T[0, :2, 3].copy()
        c, si = np.cos(heading_rad), np.sin(heading_rad)
        T[:, :2, 3] = p0 + s * (T[:, :2, 3] - p0) @ np.array([[c, si], [-si, c]])
    return T


@dataclass(frozen=True)
class ScaleFit:
    scale: float            # the scale taken: the profile's minimum if significant, else 1
    minimum: float          # s at the profile's minimum
    objective: float        # f there
    objective_at_1: float   # f(1): the graph without the scale
    evaluations: int        # graph solves the search took
    heading_rad: float = 0.0          # the heading taken (0: not estimated, or not significant)
    heading_minimum_rad: float = 0.0  # the heading profile's minimum (at the scale taken)
    heading_chi2: float = 0.0         # its likelihood-ratio statistic against 0

    @property
    def chi2(self) -> float:
        """The likelihood-ratio statistic 2 (f(1) − f(minimum)) (GTSAM's error is ½ χ²)."""
        return 2.0 * (self.objective_at_1 - self.objective)


def profile_scale(error_at: Callable[[float], float], sigma: float, half_range: float,
                  min_chi2: float = 0.0, xatol: float = 1e-4) -> ScaleFit:
    """Minimise f(s) = error_at(s) + ½((s − 1)/sigma)² over [1 − half_range, 1 + half_range];
    the minimum is taken when 2 (f(1) − f(min)) >= ``min_chi2``, else the scale stays 1.
    ``error_at(s)``: the solved graph's error at scale s (deterministic: warm-started from the
    same estimate every time, so the search depends only on its inputs)."""
    from scipy.optimize import minimize_scalar

    if not (sigma > 0 and 0 < half_range < 1):
        raise ValueError(f"profile_scale: sigma {sigma} must be > 0 and half_range {half_range} in (0, 1)")
    seen: dict[float, float] = {}

    def f(s: float) -> float:
        s = float(s)
        if s not in seen:
            seen[s] = float(error_at(s)) + 0.5 * ((s - 1.0) / sigma) ** 2
        return seen[s]

    f1 = f(1.0)
    r = minimize_scalar(f, bounds=(1.0 - half_range, 1.0 + half_range), method="bounded",
                        options={"xatol": xatol})
    s_best, f_best = float(r.x), f(float(r.x))
    if f1 <= f_best:          # the search's bracket missed a minimum at 1 (flat profile): keep the graph
        s_best, f_best = 1.0, f1
    taken = s_best if 2.0 * (f1 - f_best) >= min_chi2 else 1.0
    return ScaleFit(taken, s_best, f_best, f1, len(seen))


def warm_start(pg: "PoseGraph", T_world_cam: np.ndarray) -> None:
    """Start ``pg``'s next solve at the poses ``T_world_cam`` [N, 4, 4] (the tag L(0) at the world origin)."""
    import gtsam
    from gtsam.symbol_shorthand import L, X

    v = gtsam.Values()
    for i in range(pg.N):
        v.insert(X(i), gtsam.Pose3(np.asarray(T_world_cam[i], np.float64)))
    v.insert(L(0), gtsam.Pose3())
    pg.estimate = v


def solve_scaled(build: Callable[[np.ndarray], "PoseGraph"], T_odom_body: np.ndarray, estimate: np.ndarray,
                 add_priors: Callable[["PoseGraph"], None], estimate_scale: bool, sigma: float,
                 half_range: float, min_chi2: float = 0.0, heading_sigma_rad: float = 0.0,
                 heading_range_rad: float = 0.0) -> tuple["GraphSolution", ScaleFit | None]:
    """The pose graph with the loop's priors solved warm from ``estimate`` [N, 4, 4]
    (T_world_cam), with marginals; with ``estimate_scale`` at the profile's odometry scale
    (:func:`profile_scale`, each trial a fresh graph, ``build(scale_horizontal(T_odom_body, s))``,
    solved from the same ``estimate``). ``add_priors(pg)`` adds the priors to a fresh graph.

    With ``heading_sigma_rad`` > 0 (and the scale on) the odometry's heading misalignment α is
    profiled next, at the scale taken, in the same way: f(α) = error(s, α) + ½ (α / σ_α)² over
    ± ``heading_range_rad``, taken when its statistic reaches ``min_chi2``; the scale is then
    searched again at that α."""
    def graph_at(s: float, a: float = 0.0):
        pg = build(scale_horizontal(T_odom_body, s, a))
        if pg.N != len(estimate):
            raise ValueError(f"solve_scaled: the graph has {pg.N} poses, the estimate {len(estimate)}")
        add_priors(pg)
        warm_start(pg, estimate)
        return pg

    def error(s: float, a: float = 0.0) -> float:
        return graph_at(s, a).solve(warm_start=True, marginals=False).error_final

    fit = None
    if estimate_scale:
        fit = profile_scale(error, sigma, half_range, min_chi2)
        if heading_sigma_rad > 0 and heading_range_rad > 0:
            fit = _with_heading(fit, error, sigma, half_range, min_chi2, heading_sigma_rad, heading_range_rad)
    return graph_at(fit.scale if fit else 1.0, fit.heading_rad if fit else 0.0).solve(
        warm_start=True, marginals=True), fit


def _with_heading(fit: ScaleFit, error: Callable[[float, float], float], sigma: float, half_range: float,
                  min_chi2: float, heading_sigma: float, heading_range: float) -> ScaleFit:
    """The heading profile at ``fit``'s scale (the same search as :func:`profile_scale`, on α / range
    mapped to the scale's parametrisation), then the scale again at the heading taken."""
    s0 = fit.scale
    hf = profile_scale(lambda u: error(s0, (u - 1.0) * heading_range), heading_sigma / heading_range, 1.0 - 1e-9,
                       min_chi2, xatol=1e-3)
    a_min, a = (hf.minimum - 1.0) * heading_range, (hf.scale - 1.0) * heading_range
    if a == 0.0:
        return replace(fit, evaluations=fit.evaluations + hf.evaluations, heading_minimum_rad=a_min,
                       heading_chi2=hf.chi2)
    sf = profile_scale(lambda k: error(k, a), sigma, half_range, min_chi2)
    return replace(sf, evaluations=fit.evaluations + hf.evaluations + sf.evaluations, heading_rad=a,
                   heading_minimum_rad=a_min, heading_chi2=hf.chi2)


def consider_covariance(build: Callable[[np.ndarray], "PoseGraph"], T_odom_body: np.ndarray, sol: "GraphSolution",
                        scale_sigma: float, heading_sigma_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """([N, 6, 6] marginals, [N] σ_pos) of the graph solution ``sol`` with what the odometry's unestimated
    horizontal scale and heading misalignment (std ``scale_sigma``, ``heading_sigma_rad`` about 1 and 0) do
    to each pose added: the consider covariance of Schmidt's consider analysis (Schmidt 1966; Tapley,
    Schutz & Born 2004, "Statistical Orbit Determination", Sec. 6.3). The graph models the odometry's
    errors as white, so a systematic DVL scale or mount error, which moves every pose coherently, is
    outside its marginals (tektite: σ_pos about 3× below the error against truth). Each parameter's
    sensitivity is a central difference of the solved graph, S_k = (X(+σ_k) ⊖ X(−σ_k)) / 2 in each pose's
    tangent (GTSAM order), the graph ``build(scale_horizontal(T_odom_body, ...))`` warm-started from
    ``sol``; then Σ_i += Σ_k S_ik S_ikᵀ (the parameters independent). The tag sightings damp S near the tag
    (the graph re-anchors there), so the added σ grows with the distance travelled since. The mean is
    left where the graph put it (the nominal calibration); 4 extra solves."""
    from stages.geometry import se3_log

    T0 = np.asarray(sol.T_world_cam, np.float64)

    def solve(s: float, a: float) -> np.ndarray:
        pg = build(scale_horizontal(T_odom_body, s, a))
        warm_start(pg, T0)
        return pg.solve(warm_start=True, marginals=False).T_world_cam

    cov = np.array(sol.cov, np.float64, copy=True)
    inv0 = np.linalg.inv(T0)
    for ds, da in ((scale_sigma, 0.0), (0.0, heading_sigma_rad)):
        if ds <= 0 and da <= 0:
            continue
        Tp, Tm = solve(1.0 + ds, da), solve(1.0 - ds, -da)
        for i in range(len(T0)):
            xi = 0.5 * (se3_log(inv0[i] @ Tp[i]) - se3_log(inv0[i] @ Tm[i]))
            cov[i] += np.outer(xi, xi)
    return cov, np.sqrt(np.trace(cov[:, 3:, 3:], axis1=1, axis2=2))
