"""Camera tracking against the map: refine one frame's pose by photometric alignment.

Two optimisers:

- ``gauss_newton`` (default): Levenberg-Marquardt on the photometric residuals of the
  covered pixels (direct image alignment, Baker & Matthews 2004 "Lucas-Kanade 20 Years On";
  as LSD-SLAM / DSO track), Huber IRLS weights. Jacobians (``jacobian``): ``render``, forward
  differences of renders (n + 1 renders per linearisation), or ``image``, the image gradient of
  the render times the pixel flow of its rendered depth (``_image_jacobian``: no extra render).
  On tektite's ring 10 (240x136, replayed) ``image`` tracked in 30 s against 62 s, accepting
  as many frames, but its solves end 5 mm farther from the truth (mean, same frames): its fixed
  point is not the render's photometric optimum (it leaves out what moving the camera does
  besides the warp, and it has no rows at the edge of the covered pixels). Finishing each solve
  with forward differences closed that to 0.8 mm but took 54 s.
  By default only x, y and yaw (about the vertical through the camera) are refined: roll
  and pitch are observable from gravity (the attitude filter) and z from the pressure sensor,
  so x/y/yaw are what navigation cannot observe (cf. the 4-DoF pose graph of VINS-Mono,
  Qin et al. 2018, which has no depth sensor). Over a near-planar floor a
  small roll/pitch and a translation give almost the same image, so refining them from
  photometry trades one for the other (a 3.7 cm translation error became 2.2 cm + 0.9°
  with the full se(3) on the test floor); z, refined against a map whose height comes from
  monocular depth, took the depth model's scale error (xy_yaw against xyz_yaw: map-pose
  ATE vs truth 0.0565 / 0.0705 m on the demo, 0.1507 / 0.1662 m on demo-hard).
- ``adam``: MonoGS-style (Matsuki et al. 2024, "Gaussian Splatting SLAM", Sec. 3.3 and
``utils/slam_frontend.py`` ``tracking``): Adam on the se(3) increment of the pose with
separate rotation / translation learning rates, L1 on the pixels the map covers
(rendered alpha above a threshold), early stop when a step moves the pose by less than a
tolerance. The increment is the renderer's left twist ``pose_delta = [rho, phi]``
(``T_cam_world' = Exp(delta) T_cam_world``, :mod:`stages.render.se3`).

A refinement is rejected — the graph pose stands — when its final loss is not below the
initial one, when it moved the pose implausibly far, or when too few pixels are covered.
A Gauss-Newton solve whose correction passes a multiple of the largest one that could be
accepted is abandoned there (``abort_bounds``): on tektite 240x136 the solves that ended beyond
the limits took 66 % of tracking's iterations (13,105 of 19,806), for frames that were rejected in
the end.

Local map (gauss_newton): a frame sees a few square metres of a map that covers a whole site, and
a render projects every Gaussian it is given, so tracking cost grew with the map (2.3 s a frame
against 150k Gaussians on the 4,794-frame tektite survey, 120x68 crop). Each frame renders only
the Gaussians whose contributing footprint can reach its view cone from any pose within 0.25 m
and 5 deg of its initial pose, the "local map" of keyframe SLAM (e.g. ORB-SLAM's local map,
MonoGS' visible set). A solve that moves beyond those limits rebuilds the local map around its
current pose (``_LocalMap``): before, it rendered the whole map there, and on tektite 240x136 48 of
ring 10's 130 accepted frames (median yaw correction 3.9 deg) and all its abandoned ones left the
first cone, so each of their later renders projected 0.6-0.7 M Gaussians. Every Gaussian left out
contributes nothing, but the renders are equal only to float rounding: on the demo's seed map 8 of
280 renders at poses within the limits differed, by at most 1.8e-7 at 12-64 pixels (the cpu
kernels' vector lanes and scalar tails take the Gaussians in other groups). LM then ends up to
0.5 mm apart on a third of a ring's frames, and the loop amplifies that (see the issue note).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import torch

from stages.render import Camera, Gaussians, render, se3_exp

from .bridge import _DOF_R, _DOF_T, DOF_AXES
from .frames import downscale_camera, downscale_image
from .losses import l1


@dataclass(frozen=True)
class TrackParams:
    iterations: int = 100
    lr_rot: float = 3e-3
    lr_trans: float = 1e-3
    min_alpha: float = 0.95
    min_pixels: int = 500
    downscale: int = 2
    converged: float = 1e-4
    max_step_m: float = 0.5
    max_step_deg: float = 10.0
    backend: str = "auto"
    optimizer: str = "gauss_newton"   # gauss_newton | adam
    dof: str = "xy_yaw"               # xy_yaw | xyz_yaw | se3 (gauss_newton only)
    min_coverage: float = 0.0         # fraction of the frame the map must cover at the initial pose
    abort_m: float = math.inf         # gauss_newton: abandon the solve once its correction passes this [m] ...
    abort_deg: float = math.inf       # ... or this [deg] (abort_bounds: a multiple of what can be accepted)
    jacobian: str = "render"          # gauss_newton: render (forward differences of renders) | image (_image_jacobian)
    prior_cov: np.ndarray | None = None  # gauss_newton: [n, n] covariance of x (the graph's marginal): MAP tracking
    hac_bandwidth_px: float = 0.0     # gauss_newton: Bartlett bandwidth [full-resolution px] of the correlated-pixel
                                      # correction of the photometric covariance (0: pixels independent; _meat)
    alpha_weight: bool = False        # gauss_newton: weight each pixel's residuals by its rendered alpha


@dataclass(frozen=True)
class TrackResult:
    T_cam_world: np.ndarray    # [4, 4] refined (== the initial pose when rejected)
    delta: np.ndarray          # [6] the left twist [rho, phi] found (camera frame)
    accepted: bool
    reason: str                # "" when accepted, else why not
    loss_initial: float
    loss_final: float
    iterations: int
    pixels: int                # covered pixels at the initial pose (tracking resolution)
    correction_m: float        # |translation| of the correction of the camera centre [m]
    correction_deg: float      # rotation angle of the correction [deg]
    cov_x: np.ndarray | None = None  # [n, n] gauss_newton: covariance of the photometric estimate of the parameters
                                     # (see _gn_level: Laplace, or the sandwich with the correlated-pixel correction)
    dof: str = ""                    # the parameters of cov_x (TrackParams.dof); "" with adam
    coverage: float = math.nan       # fraction of the frame the map covers at the initial pose
    x_photo: np.ndarray | None = None  # MAP tracking: [n] the photometric evidence's own estimate of x (the prior's
                                       # pull taken out, map_factor): where the 3DGS factor is put
    factor_cov_x: np.ndarray | None = None  # MAP tracking: [n, n] the 3DGS factor's covariance of x (cov_x floored)
    outlier_d2: float = math.nan     # MAP tracking: Mahalanobis² of x_photo against the graph's marginal (screen)
    inflation: float = math.nan      # gauss_newton: the photometric noise level with correlated pixels over the one
                                     # with independent ones (tr(M H⁻¹) / (n σ̂²); 1 = independent)

    def factor_pose(self, T_cam_world0: np.ndarray) -> np.ndarray:
        """T_cam_world [4, 4] where the frame's 3DGS pose factor goes: the photometric estimate (MAP tracking),
        else the refined pose."""
        if self.x_photo is None:
            return self.T_cam_world
        return _pose(np.linalg.inv(np.asarray(T_cam_world0, np.float64)), self.x_photo, self.dof)


# why tracking rejected a frame, from its reason (the messages below): the splat figures count them
REJECTIONS = ("coverage", "loss", "step", "gate", "abandoned", "outlier", "weak", "other")


def rejection_kind(reason: str) -> str:
    """The kind of a rejected frame's ``reason`` (one of REJECTIONS; "" when accepted): coverage (the
    map covers too little of the view), loss (no lower photometric loss), step (an implausible
    correction), gate (beyond track_gate_sigmas × the graph's σ), abandoned (past the abort limits), outlier
    (MAP tracking's photometric estimate disagrees grossly with the graph), weak (its factor's σ beyond the
    cap: the view says too little)."""
    if not reason:
        return ""
    for prefix, kind in (("map covers", "coverage"), ("fewer than track_min_pixels", "coverage"),
                         ("final loss", "loss"), ("abandoned", "abandoned"), ("gross outlier", "outlier"),
                         ("factor sigma", "weak")):
        if reason.startswith(prefix):
            return kind
    if reason.startswith("correction"):
        return "gate" if "track_gate_sigmas" in reason else "step" if "track_max_step" in reason else "other"
    return "other"


def rejection_counts(reasons) -> dict:
    """{kind: frames} of the rejected frames' reasons (kinds with none left out)."""
    kinds = [rejection_kind(str(r)) for r in reasons]
    return {k: kinds.count(k) for k in REJECTIONS if k in kinds}


def abort_bounds(p: TrackParams, factor: float, sigma_pos_m: float = math.nan, gate_sigmas: float = 0.0
                 ) -> TrackParams:
    """``p`` with the abort limits of one frame: ``factor`` × the largest correction that can be
    accepted, i.e. ``max_step_m`` (tightened to ``gate_sigmas`` × ``sigma_pos_m`` where the gate
    applies, as :func:`gate`) and ``max_step_deg``. ``factor`` <= 0: no abort. A solve beyond them can
    still come back within the limits, so the factor trades that chance for time (it is > 1)."""
    if factor <= 0:
        return replace(p, abort_m=math.inf, abort_deg=math.inf)
    bound = p.max_step_m
    if gate_sigmas > 0 and math.isfinite(sigma_pos_m):
        bound = min(bound, gate_sigmas * sigma_pos_m)
    return replace(p, abort_m=factor * bound, abort_deg=factor * p.max_step_deg)


def _correction(x: np.ndarray, dof: str) -> tuple[float, float]:
    """The correction [m, deg] of the parameters x of :func:`_pose`: the camera centre moves by the
    translation, and the rotation about it is the angle of the rotation vector (yaw in xy_yaw / xyz_yaw)."""
    if dof == "xy_yaw":
        return float(np.hypot(x[0], x[1])), math.degrees(abs(float(x[2])))
    if dof == "xyz_yaw":
        return float(np.linalg.norm(x[:3])), math.degrees(abs(float(x[3])))
    return float(np.linalg.norm(x[:3])), math.degrees(float(np.linalg.norm(x[3:6])))


def _masked_l1(g: Gaussians, cam: Camera, T: torch.Tensor, target: torch.Tensor, bg: torch.Tensor,
               min_alpha: float, backend: str, delta: torch.Tensor | None = None):
    out = render(g, cam, T, bg, backend=backend, pose_delta=delta)
    mask = (out.alpha.detach() > min_alpha)
    w = mask.to(target.dtype)
    return l1(out.color, target, w), int(mask.sum())


def track_frame(g: Gaussians, camera: Camera, T_cam_world0: np.ndarray, target: torch.Tensor,
                background: torch.Tensor, p: TrackParams, weight: torch.Tensor | None = None) -> TrackResult:
    """Refine ``T_cam_world0`` [4, 4] of the frame ``target`` [H, W, 3] against the map ``g``
    (detached Gaussians). ``weight`` [H, W]: optional per-pixel weights of the residuals
    (gauss_newton; the uncertainty MLP's 1/β², as WildGS-SLAM's uncertainty-weighted tracking)."""
    if p.optimizer == "gauss_newton":
        return _track_gn(g, camera, T_cam_world0, target, background, p, weight)
    return _track_adam(g, camera, T_cam_world0, target, background, p)


def _pose(T_wc0: np.ndarray, x: np.ndarray, dof: str) -> np.ndarray:
    """T_cam_world of the parameters x: world translation [3] m of the camera centre and a
    world-frame rotation about the centre (yaw [1] or rotation vector [3] rad)."""
    from stages.geometry import so3_exp

    if dof == "xy_yaw":                    # x = [dx, dy, yaw]
        t, w = np.array([x[0], x[1], 0.0]), np.array([0.0, 0.0, x[2]])
    elif dof == "xyz_yaw":                 # x = [dx, dy, dz, yaw]
        t, w = np.asarray(x[:3]), np.array([0.0, 0.0, x[3]])
    else:                                  # x = [dx, dy, dz, rotation vector]
        t, w = np.asarray(x[:3]), np.asarray(x[3:6])
    T = np.eye(4)
    T[:3, :3] = so3_exp(w) @ T_wc0[:3, :3]
    T[:3, 3] = T_wc0[:3, 3] + t
    return np.linalg.inv(T)


LOCAL_STEP_M = 0.25     # [m] the local map's translation limit (performance only: results are the same)
LOCAL_STEP_DEG = 5.0    # [deg] its rotation limit


# Radius, in footprint standard deviations, beyond which a Gaussian adds nothing: alpha = o·exp(-d²/2σ²)
# < 1/255 for every o ≤ 1 (the compositing skip) past sqrt(2 ln 255) = 3.33 σ; the renderer's 3σ tile
# bounds are within it. 4 is kept for margin.
FOOTPRINT_SIGMAS = 4.0


def local_map(g: Gaussians, camera: Camera, T_cam_world0: np.ndarray, max_step_m: float,
              max_step_deg: float) -> torch.Tensor | None:
    """Indices of the Gaussians that can contribute to a render of ``camera`` from any pose whose
    camera centre is within ``max_step_m`` of T_cam_world0's and whose rotation differs from it by at
    most ``max_step_deg``; None when that is all of them. Conservative cone test: a Gaussian at
    distance d and angle α from the optical axis, radius r = k (σ + σ_lp d / f) + one pixel (the 0.3 px²
    low-pass filter of 3DGS, k = FOOTPRINT_SIGMAS), is kept when α - asin((r + δt) / d) ≤ θ + δθ,
    θ the half-angle of the cone through the image corners (a translation δt moves the point by δt
    relative to the camera; a rotation δθ turns the axis by δθ)."""
    T = np.asarray(T_cam_world0, np.float64)
    R, t = T[:3, :3], T[:3, 3]
    c = -R.T @ t                                              # camera centre (world)
    axis = R[2]                                               # optical axis (world): third row of R_cw
    W, H = camera.width, camera.height
    corners = np.array([[-1.0, -1.0], [W + 1.0, -1.0], [-1.0, H + 1.0], [W + 1.0, H + 1.0]])
    rays = np.column_stack([(corners[:, 0] - camera.cx) / camera.fx, (corners[:, 1] - camera.cy) / camera.fy,
                            np.ones(4)])
    theta = float(np.max(np.arccos(1.0 / np.linalg.norm(rays, axis=1))))
    lim = theta + math.radians(max_step_deg)
    if lim >= math.pi / 2 - 1e-3:
        return None                                           # the cone test is not valid beyond 90 deg
    # float32 and no trigonometry per Gaussian (a mapping step culls a site-sized map every time):
    # α - asin(r/d) <= lim  <=>  cos α >= cos(lim + β) = cos lim cos β - sin lim sin β, β = asin(r/d)
    # (both angles in [0, π), lim < π/2); the 1e-5 slack keeps float32 rounding on the safe side
    f = min(camera.fx, camera.fy)
    cos_lim, sin_lim = math.cos(lim), math.sin(lim)
    ext = _cull_extension(g)
    if ext is not None:   # the same test in one C++ pass (stages/render/csrc/cull_cpu.cpp)
        idx = ext.cone_cull(g.means.detach().contiguous(), g.log_scales.detach().contiguous(), c.tolist(),
                            axis.tolist(), FOOTPRINT_SIGMAS, math.sqrt(0.3), f, max_step_m, cos_lim, sin_lim,
                            max(1, torch.get_num_threads()))
        return None if idx.numel() == g.means.shape[0] else idx
    m = g.means.detach().float()
    v = m - torch.as_tensor(c, dtype=torch.float32)
    d = v.norm(dim=1).clamp_min(1e-9)
    cos_a = (v @ torch.as_tensor(axis, dtype=torch.float32)) / d
    sigma = g.log_scales.detach().float().exp().reshape(-1)
    r = FOOTPRINT_SIGMAS * (sigma + math.sqrt(0.3) * d / f) + d / f + max_step_m
    sin_b = (r / d).clamp(max=1.0)
    cos_b = (1.0 - sin_b * sin_b).clamp_min(0.0).sqrt()
    keep = (r >= d) | (cos_a >= cos_lim * cos_b - sin_lim * sin_b - 1e-5)
    if bool(keep.all()):
        return None
    return torch.nonzero(keep).reshape(-1)


def _cull_extension(g: Gaussians):
    """The cpu render extension when it is built and ``g`` is float32 on the CPU, else None."""
    if g.means.dtype != torch.float32 or g.means.device.type != "cpu" or g.log_scales.dtype != torch.float32:
        return None
    from stages.render.cpu import built_extension

    return built_extension()   # None without a compiler: the torch expressions above do the same


def _subset(g: Gaussians, idx: torch.Tensor) -> Gaussians:
    return Gaussians(g.means[idx], g.log_scales[idx], g.opacity_logits[idx], g.colors[idx])


class _LocalMap:
    """The Gaussians one solve renders at its parameters x (of :func:`_pose` about ``T_wc0``): the
    local map of the pose it was last built at, rebuilt at x once x leaves that pose's limits
    (``lim_m`` of camera-centre motion, ``lim_deg`` of relative rotation). ``builds`` counts them."""

    def __init__(self, g: Gaussians, camera: Camera, T_cam_world0: np.ndarray, dof: str, lim_m: float, lim_deg: float):
        self.g, self.camera, self.dof = g, camera, dof
        self.T_cam_world0 = np.asarray(T_cam_world0, np.float64)
        self.T_wc0 = np.linalg.inv(self.T_cam_world0)
        self.lim_m, self.lim_deg = lim_m, lim_deg
        self.centre: np.ndarray | None = None
        self.gaussians = g
        self.builds = 0

    def _within(self, x: np.ndarray) -> bool:
        from stages.geometry import so3_exp

        c = self.centre
        if self.dof == "se3":     # the relative rotation exp(w_x) exp(w_c)^T: its angle
            R = so3_exp(np.asarray(x[3:6], np.float64)) @ so3_exp(np.asarray(c[3:6], np.float64)).T
            rot = math.acos(max(-1.0, min(1.0, (float(np.trace(R)) - 1.0) / 2.0)))
            dm = float(np.linalg.norm(x[:3] - c[:3]))
        else:                     # rotations about the same vertical axis: the yaw difference
            k = 2 if self.dof == "xy_yaw" else 3
            dm, rot = float(np.linalg.norm(x[:k] - c[:k])), abs(float(x[-1] - c[-1]))
        return dm <= self.lim_m and rot <= math.radians(self.lim_deg)

    def at(self, x: np.ndarray) -> Gaussians:
        if self.centre is None or not self._within(x):
            T = self.T_cam_world0 if not np.any(x) else _pose(self.T_wc0, x, self.dof)
            idx = local_map(self.g, self.camera, T, self.lim_m, self.lim_deg)
            self.gaussians = self.g if idx is None else _subset(self.g, idx)
            self.centre = np.array(x, np.float64)
            self.builds += 1
        return self.gaussians


@torch.no_grad()
def _track_gn(g: Gaussians, camera: Camera, T_cam_world0: np.ndarray, target: torch.Tensor,
              background: torch.Tensor, p: TrackParams, weight: torch.Tensor | None = None,
              cull: bool = True) -> TrackResult:
    """Coarse to fine: ``downscale``, then halved down to full resolution (a block-averaged
    target and the render at low resolution differ by aliasing, which biases the pose at the
    coarse level alone: 3.1 cm on the test floor at 2x; full resolution removes it)."""
    T_wc0 = np.linalg.inv(np.asarray(T_cam_world0, np.float64))
    n = {"xy_yaw": 3, "xyz_yaw": 4}.get(p.dof, 6)
    x = np.zeros(n)
    levels: list[int] = []
    s = max(1, p.downscale)
    while s >= 1:
        levels.append(s)
        s //= 2
    res = None
    its = 0
    # the local map covers the corrections tracking usually makes (LOCAL_STEP_*; demo-hard: 11 cm / 2.3 deg
    # mean); a solve that goes beyond them rebuilds it where it is
    lm, ld = min(p.max_step_m, LOCAL_STEP_M), min(p.max_step_deg, LOCAL_STEP_DEG)
    local = _LocalMap(g, camera, T_cam_world0, p.dof, lm, ld) if cull else None
    prior_info = None if p.prior_cov is None else np.linalg.inv(np.asarray(p.prior_cov, np.float64))
    for lvl in levels:
        wl = None if weight is None else downscale_image(weight[..., None], lvl)[..., 0]
        res = _gn_level(g, downscale_camera(camera, lvl), downscale_image(target, lvl), T_wc0, x, background, p, lvl,
                        wl, local, prior_info)
        if res.x is None:         # too few covered pixels: nothing to refine
            break
        x = res.x
        its += res.iterations
        if res.aborted:           # abandoned: the correction passed the abort limits
            break
    frac = res.pixels / float(target.shape[0] * target.shape[1])
    if res.x is None:
        return TrackResult(np.asarray(T_cam_world0, np.float64), np.zeros(6), False,
                           f"map covers {res.pixels} px ({100 * frac:.0f} % of the frame) < track_min_pixels "
                           f"{p.min_pixels} or track_min_coverage {p.min_coverage:g}", res.loss_start, res.loss_start,
                           0, res.pixels, 0.0, 0.0, coverage=frac)
    # the initial and final loss at full resolution, on the pixels covered at each pose
    T1 = _pose(T_wc0, x, p.dof)
    E = T1 @ T_wc0                      # Exp(delta) = T_cw1 T_cw0^-1
    r = replace(_result(T_cam_world0, T1, E, res.loss_start, res.loss, its, res.pixels, p,
                        map_mode=prior_info is not None),
                cov_x=res.cov_x, dof=p.dof, coverage=frac, inflation=res.inflation)
    if prior_info is not None and res.hessian is not None:
        r = replace(r, x_photo=photometric_estimate(x, res.hessian, prior_info))
    if res.aborted:
        r = replace(r, T_cam_world=np.asarray(T_cam_world0, np.float64), accepted=False,
                    reason=f"abandoned at iteration {its}: correction {r.correction_m:.3f} m / {r.correction_deg:.2f} "
                           f"deg passed the abort limits {p.abort_m:.3f} m / {p.abort_deg:.1f} deg "
                           f"(splat.track.abort_factor x the largest correction that can be accepted)")
    return r


def photometric_estimate(x: np.ndarray, hessian: np.ndarray, prior_info: np.ndarray) -> np.ndarray:
    """The photometric evidence's own estimate of x, from the MAP solve's optimum ``x`` (prior N(0, Λp⁻¹)):
    at the optimum the photometric gradient balances the prior's, ∇f_photo(x) = −Λp x, so the linearised
    photometric-only optimum is x + H⁻¹ Λp x (``hessian`` H, the photometric term's Gauss-Newton Hessian
    in the solve's scaling). Fusing it back, N(μ, H⁻¹) × N(0, Λp⁻¹) has its mean at x again: the graph that
    receives the factor (μ, its photometric covariance) and holds the prior itself ends where tracking did,
    counting the prior once (Bayes' rule for Gaussians: Bishop 2006, "Pattern Recognition and Machine
    Learning", Sec. 2.3.3)."""
    return np.asarray(x, np.float64) + np.linalg.solve(hessian, prior_info @ np.asarray(x, np.float64))


@dataclass
class _Level:
    """One resolution level's solve (_gn_level)."""

    x: np.ndarray | None            # the parameters at the end; None: fewer than min_pixels covered
    loss_start: float               # L1 at the level's start pose (T_wc0 itself on the first level, else x0) ...
    loss: float                     # ... and at x, both on the pixels covered at both poses
    iterations: int
    pixels: int                     # covered pixels at the start, full resolution
    cov_x: np.ndarray | None = None  # covariance of the photometric estimate (last linearisation)
    aborted: bool = False
    hessian: np.ndarray | None = None  # MAP: the photometric term's Hessian in the solve's scaling (H / s)
    inflation: float = math.nan     # tr(M H⁻¹) / (n σ̂²): correlated over independent pixels' noise level


def _meat(J: torch.Tensor, wr: torch.Tensor, mask: torch.Tensor, bandwidth: float) -> torch.Tensor:
    """[n, n] the "meat" M = Σ_u Σ_v k(u − v) g_u g_vᵀ of the sandwich covariance H⁻¹ M H⁻¹ of the
    photometric estimate, g_u = Σ_c w r ∂r/∂x the score of pixel u (its three residuals, rows of ``J`` /
    ``wr`` in ``mask``'s order). Neighbouring pixels' residuals are correlated (the map's blur, the
    footprints, the image's own texture), so treating them as independent (M = Σ g gᵀ) makes a pose
    look many times more certain than it is. k is the product Bartlett (triangle) kernel of half-width
    ``bandwidth`` px: the heteroskedasticity-and-autocorrelation-consistent estimator of Newey & West
    1987 (Econometrica 55(3)) on the image lattice, as Conley 1999 ("GMM estimation with cross sectional
    dependence", J. Econometrics 92) extends it to space; the triangle's Fourier transform is
    non-negative, so M is positive semi-definite. ``bandwidth`` < 1: independent pixels."""
    n = J.shape[1]
    g = (J * wr[:, None]).reshape(-1, 3, n).sum(1)                           # [M, n]
    L = int(round(bandwidth))
    if L < 1:
        return g.T @ g
    H, W = mask.shape
    img = torch.zeros((n, 1, H, W), dtype=torch.float64)
    img[:, 0, mask] = g.T
    k = (1.0 - torch.arange(-(L - 1), L, dtype=torch.float64).abs() / L)
    sm = torch.nn.functional.conv2d(img, k.view(1, 1, 1, -1), padding=(0, L - 1))
    sm = torch.nn.functional.conv2d(sm, k.view(1, 1, -1, 1), padding=(L - 1, 0))
    M = g.T @ sm[:, 0, mask].T
    return 0.5 * (M + M.T)


@torch.no_grad()
def _image_jacobian(col: torch.Tensor, alpha: torch.Tensor, depth: torch.Tensor, cam: Camera, T_wc0: np.ndarray,
                    x: np.ndarray, dof: str, min_alpha: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(J [3M, n], mask [H, W]): d(render)/dx at x from one render, on the M pixels of ``mask``
    (covered, with all four neighbours covered), rows in ``(render - target)[mask].reshape(-1)``'s
    order. The image-gradient Jacobian of direct alignment (Baker & Matthews 2004, Sec. 3.1,
    forward additive; the photometric Jacobian of dense visual odometry, Kerl et al. 2013 "Robust
    Odometry Estimation for RGB-D Cameras", Eq. 11-12, with the rendered depth as the depth map):
    brightness constancy gives render_{x+δ}(u) ≈ render_x(u) − ∇render_x(u) · (∂u/∂x) δ, with
    ∇render a central difference and ∂u/∂x the pinhole projection's derivative at the pixel's
    surface point P_c (back-projected with the normalised rendered depth, camera frame). A
    camera-centre step t along the world axis e moves P_c by −R_cw e; a rotation δ about the world
    axis a through the centre (``_pose``'s parameters) by −δ (R_cw a) × P_c, exact for yaw, first
    order in se3's rotation vector. No render: what moving the camera changes besides the warp
    (occlusion order, the footprints' low-pass) is left out, and the LM step's test against a
    real render catches it."""
    cov = alpha > min_alpha
    mask = torch.zeros_like(cov)
    mask[1:-1, 1:-1] = cov[1:-1, 1:-1] & cov[2:, 1:-1] & cov[:-2, 1:-1] & cov[1:-1, 2:] & cov[1:-1, :-2]
    mask &= depth > cam.near * alpha
    i, j = torch.nonzero(mask, as_tuple=True)
    gx = 0.5 * (col[i, j + 1] - col[i, j - 1])                               # [M, 3]
    gy = 0.5 * (col[i + 1, j] - col[i - 1, j])
    z = depth[i, j] / alpha[i, j]
    Pc = torch.stack(((j + 0.5 - cam.cx) / cam.fx * z, (i + 0.5 - cam.cy) / cam.fy * z, z), -1)   # pixel centres
    R_cw = _pose(T_wc0, x, dof)[:3, :3]
    t_axes, r_axes = DOF_AXES[dof]
    axes = [("t", a) for a in t_axes] + [("r", a) for a in r_axes]
    J = torch.empty((len(i), 3, len(axes)), dtype=torch.float64)
    for k, (kind, ax) in enumerate(axes):
        e = torch.as_tensor(R_cw[:, ax], dtype=torch.float32)                 # R_cw e_ax
        dP = -e.expand_as(Pc) if kind == "t" else -torch.linalg.cross(e.expand_as(Pc), Pc, dim=-1)
        du = cam.fx * (dP[:, 0] - Pc[:, 0] / z * dP[:, 2]) / z
        dv = cam.fy * (dP[:, 1] - Pc[:, 1] / z * dP[:, 2]) / z
        J[:, :, k] = -(gx * du[:, None] + gy * dv[:, None])
    return J.reshape(-1, len(axes)), mask


@torch.no_grad()
def _gn_level(g: Gaussians, cam: Camera, tgt: torch.Tensor, T_wc0: np.ndarray, x0: np.ndarray,
              background: torch.Tensor, p: TrackParams, level: int, pix_w: torch.Tensor | None = None,
              local: "_LocalMap | None" = None, prior_info: np.ndarray | None = None) -> _Level:
    """Levenberg-Marquardt at one resolution from x0 (a :class:`_Level`; x None when fewer than min_pixels,
    full-resolution pixels, are covered; aborted when a step took the correction beyond ``p.abort_m`` /
    ``p.abort_deg``). With ``p.jacobian == "image"`` the residuals are those of the pixels
    ``_image_jacobian`` is defined at (covered, with covered neighbours), and each linearisation reuses
    the render of the step that was accepted.

    ML (``prior_info`` None): minimises the Huber-weighted photometric cost Σ w r² (IRLS). MAP
    (``prior_info`` Λp, the information of the graph's marginal of the pose, prior mean x = 0): minimises
    Σ w r² / s + xᵀ Λp x, the photometric negative log-likelihood in units of its own measured noise
    level s plus the prior's Mahalanobis term (the MAP estimate of a Laplace/Gauss-Newton problem with a
    Gaussian prior: Bishop 2006, Sec. 4.4; the pose prior of a constant-velocity tracker in a
    photometric SLAM front end, as DSO's and MonoGS' tracking take their initial pose from motion). s =
    tr(M H⁻¹) / n (``_meat``: correlated pixels; with independent pixels it is σ̂², the residual
    variance), re-estimated at every linearisation as IRLS re-estimates its scale: far from the optimum
    the residual holds the misalignment itself, which a scale fixed there would count as noise.

    The covariance of the photometric estimate is the Laplace (Gauss-Newton) approximation of the last
    linearisation: σ̂² (JᵀWJ)⁻¹ with σ̂² = Σ w r² / (m − n), the IRLS estimate of a robust M-estimator's
    covariance (Huber 1981, "Robust Statistics", Sec. 7.6; Hartley & Zisserman 2004, Sec. 5.2.3), when
    pixels are taken as independent (ML, ``p.hac_bandwidth_px`` 0), else the sandwich H⁻¹ M H⁻¹ of
    ``_meat``; None when no step was linearised."""
    n = len(x0)
    eps = 1e-3  # [m, rad] forward-difference step (~0.3 px at 2 m for the demo's crop)
    image_j = p.jacobian == "image"
    measured = prior_info is not None or p.hac_bandwidth_px > 0
    bandwidth = p.hac_bandwidth_px / level

    def render_at(x):
        gm = g if local is None else local.at(x)
        out = render(gm, cam, torch.as_tensor(_pose(T_wc0, x, p.dof), dtype=torch.float32), background,
                     backend=p.backend)
        return out.color, out.alpha, out.depth

    def prior_cost(x):
        return 0.0 if prior_info is None else float(x @ prior_info @ x)

    x = np.array(x0, np.float64)
    col0, alpha0, dep0 = render_at(np.zeros(n))
    mask0 = alpha0 > p.min_alpha
    pix0 = int(mask0.sum()) * level * level
    loss0 = float(l1(col0, tgt, mask0.to(tgt.dtype)))
    col, alpha, dep = (col0, alpha0, dep0) if not x.any() else render_at(x)
    if pix0 < p.min_pixels or pix0 < p.min_coverage * tgt.shape[0] * tgt.shape[1] * level * level:
        return _Level(None, loss0, loss0, 0, pix0)
    lam = 1e-3
    it = 0
    cov_x = None
    hess = None
    infl = math.nan
    s_level = None
    aborted = False
    for it in range(1, p.iterations + 1):
        if image_j:
            J, m = _image_jacobian(col, alpha, dep, cam, T_wc0, x, p.dof, p.min_alpha)
        else:
            m = alpha > p.min_alpha
        if int(m.sum()) * level * level < p.min_pixels:
            break
        r = (col - tgt)[m].reshape(-1).double()                           # [3M]
        if not image_j:
            J = torch.empty((r.numel(), n), dtype=torch.float64)
            for k in range(n):
                e = np.zeros(n)
                e[k] = eps
                ck, _, _ = render_at(x + e)
                J[:, k] = ((ck - tgt)[m].reshape(-1).double() - r) / eps
        # Huber IRLS weights, k = 1.345 robust sigmas (MAD)
        sig = 1.4826 * float(r.abs().median()) + 1e-6
        w = torch.clamp(1.345 * sig / r.abs().clamp_min(1e-12), max=1.0)
        if pix_w is not None:    # per-pixel weights (3 residuals a pixel), mean 1 over the covered pixels
            pw = pix_w[m].double()
            w = w * (pw / pw.mean().clamp_min(1e-12)).repeat_interleave(3)
        if p.alpha_weight:       # a partly transparent pixel's colour is partly the background's
            w = w * alpha[m].double().repeat_interleave(3)
        H = J.T @ (w[:, None] * J)
        b = J.T @ (w * r)
        cost = float((w * r * r).sum())
        scale = 1.0
        if r.numel() > n:
            try:
                Hinv = torch.linalg.inv(H)
                sig2 = cost / (r.numel() - n)
                if measured:
                    Mt = _meat(J, w * r, m, bandwidth)
                    cov_x = (Hinv @ Mt @ Hinv).numpy()
                    noise = float(torch.trace(Mt @ Hinv)) / n
                    infl = noise / max(sig2, 1e-30)
                    s_level = max(noise, 1e-30)
                else:
                    cov_x = sig2 * Hinv.numpy()
            except RuntimeError:    # singular normal matrix: no covariance from this linearisation
                cov_x = None
        if prior_info is not None:
            if s_level is None:     # no noise level measured yet (singular first linearisation): no prior step
                break
            scale = s_level
            hess = H.numpy() / scale
            Hs = torch.as_tensor(hess + prior_info)
            bs = b / scale + torch.as_tensor(prior_info @ x)
            total = cost / scale + prior_cost(x)
        else:
            Hs, bs, total = H, b, cost
        step = None
        while lam < 1e6:
            dx = -torch.linalg.solve(Hs + lam * torch.diag(torch.diag(Hs) + 1e-12), bs).numpy()
            cn, an, dn = render_at(x + dx)
            rn = (cn - tgt)[m].reshape(-1).double()
            if float((w * rn * rn).sum()) / scale + prior_cost(x + dx) < total:
                step, col, alpha, dep = dx, cn, an, dn
                lam = max(lam / 10, 1e-7)
                break
            lam *= 10
        if step is None:
            break
        x = x + step
        cm, cd = _correction(x, p.dof)
        if cm > p.abort_m or cd > p.abort_deg:
            aborted = True
            break
        if float(np.linalg.norm(step)) < p.converged:
            break
    # the accept test compares the initial and the final pose on the same pixels (covered at both): on
    # each pose's own pixels, a pose that slides the frame off the map onto its best-rendered part
    # "improved" (tektite: 7-11 deg corrections accepted at 20-30 % coverage)
    both = (mask0 & (alpha > p.min_alpha)).to(tgt.dtype)
    if float(both.sum()) * level * level < p.min_pixels:
        return _Level(x, loss0, float("inf"), it, pix0, cov_x, aborted, hess, infl)
    return _Level(x, float(l1(col0, tgt, both)), float(l1(col, tgt, both)), it, pix0, cov_x, aborted, hess, infl)


def _result(T_cam_world0, T1, E, loss0, loss1, it, pix0, p: TrackParams, map_mode: bool = False) -> TrackResult:
    """The outcome of a solve ending at T1. ML: rejected when the photometric loss did not fall; MAP: the
    prior may hold a frame where its photometry alone would not be, so only the total (LM's) cost must fall,
    which every accepted LM step ensures."""
    from stages.geometry import se3_log

    c0 = -np.asarray(T_cam_world0)[:3, :3].T @ np.asarray(T_cam_world0)[:3, 3]
    c1 = -T1[:3, :3].T @ T1[:3, 3]
    dm = float(np.linalg.norm(c1 - c0))
    cos = np.clip((np.trace(E[:3, :3]) - 1) / 2, -1.0, 1.0)
    ddeg = float(math.degrees(math.acos(cos)))
    rot_trans = se3_log(E)                      # [rot, trans] -> the renderer's [rho, phi]
    delta = np.concatenate([rot_trans[3:], rot_trans[:3]])
    reason = ""
    if loss1 == float("inf"):
        reason = f"fewer than track_min_pixels {p.min_pixels} pixels covered at both the initial and the final pose"
    elif not map_mode and (not math.isfinite(loss1) or loss1 >= loss0):
        reason = f"final loss {loss1:.5f} not below initial {loss0:.5f}"
    elif dm > p.max_step_m or ddeg > p.max_step_deg:
        reason = (f"correction {dm:.3f} m / {ddeg:.2f} deg beyond track_max_step_m {p.max_step_m} / "
                  f"track_max_step_deg {p.max_step_deg}")
    ok = reason == ""
    return TrackResult(T1 if ok else np.asarray(T_cam_world0, np.float64), delta, ok, reason, loss0, loss1, it,
                       pix0, dm, ddeg)


def gate(r: TrackResult, T_cam_world0: np.ndarray, sigma_pos_m: float, k: float) -> TrackResult:
    """Rejects an accepted correction larger than ``k`` × the pose graph's position σ of the frame
    (its marginal, sqrt of the trace of the position covariance): the innovation gate of a Kalman
    filter or of loop-closure verification (Bar-Shalom et al. 2001, "Estimation with Applications to
    Tracking and Navigation", Sec. 5.4). The photometric optimum of a frame whose view is ambiguous
    (texture-poor, half off the map) can lie far from the truth and still lower the loss; the graph
    pose ``T_cam_world0`` then stands. ``k`` <= 0 or a σ that is not finite: no gate."""
    if not r.accepted or k <= 0 or not math.isfinite(sigma_pos_m) or r.correction_m <= k * sigma_pos_m:
        return r
    return replace(r, T_cam_world=np.asarray(T_cam_world0, np.float64), accepted=False,
                   reason=f"correction {r.correction_m:.3f} m beyond track_gate_sigmas {k:g} x the graph's "
                          f"sigma_pos {sigma_pos_m:.3f} m")


def screen(r: TrackResult, T_cam_world0: np.ndarray, prior_cov: np.ndarray, floor: np.ndarray, chi2: float,
           cap_m: float, cap_deg: float) -> TrackResult:
    """MAP tracking's tests on an accepted solve, in place of the gate: its factor covariance, ``cov_x`` +
    ``floor`` [n, n] (what the map's own registration error adds, independent of the view), must not be
    weaker than ``cap_m`` / ``cap_deg`` in any refined direction (a view that says that little would only
    add an almost empty factor, put where an ill-conditioned solve left it), and the photometric estimate
    ``x_photo`` must pass the χ² test of its innovation against the graph's marginal ``prior_cov`` [n, n]:
    d² = μᵀ (Σ_photo + Σ_prior)⁻¹ μ ≤ ``chi2`` (Bar-Shalom et al. 2001, "Estimation with Applications to
    Tracking and Navigation", Sec. 5.4: the normalised innovation squared), the gross-outlier test of a
    Kalman update. A frame that fails keeps the graph's pose and gives no factor."""
    if not r.accepted or r.x_photo is None:
        return r
    keep = np.asarray(T_cam_world0, np.float64)
    if r.cov_x is None or not np.all(np.isfinite(r.cov_x)):
        return replace(r, T_cam_world=keep, accepted=False,
                       reason="factor sigma not measured (singular normal matrix at the last linearisation)")
    C = np.asarray(r.cov_x, np.float64) + np.asarray(floor, np.float64)
    ti, ri = _DOF_T[r.dof], _DOF_R[r.dof]
    sd = np.sqrt(np.clip(np.diag(C), 0.0, None))
    sd_m, sd_deg = float(np.max(sd[list(ti)])), math.degrees(float(np.max(sd[list(ri)])))
    if sd_m > cap_m or sd_deg > cap_deg:
        return replace(r, T_cam_world=keep, accepted=False, factor_cov_x=C,
                       reason=f"factor sigma {sd_m:.3f} m / {sd_deg:.2f} deg beyond splat.factors.sigma_cap_m "
                              f"{cap_m:g} / sigma_cap_deg {cap_deg:g}: the view carries too little for a factor")
    mu = np.asarray(r.x_photo, np.float64)
    d2 = float(mu @ np.linalg.solve(C + np.asarray(prior_cov, np.float64), mu))
    if d2 > chi2:
        return replace(r, T_cam_world=keep, accepted=False, factor_cov_x=C, outlier_d2=d2,
                       reason=f"gross outlier: the photometric estimate is {d2:.1f} (Mahalanobis²) from the graph's "
                              f"marginal, beyond {chi2:.2f} (splat.track.outlier_p)")
    return replace(r, factor_cov_x=C, outlier_d2=d2)


def _track_adam(g: Gaussians, camera: Camera, T_cam_world0: np.ndarray, target: torch.Tensor,
                background: torch.Tensor, p: TrackParams) -> TrackResult:
    cam = downscale_camera(camera, p.downscale)
    tgt = downscale_image(target, p.downscale)
    T0 = torch.as_tensor(np.asarray(T_cam_world0, np.float32))
    rho = torch.zeros(3, requires_grad=True)
    phi = torch.zeros(3, requires_grad=True)
    opt = torch.optim.Adam([{"params": [rho], "lr": p.lr_trans}, {"params": [phi], "lr": p.lr_rot}])
    with torch.no_grad():
        loss0, pix0 = _masked_l1(g, cam, T0, tgt, background, p.min_alpha, p.backend)
    loss0 = float(loss0)
    if pix0 < p.min_pixels:
        return TrackResult(np.asarray(T_cam_world0, np.float64), np.zeros(6), False,
                           f"map covers {pix0} px < track_min_pixels {p.min_pixels}", loss0, loss0, 0, pix0, 0.0, 0.0)
    prev = torch.zeros(6)
    it = 0
    for it in range(1, p.iterations + 1):
        opt.zero_grad(set_to_none=True)
        loss, pix = _masked_l1(g, cam, T0, tgt, background, p.min_alpha, p.backend, torch.cat([rho, phi]))
        if pix == 0:
            break
        loss.backward()
        opt.step()
        cur = torch.cat([rho, phi]).detach()
        step = float((cur - prev).norm())
        prev = cur
        if step < p.converged:
            break
    delta = torch.cat([rho, phi]).detach()
    with torch.no_grad():
        loss1, _ = _masked_l1(g, cam, T0, tgt, background, p.min_alpha, p.backend, delta)
    loss1 = float(loss1)
    E = se3_exp(delta.double()).numpy()
    T1 = E @ np.asarray(T_cam_world0, np.float64)
    return _result(T_cam_world0, T1, E, loss0, loss1, it, pix0, p)
