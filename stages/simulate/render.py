"""Ray casting of the heightfield and underwater image formation (no Gaussian renderer).

Intersection: Lipschitz-safe ray marching (Hart 1996, "Sphere tracing", applied to a
heightfield with slope bound L: step = f / (|d_z| + L |d_xy|_1) never crosses the first
hit), then Newton steps on f(t) = z_ray(t) - h(xy_ray(t)). All heightfield lookups are
bilinear ``cv2.remap`` calls, so a 0.5 MP frame costs a few tens of milliseconds.

Image formation (Akkaynak & Treibitz 2018, "A revised underwater image formation model",
CVPR, eq. 1 with range-dependent coefficients taken constant):
    I_c = J_c exp(-beta^D_c rho) + B^inf_c (1 - exp(-beta^B_c rho)),
rho = range along the line of sight, J_c = albedo_c * E_c (light on the seafloor: sunlight
colour x caustics x lamp pattern). Vignetting: cos^4 law (e.g. Szeliski, Computer Vision,
§2.2.3), blended by ``vignetting``.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .config import DifficultyConfig, WaterConfig
from .scene import Scene

_SAFE_STEPS = 40
_NEWTON_STEPS = 3
_TOL_M = 1e-3


def _remap(img: np.ndarray, u: np.ndarray, v: np.ndarray, border=cv2.BORDER_REPLICATE, value=0.0) -> np.ndarray:
    return cv2.remap(img, u.astype(np.float32, copy=False), v.astype(np.float32, copy=False), cv2.INTER_LINEAR,
                     borderMode=border, borderValue=value)


def cast(scene: Scene, origin: np.ndarray, dirs: np.ndarray, coarse: int = 4) -> np.ndarray:
    """Range [H, W] (m, NaN = no hit) of rays ``origin`` [3] or [H, W, 3] + t * dirs [H, W, 3] (unit, world).

    Safe step from t: with L = max(|h_x|, |h_y|) over the square of half size ``reach_m``
    around the current point, |h(p + s d) - h(p)| <= L s (|d_x| + |d_y|) while the step
    stays in that square, so t += min(f / (|d_z| + L (|d_x| + |d_y|)), reach / max(|d_x|, |d_y|))
    never passes the first intersection. A 1/``coarse`` resolution pass first gives each ray
    a start just short of its neighbours' hits (rays that start below the floor restart
    from the top), so the full-resolution pass needs only a few steps.
    """
    o = np.broadcast_to(np.asarray(origin, np.float64), dirs.shape)
    ox, oy, oz = (np.ascontiguousarray(o[..., i], dtype=np.float32) for i in range(3))
    dx, dy, dz = (np.ascontiguousarray(dirs[..., i], dtype=np.float32) for i in range(3))
    down = dz < -1e-3
    dzs = np.where(down, dz, -1e-3).astype(np.float32)
    t_top = np.maximum((oz - scene.h_max) / -dzs, 0).astype(np.float32)
    t_far = ((oz - scene.h_min) / -dzs + 0.01).astype(np.float32)
    inv_tx = np.float32(1.0 / scene.texel_m)
    E = np.float32(scene.extent_m)
    adxy = np.abs(dx) + np.abs(dy)
    max_step = (np.float32(scene.reach_m) / np.maximum(np.maximum(np.abs(dx), np.abs(dy)), 1e-6)).astype(np.float32)
    u0, v0 = (ox + E) * inv_tx, (oy + E) * inv_tx
    du, dv = dx * inv_tx, dy * inv_tx

    def f_at(t, hs=False):
        u = u0 + t * du
        v = v0 + t * dv
        if hs:
            m = _remap(scene.height_slope, u, v)
            return oz + t * dz - m[..., 0], m[..., 1], u, v
        return oz + t * dz - _remap(scene.height_m, u, v), u, v

    t = t_top
    H, W = dirs.shape[:2]
    if coarse > 1 and H >= 8 * coarse and W >= 8 * coarse:
        sub = (slice(None, None, coarse), slice(None, None, coarse))
        tc = cast(scene, o[sub], dirs[sub], coarse=1)
        tc = np.where(np.isfinite(tc), tc, t_far[sub]).astype(np.float32)
        tc = cv2.erode(tc, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_REPLICATE)
        tc = np.repeat(np.repeat(tc, coarse, 0), coarse, 1)[:H, :W]
        t = np.maximum(t_top, tc - np.float32(0.08))
        f, _, _ = f_at(t)
        t = np.where(f >= 0, t, t_top)  # started below the floor: restart from the top
    tol_count = max(1, int(1e-3 * t.size))
    for i in range(_SAFE_STEPS):
        f, L, u, v = f_at(t, hs=True)
        t = np.minimum(t + np.minimum(np.maximum(f, 0) / (-dzs + L * adxy), max_step), t_far)
        if i % 2 == 1 and np.count_nonzero((f > _TOL_M * 5) & (t < t_far)) < tol_count:
            break
    for _ in range(_NEWTON_STEPS):
        f, u, v = f_at(t)
        g = _remap(scene.grad, u, v)
        fp = dz - g[..., 0] * dx - g[..., 1] * dy  # df/dt
        step = np.where(fp < -1e-3, -f / np.minimum(fp, -1e-3), 0.0)
        t = np.clip(t + np.clip(step, -0.05, 0.05), 0, t_far)
    f, _, _ = f_at(t)
    hit = down & (t < t_far - 0.005) & (np.abs(f) < 0.02)
    return np.where(hit, t, np.nan).astype(np.float32)


@dataclass(frozen=True)
class Lighting:
    """Per-frame light state (drawn once per frame from the difficulty knobs)."""

    gain: float  # flicker multiplier of all light
    caustic_phase: np.ndarray  # [2, 3] rad phases of the two caustic layers
    time_s: float  # [s] drives the caustic drift


def _caustic_layers(x, y, t, scale, phase):
    """Two drifting sums of three plane waves; caustic light concentrates along their zero
    sets, giving a cell network (the usual real-time approximation, e.g. GPU Gems ch. 2)."""
    out = []
    for layer, (sc, speed) in enumerate(((scale, 0.6), (scale * 1.73, -0.4))):
        k = 2 * np.pi / sc
        # domain warp breaks the lattice's regularity (slow, world-fixed, drifting)
        xw = x + 0.3 * sc * np.sin(k * y / 3.1 + 0.05 * t + phase[layer, 0])
        yw = y + 0.3 * sc * np.sin(k * x / 2.7 - 0.04 * t + phase[layer, 1])
        s = np.zeros_like(x)
        for i in range(3):
            a = 0.3 + 2 * np.pi * i / 3 + 0.9 * layer + 0.15 * i * i
            s += np.cos(k * (xw * np.cos(a) + yw * np.sin(a)) + speed * t * k * 0.1 + phase[layer, i])
        out.append(np.exp(-(s / 0.7) ** 2))
    return out


_rs = np.random.default_rng(12345)
_CAUSTIC_MEAN = float(np.mean(_caustic_layers(_rs.uniform(-50, 50, 200000), _rs.uniform(-50, 50, 200000), 0.0, 1.0,
                                              np.zeros((2, 3)))))  # normaliser: mean of one layer


def caustics(diff: DifficultyConfig, light: Lighting, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Moving caustic network, a function of world position and time only; mean ~1."""
    if diff.caustics <= 0:
        return np.ones_like(x)
    l1, l2 = _caustic_layers(x, y, light.time_s, diff.caustic_scale_m, light.caustic_phase)
    c = 0.5 * (l1 + l2) / _CAUSTIC_MEAN
    return ((1 - diff.caustics) + diff.caustics * c).astype(np.float32)


def shade(scene: Scene, water: WaterConfig, diff: DifficultyConfig, light: Lighting,
          origin: np.ndarray, dirs_w: np.ndarray, rays_cam: np.ndarray, range_m: np.ndarray) -> np.ndarray:
    """Linear sRGB radiance [H, W, 3] reaching the lens (before exposure)."""
    hit = np.isfinite(range_m)
    r = np.where(hit, range_m, 50.0).astype(np.float32)
    px = (origin[0] + r * dirs_w[..., 0]).astype(np.float32)
    py = (origin[1] + r * dirs_w[..., 1]).astype(np.float32)
    E = scene.extent_m
    u, v = (px + E) / scene.texel_m, (py + E) / scene.texel_m
    alb = _remap(scene.albedo, u, v)
    M = scene.tag_rgba.shape[0]
    th = scene.tag_extent_m
    tu = (px + th) / (2 * th) * M - 0.5
    tv = (th - py) / (2 * th) * M - 0.5  # tag rows run towards -y (bitmap top = +y)
    tag = _remap(scene.tag_rgba, tu, tv, cv2.BORDER_CONSTANT, (0, 0, 0, 0))
    alb = alb * (1 - tag[..., 3:]) + tag[..., :3]
    Ec = np.asarray(water.illuminant_rgb, np.float32) * light.gain
    light_map = caustics(diff, light, px, py)
    if diff.light_falloff > 0:  # off-axis lamp hot spot, a function of the ray (same in every view)
        d0 = np.array([0.3, -0.2, 1.0]) / np.linalg.norm([0.3, -0.2, 1.0])
        cosang = np.clip(rays_cam @ d0, -1, 1)
        light_map = light_map * ((1 - diff.light_falloff) + diff.light_falloff * 1.6 * np.exp(-(1 - cosang) / 0.12))
    J = alb * Ec * light_map[..., None]
    bD = np.asarray(water.attenuation_per_m, np.float32) * diff.turbidity
    bB = np.asarray(water.backscatter_per_m, np.float32) * diff.turbidity
    Binf = np.asarray(water.veiling_rgb, np.float32) * light.gain
    rr = r[..., None]
    I = J * np.exp(-bD * rr) + Binf * (1 - np.exp(-bB * rr))
    I = np.where(hit[..., None], I, Binf)
    return I.astype(np.float32)


def vignette(rays_cam: np.ndarray, strength: float) -> np.ndarray:
    """[H, W] cos^4 falloff of the ray angle, blended by strength."""
    c = np.clip(rays_cam[..., 2], 0, 1)
    return (1 - strength * (1 - c**4)).astype(np.float32)


def motion_blur(img: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Average ``img`` [H, W, C] along each pixel's image motion ``d`` [H, W, 2] px over the exposure.

    A gather approximation of integrating the frame over the exposure (Potmesil &
    Chakravarty 1983 post-process blur): sample n points on the segment centred on the pixel.
    """
    d = np.where(np.isfinite(d), d, 0)
    n = int(np.clip(np.ceil(np.percentile(np.linalg.norm(d, axis=-1), 99)) + 1, 1, 15))
    if n <= 1:
        return img
    H, W = img.shape[:2]
    gu, gv = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    acc = np.zeros_like(img)
    for s in np.linspace(-0.5, 0.5, n):
        acc += _remap(img, gu + s * d[..., 0], gv + s * d[..., 1])
    return acc / n


def defocus_sigma_px(depth_m: np.ndarray, aperture_m: float, fx_px: float, focus_m: float) -> np.ndarray:
    """[H, W] Gaussian sigma [px] of the thin-lens defocus blur at z-depth ``depth_m`` [H, W].

    Circle of confusion (Potmesil & Chakravarty 1981, "A lens and aperture camera model for
    synthetic image generation", SIGGRAPH): c = A f |z - z_f| / (z (z_f - f)) on the sensor; with
    f << z_f and f / pixel pitch = fx, its diameter is c_px = A fx |1/z - 1/z_f|. A uniform disk of
    diameter c has the second moment of a Gaussian of sigma = c / 4. NaN depth (no hit): the far limit."""
    inv_z = np.where(np.isfinite(depth_m) & (depth_m > 0), 1.0 / np.maximum(depth_m, 1e-3), 0.0)
    return (aperture_m * fx_px * np.abs(inv_z - 1.0 / focus_m) / 4.0).astype(np.float32)


def defocus_blur(img: np.ndarray, sigma_px: np.ndarray) -> np.ndarray:
    """Spatially varying Gaussian blur of ``img`` [H, W, C] by ``sigma_px`` [H, W]: layered
    depth of field (the image blurred at a ladder of sigmas, each pixel blended linearly between
    the two layers around its own sigma; cf. Kraus & Strengert 2007, "Depth-of-field rendering by
    pyramidal image processing", Eurographics). Ladder: 0, 0.25, 0.5, 1, 1.5, 2, 3, 4, 6, 8 px."""
    ladder = np.array([0.0, 0.25, 0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0], np.float32)
    s = np.clip(sigma_px, 0, ladder[-1])
    hi_k = int(np.searchsorted(ladder, float(s.max()), side="left"))
    if hi_k == 0:
        return img
    layers = [img] + [cv2.GaussianBlur(img, (0, 0), float(sg)) for sg in ladder[1:hi_k + 1]]
    k = np.clip(np.searchsorted(ladder, s, side="right") - 1, 0, hi_k - 1)   # [H, W] lower layer
    w = ((s - ladder[k]) / (ladder[k + 1] - ladder[k]))[..., None]          # [H, W, 1] weight of the upper
    out = np.zeros_like(img)
    for j in range(hi_k):
        m = (k == j)[..., None]
        out += np.where(m, (1 - w) * layers[j] + w * layers[j + 1], 0)
    return out.astype(img.dtype)


def cast_reference(scene: Scene, origin: np.ndarray, dirs: np.ndarray, step_m: float = 0.002) -> np.ndarray:
    """Slow reference of :func:`cast`: fixed 2 mm steps from the top plane, then bisection.

    Same bilinear heightfield (cv2.remap); used by the tests only.
    """
    d = dirs.reshape(-1, 3).astype(np.float64)
    o = np.broadcast_to(np.asarray(origin, np.float64), dirs.shape).reshape(-1, 3)
    E, inv = scene.extent_m, 1.0 / scene.texel_m

    def f(t):
        p = o + t[:, None] * d
        h = _remap(scene.height_m, ((p[:, 0] + E) * inv)[None], ((p[:, 1] + E) * inv)[None])[0]
        return p[:, 2] - h

    t0 = np.maximum((o[:, 2] - scene.h_max) / -d[:, 2], 0)
    t1 = (o[:, 2] - scene.h_min) / -d[:, 2] + 0.01
    out = np.full(len(d), np.nan)
    lo = t0.copy()
    active = np.ones(len(d), bool)
    for _ in range(int(np.ceil((t1 - t0).max() / step_m)) + 1):
        hi = np.minimum(lo + step_m, t1)
        below = active & (f(hi) < 0)
        for _ in range(30):  # bisection on [lo, hi] for the rays that crossed
            mid = 0.5 * (lo + hi)
            fm = f(mid)
            hi = np.where(below & (fm < 0), mid, hi)
            lo = np.where(below & (fm >= 0), mid, lo)
        out[below] = hi[below]
        active &= ~below
        lo = np.where(active, hi, lo)
        if not active.any():
            break
    return out.reshape(dirs.shape[:-1]).astype(np.float32)
