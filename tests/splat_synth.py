"""A tiny synthetic scene for the splat tests: a textured floor of Gaussians seen by
downward cameras (OpenCV frame: x right, y down, z forward = world −z)."""
from __future__ import annotations

import numpy as np
import torch

from stages.render import Camera, Gaussians, render
from stages.splat.frames import Frame
from stages.splat.gaussians import rgb_to_sh

K = np.array([[60.0, 0, 39.5], [0, 60.0, 29.5], [0, 0, 1]])
W, H = 80, 60


def T_world_cam(x: float, y: float, z: float = 2.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [x, y, z]
    return T


def floor(seed: int = 0, spacing: float = 0.04, half: float = 2.0, freq: float = 4.0) -> dict[str, np.ndarray]:
    """Map arrays of a floor at z = 0 with a smooth random texture (blobs of colour)."""
    rng = np.random.default_rng(seed)
    g = np.arange(-half, half + 1e-9, spacing)
    xx, yy = np.meshgrid(g, g)
    pts = np.stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)], 1)
    # texture: sum of a few sinusoids per channel
    col = np.zeros((len(pts), 3))
    for c in range(3):
        for _ in range(4):
            k = rng.normal(0, freq, 2)   # [rad/m] spatial frequency of the texture
            ph = rng.uniform(0, 2 * np.pi)
            col[:, c] += np.sin(pts[:, :2] @ k + ph)
    col = 0.5 + 0.12 * col
    n = len(pts)
    return {"means": pts, "log_scales": np.full((n, 1), np.log(spacing * 0.7)),
            "opacity_logits": np.full((n, 1), 4.0), "sh_dc": rgb_to_sh(np.clip(col, 0, 1))}


def gaussians_of(arrays: dict[str, np.ndarray]) -> Gaussians:
    from stages.splat.gaussians import SH_C0

    t = {k: torch.as_tensor(np.asarray(v, np.float32)) for k, v in arrays.items()}
    return Gaussians(t["means"], t["log_scales"], t["opacity_logits"], torch.clamp(0.5 + SH_C0 * t["sh_dc"], 0, 1))


def make_frame(arrays, T_wc: np.ndarray, index: int = 0, ring: int = 0, heldout: bool = False,
               backend: str = "reference") -> Frame:
    from stages.splat.frames import camera_from_K

    cam = camera_from_K(K, W, H)
    out = render(gaussians_of(arrays), cam, torch.as_tensor(np.linalg.inv(T_wc), dtype=torch.float32),
                 torch.zeros(3), backend=backend)
    depth = (out.depth / out.alpha.clamp_min(1e-6)).numpy()
    depth = np.where(out.alpha.numpy() > 0.5, depth, 0.0).astype(np.float32)
    return Frame(index, f"{index:06d}.png", float(index), ring, heldout, out.color.detach().clone(), depth, K)


def tracking_scene():
    """(map arrays, T_world_cam, frame): the tracking tests' textured floor seen from 1.5 m, rendered on cpu."""
    torch.set_num_threads(2)
    arr = floor(spacing=0.015, half=1.3, freq=20.0)
    T = T_world_cam(0.1, 0.2, 1.5)
    return arr, T, make_frame(arr, T, backend="cpu")
