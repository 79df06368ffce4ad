"""LPIPS-VGG (Zhang et al. 2018, "The Unreasonable Effectiveness of Deep Features as a
Perceptual Metric"; richzhang/PerceptualSimilarity ``lpips/pretrained_networks.py`` and
``lpips/lpips.py``) in plain torch, from weights in a local folder — no torchvision (it
breaks beside torch 2.13) and no download.

The folder holds two state dicts (``*.pth``):
- the VGG16 features, torchvision's layout (keys ``features.0.weight`` ...; e.g.
  ``vgg16-397923af.pth``);
- the LPIPS linear layers (keys ``lin0.model.1.weight`` ... ``lin4.model.1.weight``; the
  package's ``weights/v0.1/vgg.pth``).

d(x, y) = Σ_l mean_hw || w_l ⊙ (n(f_l(x)) − n(f_l(y))) ||², n = unit-normalised over channels,
f_l the relu1_2, relu2_2, relu3_3, relu4_3, relu5_3 activations of inputs scaled to [−1, 1]
and shifted / scaled by the ScalingLayer constants.
"""
from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from storage.errors import StageError

# torchvision vgg16 ``features``: conv channels, "M" = max-pool
_VGG16 = (64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M", 512, 512, 512)
_SLICES = (4, 9, 16, 23, 30)   # features[0:4] -> relu1_2, [4:9] -> relu2_2, ... (lpips pretrained_networks.vgg16)
_CHANNELS = (64, 128, 256, 512, 512)
_SHIFT = (-0.030, -0.088, -0.188)  # lpips ScalingLayer
_SCALE = (0.458, 0.448, 0.450)


def _features() -> nn.Sequential:
    layers: list[nn.Module] = []
    c = 3
    for v in _VGG16:
        if v == "M":
            layers.append(nn.MaxPool2d(2, 2))
        else:
            layers += [nn.Conv2d(c, int(v), 3, padding=1), nn.ReLU(inplace=False)]
            c = int(v)
    return nn.Sequential(*layers)


class LPIPS(nn.Module):
    def __init__(self):
        super().__init__()
        self.features = _features()
        self.lins = nn.ModuleList(nn.Conv2d(ch, 1, 1, bias=False) for ch in _CHANNELS)
        self.register_buffer("shift", torch.tensor(_SHIFT).view(1, 3, 1, 1))
        self.register_buffer("scale", torch.tensor(_SCALE).view(1, 3, 1, 1))

    @torch.no_grad()
    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """x, y [H, W, 3] in 0..1 -> scalar distance."""
        def feats(img):
            h = (img.permute(2, 0, 1)[None] * 2 - 1 - self.shift) / self.scale
            out, start = [], 0
            for end in _SLICES:
                for layer in self.features[start:end]:
                    h = layer(h)
                out.append(h)
                start = end
            return out

        d = torch.zeros(())
        for lin, a, b in zip(self.lins, feats(x), feats(y)):
            na = a / (a.pow(2).sum(1, keepdim=True).sqrt() + 1e-10)
            nb = b / (b.pow(2).sum(1, keepdim=True).sqrt() + 1e-10)
            d = d + lin((na - nb) ** 2).mean()
        return d


def load_lpips(folder: str | Path) -> LPIPS:
    """LPIPS-VGG with the weights found in ``folder`` (see the module docstring)."""
    d = Path(folder)
    if not d.is_dir():
        raise StageError(f"evaluate_render.lpips_weights: {d} is not a folder")
    vgg = lin = None
    for p in sorted(d.glob("*.pth")):
        try:
            sd = torch.load(p, map_location="cpu", weights_only=True)
        except Exception as e:
            raise StageError(f"evaluate_render.lpips_weights: cannot read {p}: {e}") from e
        if isinstance(sd, dict) and "features.0.weight" in sd:
            vgg = sd
        elif isinstance(sd, dict) and "lin0.model.1.weight" in sd:
            lin = sd
    if vgg is None or lin is None:
        raise StageError(f"evaluate_render.lpips_weights: {d} needs a VGG16 state dict (keys features.*, e.g. "
                         f"torchvision's vgg16-397923af.pth) and the LPIPS linear layers (keys lin0.model.1.weight.., "
                         f"lpips' weights/v0.1/vgg.pth); found {'VGG' if vgg is not None else 'no VGG'}, "
                         f"{'linear layers' if lin is not None else 'no linear layers'}")
    m = LPIPS()
    m.features.load_state_dict({k[len("features."):]: v for k, v in vgg.items() if k.startswith("features.")})
    for i, l in enumerate(m.lins):
        l.weight.data.copy_(lin[f"lin{i}.model.1.weight"])
    return m.eval()
