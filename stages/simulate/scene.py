"""Procedural reef: a heightfield with relief and a baked, multi-scale albedo texture,
plus the AprilTag bitmap lying at the world origin.

Grid: sample (i, j) (row i, column j) sits at world x = -E + j*texel, y = -E + i*texel,
so a world point maps to remap coordinates (u, v) = ((x + E)/texel, (y + E)/texel).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from storage.errors import SimulationError

from .config import DifficultyConfig, LandmarkConfig, SceneConfig

_TAG_DICTS = {"tag36h11": cv2.aruco.DICT_APRILTAG_36h11}
_TAG_CELLS = {"tag36h11": 8}  # 6x6 data bits + 1-bit black border each side
TAG_PX_PER_CELL = 16  # resolution of the tag bitmap texture


@dataclass(frozen=True)
class Scene:
    extent_m: float  # E: the grid covers [-E, E]² in x and y
    texel_m: float  # [m] grid spacing
    height_m: np.ndarray  # [N, N] float32 seafloor height z [m]; 0 at the tag
    grad: np.ndarray  # [N, N, 2] float32 dh/dx, dh/dy
    albedo: np.ndarray  # [N, N, 3] float32 linear sRGB reflectance incl. baked shading
    h_min: float  # [m]
    h_max: float  # [m]
    slope_bound: float  # global max(|dh/dx|, |dh/dy|)
    slope_local: np.ndarray  # [N, N] float32 max(|dh/dx|, |dh/dy|) within +-reach_m (square window)
    height_slope: np.ndarray  # [N, N, 2] float32 (height_m, slope_local): one remap gives both
    reach_m: float  # [m] half size of that window: a marching step may move this far in x and y
    tag_rgba: np.ndarray  # [M, M, 4] float32 tag + quiet zone (rgb albedo, alpha=1 inside)
    tag_extent_m: float  # [m] half edge of the tag texture (black square + quiet zone)
    tag_corners_world: np.ndarray  # [4, 3] black-square corners, OpenCV ArUco order


def _octave(rng: np.random.Generator, n: int, cell_px: float) -> np.ndarray:
    """Smooth noise [n, n] float32 with feature size ``cell_px`` (bicubic upsampling of white noise)."""
    cell = max(cell_px, 1.0)
    m = int(np.ceil(n / cell)) + 4
    small = rng.standard_normal((m, m)).astype(np.float32)
    M = np.array([[1 / cell, 0, 1.0], [0, 1 / cell, 1.0]], np.float64)  # dst px -> src px
    return cv2.warpAffine(small, M, (n, n), flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_REFLECT)


def fractal(rng: np.random.Generator, n: int, texel: float, scales_m: list[float], weights: list[float]) -> np.ndarray:
    """Sum of smooth-noise octaves ("fBm", Perlin 1985 style), normalised to unit std."""
    out = np.zeros((n, n), np.float32)
    for s, w in zip(scales_m, weights):
        out += w * _octave(rng, n, s / texel)
    return (out - out.mean()) / (out.std() + 1e-9)


def smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def tag_bitmap(lm: LandmarkConfig, margin_cells: int, px_per_cell: int = TAG_PX_PER_CELL) -> tuple[np.ndarray, float]:
    """Tag albedo [M, M, 4] (black 0.04, white 0.85) with a white quiet zone; half extent [m]."""
    cells = _TAG_CELLS[lm.family]
    d = cv2.aruco.getPredefinedDictionary(_TAG_DICTS[lm.family])
    img = cv2.aruco.generateImageMarker(d, lm.id, cells * TAG_PX_PER_CELL, borderBits=1)
    pad = margin_cells * TAG_PX_PER_CELL
    img = cv2.copyMakeBorder(img, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=255)
    a = np.where(img > 127, 0.85, 0.04).astype(np.float32)
    if px_per_cell < TAG_PX_PER_CELL:  # box-filter down to ~2 texels per image pixel (no aliasing)
        m = (cells + 2 * margin_cells) * px_per_cell
        a = cv2.resize(a, (m, m), interpolation=cv2.INTER_AREA)
    rgba = np.stack([a, a, a, np.ones_like(a)], axis=-1)
    half = lm.size_m / 2 * (cells + 2 * margin_cells) / cells
    return rgba, half


def make_scene(cfg: SceneConfig, lm: LandmarkConfig, diff: DifficultyConfig, radius_m: float,
               rng: np.random.Generator, tag_px_per_cell: int = TAG_PX_PER_CELL) -> Scene:
    tx = cfg.texel_m
    half = int(np.ceil((radius_m + cfg.margin_m) / tx))
    E = half * tx  # grid sample n//2 sits exactly at the tag (x = y = 0)
    n = 2 * half + 1
    if n > 32000:
        raise SimulationError(f"scene grid {n}x{n} too large for cv2.remap (max 32000); raise scene.texel_m or lower radius")
    ax = -E + tx * np.arange(n, dtype=np.float32)
    X, Y = np.meshgrid(ax, ax)  # [n, n] world x (columns), y (rows)
    R = np.hypot(X, Y)

    # --- masks: seagrass, low-texture sand patches --------------------------------------
    grass_n = fractal(rng, n, tx, [6.0, 2.0, 0.7], [1.0, 0.6, 0.3])
    grass = smoothstep((grass_n - np.quantile(grass_n, 1 - cfg.seagrass_fraction)) / 0.3) if cfg.seagrass_fraction > 0 else np.zeros_like(X)
    patch_n = fractal(rng, n, tx, [5.0, 1.5], [1.0, 0.4])
    patch = smoothstep((patch_n - np.quantile(patch_n, 1 - diff.sand_patch_fraction)) / 0.25) if diff.sand_patch_fraction > 0 else np.zeros_like(X)
    patch *= 1 - grass

    # --- height: undulation + ripples + coral heads, flattened around the tag -----------
    h = cfg.undulation_m * fractal(rng, n, tx, [9.0, 4.0, 2.0], [1.0, 0.5, 0.25])
    phase = 2 * np.pi * 0.4 * fractal(rng, n, tx, [3.0], [1.0])
    a = rng.uniform(0, np.pi)
    ripples = cfg.ripple_amplitude_m * np.sin(2 * np.pi * (X * np.cos(a) + Y * np.sin(a)) / cfg.ripple_wavelength_m + phase)
    h += ripples * (1 - grass) * (1 - 0.8 * patch)
    coral = np.zeros_like(X)
    coral_id = np.full(X.shape, -1, np.int32)
    clear_r = cfg.tag_clear_radius_m + 0.3
    n_heads = rng.poisson(cfg.coral_density_per_m2 * (2 * E) ** 2) if cfg.coral_max_height_m > 0 else 0
    bump = fractal(rng, n, tx, [0.15, 0.07], [1.0, 0.5])
    for k in range(n_heads):
        rad = rng.uniform(0.25, cfg.coral_max_radius_m)
        cx, cy = rng.uniform(-E, E, size=2)
        if np.hypot(cx, cy) < clear_r + rad:
            continue
        hh = min(cfg.coral_max_height_m * rng.uniform(0.3, 1.0), 0.9 * rad)  # aspect cap keeps slopes < ~2
        j0, j1 = np.searchsorted(ax, [cx - 1.4 * rad, cx + 1.4 * rad])
        i0, i1 = np.searchsorted(ax, [cy - 1.4 * rad, cy + 1.4 * rad])
        if j1 <= j0 or i1 <= i0:
            continue
        dx, dy = X[i0:i1, j0:j1] - cx, Y[i0:i1, j0:j1] - cy
        phi = np.arctan2(dy, dx)
        lobes = 1 + 0.18 * np.sin(3 * phi + rng.uniform(0, 6.3)) + 0.08 * np.sin(5 * phi + rng.uniform(0, 6.3))
        u = np.hypot(dx, dy) / (rad * lobes)
        dome = hh * np.clip(1 - u**2, 0, None) ** 1.5 * (1 + 0.05 * bump[i0:i1, j0:j1])  # C1 at the rim: bounded slope
        sub = coral[i0:i1, j0:j1]
        win = dome > sub
        sub[win] = dome[win]
        coral_id[i0:i1, j0:j1][win] = k
    h += coral
    flat = smoothstep((R - 0.35) / max(cfg.tag_clear_radius_m - 0.35, 0.05))
    h = h * flat
    h = cv2.GaussianBlur(h.astype(np.float32), (0, 0), 1.2)  # finite slopes at coral edges
    h -= h[n // 2, n // 2]
    gy, gx = np.gradient(h, tx)
    grad = np.stack([gx, gy], axis=-1).astype(np.float32)
    g_inf = np.maximum(np.abs(gx), np.abs(gy)).astype(np.float32)
    slope = float(g_inf.max()) * 1.05 + 1e-3
    reach_m = 0.25
    r_px = int(np.ceil(reach_m / tx)) + 2  # +2 texels: bilinear support
    slope_local = cv2.dilate(g_inf, np.ones((2 * r_px + 1, 2 * r_px + 1), np.uint8)) * 1.05 + 1e-3

    # --- albedo (linear sRGB), multi-scale ------------------------------------------------
    fine = fractal(rng, n, tx, [0.03, 0.01], [1.0, 0.6])
    mid = fractal(rng, n, tx, [0.4, 0.12], [1.0, 0.7])
    low = fractal(rng, n, tx, [3.0], [1.0])
    tex_gain = 1 - 0.9 * patch  # texture-less sand patches
    sand = np.array([0.52, 0.46, 0.34], np.float32)
    alb = sand * (1 + tex_gain * (0.18 * mid + 0.12 * fine) + 0.10 * low)[..., None]
    # pebbles / urchins: sparse dark and light dots (strong point features)
    dots = fractal(rng, n, tx, [0.03], [1.0])
    alb *= (1 - 0.6 * tex_gain * smoothstep((dots - 2.6) / 0.4))[..., None]
    alb += (0.25 * tex_gain * smoothstep((-dots - 2.8) / 0.3))[..., None]
    # seagrass: green streaks
    streak = _octave(rng, n, 0.5 / tx)
    streak_fine = cv2.resize(rng.standard_normal((n // 2 + 1, max(n // 40, 4))).astype(np.float32), (n, n), interpolation=cv2.INTER_LINEAR)
    g_col = np.array([0.10, 0.22, 0.07], np.float32) * (1 + 0.35 * streak_fine + 0.15 * streak)[..., None]
    alb = alb * (1 - grass[..., None]) + g_col * grass[..., None]
    # corals: one colour per head, polyp texture
    palette = np.array([[0.30, 0.10, 0.35], [0.60, 0.30, 0.10], [0.35, 0.25, 0.12], [0.40, 0.45, 0.12],
                        [0.62, 0.25, 0.30], [0.25, 0.30, 0.35], [0.55, 0.50, 0.20]], np.float32)
    if n_heads:
        cols = palette[rng.integers(0, len(palette), n_heads)] * rng.uniform(0.7, 1.2, (n_heads, 1)).astype(np.float32)
        # polyps / corallites: a warped cell pattern at ~4 cm, plus blotches at ~15 cm
        warp = 0.02 * fractal(rng, n, tx, [0.08], [1.0])
        cells = np.abs(np.sin((X + warp) * 2 * np.pi / 0.045) * np.sin((Y - warp) * 2 * np.pi / 0.045)) ** 0.5
        blotch = fractal(rng, n, tx, [0.15, 0.06], [1.0, 0.5])
        polyp = 0.55 + 0.45 * cells + 0.12 * fine + 0.15 * blotch
        cmask = smoothstep((coral - 0.02) / 0.05) * (coral_id >= 0)
        rel = np.clip(coral / max(cfg.coral_max_height_m, 1e-3), 0, 1)  # tops lighter than flanks
        ccol = cols[np.clip(coral_id, 0, None)] * (polyp * (0.75 + 0.35 * rel))[..., None]
        alb = alb * (1 - cmask[..., None]) + ccol * cmask[..., None]
    # baked shading: ambient occlusion (cavities darker) and a soft sun from above
    ao = np.clip(1 - 2.0 * (cv2.GaussianBlur(h, (0, 0), 0.25 / tx) - h), 0.35, 1.0)
    nz = 1 / np.sqrt(1 + gx**2 + gy**2)
    sun = np.array([0.25, 0.15, 0.95]) / np.linalg.norm([0.25, 0.15, 0.95])
    lambert = np.clip((-gx * sun[0] - gy * sun[1] + sun[2]) * nz, 0, 1)
    shade = ao * (0.45 + 0.55 * lambert)
    alb = np.clip(alb * shade[..., None], 0.005, 1.0).astype(np.float32)

    tag_rgba, tag_half = tag_bitmap(lm, cfg.tag_margin_cells, tag_px_per_cell)
    s = lm.size_m / 2
    corners = np.array([[-s, s, 0], [s, s, 0], [s, -s, 0], [-s, -s, 0]], np.float64)  # TL TR BR BL
    return Scene(E, tx, h.astype(np.float32), grad, alb, float(h.min()), float(h.max()), slope,
                 slope_local, np.ascontiguousarray(np.stack([h.astype(np.float32), slope_local], -1)),
                 reach_m, tag_rgba, tag_half, corners)


def sample_height(scene: Scene, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear seafloor height at world (x, y), any shape (float32 precision)."""
    shp = np.shape(x)
    u = ((np.ravel(x) + scene.extent_m) / scene.texel_m).astype(np.float32)
    v = ((np.ravel(y) + scene.extent_m) / scene.texel_m).astype(np.float32)
    w = 4096
    m = len(u)
    rows = max(1, -(-m // w))
    pu = np.zeros(rows * w, np.float32)
    pv = np.zeros(rows * w, np.float32)
    pu[:m], pv[:m] = u, v
    out = cv2.remap(scene.height_m, pu.reshape(rows, w), pv.reshape(rows, w), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return out.ravel()[:m].reshape(shp).astype(np.float64)
