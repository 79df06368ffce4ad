"""Depth Anything V2 through transformers: load from a local folder, or build a small model of
the same class with random weights (a folder of the pretrained-encoder network of
``stages.monodepth.encoder`` loads too, as ``weights``) (docs/ARCHITECTURE.md "Models without a hub"); preprocessing and
batched prediction at the working resolution.

Metric head (DA-V2 metric_depth, Yang et al. 2024): depth = sigmoid(conv(features)) × max_depth,
which transformers implements as ``depth_estimation_type="metric"``.
"""
from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import NamedTuple

import numpy as np

from stages.monodepth.errors import DepthError

logger = logging.getLogger(__name__)

# ImageNet statistics, as the DA-V2 image processor (image_mean / image_std)
MEAN_RGB = np.array([0.485, 0.456, 0.406], np.float32)
STD_RGB = np.array([0.229, 0.224, 0.225], np.float32)
PATCH = 14


class LoadedModel(NamedTuple):
    model: object          # DepthAnythingForDepthEstimation (eval mode)
    source: str            # "pretrained <path>" | "checkpoint <path>" | "random-init"
    kind: str              # "relative" | "metric"


def small_config(hidden: int, layers: int, heads: int, max_depth_m: int, kind: str = "metric"):
    """A DepthAnythingConfig with a small Dinov2 backbone (reassemble_hidden_size must equal the
    backbone's hidden size; out_indices = the last 4 layers, as DA-V2-Small takes [9..12] of 12)."""
    from transformers import DepthAnythingConfig, Dinov2Config

    backbone = Dinov2Config(image_size=224, patch_size=PATCH, hidden_size=hidden, num_hidden_layers=layers,
                            num_attention_heads=heads, intermediate_size=4 * hidden,
                            out_indices=list(range(layers - 3, layers + 1)), reshape_hidden_states=False)
    neck = [hidden // 4, hidden // 2, hidden, hidden * 2]
    return DepthAnythingConfig(backbone_config=backbone, reassemble_hidden_size=hidden, neck_hidden_sizes=neck,
                               fusion_hidden_size=max(32, hidden // 3), head_hidden_size=16,
                               depth_estimation_type=kind, max_depth=int(max_depth_m))


def build_random(hidden: int, layers: int, heads: int, max_depth_m: int, seed: int = 0):
    import torch
    from transformers import DepthAnythingForDepthEstimation

    torch.manual_seed(seed)
    m = DepthAnythingForDepthEstimation(small_config(hidden, layers, heads, max_depth_m))
    # transformers initialises every conv with N(0, 0.02): through the ~20 convs of the DPT
    # decoder the signal shrinks to ~1e-6 and so do the gradients. The DA-V2 repository's DPT
    # head keeps PyTorch's default (Kaiming-uniform) conv init; do the same for neck and head.
    for mod in list(m.neck.modules()) + list(m.head.modules()):
        if isinstance(mod, (torch.nn.Conv2d, torch.nn.ConvTranspose2d)):
            mod.reset_parameters()
    return m.eval()


def check_folder(path: str | Path, what: str) -> Path:
    """The folder must hold a transformers config.json of model_type depth_anything and weights."""
    p = Path(path).expanduser()
    if not p.is_dir():
        raise DepthError(f"monodepth.{what}: model folder {p} does not exist; give a local folder written by "
                         f"save_pretrained (config.json + model.safetensors) or set monodepth.{what}: null")
    cfg_p = p / "config.json"
    if not cfg_p.is_file():
        raise DepthError(f"monodepth.{what}: {p} has no config.json; it is not a transformers model folder "
                         f"(found {sorted(q.name for q in p.iterdir())[:8]})")
    try:
        mt = json.loads(cfg_p.read_text()).get("model_type")
    except ValueError as e:
        raise DepthError(f"monodepth.{what}: {cfg_p} is not valid JSON ({e})") from e
    if mt == "reefmap_encoder_depth" and what == "weights":     # stages/monodepth/encoder.py
        if not (p / "decoder.safetensors").is_file():
            raise DepthError(f"monodepth.{what}: {p} has no decoder.safetensors (an encoder-depth model folder)")
        return p
    if mt != "depth_anything":
        raise DepthError(f"monodepth.{what}: {cfg_p} has model_type {mt!r}; expected 'depth_anything' "
                         f"(a Depth Anything V2 folder)")
    if not any(p.glob("*.safetensors")) and not any(p.glob("*.bin")):
        raise DepthError(f"monodepth.{what}: {p} has no weights (*.safetensors or *.bin)")
    return p


def load_folder(path: str | Path, what: str, as_metric_max_depth: int | None = None):
    """Load a DA model from a local folder (never the hub). With ``as_metric_max_depth`` a
    relative model is turned into a metric one (same weights; the head's last activation
    becomes sigmoid × max_depth, DA-V2 metric)."""
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation

    p = check_folder(path, what)
    from stages.monodepth import encoder as enc

    if enc.is_folder(p):     # a pretrained-encoder model trained here (only as monodepth.weights)
        return enc.load(p, what)
    try:
        kw = {}
        if as_metric_max_depth is not None:
            cfg = DepthAnythingConfig.from_pretrained(p, local_files_only=True)
            cfg.depth_estimation_type = "metric"
            cfg.max_depth = int(as_metric_max_depth)
            kw["config"] = cfg
        m = DepthAnythingForDepthEstimation.from_pretrained(p, local_files_only=True, **kw)
    except DepthError:
        raise
    except Exception as e:  # transformers raises OSError/ValueError/RuntimeError for bad folders
        raise DepthError(f"monodepth.{what}: cannot load the model in {p}: {type(e).__name__}: {e}") from e
    return m.eval()


def save(model, out_dir: Path) -> Path:
    out_dir.mkdir(parents=True, exist_ok=True)
    model.save_pretrained(out_dir)
    return out_dir


def input_size(width: int, height: int, input_width: int) -> tuple[int, int]:
    """(H_in, W_in): W_in = input_width, H_in the crop aspect rounded to a multiple of the patch."""
    h = max(PATCH, int(round(input_width * height / width / PATCH)) * PATCH)
    return h, input_width


def preprocess(rgb: np.ndarray, size_hw: tuple[int, int]) -> np.ndarray:
    """[H, W, 3] uint8/uint16 sRGB -> [3, H_in, W_in] float32 normalised (DA-V2 processor, bicubic)."""
    import cv2

    a = rgb.astype(np.float32) / (65535.0 if rgb.dtype == np.uint16 else 255.0)
    a = cv2.resize(a, (size_hw[1], size_hw[0]), interpolation=cv2.INTER_CUBIC if a.shape[0] < size_hw[0] else cv2.INTER_AREA)
    a = (np.clip(a, 0, 1) - MEAN_RGB) / STD_RGB
    return np.ascontiguousarray(a.transpose(2, 0, 1))


def predict(model, batch: np.ndarray, out_hw: tuple[int, int] | None = None, chunk: int = 8) -> np.ndarray:
    """[B, 3, H_in, W_in] preprocessed -> [B, H, W] model output (metric m, or relative disparity),
    resized bilinearly to out_hw (default: the input size)."""
    import torch
    import torch.nn.functional as F

    outs = []
    with torch.no_grad():
        for i in range(0, len(batch), chunk):
            x = torch.from_numpy(batch[i:i + chunk])
            y = model(pixel_values=x).predicted_depth[:, None]
            if out_hw is not None and tuple(y.shape[-2:]) != tuple(out_hw):
                y = F.interpolate(y, size=out_hw, mode="bilinear", align_corners=False)
            outs.append(y[:, 0].numpy())
    return np.concatenate(outs, 0).astype(np.float32)
