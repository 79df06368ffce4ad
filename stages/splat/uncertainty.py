"""Uncertainty-aware mapping (paper Sec. III-C, Eq. 3-4): a shallow MLP 𝒫 maps per-patch
features to a per-pixel uncertainty β, trained jointly with the map, so that transient
distractors (fish, marine snow, the vehicle's shadow) are not baked into the reef.

- The MLP: WildGS-SLAM's shape (Zheng et al. 2025, ``src/utils/dyn_uncertainty``): C -> 64
  -> 1, ReLU, dropout, Softplus; β bounded from below by ``beta_min`` (NeRF On-the-go, Ren et
  al. 2024: ``uncer_clip_min`` 0.1, then + 1e-3) — softly, β = β_min + Softplus(·), because a
  hard clip has no gradient below it (see :meth:`BetaModel.beta_grid`). It runs on the feature grid (DINOv2's 14-px patches,
  or the fallback's); β is upsampled bilinearly to the image.
- Reconstruction term: the L1 of paper Eq. 3 weighted per pixel by 1 / β² with β detached
  (WildGS-SLAM's uncertainty-weighted colour loss; :func:`stages.splat.losses.l1`
  normalises the weights).
- Uncertainty term (paper Eq. 4, the regularisers of NeRF On-the-go Eq. 8-10), with the
  render detached: L_unc = mean(L'_SSIM / β²) + λ3 · L_unc-var + λ4 · mean(log β), where
  L'_SSIM = (1 − l)(1 − c)(1 − s) is On-the-go's modified SSIM from the luminance,
  contrast and structure maps of SSIM (Wang et al. 2004; 11-px Gaussian window, σ 1.5), and
  L_unc-var the variance of β among patches whose features are alike (cosine similarity
  above a threshold; On-the-go's feature-similarity variance regulariser).

Everything here is deterministic given its seed: dropout draws from an explicit generator.
"""
from __future__ import annotations

import io
from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch
import torch.nn.functional as F


@dataclass(frozen=True)
class BetaParams:
    hidden: int = 64            # WildGS-SLAM: 64
    dropout: float = 0.1        # WildGS-SLAM's MLP has dropout; 0.1 is our choice
    beta_min: float = 0.01      # soft floor; NeRF On-the-go's uncer_clip_min is 0.1 (see UncertaintySection.beta_min)
    lr: float = 1e-3            # Adam lr of the MLP (our choice; its output layer starts at β ≈ 1)
    lambda_var: float = 0.1     # λ3 of paper Eq. 4 (On-the-go's similarity variance term)
    lambda_log: float = 0.5     # λ4 of paper Eq. 4 (On-the-go reg_mult 0.5)
    sim_threshold: float = 0.75  # cosine similarity above which two patches count as alike
    min_alpha: float = 0.5      # the uncertainty loss only sees pixels the map covers
    seed: int = 0
    residual: str = "ssim"      # ssim: paper Eq. 4's L'_SSIM | l1: NeRF-W's squared colour error (Martin-Brualla et al. 2021, Eq. 13)


class BetaMLP(torch.nn.Module):
    def __init__(self, channels: int, hidden: int):
        super().__init__()
        self.fc1 = torch.nn.Linear(channels, hidden)
        self.fc2 = torch.nn.Linear(hidden, 1)


class BetaModel:
    """The MLP 𝒫 with its Adam state; saved to / read from deterministic npz bytes."""

    def __init__(self, channels: int, p: BetaParams, state: Optional[dict[str, np.ndarray]] = None):
        self.p, self.channels = p, int(channels)
        gen = torch.Generator().manual_seed(p.seed)
        self.net = BetaMLP(self.channels, p.hidden)
        with torch.no_grad():
            for lin in (self.net.fc1, self.net.fc2):   # He-uniform weights (WildGS-SLAM), zero bias
                bound = float(np.sqrt(6.0 / lin.in_features))
                lin.weight.copy_(torch.rand(lin.weight.shape, generator=gen) * 2 * bound - bound)
                lin.bias.zero_()
            self.net.fc2.weight.mul_(0.01)
            self.net.fc2.bias.fill_(float(np.log(np.expm1(max(1.0 - p.beta_min, 1e-3)))))   # β starts at ≈ 1
        self.opt = torch.optim.Adam(self.net.parameters(), lr=p.lr)
        self.steps = 0
        if state is not None:
            self._load(state)

    # -- prediction ----------------------------------------------------------------------------
    def beta_grid(self, feats: torch.Tensor, train: bool = False, step: int = 0) -> torch.Tensor:
        """feats [h, w, C] -> β [h, w] (> beta_min + 1e-3)."""
        x = feats.reshape(-1, self.channels).float()
        h = F.relu(self.net.fc1(x))
        if train and self.p.dropout > 0:
            gen = torch.Generator().manual_seed(self.p.seed * 1_000_003 + int(step))
            keep = (torch.rand(h.shape, generator=gen) >= self.p.dropout).to(h.dtype)
            h = h * keep / (1.0 - self.p.dropout)
        # a soft floor: β_min + Softplus. NeRF On-the-go clips (max(β, 0.1) + 1e-3), but below the
        # clip the gradient is zero: on demo-distractors every β sank under it within the seed's
        # steps and stayed at 0.101 for good (AUC 0.50); the soft floor keeps a gradient.
        b = self.p.beta_min + F.softplus(self.net.fc2(h))[:, 0] + 1e-3
        return b.reshape(feats.shape[0], feats.shape[1])

    def beta_image(self, feats: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
        """β [H, W] at the image size ``size`` = (H, W), no gradient."""
        with torch.no_grad():
            return upsample(self.beta_grid(feats), size)

    def weight(self, feats: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
        """The reconstruction term's per-pixel weight 1 / β² [H, W] (β detached)."""
        return 1.0 / self.beta_image(feats, size) ** 2

    # -- training ------------------------------------------------------------------------------
    def step(self, feats: torch.Tensor, pred: torch.Tensor, target: torch.Tensor, alpha: torch.Tensor,
             step: int) -> float:
        """One Adam step of paper Eq. 4 on one frame (the render ``pred`` is detached here)."""
        H, W = target.shape[:2]
        beta_g = self.beta_grid(feats, train=True, step=step)
        beta = upsample(beta_g, (H, W))
        mask = (alpha.detach() > self.p.min_alpha).to(beta.dtype)
        if float(mask.sum()) < 16:
            return float("nan")
        if self.p.residual == "l1":
            # NeRF in the Wild: ||C − Ĉ||² / (2 β²) + log β (the mean colour error per pixel)
            res = 0.5 * (pred.detach().clamp(0, 1) - target).abs().mean(-1) ** 2
        else:
            res = modified_ssim(pred.detach().clamp(0, 1), target)
        n = mask.sum()
        loss = (mask * res / beta ** 2).sum() / n + self.p.lambda_log * (mask * torch.log(beta)).sum() / n
        if self.p.lambda_var > 0:
            loss = loss + self.p.lambda_var * similarity_variance(beta_g, feats, self.p.sim_threshold)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        self.steps += 1
        return float(loss.detach())

    # -- state -------------------------------------------------------------------------------
    def to_npz_bytes(self) -> bytes:
        d: dict[str, np.ndarray] = {"channels": np.asarray(self.channels, np.int64),
                                    "steps": np.asarray(self.steps, np.int64)}
        params = dict(self.net.named_parameters())
        for k, v in params.items():
            d[f"param/{k}"] = v.detach().numpy().copy()
            st = self.opt.state.get(v, {})
            if st:
                d[f"adam/{k}/exp_avg"] = st["exp_avg"].numpy().copy()
                d[f"adam/{k}/exp_avg_sq"] = st["exp_avg_sq"].numpy().copy()
                d[f"adam/{k}/step"] = np.asarray(float(st["step"]), np.float64)
        buf = io.BytesIO()
        np.savez(buf, **d)
        return buf.getvalue()

    @classmethod
    def from_npz(cls, path, p: BetaParams) -> "BetaModel":
        z = np.load(path)
        return cls(int(z["channels"]), p, {k: z[k] for k in z.files})

    def _load(self, z: dict[str, np.ndarray]) -> None:
        params = dict(self.net.named_parameters())
        with torch.no_grad():
            for k, v in params.items():
                v.copy_(torch.as_tensor(z[f"param/{k}"]))
        for k, v in params.items():
            if f"adam/{k}/exp_avg" in z:
                self.opt.state[v] = {"step": torch.tensor(float(z[f"adam/{k}/step"])),
                                     "exp_avg": torch.as_tensor(z[f"adam/{k}/exp_avg"]).clone(),
                                     "exp_avg_sq": torch.as_tensor(z[f"adam/{k}/exp_avg_sq"]).clone()}
        self.steps = int(z["steps"])


def upsample(grid: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """[h, w] -> [H, W], bilinear (align_corners=False: patch centres at their pixel centres)."""
    return F.interpolate(grid[None, None], size=size, mode="bilinear", align_corners=False)[0, 0]


def _gauss_window(size: int = 11, sigma: float = 1.5) -> torch.Tensor:
    x = torch.arange(size, dtype=torch.float32) - (size - 1) / 2
    g = torch.exp(-x ** 2 / (2 * sigma ** 2))
    g = g / g.sum()
    return g[:, None] * g[None, :]


def modified_ssim(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """NeRF On-the-go's L'_SSIM = (1 − l)(1 − c)(1 − s) per pixel [H, W], from the SSIM maps
    of Wang et al. 2004 (C1 = 0.01², C2 = 0.03², C3 = C2 / 2; 11-px Gaussian window, σ 1.5;
    reflect padding so the map has the image size; each term clipped to [0, 1]), averaged
    over the colour channels."""
    C1, C2 = 0.01 ** 2, 0.03 ** 2
    C3 = C2 / 2
    x = pred.permute(2, 0, 1)[None].float()
    y = target.permute(2, 0, 1)[None].float()
    ch = x.shape[1]
    w = _gauss_window().to(x.dtype)[None, None].repeat(ch, 1, 1, 1)

    def blur(z):
        return F.conv2d(F.pad(z, (5, 5, 5, 5), mode="reflect"), w, groups=ch)

    mx, my = blur(x), blur(y)
    vx = (blur(x * x) - mx * mx).clamp_min(0)
    vy = (blur(y * y) - my * my).clamp_min(0)
    cxy = blur(x * y) - mx * my
    sx, sy = vx.sqrt(), vy.sqrt()
    lum = (2 * mx * my + C1) / (mx * mx + my * my + C1)
    con = (2 * sx * sy + C2) / (vx + vy + C2)
    st = (cxy + C3) / (sx * sy + C3)
    out = (1 - lum.clamp(0, 1)) * (1 - con.clamp(0, 1)) * (1 - st.clamp(0, 1))
    return out.mean(1)[0]


def similarity_variance(beta: torch.Tensor, feats: torch.Tensor, threshold: float) -> torch.Tensor:
    """Mean over patches i of the variance of β over the patches whose features have cosine
    similarity > ``threshold`` with i's (i included)."""
    b = beta.reshape(-1)
    f = F.normalize(feats.reshape(b.numel(), -1).float(), dim=1)
    m = (f @ f.T > threshold).to(b.dtype)
    cnt = m.sum(1)
    mean = (m @ b) / cnt
    var = (m * (b[None, :] - mean[:, None]) ** 2).sum(1) / cnt
    return var.mean()


def auc(score: np.ndarray, label: np.ndarray) -> float:
    """Area under the ROC curve of ``score`` for the binary ``label`` (Mann-Whitney U with
    average ranks for ties); NaN when a class is empty."""
    s = np.asarray(score, np.float64).ravel()
    y = np.asarray(label, bool).ravel()
    n1, n0 = int(y.sum()), int((~y).sum())
    if n1 == 0 or n0 == 0:
        return float("nan")
    from scipy.stats import rankdata

    r = rankdata(s)
    return float((r[y].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))
