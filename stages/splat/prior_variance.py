"""One variance factor of the 3DGS pose priors, estimated in the loop's re-solve.

Σ_3DGS (paper Eq. 1-2) is a guess of how far a tracked pose is from the truth, and the right size
depends on the survey: on tektite, where the graph is 0.19 m off, tight priors (0.01 m) did best;
on the demo, where the graph is within 2.5 cm, loose ones (0.05 m) did (README). The re-solve has
what it takes to measure it: the priors' residuals against the rest of the graph (odometry,
pressure, tag). Variance component estimation gives one factor κ² for the priors' covariances
C_i (fixed or per frame), with the graph's other factors taken as calibrated:

    κ²_new = κ² Ω / r,   Ω = Σ_i v_iᵀ (κ² S_i)⁻¹ v_i,   r = Σ_i (n − tr((κ² S_i)⁻¹ P_i))

with v_i the prior's residual at the solution, S_i its covariance and P_i the pose's posterior
(marginal) covariance, all restricted to the n directions tracking refines (the other directions
of a prior repeat the graph's own estimate and say nothing about tracking's error). r is the
priors' redundancy (Σ of their redundancy numbers). Iterated to its fixed point (Ω = r) this is
Förstner's estimate, equal to the REML one (Förstner 1979, "Ein Verfahren zur Schätzung von
Varianz- und Kovarianzkomponenten", AVN 86; Koch 1999, "Parameter Estimation and Hypothesis
Testing in Linear Models", Sec. 3.6). Joint maximum likelihood of κ with the poses would
collapse (κ → 0 lets the poses follow the priors), the redundancy is what prevents it.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable

import numpy as np

from stages.splat.bridge import tracked_to_graph_jacobian

if TYPE_CHECKING:
    from stages.graph import GraphSolution


@dataclass(frozen=True)
class VarianceFit:
    factor: float         # κ: the priors' σ's of the final solve are the configured ones times this
    chi2: float           # Ω of the final solve: the priors' squared residuals in units of their κ-scaled covariances
    redundancy: float     # r of the final solve (Ω ≈ r at the fixed point)
    iterations: int       # re-solves the estimate took
    converged: bool       # the last update moved κ by less than the tolerance
    why: str = ""         # why κ was kept at 1 or stopped at a bound ("" when neither)


def scaled_covariances(C: np.ndarray, A: np.ndarray, kappa: float) -> np.ndarray:
    """[K, 6, 6] C_i with their block in the refined directions times κ²: C + (κ² − 1) A S Aᵀ,
    S = Aᵀ C A (A [K, 6, n] orthonormal columns; C must not couple those directions with the
    others, as bridge's fixed and tracked covariances do not)."""
    AS = np.einsum("kij,kjl->kil", A, block(C, A))
    out = C + (kappa ** 2 - 1.0) * np.einsum("kil,kml->kim", AS, A)
    return 0.5 * (out + np.swapaxes(out, 1, 2))


def block(C: np.ndarray, A: np.ndarray) -> np.ndarray:
    """[K, n, n] Aᵀ C A: a [K, 6, 6] covariance in the refined directions."""
    return np.einsum("kji,kjl,klm->kim", A, C, A)


def refined_directions(dof: str, R_world_cam: np.ndarray) -> np.ndarray:
    """[K, 6, n] the graph-tangent directions tracking refined at each prior (bridge)."""
    return np.stack([tracked_to_graph_jacobian(dof, R) for R in R_world_cam])


def variance_statistics(v: np.ndarray, S: np.ndarray, P: np.ndarray) -> tuple[float, float]:
    """(Ω, r) of priors with residuals v [K, n], covariances S [K, n, n] (as used in the solve)
    and posterior covariances P [K, n, n] (module docstring)."""
    Si = np.linalg.inv(S)
    omega = float(np.einsum("ki,kij,kj->", v, Si, v))
    r = float(S.shape[0] * S.shape[1] - np.einsum("kij,kji->", Si, P))
    return omega, r


def prior_residuals(T_prior: np.ndarray, T_solved: np.ndarray) -> np.ndarray:
    """[K, 6] the prior factors' residuals, GTSAM's Pose3 localCoordinates (prior → solved) in
    the tangent order [rot, trans] (PriorFactorPose3's error)."""
    import gtsam

    return np.stack([gtsam.Pose3(np.asarray(a, np.float64)).localCoordinates(gtsam.Pose3(np.asarray(b, np.float64)))
                     for a, b in zip(T_prior, T_solved)])


def estimate_prior_variance(solve_at: Callable[[np.ndarray], "GraphSolution"], prior_index: np.ndarray,
                            prior_T: np.ndarray, C: np.ndarray, A: np.ndarray, bound: float,
                            min_redundancy: float, max_iterations: int,
                            tol: float = 0.02) -> tuple["GraphSolution", VarianceFit]:
    """Solve with the priors' covariances C [K, 6, 6] scaled by κ² in their refined directions
    A [K, 6, n], κ iterated to Förstner's fixed point (module docstring), kept in
    [1/bound, bound]. ``solve_at(C_κ)`` returns the graph solved with those covariances, with
    marginals. Stops when κ moves by less than ``tol`` (relative), or after ``max_iterations``
    solves; κ stays 1 if the priors' redundancy at the configured σ's is below ``min_redundancy``. Returns the last
    solution (at the κ reported) and the fit."""
    if not (bound > 1 and min_redundancy > 0 and max_iterations >= 1 and tol > 0):
        raise ValueError(f"estimate_prior_variance: bound {bound} must be > 1, min_redundancy {min_redundancy} > 0, "
                         f"max_iterations {max_iterations} >= 1, tol {tol} > 0")
    idx = np.asarray(prior_index, np.int64)
    S1 = block(C, A)
    kappa, why, converged = 1.0, "", False
    for it in range(1, max_iterations + 1):
        sol = solve_at(C if kappa == 1.0 else scaled_covariances(C, A, kappa))
        if not np.all(np.isfinite(sol.cov[idx])):
            raise ValueError("estimate_prior_variance: the solution has no marginals at the priors (solve with "
                             "marginals)")
        v = np.einsum("kji,kj->ki", A, prior_residuals(prior_T, sol.T_world_cam[idx]))
        S = kappa ** 2 * S1
        omega, r = variance_statistics(v, S, block(sol.cov[idx], A))
        if it == 1 and r < min_redundancy:      # at the configured σ's (r falls with κ: asked once)
            why = f"redundancy {r:.2f} < {min_redundancy:g}: too few priors to estimate it"
            converged = True
            break
        new = float(np.sqrt(kappa ** 2 * omega / r))
        clipped = float(np.clip(new, 1.0 / bound, bound))
        why = f"at the bound (κ would be {new:.3g})" if clipped != new else ""
        if abs(clipped / kappa - 1.0) < tol:
            converged = True
            break
        if it == max_iterations:
            break
        kappa = clipped
    return sol, VarianceFit(kappa, omega, r, it, converged, why)
