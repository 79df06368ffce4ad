"""Rings: frames grouped by the horizontal distance of their pose from the tag (the world
origin), the seed ring first (paper Sec. III-C: the map grows outward from the tag,
where the pose graph is most certain).

Ring r holds the frames with r·w <= d < (r+1)·w (w = ring width, d = |xy| of the camera
centre in the tag frame). Rings with fewer than ``min_ring_frames`` usable frames join the
next ring outward (the last one joins the previous), and the seed ring (ring 0) grows
outward until it has ``seed_min_frames`` usable frames. The seed is reported with its
mean marginal σ_pos beside every other ring's, so a survey where the tag region is not
the most certain one is visible (a warning is logged).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class Rings:
    ring: np.ndarray         # [N] int ring of each frame (-1: not usable)
    distance_m: np.ndarray   # [N] horizontal distance of the camera from the tag
    heldout: np.ndarray      # [N] bool: held out of mapping (tracked and evaluated only)

    @property
    def count(self) -> int:
        r = self.ring[self.ring >= 0]
        return int(r.max() + 1) if len(r) else 0


def assign_rings(T_world_cam: np.ndarray, usable: np.ndarray, width_m: float, min_ring_frames: int,
                 seed_min_frames: int, heldout_every: int = 0) -> Rings:
    """T_world_cam [N, 4, 4] (world = tag frame), usable [N] bool (rectified and with depth)."""
    usable = np.asarray(usable, bool)
    d = np.linalg.norm(np.asarray(T_world_cam)[:, :2, 3], axis=1)
    raw = np.floor(d / width_m).astype(np.int64)
    labels = sorted(set(raw[usable].tolist()))
    # merge: walk outward, accumulating raw rings until a group is big enough
    groups: list[list[int]] = []
    cur: list[int] = []
    count = 0
    need = seed_min_frames
    for lab in labels:
        cur.append(lab)
        count += int(((raw == lab) & usable).sum())
        if count >= need:
            groups.append(cur)
            cur, count, need = [], 0, min_ring_frames
    if cur:
        if groups:
            groups[-1].extend(cur)
        else:
            groups.append(cur)
    lut = {lab: g for g, labs in enumerate(groups) for lab in labs}
    ring = np.array([lut.get(int(r), -1) if u else -1 for r, u in zip(raw, usable)], np.int64)
    held = np.zeros(len(ring), bool)
    if heldout_every > 0:
        idx = np.flatnonzero(ring >= 0)
        held[idx[heldout_every - 1::heldout_every]] = True
        # a ring must keep at least one mapping frame
        for r in np.unique(ring[ring >= 0]):
            m = ring == r
            if not (m & ~held).any():
                held[np.flatnonzero(m)[0]] = False
    return Rings(ring, d, held)


def ring_table(rings: Rings, sigma_pos_m: np.ndarray) -> list[dict]:
    """Figures per ring: frames, held-out frames, distance span [m], mean σ_pos [m]."""
    out = []
    for r in range(rings.count):
        m = rings.ring == r
        s = np.asarray(sigma_pos_m)[m]
        s = s[np.isfinite(s)]
        out.append({"ring": r, "frames": int(m.sum()), "heldout": int((m & rings.heldout).sum()),
                    "d_min_m": round(float(rings.distance_m[m].min()), 3),
                    "d_max_m": round(float(rings.distance_m[m].max()), 3),
                    "mean_sigma_pos_m": round(float(s.mean()), 5) if len(s) else None})
    return out


# the reason a frame left out of the loop by rings.keyframe_every carries: a choice, not a fault
NOT_KEYFRAME = "not a keyframe"


def should_resolve(frontier_sigma_m: float, seed_sigma_m: float, factor: float) -> bool:
    """The paper's re-optimisation rule: re-solve the graph with the 3DGS pose priors only
    while the frontier ring's mean pose uncertainty is at most ``factor`` (2) × the seed
    ring's (Sec. III-C). Unknown uncertainties (NaN: marginals off) never trigger it."""
    if not (np.isfinite(frontier_sigma_m) and np.isfinite(seed_sigma_m)):
        return False
    return bool(frontier_sigma_m <= factor * seed_sigma_m)


def factors_disagree(d2: np.ndarray, dof: int, p: float) -> tuple[bool, float]:
    """(whether, the statistic's p-value): the χ² rule of re-solving: the ring's K new 3DGS factors' normalised
    innovations squared ``d2`` [K] (each χ²_dof under the graph's marginals, :func:`stages.splat.track.screen`)
    summed, Σ d² ~ χ²_{K·dof} when the factors agree with the current graph (the NIS test of Bar-Shalom et al.
    2001, Sec. 5.4.2, over a batch). The graph needs re-solving when they disagree, sf < 1 − ``p``; factors that
    agree add information but would not move it much. No finite d² (ML tracking): never."""
    from scipy.stats import chi2

    d2 = np.asarray(d2, np.float64)
    d2 = d2[np.isfinite(d2)]
    if not len(d2):
        return False, float("nan")
    sf = float(chi2.sf(float(d2.sum()), dof * len(d2)))
    return bool(sf < 1.0 - p), sf


def rule_sigmas(sigma_current: np.ndarray, sigma_initial: np.ndarray, ring_of: np.ndarray, ring: int,
                which: str = "current") -> tuple[float, float]:
    """(seed ring's, ring ``ring``'s) mean σ_pos for :func:`should_resolve`. ``current``: the
    latest solve's marginals, as the paper's rule reads (Sec. III-C); every re-solve adds 3DGS
    priors that shrink the seed's σ, so the rule tightens as the loop goes. ``initial``: the
    graph's marginals before the loop, a fixed ratio per ring."""
    if which not in ("current", "initial"):
        raise ValueError(f"reopt_sigma must be current or initial, not {which!r}")
    s = np.asarray(sigma_current if which == "current" else sigma_initial, np.float64)
    ring_of = np.asarray(ring_of)

    def mean(mask: np.ndarray) -> float:
        v = s[mask]
        v = v[np.isfinite(v)]
        return float(v.mean()) if len(v) else float("nan")
    return mean(ring_of == 0), mean(ring_of == ring)



@dataclass(frozen=True)
class RingPlan:
    """The rings stage's result: which frames enter the loop, in which ring, and why the others do not."""

    rings: Rings
    usable: np.ndarray       # [N] bool
    reason: list[str]        # [N] why a frame is not usable ("" when it is)
    table: list[dict]        # :func:`ring_table`
    non_keyframes: int       # frames left out by keyframe_every (a choice, not a fault)
    unusable: int            # frames left out for a fault (no crop, no depth, no pose)


def plan_rings(T_world_cam: np.ndarray, rectified: np.ndarray, has_depth: np.ndarray, sigma_pos_m: np.ndarray,
               width_m: float, min_ring_frames: int, seed_min_frames: int, heldout_every: int,
               keyframe_every: int, no_pose: str = "no pose") -> RingPlan:
    """Rings of the frames with poses ``T_world_cam`` [N, 4, 4] (NaN: none), a rectified crop and a
    depth map, every ``keyframe_every``-th frame; ``no_pose``: the reason a frame without a pose gets."""
    usable, reason = [], []
    for i in range(len(T_world_cam)):
        why = ""
        if not rectified[i]:
            why = "not rectified"
        elif not has_depth[i]:
            why = "no depth map"
        elif not np.isfinite(T_world_cam[i]).all():
            why = no_pose
        elif keyframe_every > 1 and i % keyframe_every:
            why = f"{NOT_KEYFRAME} (rings.keyframe_every {keyframe_every})"
        usable.append(why == "")
        reason.append(why)
    usable = np.asarray(usable, bool)
    r = assign_rings(np.where(np.isfinite(T_world_cam), T_world_cam, 0.0), usable, width_m, min_ring_frames,
                     seed_min_frames, heldout_every)
    non_key = int(sum(w.startswith(NOT_KEYFRAME) for w in reason))
    return RingPlan(r, usable, reason, ring_table(r, sigma_pos_m), non_key, int((~usable).sum()) - non_key)
