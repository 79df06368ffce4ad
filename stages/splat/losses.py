"""Losses of the map and of tracking (paper Eq. 3).

L_map = (1 − λ1) · L1 + λ1 · (1 − SSIM) + λ2 · L_depth-TV [+ λ_d · L_depth]

- L1 and SSIM as 3DGS (Kerbl et al. 2023, ``train.py``: λ1 = 0.2, an 11-px Gaussian
  window, σ 1.5 — pytorch-msssim's ``ssim`` with its defaults);
- L_depth-TV: the edge-aware smoothness of Godard et al. 2017 ("Unsupervised monocular
  depth estimation with left-right consistency", Eq. 3) on the rendered mean-normalised
  inverse depth: |∂x d*| e^{−|∂x I|} + |∂y d*| e^{−|∂y I|}.
- L_depth (not in the paper's Eq. 3; ``splat.map.lambda_depth``, 0 = off): the depth term of
  MonoGS' RGB-D mapping (Matsuki et al. 2024, "Gaussian Splatting SLAM", Sec. 3.3: the L1 of
  the rendered against the measured depth), here on the rendered depth normalised by its
  alpha and relative to the frame's metric depth map, |D̂/α − D| / D, over the pixels where
  the frame has depth and the render is opaque (alpha > 0.5), so it pulls the surfaces onto
  the depth maps without pushing opacity.

The photometric L1 takes an optional per-pixel weight [H, W] (the uncertainty issue's β
plugs in there without touching the loop): L1 = Σ w |Î − I| / Σ w over the pixels.
"""
from __future__ import annotations

from typing import NamedTuple, Optional

import torch


def l1(pred: torch.Tensor, target: torch.Tensor, weight: Optional[torch.Tensor] = None) -> torch.Tensor:
    """pred, target [H, W, 3]; weight [H, W] >= 0 (None = 1). Weighted mean absolute error."""
    err = (pred - target).abs().mean(dim=-1)  # [H, W]
    if weight is None:
        return err.mean()
    w = weight.to(err.dtype)
    return (w * err).sum() / w.sum().clamp_min(1e-12)


_WINDOW: dict = {}


def _window(size: int = 11, sigma: float = 1.5) -> torch.Tensor:
    """pytorch-msssim's ``_fspecial_gauss_1d``: the normalised Gaussian on −size//2 .. size//2, float32."""
    if (size, sigma) not in _WINDOW:
        c = torch.arange(size, dtype=torch.float32) - size // 2
        g = torch.exp(-(c ** 2) / (2 * sigma ** 2))
        _WINDOW[size, sigma] = g / g.sum()
    return _WINDOW[size, sigma]


def ssim(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean SSIM of two [H, W, 3] images in 0..1 (pytorch-msssim: 11-px Gaussian window, σ 1.5).

    float32 CPU images at least as large as the window, with no gradient wanted in ``target``, go
    to the fused kernel of the cpu render extension (:func:`stages.render.cpu.ssim_cpu`, the same
    formula in one pass; held to pytorch-msssim's value and gradient in ``tests/test_splat.py``):
    320 × 180, forward and backward, 14.5 -> 5.4 ms on 2 threads (measured). Anything else, or
    no extension, takes pytorch-msssim."""
    g = _window()
    if (pred.dtype == torch.float32 and target.dtype == torch.float32 and pred.device.type == "cpu"
            and target.device.type == "cpu" and not target.requires_grad and min(pred.shape[:2]) >= g.numel()):
        from stages.render.cpu import built_extension, ssim_cpu

        if built_extension() is not None:
            return ssim_cpu(pred, target, g)
    from pytorch_msssim import ssim as _ssim

    return _ssim(pred.permute(2, 0, 1)[None], target.permute(2, 0, 1)[None], data_range=1.0, size_average=True)


def depth_tv(depth: torch.Tensor, alpha: torch.Tensor, image: torch.Tensor, min_alpha: float = 0.5) -> torch.Tensor:
    """Edge-aware smoothness of the rendered inverse depth (Godard et al. 2017, Eq. 3).

    depth [H, W] expected depth (not divided by alpha), alpha [H, W], image [H, W, 3]
    (the target frame: its edges let depth jump). Only pixel pairs both opaque enough
    (alpha > ``min_alpha``) count."""
    z = depth / alpha.clamp_min(1e-6)
    ok = (alpha > min_alpha) & (z > 1e-3)
    if int(ok.sum()) < 4:
        return depth.sum() * 0.0
    disp = torch.where(ok, 1.0 / z.clamp_min(1e-3), torch.zeros_like(z))
    disp = disp / disp[ok].mean().detach().clamp_min(1e-6)
    gx = (disp[:, 1:] - disp[:, :-1]).abs()
    gy = (disp[1:, :] - disp[:-1, :]).abs()
    ix = (image[:, 1:] - image[:, :-1]).abs().mean(-1)
    iy = (image[1:, :] - image[:-1, :]).abs().mean(-1)
    mx = (ok[:, 1:] & ok[:, :-1]).to(gx.dtype)
    my = (ok[1:, :] & ok[:-1, :]).to(gy.dtype)
    return ((gx * torch.exp(-ix) * mx).sum() + (gy * torch.exp(-iy) * my).sum()) / (mx.sum() + my.sum()).clamp_min(1)


def depth_l1(depth: torch.Tensor, alpha: torch.Tensor, target_depth: torch.Tensor, min_alpha: float = 0.5
             ) -> torch.Tensor:
    """mean |D̂/α − D| / D over pixels with D > 0 and alpha > ``min_alpha`` (module docstring).
    depth [H, W] expected depth (not divided by alpha), alpha [H, W], target_depth [H, W] m (0 = none)."""
    z = depth / alpha.clamp_min(1e-6)
    ok = (alpha > min_alpha) & (target_depth > 0)
    if int(ok.sum()) == 0:
        return depth.sum() * 0.0
    return ((z[ok] - target_depth[ok]).abs() / target_depth[ok]).mean()


class MapLoss(NamedTuple):
    total: torch.Tensor
    l1: float
    ssim: float
    depth_tv: float
    depth: float = 0.0


def map_loss(color: torch.Tensor, depth: torch.Tensor, alpha: torch.Tensor, target: torch.Tensor,
             lambda_ssim: float, lambda_depth_tv: float, weight: Optional[torch.Tensor] = None,
             target_depth: Optional[torch.Tensor] = None, lambda_depth: float = 0.0) -> MapLoss:
    """Paper Eq. 3 on one render (+ λ_d L_depth when ``lambda_depth`` > 0 and the frame has a
    depth map). ``weight`` [H, W] weights the L1 term only."""
    a = l1(color, target, weight)
    s = ssim(color, target) if lambda_ssim > 0 else torch.ones((), dtype=color.dtype)
    tv = depth_tv(depth, alpha, target) if lambda_depth_tv > 0 else torch.zeros((), dtype=color.dtype)
    total = (1 - lambda_ssim) * a + lambda_ssim * (1 - s) + lambda_depth_tv * tv
    dl = 0.0
    if lambda_depth > 0 and target_depth is not None:
        d = depth_l1(depth, alpha, target_depth)
        total = total + lambda_depth * d
        dl = float(d.detach())
    return MapLoss(total, float(a.detach()), float(s.detach()), float(tv.detach()), dl)


def psnr(pred: torch.Tensor, target: torch.Tensor) -> float:
    """[dB] of two images in 0..1: −10 log10(MSE)."""
    mse = float(((pred - target) ** 2).mean())
    return float("inf") if mse <= 0 else -10.0 * float(torch.log10(torch.tensor(mse)))
