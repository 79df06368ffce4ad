"""Fine-tuning a metric Depth Anything model on pseudo ground truth.

Recipe of Depth-Anything-V2 metric_depth/train.py (Yang et al. 2024): SiLog loss with λ = 0.5,
AdamW (β = 0.9, 0.999; weight decay 0.01), encoder lr 5e-6 and decoder 10×, poly decay
lr = lr₀ (1 − progress)^0.9. Adapted here: a random-init model trains every parameter at
``lr_random_init`` (there are no pretrained features to preserve); progress is iterations /
planned iterations only, never wall time, so the same config and data give the same model on
any machine and under any load (a schedule that also followed the time budget gave demo AbsRel
gains of 16 %, 30 % and 37 % over the DVL plane in three runs of one config, measured).
Early stopping on the validation SiLog keeps the best weights.

A model with a frozen encoder (stages/monodepth/encoder.py: ``encode`` / ``decode``) has its
encoder taps computed once per frame and flip variant before the first epoch (the augmentation
flips the image before the encoder, exactly as the uncached path, so the four variants are
cached); every step then runs the decoder alone. Same losses, schedule, early stop and random
draws as the uncached path.

The time budget is a guard, not a stop: when training has not finished (max_epochs or early
stopping) within ``budget_s``, :func:`finetune` raises :class:`TrainingBudgetExceeded` naming
the epochs done, and nothing is published. Stopping there and publishing the best weights so
far would put a model that depends on the machine's speed and load under a key that names
only the config and data (docs/ARCHITECTURE.md "Artifacts, caching and resume":
"a result depends only on its key"); keying on what was
actually trained instead would make the key known only after training, so a resume could never
find the artifact without training again. The result therefore never depends on the budget.
"""
from __future__ import annotations

import copy
import logging
import time
from typing import NamedTuple, Protocol

import numpy as np

from stages.monodepth.errors import DepthError
from storage.errors import StageError

logger = logging.getLogger(__name__)


class TrainingBudgetExceeded(DepthError, StageError):
    """Fine-tuning did not finish within monodepth.train_budget_s (nothing is published)."""


class ProgressLike(Protocol):
    def update(self, k: int = 1, **postfix) -> None: ...


class TrainResult(NamedTuple):
    model: object                  # the best model (eval mode)
    epochs: int
    steps: int
    train_s: float                 # [s] wall clock of the loop (a timing: in no file, in no key)
    best_val_silog: float
    best_epoch: int
    history: list[dict]            # per epoch: epoch, train_silog, val_silog, lr (deterministic: no wall times)
    stopped: str                   # "early-stop" | "max-epochs"


def silog_loss(pred, target, mask, lam: float = 0.5, eps: float = 1e-6):
    """Scale-invariant log loss (Eigen et al. 2014, eq. 4; DA-V2 util/loss.py SiLogLoss):
    g = log d − log d*,  L = sqrt(mean(g²) − λ mean(g)²). pred, target: [B, H, W] m; mask: [B, H, W] bool."""
    import torch

    g = torch.log(pred[mask].clamp_min(eps)) - torch.log(target[mask].clamp_min(eps))
    if g.numel() == 0:
        return pred.sum() * 0.0
    return torch.sqrt(torch.clamp((g ** 2).mean() - lam * g.mean() ** 2, min=1e-12))


def anchor_like_inference(pred, target, mask, eps: float = 1e-6):
    """[B, H, W] the prediction anchored to the target as inference anchors it to the reference
    points (stages/monodepth/anchor.py): per image, a = 1/s with s the geometric-mean ratio
    target / pred over the mask, then a plane in inverse depth fitted by least squares,
    1/p' = a/p + b + c u + e v. The plane is linear in the pixel coordinates u, v (here
    normalised to [-0.5, 0.5]: any affine basis of the pixel grid spans it, so flips change
    nothing), as in normalised image coordinates. The fit is in closed form and differentiable,
    as the scale-and-shift-invariant loss of MiDaS (Ranftl et al. 2020, eq. 4-5) with the shift a
    plane: the loss then measures the relief the network adds, not the plane the anchor replaces.
    An image with fewer than 16 valid pixels keeps its prediction."""
    import torch

    B, H, W = pred.shape
    v, u = torch.meshgrid(torch.linspace(-0.5, 0.5, H, dtype=pred.dtype),
                          torch.linspace(-0.5, 0.5, W, dtype=pred.dtype), indexing="ij")
    m = mask.to(pred.dtype)                                                  # [B, H, W]
    n = m.sum((1, 2))                                                        # [B]
    p, t = pred.clamp_min(eps), target.clamp_min(eps)
    a = torch.exp(-(m * (torch.log(t) - torch.log(p))).sum((1, 2)) / n.clamp_min(1.0))   # [B]
    basis = torch.stack([torch.ones_like(u), u, v], -1)                     # [H, W, 3]
    r = m * (1.0 / t - a[:, None, None] / p)                                 # [B, H, W], 0 off the mask
    AtA = torch.einsum("bhw,hwi,hwj->bij", m, basis, basis) + 1e-9 * torch.eye(3, dtype=pred.dtype)
    Atr = torch.einsum("bhw,hwi->bi", r, basis)
    coef = torch.linalg.solve(AtA, Atr)                                      # [B, 3]
    inv = a[:, None, None] / p + torch.einsum("bi,hwi->bhw", coef, basis)
    out = 1.0 / inv.clamp_min(eps)
    keep = (n < 16)[:, None, None]                                           # too few pixels: as predicted
    return torch.where(keep, pred, out)


def train_loss(pred, target, mask, lam: float, anchored: bool):
    """SiLog of the prediction, anchored first (:func:`anchor_like_inference`) when ``anchored``."""
    return silog_loss(anchor_like_inference(pred, target, mask) if anchored else pred, target, mask, lam)


def split_frames(n: int, val_fraction: float, block: int) -> np.ndarray:
    """[n] bool, True = validation. Consecutive frames overlap, so frames are split in blocks of
    ``block``; every k-th block (k = round(1 / val_fraction)) is held out, starting with block k//2."""
    k = max(2, int(round(1.0 / val_fraction)))
    b = np.arange(n) // block
    return (b % k) == (k // 2)


def param_groups(model, lr_encoder: float, lr_head_factor: float, pretrained: bool, lr_random_init: float):
    """DA-V2: encoder (backbone) at lr, the rest at 10× lr; random init: everything at lr_random_init."""
    if not pretrained:
        return [{"params": [p for p in model.parameters() if p.requires_grad], "lr": lr_random_init, "name": "all"}]
    enc = [p for n, p in model.named_parameters() if n.startswith("backbone.") and p.requires_grad]
    rest = [p for n, p in model.named_parameters() if not n.startswith("backbone.") and p.requires_grad]
    groups = [{"params": enc, "lr": lr_encoder, "name": "encoder"},
              {"params": rest, "lr": lr_encoder * lr_head_factor, "name": "decoder"}]
    return [g for g in groups if g["params"]] or groups[1:]   # a frozen encoder has no group


def init_head_bias(model, depth_m: np.ndarray, mask: np.ndarray) -> float:
    """Random init only: set the metric head's last bias so the untrained model predicts the median
    training depth everywhere (sigmoid(b) × max_depth = median): training starts from the best
    constant instead of max_depth / 2. Returns that depth [m]."""
    import torch

    med = float(np.median(depth_m[mask])) if mask.any() else 0.5 * float(model.config.max_depth)
    p = min(max(med / float(model.config.max_depth), 1e-3), 1 - 1e-3)
    with torch.no_grad():
        model.head.conv3.bias.fill_(float(np.log(p / (1 - p))))
    return med


def frozen_encoder(model) -> bool:
    """True for a model whose encoder is frozen and whose decoder runs on cached taps."""
    return callable(getattr(model, "encode", None)) and callable(getattr(model, "decode", None)) and not any(
        p.requires_grad for p in model.backbone.parameters())


def encode_variants(model, X, flip: bool, chunk: int = 8) -> dict:
    """{(hflip, vflip): [taps [N, C, h, w]]} of the frozen encoder on every frame of X, for the
    flip variants the training draws ((0, 0) only without flips)."""
    import torch

    out = {}
    for fh, fv in ([(0, 0), (1, 0), (0, 1), (1, 1)] if flip else [(0, 0)]):
        parts = []
        for i in range(0, len(X), chunk):
            x = X[i:i + chunk]
            x = x.flip(-1) if fh else x
            x = x.flip(-2) if fv else x
            with torch.no_grad():
                parts.append(model.encode(x))
        out[(fh, fv)] = [torch.cat([p[k] for p in parts], 0) for k in range(len(parts[0]))]
    return out


def finetune(model, images: np.ndarray, depth_m: np.ndarray, mask: np.ndarray, val: np.ndarray, *,
             pretrained: bool, budget_s: float, max_epochs: int, patience: int, batch_size: int,
             lr_encoder: float, lr_head_factor: float, lr_random_init: float, weight_decay: float,
             silog_lambda: float, flip: bool, seed: int, progress: ProgressLike | None = None,
             anchored: bool = False) -> TrainResult:
    """images: [N, 3, H, W] float32 preprocessed; depth_m: [N, H, W] m; mask: [N, H, W] bool;
    val: [N] bool (held-out frames). Returns the model with the best validation SiLog.

    ``budget_s`` [s]: raise TrainingBudgetExceeded when the loop runs longer (checked every step).
    ``anchored``: the training and validation losses take the prediction anchored to the target
    first (:func:`anchor_like_inference`), as inference writes it."""
    import torch

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    tr_idx, va_idx = np.flatnonzero(~val), np.flatnonzero(val)
    if len(tr_idx) == 0:
        raise ValueError("no training frames (all frames are held out)")
    if not pretrained:
        init_head_bias(model, depth_m[tr_idx], mask[tr_idx])
    X = torch.from_numpy(images)
    D = torch.from_numpy(depth_m)
    M = torch.from_numpy(mask)
    groups = param_groups(model, lr_encoder, lr_head_factor, pretrained, lr_random_init)
    for g in groups:
        g["lr0"] = g["lr"]
    opt = torch.optim.AdamW(groups, betas=(0.9, 0.999), weight_decay=weight_decay)
    steps_per_epoch = int(np.ceil(len(tr_idx) / batch_size))
    total_iters = max_epochs * steps_per_epoch
    hw = tuple(X.shape[-2:])
    feats = encode_variants(model, X, flip) if frozen_encoder(model) else None

    def forward(j, fh: int = 0, fv: int = 0):
        if feats is None:
            x = X[j]
            x = x.flip(-1) if fh else x
            return model(pixel_values=x.flip(-2) if fv else x).predicted_depth
        return model.decode([f[j] for f in feats[(fh, fv)]], hw)

    def evaluate(idx: np.ndarray) -> float:
        model.eval()
        losses, w = [], []
        with torch.no_grad():
            for i in range(0, len(idx), 8):
                j = idx[i:i + 8]
                pred = forward(j)
                losses.append(float(train_loss(pred, D[j], M[j], silog_lambda, anchored)))
                w.append(len(j))
        return float(np.average(losses, weights=w)) if losses else float("nan")

    t0 = time.perf_counter()
    best, best_state, best_epoch, bad = float("inf"), None, -1, 0
    it, history, stopped = 0, [], "max-epochs"

    def guard(epochs_done: int) -> None:
        elapsed = time.perf_counter() - t0
        if elapsed < budget_s:
            return
        per_epoch = elapsed / max(epochs_done + it % steps_per_epoch / steps_per_epoch, 1e-9)
        raise TrainingBudgetExceeded(
            f"monodepth.train: fine-tuning used its whole budget (monodepth.train_budget_s = {budget_s:g} s) "
            f"after {epochs_done} of monodepth.max_epochs = {max_epochs} epochs ({it} steps, about "
            f"{per_epoch:.1f} s per epoch on this machine now); nothing is published, because a model cut "
            f"short by the clock would differ from machine to machine under the same cache key. Raise "
            f"monodepth.train_budget_s (--set monodepth.train_budget_s={max(2 * budget_s, 1.2 * per_epoch * max_epochs):.0f}) "
            f"or lower monodepth.max_epochs (e.g. --set monodepth.max_epochs={max(1, int(0.8 * budget_s / per_epoch))}) "
            f"so that training finishes within the budget")

    for epoch in range(max_epochs):
        model.train()
        order = rng.permutation(tr_idx)
        run_loss = []
        for s in range(steps_per_epoch):
            guard(epoch)
            j = np.sort(order[s * batch_size:(s + 1) * batch_size])
            d, m = D[j], M[j]
            fh = int(bool(flip and rng.random() < 0.5))
            if fh:
                d, m = d.flip(-1), m.flip(-1)
            fv = int(bool(flip and rng.random() < 0.5))
            if fv:
                d, m = d.flip(-2), m.flip(-2)
            frac = min(1.0, it / total_iters)
            for g in opt.param_groups:
                g["lr"] = g["lr0"] * (1.0 - frac) ** 0.9      # DA-V2 poly decay
            loss = train_loss(forward(j, fh, fv), d, m, silog_lambda, anchored)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            run_loss.append(loss.item())
            it += 1
        v = evaluate(va_idx) if len(va_idx) else float(np.mean(run_loss))
        history.append({"epoch": epoch, "train_silog": float(np.mean(run_loss)), "val_silog": v,
                        "lr": float(opt.param_groups[0]["lr"])})
        if progress is not None:
            progress.update(1, train=f"{np.mean(run_loss):.4f}", val=f"{v:.4f}")
        if v < best:
            best, best_epoch, bad = v, epoch, 0
            best_state = copy.deepcopy(model.state_dict())
        else:
            bad += 1
        if bad >= patience:
            stopped = "early-stop"
            break
        if epoch + 1 < max_epochs:
            guard(epoch + 1)
    if best_state is not None:
        model.load_state_dict(best_state)
    train_s = time.perf_counter() - t0
    logger.info("fine-tuning: %d epochs, %d steps in %.1f s (%s); best validation SiLog %.4f at epoch %d",
                len(history), it, train_s, stopped, best, best_epoch)
    return TrainResult(model.eval(), len(history), it, train_s, best, best_epoch, history, stopped)
