"""Mapping: optimise the Gaussians over the frames so far, with adaptive density control,
and add Gaussians from metric depth where the map is still empty.

- Steps sample a ring uniformly, then a frame uniformly within it, so the old rings keep
  being seen as the map grows (the paper's incremental schedule; cf. the keyframe window
  of MonoGS, which would forget them).
- Adaptive density control as 3DGS (Kerbl et al. 2023 Sec. 5.2, ``densify_and_prune``):
  every ``densify_every`` steps, Gaussians whose mean NDC gradient exceeds ``densify_grad``
  are cloned (small: scale <= percent_dense × extent) or split into two samples of the
  Gaussian with scale / 1.6 (large); Gaussians with opacity < ``prune_opacity``, a screen
  radius above ``prune_screen_frac`` of the image (gsplat ``prune_scale2d``) or a world
  scale above 0.1 × extent are pruned; opacities are reset to 0.01 every
  ``opacity_reset_every`` steps, but only when every frame being mapped will still be sampled
  ``opacity_reset_min_visits`` times on average before the call ends. 3DGS resets every 3,000 of
  30,000 steps over 100-300 views, so each view is seen 10-30 times after a reset; an incremental
  map over thousands of frames gets far fewer steps per frame, and a reset there handed the next
  ring a transparent map (tektite, 4,794 frames: after a reset with 530 steps left in ring 1, 60 of
  ring 2's frames found the map covering 0 px; that run's final pass ended at L1 0.40).
- Each step renders only the Gaussians that can reach the frame's view cone
  (:func:`stages.splat.track.local_map` with no margin); the others get no gradient either way, so
  the step is the same up to float rounding, and its cost no longer grows with the site.
- Densification from depth (the paper's growth step, as SplaTAM's silhouette-guided
  densification, Keetha et al. 2024): back-project the metric depth of a frame's pixels
  whose rendered alpha is below ``densify_alpha``.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Optional, Protocol, Sequence, Union

import numpy as np
import torch

from stages.render import GradStats, render

from .frames import Frame
from .gaussians import GaussianMap, init_arrays, voxel_downsample
from .losses import map_loss
from .track import local_map

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class MapParams:
    lambda_ssim: float = 0.2
    lambda_depth_tv: float = 0.1
    lambda_depth: float = 0.0     # λ_d of the depth term (stages/splat/losses.py; not in paper Eq. 3)
    densify_every: int = 100
    densify_grad: float = 2e-4
    percent_dense: float = 0.01
    prune_opacity: float = 0.005
    prune_screen_frac: float = 0.15
    opacity_reset_every: int = 3000
    opacity_reset_min_visits: float = 10.0   # a reset needs this many steps per mapped frame still to come
    new_ring_share: float = 0.0   # share of a ring's steps on its own frames (the rest balanced over all rings)
    max_gaussians: int = 400_000
    extent: float = 1.0           # [m] scene extent (3DGS cameras_extent)
    backend: str = "auto"


@dataclass
class MapReport:
    steps: int = 0
    cloned: int = 0
    split: int = 0
    pruned: int = 0
    opacity_resets: int = 0
    last_l1: float = float("nan")
    last_ssim: float = float("nan")
    mean_l1: float = float("nan")


class PixelWeighting(Protocol):
    """Per-pixel weights of the photometric L1 that learn as the map does (the uncertainty
    MLP's 1/β², stages/splat/uncertainty.py): ``weight`` before a mapping step (detached),
    ``update`` after it with the step's render."""

    def weight(self, frame: Frame) -> Optional[torch.Tensor]: ...

    def update(self, frame: Frame, out, step: int) -> None: ...


class BetaWeighting:
    """1/β² of the frames' features (paper Eq. 3), the MLP trained by paper Eq. 4 after each step."""

    def __init__(self, model):
        self.model = model
        self.losses: list[float] = []

    def weight(self, frame: Frame) -> Optional[torch.Tensor]:
        if frame.feats is None:
            return None
        return self.model.weight(frame.feats, tuple(frame.rgb.shape[:2]))

    def update(self, frame: Frame, out, step: int) -> None:
        if frame.feats is not None:
            self.losses.append(self.model.step(frame.feats, out.color, frame.rgb, out.alpha, step))


Weights = Union[dict, PixelWeighting, None]


def sample_frames(rings: Sequence[int], n: int, rng: np.random.Generator, new_ring: Optional[int] = None,
                  new_share: float = 0.0) -> np.ndarray:
    """[n] indices into ``rings`` (one ring label per frame): a ring uniformly, then a frame
    of that ring uniformly, so every ring is seen as often whatever its size. With ``new_ring``,
    a share ``new_share`` of the steps goes to that ring first (the one just added: its Gaussians
    start transparent, at the initial opacity), the rest is balanced over every ring as above —
    MonoGS maps its current keyframe window and adds random past keyframes (Matsuki et al. 2024,
    Sec. 3.4); spread evenly over k rings alone, a new ring gets 1/k of the steps, and its Gaussians
    start at the initial opacity (on tektite that run also hit the Gaussian cap; the two were not
    measured apart)."""
    rings = np.asarray(rings)
    labels = np.unique(rings)
    members = [np.flatnonzero(rings == r) for r in labels]
    pick_ring = rng.integers(0, len(labels), size=n)
    if new_ring is not None and new_share > 0 and new_ring in labels:
        j = int(np.flatnonzero(labels == new_ring)[0])
        pick_ring = np.where(rng.random(n) < new_share, j, pick_ring)
    out = np.empty(n, np.int64)
    for i, r in enumerate(pick_ring):
        m = members[r]
        out[i] = m[rng.integers(0, len(m))]
    return out


def optimise(gmap: GaussianMap, frames: Sequence[Frame], poses_cam_world: dict[str, np.ndarray],
             steps: int, p: MapParams, rng: np.random.Generator, step0: int,
             background: torch.Tensor, weights: Weights = None,
             progress=None, cull: bool = True, new_ring: Optional[int] = None) -> tuple[int, MapReport]:
    """``steps`` mapping steps over ``frames`` (balanced across rings) at the poses
    ``poses_cam_world`` (name -> [4, 4] T_cam_world). ``step0`` is the global step count
    (densification and opacity reset follow it). ``weights``: per-pixel L1 weights, either
    fixed (name -> [H, W]) or a :class:`PixelWeighting` that learns with the map.
    Returns (global step, report)."""
    rep = MapReport()
    if not frames or steps <= 0 or gmap.num == 0:
        return step0, rep
    order = sample_frames([f.ring for f in frames], steps, rng, new_ring, p.new_ring_share if new_ring is not None
                          else 0.0)
    stats = GradStats(gmap.num)
    T = {f.name: torch.as_tensor(np.asarray(poses_cam_world[f.name], np.float32)) for f in frames}
    l1_sum = 0.0
    step = step0
    for k, fi in enumerate(order):
        f = frames[int(fi)]
        cam = f.camera
        idx = local_map(gmap.geometry(), cam, T[f.name].numpy(), 0.0, 0.0) if cull else None
        out = render(gmap.gaussians(idx), cam, T[f.name], background, backend=p.backend)
        if weights is None:
            w = None
        elif isinstance(weights, dict):
            w = weights.get(f.name)
        else:
            w = weights.weight(f)
        loss = map_loss(out.color, out.depth, out.alpha, f.rgb, p.lambda_ssim, p.lambda_depth_tv, w,
                        torch.from_numpy(f.depth_m) if p.lambda_depth > 0 else None, p.lambda_depth)
        gmap.opt.zero_grad(set_to_none=True)
        loss.total.backward()
        stats.update(out, cam, idx)
        gmap.opt.step()
        if weights is not None and not isinstance(weights, dict):
            weights.update(f, out, step)
        step += 1
        rep.steps += 1
        l1_sum += loss.l1
        rep.last_l1, rep.last_ssim = loss.l1, loss.ssim
        remaining = steps - (k + 1)
        if step % p.densify_every == 0:
            c, s, pr = densify_and_prune(gmap, stats, p, cam)
            rep.cloned += c
            rep.split += s
            rep.pruned += pr
            stats = GradStats(gmap.num)
        # an opacity reset right before the end would hand a transparent map to tracking
        # (and one that the frames cannot recover from before the call ends makes the map transparent)
        if (step % p.opacity_reset_every == 0 and remaining >= p.densify_every * 5
                and remaining >= p.opacity_reset_min_visits * len(frames)):
            gmap.set_opacity(0.01)
            rep.opacity_resets += 1
        if progress is not None:
            progress(1, l1=f"{loss.l1:.4f}", gaussians=gmap.num)
    rep.mean_l1 = l1_sum / max(rep.steps, 1)
    return step, rep


@torch.no_grad()
def densify_and_prune(gmap: GaussianMap, stats: GradStats, p: MapParams, cam) -> tuple[int, int, int]:
    """3DGS clone / split / prune from the accumulated statistics. Returns (cloned, split, pruned)."""
    n = gmap.num
    grads = stats.mean_grad2d()
    scales = torch.exp(gmap.params["log_scales"].detach()[:, 0])
    high = (grads >= p.densify_grad) & (stats.count > 0)
    room = max(p.max_gaussians - n, 0)
    small = high & (scales <= p.percent_dense * p.extent)
    large = high & (scales > p.percent_dense * p.extent)
    # keep within the cap, largest gradients first
    for mask in (small, large):
        idx = torch.nonzero(mask)[:, 0]
        if idx.numel() > room:
            keep = idx[torch.argsort(grads[idx], descending=True, stable=True)[:room]]
            mask.zero_()
            mask[keep] = True
        room -= int(mask.sum())
        room = max(room, 0)
    arr = {k: v.detach() for k, v in gmap.params.items()}
    cloned = int(small.sum())
    new = {k: arr[k][small].clone() for k in arr}
    split = int(large.sum())
    if split:
        # two samples of N(mean, scale²) per split Gaussian, scale / (0.8 · 2) (3DGS densify_and_split)
        s = scales[large][:, None].repeat(2, 1)
        gen = torch.Generator().manual_seed(int(n) * 7919 + split)
        offs = torch.randn((2 * split, 3), generator=gen) * s
        big = {k: arr[k][large].repeat(2, 1) for k in arr}
        big["means"] = big["means"] + offs
        big["log_scales"] = big["log_scales"] - float(np.log(1.6))
        new = {k: torch.cat([new[k], big[k]]) for k in arr}
    gmap.append(new)
    # prune: the split originals, transparent, too large on screen or in the world
    n2 = gmap.num
    drop = torch.zeros(n2, dtype=torch.bool)
    drop[:n][large] = True
    opac = torch.sigmoid(gmap.params["opacity_logits"].detach()[:, 0])
    drop |= opac < p.prune_opacity
    sc = torch.exp(gmap.params["log_scales"].detach()[:, 0])
    drop |= sc > 0.1 * p.extent
    big_screen = torch.zeros(n2, dtype=torch.bool)
    big_screen[:n] = stats.max_radius > p.prune_screen_frac
    drop |= big_screen
    pruned = gmap.keep(~drop) - split
    return cloned, split, max(pruned, 0)


@torch.no_grad()
def grow_from_depth(gmap: GaussianMap, frame: Frame, T_world_cam: np.ndarray, alpha_threshold: float,
                    stride: int, voxel_m: float, opacity: float, knn: int, background: torch.Tensor,
                    backend: str) -> int:
    """Adds Gaussians from ``frame``'s metric depth at the pixels whose rendered alpha is
    below ``alpha_threshold``. Returns the number added."""
    T_cw = np.linalg.inv(np.asarray(T_world_cam, np.float64))
    if gmap.num:
        out = render(gmap.detached(), frame.camera, torch.as_tensor(T_cw, dtype=torch.float32), background,
                     backend=backend)
        empty = out.alpha.numpy() < alpha_threshold
    else:
        empty = np.ones(frame.depth_m.shape, bool)
    pts, col = frame.backproject(T_world_cam, stride, empty)
    if len(pts) == 0:
        return 0
    pts, col = voxel_downsample(pts, col, voxel_m)
    return gmap.append(init_arrays(pts, col, opacity, knn))

