"""The map: isotropic SH-degree-0 Gaussians with their Adam state, and the operations that
change the number of Gaussians (densify, prune) keeping optimiser rows in step.

Parametrisation (3DGS, Kerbl et al. 2023; docs/ARCHITECTURE.md "Conventions"): means [N, 3] m,
log_scales [N, 1] log m, opacity logits [N, 1], SH DC coefficients [N, 3] with
colour = clamp(0.5 + C0 · f_dc, 0, 1) (3DGS ``SH2RGB`` and the +0.5 of its renderer).

The state is saved as plain arrays (``.npz``) so a checkpoint is byte-identical for
identical content and readable without torch; the map alone as a standard 3DGS PLY
(:mod:`stages.splat.ply`).
"""
from __future__ import annotations

import io
from dataclasses import dataclass

import numpy as np
import torch

from stages.render import Gaussians

SH_C0 = 0.28209479177387814  # degree-0 real spherical harmonic, 1 / (2 sqrt(pi)) (3DGS utils/sh_utils.py)
PARAMS = ("means", "log_scales", "opacity_logits", "sh_dc")


def rgb_to_sh(rgb: np.ndarray) -> np.ndarray:
    """[..., 3] colour in 0..1 -> SH DC coefficient (3DGS ``RGB2SH``)."""
    return (np.asarray(rgb, np.float64) - 0.5) / SH_C0


def rendered_params(arrays: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A saved map's parameters (``PARAMS``, as ``map.npz`` / ``map.ply`` hold them) as the renderer
    sees them, float64: means [N, 3], log scale [N], opacity [N] = sigmoid(logit), colour [N, 3] =
    clamp(0.5 + C0 f_dc, 0, 1) (:meth:`GaussianMap.gaussians`; 3DGS ``SH2RGB``)."""
    means = np.asarray(arrays["means"], np.float64).reshape(-1, 3)
    n = len(means)
    log_scales = np.asarray(arrays["log_scales"], np.float64).reshape(n)
    opacity = 1.0 / (1.0 + np.exp(-np.asarray(arrays["opacity_logits"], np.float64).reshape(n)))
    colors = np.clip(0.5 + SH_C0 * np.asarray(arrays["sh_dc"], np.float64).reshape(n, 3), 0.0, 1.0)
    return means, log_scales, opacity, colors


def logit(p: float | np.ndarray) -> np.ndarray:
    p = np.clip(np.asarray(p, np.float64), 1e-6, 1 - 1e-6)
    return np.log(p / (1 - p))


@dataclass(frozen=True)
class LearningRates:
    means: float       # [m] per step (already × scene extent)
    log_scales: float
    opacity_logits: float
    sh_dc: float


class GaussianMap:
    """Parameters + one Adam optimiser (one param group per parameter, as 3DGS)."""

    def __init__(self, arrays: dict[str, np.ndarray], lr: LearningRates,
                 adam: dict[str, dict[str, np.ndarray]] | None = None, adam_step: int = 0):
        self.lr = lr
        self.params = {k: torch.nn.Parameter(torch.as_tensor(np.asarray(arrays[k], np.float32)).clone())
                       for k in PARAMS}
        # foreach: the same arithmetic as torch's default per-tensor loop (bit-for-bit, measured
        # on 20 mapping steps of the demo map), in fewer, larger kernels: 9.3 -> 5.4 ms a step
        # over 200k Gaussians on 2 threads
        self.opt = torch.optim.Adam(
            [{"params": [self.params[k]], "lr": getattr(lr, k), "name": k} for k in PARAMS], eps=1e-15,
            foreach=True)
        if adam is not None and adam_step > 0:
            for k in PARAMS:
                p = self.params[k]
                self.opt.state[p] = {
                    "step": torch.tensor(float(adam_step)),
                    "exp_avg": torch.as_tensor(np.asarray(adam[k]["exp_avg"], np.float32)).clone(),
                    "exp_avg_sq": torch.as_tensor(np.asarray(adam[k]["exp_avg_sq"], np.float32)).clone()}

    # -- views --------------------------------------------------------------------
    @property
    def num(self) -> int:
        return int(self.params["means"].shape[0])

    def gaussians(self, index: torch.Tensor | None = None) -> Gaussians:
        """The renderer's view (differentiable in every parameter); ``index`` [M]: only those rows
        (their gradients flow back into the full parameters)."""
        p = self.params if index is None else {k: v[index] for k, v in self.params.items()}
        colors = torch.clamp(0.5 + SH_C0 * p["sh_dc"], 0.0, 1.0)
        return Gaussians(p["means"], p["log_scales"], p["opacity_logits"], colors)

    def geometry(self) -> Gaussians:
        """Means and scales only (detached; no opacity or colour): what view culling needs."""
        return Gaussians(self.params["means"].detach(), self.params["log_scales"].detach(), None, None)

    def detached(self) -> Gaussians:
        with torch.no_grad():
            g = self.gaussians()
        return Gaussians(*(t.detach() for t in g))

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: self.params[k].detach().numpy().copy() for k in PARAMS}

    def adam_state(self) -> tuple[dict[str, dict[str, np.ndarray]], int]:
        out, step = {}, 0
        for k in PARAMS:
            st = self.opt.state.get(self.params[k], {})
            if "exp_avg" in st:
                out[k] = {"exp_avg": st["exp_avg"].numpy().copy(), "exp_avg_sq": st["exp_avg_sq"].numpy().copy()}
                step = int(st["step"])
            else:
                z = np.zeros_like(self.params[k].detach().numpy())
                out[k] = {"exp_avg": z, "exp_avg_sq": z.copy()}
        return out, step

    # -- saving -------------------------------------------------------------------
    def to_npz_bytes(self, extra: dict[str, np.ndarray] | None = None) -> bytes:
        """Parameters + Adam moments + step as one .npz (deterministic bytes)."""
        adam, step = self.adam_state()
        d = {f"param/{k}": v for k, v in self.arrays().items()}
        for k, st in adam.items():
            d[f"adam/{k}/exp_avg"] = st["exp_avg"]
            d[f"adam/{k}/exp_avg_sq"] = st["exp_avg_sq"]
        d["adam/step"] = np.asarray(step, np.int64)
        d["lr"] = np.asarray([self.lr.means, self.lr.log_scales, self.lr.opacity_logits, self.lr.sh_dc])
        for k, v in (extra or {}).items():
            d[f"extra/{k}"] = np.asarray(v)
        buf = io.BytesIO()
        np.savez(buf, **d)
        return buf.getvalue()

    @classmethod
    def from_npz(cls, path) -> tuple["GaussianMap", dict[str, np.ndarray]]:
        z = np.load(path)
        arrays = {k: z[f"param/{k}"] for k in PARAMS}
        adam = {k: {"exp_avg": z[f"adam/{k}/exp_avg"], "exp_avg_sq": z[f"adam/{k}/exp_avg_sq"]} for k in PARAMS}
        lr = LearningRates(*[float(x) for x in z["lr"]])
        extra = {k[len("extra/"):]: z[k] for k in z.files if k.startswith("extra/")}
        return cls(arrays, lr, adam, int(z["adam/step"])), extra

    # -- changing the number of Gaussians ------------------------------------------
    def _replace(self, fn_param, fn_state) -> None:
        """New Parameters from ``fn_param(name, old)``; Adam moments through ``fn_state``."""
        for group in self.opt.param_groups:
            k = group["name"]
            old = group["params"][0]
            new = torch.nn.Parameter(fn_param(k, old.detach()))
            st = self.opt.state.pop(old, None)
            if st is not None and "exp_avg" in st:
                st["exp_avg"] = fn_state(st["exp_avg"])
                st["exp_avg_sq"] = fn_state(st["exp_avg_sq"])
                self.opt.state[new] = st
            group["params"][0] = new
            self.params[k] = new

    def append(self, arrays: dict[str, np.ndarray | torch.Tensor]) -> int:
        """Adds Gaussians (zero Adam moments, as 3DGS ``densification_postfix``)."""
        add = {k: torch.as_tensor(np.asarray(arrays[k], np.float32)) if not torch.is_tensor(arrays[k])
               else arrays[k].detach().float() for k in PARAMS}
        n = int(add["means"].shape[0])
        if n == 0:
            return 0
        self._replace(lambda k, old: torch.cat([old, add[k]]),
                      lambda t: torch.cat([t, t.new_zeros((n, *t.shape[1:]))]))
        return n

    def keep(self, mask: torch.Tensor) -> int:
        """Keeps the rows where ``mask`` [N] bool is True; returns how many were removed."""
        removed = int((~mask).sum())
        if removed:
            self._replace(lambda k, old: old[mask].clone(), lambda t: t[mask].clone())
        return removed

    def set_opacity(self, max_opacity: float) -> None:
        """3DGS opacity reset: opacities clamped to ``max_opacity``, their Adam moments zeroed."""
        cap = float(logit(max_opacity))
        self._replace(lambda k, old: torch.minimum(old, torch.tensor(cap)) if k == "opacity_logits" else old.clone(),
                      lambda t: t)
        st = self.opt.state.get(self.params["opacity_logits"])
        if st is not None and "exp_avg" in st:
            st["exp_avg"].zero_()
            st["exp_avg_sq"].zero_()


def init_arrays(points: np.ndarray, colors: np.ndarray, opacity: float, knn: int) -> dict[str, np.ndarray]:
    """Gaussians at ``points`` [M, 3] with ``colors`` [M, 3] (0..1): isotropic scale = RMS
    distance to the ``knn`` nearest neighbours (3DGS ``create_from_pcd``: distCUDA2 mean
    squared distance of the 3 nearest), opacity ``opacity`` (3DGS: 0.1)."""
    from scipy.spatial import cKDTree

    points = np.asarray(points, np.float64)
    m = len(points)
    if m == 0:
        return {"means": np.zeros((0, 3)), "log_scales": np.zeros((0, 1)), "opacity_logits": np.zeros((0, 1)),
                "sh_dc": np.zeros((0, 3))}
    k = min(knn, m - 1)
    if k >= 1:
        d, _ = cKDTree(points).query(points, k=k + 1)
        d2 = np.mean(np.asarray(d).reshape(m, -1)[:, 1:] ** 2, axis=1)
    else:
        d2 = np.full(m, 1e-4)
    scale = np.sqrt(np.maximum(d2, 1e-7))
    return {"means": points, "log_scales": np.log(scale)[:, None],
            "opacity_logits": np.full((m, 1), float(logit(opacity))),
            "sh_dc": rgb_to_sh(np.clip(colors, 0, 1))}


def voxel_downsample(points: np.ndarray, colors: np.ndarray, voxel_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Mean point and colour per occupied voxel of edge ``voxel_m`` (deterministic order)."""
    if len(points) == 0:
        return points.reshape(0, 3), colors.reshape(0, 3)
    idx = np.floor(points / voxel_m).astype(np.int64)
    _, inv, counts = np.unique(idx, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    p = np.zeros((len(counts), 3))
    c = np.zeros((len(counts), 3))
    np.add.at(p, inv, points)
    np.add.at(c, inv, colors)
    return p / counts[:, None], c / counts[:, None]


def scene_extent(T_world_cam: np.ndarray) -> float:
    """1.1 × the largest camera distance from the cameras' centroid (3DGS ``getNerfppNorm``)."""
    c = np.asarray(T_world_cam)[:, :3, 3]
    if len(c) == 0:
        return 1.0
    return float(1.1 * max(np.linalg.norm(c - c.mean(0), axis=1).max(), 1e-3))

