"""Pure-PyTorch tiled rasteriser: the autograd oracle for the fast backends.

Model: 3D Gaussian Splatting (Kerbl et al., SIGGRAPH 2023) restricted to isotropic
Gaussians, following the reference CUDA code (graphdeco-inria/diff-gaussian-rasterization,
cuda_rasterizer/forward.cu) and gsplat's conventions (nerfstudio-project/gsplat,
gsplat/cuda/_torch_impl.py: _persp_proj, _fully_fused_projection).

Gradient convention at the alpha clamp: alpha = min(0.99, o G) has zero gradient with
respect to o and G where o G > 0.99 (autograd's derivative of ``clamp``; gsplat does the
same, the 3DGS CUDA backward passes the gradient through). The cpu backend matches this.
"""
from __future__ import annotations



import torch

from .types import (
    ALPHA_MAX,
    ALPHA_MIN,
    EIG_FLOOR,
    FOV_CLAMP,
    LOWPASS,
    SIGMA_EXTENT,
    T_MIN,
    TILE,
    Camera,
    Projected,
)

__all__ = ["project_reference", "rasterize_reference", "tile_rects"]

_CHUNK_ELEMENTS = 1 << 22  # tiles x Gaussians x 256 pixels per chunk, bounds peak memory


def project_reference(
    means: torch.Tensor,  # [N, 3] world
    log_scales: torch.Tensor,  # [N, 1]
    rot_cam_world: torch.Tensor,  # [3, 3]
    t_cam_world: torch.Tensor,  # [3]
    camera: Camera,
) -> Projected:
    """EWA projection of isotropic Gaussians (Zwicker et al. 2002, eq. 31-34;
    Kerbl et al. 2023 eq. 5: Sigma' = J W Sigma W^T J^T)."""
    # Elementwise (not a BLAS matmul) so the cpu kernel can reproduce it bit for bit.
    r = rot_cam_world
    x, y, z = (means[:, 0] * r[i, 0] + means[:, 1] * r[i, 1] + means[:, 2] * r[i, 2]
               + t_cam_world[i] for i in range(3))  # [N] each, camera frame
    in_range = (z >= camera.near) & (z <= camera.far)  # [N]
    zs = torch.where(in_range, z, torch.ones_like(z))
    # FOV clamp of x/z, y/z for the Jacobian (gsplat _persp_proj; 3DGS computeCov2D).
    tan_x, tan_y = 0.5 * camera.width / camera.fx, 0.5 * camera.height / camera.fy
    lim_xp = (camera.width - camera.cx) / camera.fx + FOV_CLAMP * tan_x
    lim_xn = camera.cx / camera.fx + FOV_CLAMP * tan_x
    lim_yp = (camera.height - camera.cy) / camera.fy + FOV_CLAMP * tan_y
    lim_yn = camera.cy / camera.fy + FOV_CLAMP * tan_y
    xz, yz = x / zs, y / zs  # [N]
    a = torch.clamp(xz, -lim_xn, lim_xp)  # [N]
    b = torch.clamp(yz, -lim_yn, lim_yp)  # [N]
    u = camera.fx * xz + camera.cx  # [N] px
    v = camera.fy * yz + camera.cy  # [N] px
    # Isotropic Sigma = s^2 I is rotation invariant, so J W s^2 I W^T J^T = s^2 J J^T with
    # J = [[fx/z, 0, -fx a/z], [0, fy/z, -fy b/z]] (perspective Jacobian, EWA eq. 29).
    k = torch.exp(2.0 * log_scales[:, 0]) / (zs * zs)  # [N] s^2 / z^2
    sxx = k * camera.fx**2 * (1.0 + a * a) + LOWPASS  # [N] 0.3 px low-pass dilation
    sxy = k * camera.fx * camera.fy * a * b  # [N]
    syy = k * camera.fy**2 * (1.0 + b * b) + LOWPASS  # [N]
    det = sxx * syy - sxy * sxy  # [N] > 0.09
    conics = torch.stack([syy / det, -sxy / det, sxx / det], dim=-1)  # [N, 3]
    with torch.no_grad():
        mid = 0.5 * (sxx + syy)
        lam = mid + torch.sqrt(torch.clamp(mid * mid - det, min=EIG_FLOOR))
        radii = torch.ceil(SIGMA_EXTENT * torch.sqrt(lam))  # [N] px
        means2d_d = torch.stack([u, v], dim=-1)
        x0, x1, y0, y1 = tile_rects(means2d_d, radii, camera)
        on_screen = (x1 > x0) & (y1 > y0)
        radii = torch.where(in_range & on_screen, radii, torch.zeros_like(radii)).to(torch.int32)
    zero = torch.zeros_like(u)
    means2d = torch.stack([torch.where(in_range, u, zero), torch.where(in_range, v, zero)], -1)
    conics = torch.where(in_range[:, None], conics, torch.zeros_like(conics))
    depths = torch.where(in_range, z, zero)
    return Projected(means2d, conics, depths, radii)


def tile_rects(means2d: torch.Tensor, radii: torch.Tensor, camera: Camera):
    """Tiles touched by the square of half-size ``radii`` around each mean
    (3DGS auxiliary.h getRect; gsplat uses floor / ceil). Returns x0, x1, y0, y1 [N]
    (int64, x1 / y1 exclusive)."""
    tiles_x = (camera.width + TILE - 1) // TILE
    tiles_y = (camera.height + TILE - 1) // TILE
    r = radii.to(means2d.dtype)
    u, v = means2d[:, 0].detach(), means2d[:, 1].detach()
    x0 = torch.clamp(torch.floor((u - r) / TILE), 0, tiles_x).long()
    x1 = torch.clamp(torch.ceil((u + r) / TILE), 0, tiles_x).long()
    y0 = torch.clamp(torch.floor((v - r) / TILE), 0, tiles_y).long()
    y1 = torch.clamp(torch.ceil((v + r) / TILE), 0, tiles_y).long()
    return x0, x1, y0, y1


def _bin(proj: Projected, camera: Camera):
    """(tile, depth)-sorted Gaussian ids and per-tile counts (3DGS duplicateWithKeys +
    radix sort on [tile | depth] keys; here a stable depth sort, then a stable tile sort)."""
    tiles_x = (camera.width + TILE - 1) // TILE
    tiles_y = (camera.height + TILE - 1) // TILE
    vis = torch.nonzero(proj.radii > 0).squeeze(1)  # [V]
    order = vis[torch.sort(proj.depths.detach()[vis], stable=True).indices]  # [V]
    x0, x1, y0, y1 = tile_rects(proj.means2d[order], proj.radii[order], camera)
    wr = x1 - x0
    n = wr * (y1 - y0)  # [V] tiles per Gaussian
    gid = torch.repeat_interleave(order, n)  # [P]
    first = torch.repeat_interleave(torch.cumsum(n, 0) - n, n)
    local = torch.arange(gid.shape[0]) - first
    wrep = torch.repeat_interleave(wr, n)
    tile = (torch.repeat_interleave(y0, n) + local // wrep) * tiles_x + (
        torch.repeat_interleave(x0, n) + local % wrep
    )  # [P]
    perm = torch.sort(tile, stable=True).indices
    counts = torch.bincount(tile, minlength=tiles_x * tiles_y)  # [tiles]
    return gid[perm], counts, tiles_x, tiles_y


def rasterize_reference(
    proj: Projected,
    opacities: torch.Tensor,  # [N] in (0, 1)
    colors: torch.Tensor,  # [N, 3]
    background: torch.Tensor,  # [3]
    camera: Camera,
):
    """Front-to-back alpha compositing per 16x16 tile (Kerbl et al. 2023 eq. 3 and
    sec. 6; forward.cu renderCUDA). Returns color [H, W, 3], depth [H, W], alpha [H, W]."""
    dt = proj.means2d.dtype
    gid, counts, tiles_x, tiles_y = _bin(proj, camera)
    n_tiles = tiles_x * tiles_y
    n = proj.means2d.shape[0]
    # Pad slot n: a Gaussian with zero opacity far away.
    pad = lambda t, val: torch.cat([t, torch.full_like(t[:1], val)], 0)  # noqa: E731
    means2d = pad(proj.means2d, -1e6)
    conics = pad(proj.conics, 1.0)
    opac = pad(opacities, 0.0)
    cols = pad(colors, 0.0)
    depths = pad(proj.depths, 0.0)
    starts = torch.cumsum(counts, 0) - counts
    lane = torch.arange(TILE * TILE)
    out_c, out_d, out_a = [], [], []
    tile0 = 0
    while tile0 < n_tiles:
        tile1, kmax = tile0, 1
        while tile1 < n_tiles:
            k_new = max(kmax, int(counts[tile1]))
            if tile1 > tile0 and (tile1 - tile0 + 1) * k_new * TILE * TILE > _CHUNK_ELEMENTS:
                break
            kmax, tile1 = k_new, tile1 + 1
        tiles = torch.arange(tile0, tile1)  # [Tc]
        ks = torch.arange(kmax)
        slot_ok = ks[None, :] < counts[tiles][:, None]  # [Tc, K]
        pos = torch.clamp(starts[tiles][:, None] + ks[None, :], max=max(gid.shape[0] - 1, 0))
        idx = torch.where(slot_ok, gid[pos] if gid.numel() else torch.full_like(pos, n),
                          torch.full_like(pos, n))  # [Tc, K]
        px = ((tiles % tiles_x)[:, None] * TILE + lane % TILE).to(dt) + 0.5  # [Tc, 256]
        py = ((tiles // tiles_x)[:, None] * TILE + lane // TILE).to(dt) + 0.5  # [Tc, 256]
        c, d, a = _composite(px, py, means2d[idx], conics[idx], opac[idx], cols[idx],
                             depths[idx], background)
        out_c.append(c)
        out_d.append(d)
        out_a.append(a)
        tile0 = tile1
    color = _untile(torch.cat(out_c, 0), tiles_x, tiles_y, camera)
    depth = _untile(torch.cat(out_d, 0)[..., None], tiles_x, tiles_y, camera)[..., 0]
    alpha = _untile(torch.cat(out_a, 0)[..., None], tiles_x, tiles_y, camera)[..., 0]
    return color, depth, alpha


def _composite(px, py, m2, con, opac, cols, z, background):
    """One chunk of tiles: px, py [Tc, P]; m2 [Tc, K, 2]; con [Tc, K, 3]; opac, z [Tc, K];
    cols [Tc, K, 3]. Returns color [Tc, P, 3], depth [Tc, P], alpha [Tc, P]."""
    dx = px[:, None, :] - m2[..., 0:1]  # [Tc, K, P]
    dy = py[:, None, :] - m2[..., 1:2]  # [Tc, K, P]
    q = con[..., 0:1] * dx * dx + 2.0 * con[..., 1:2] * dx * dy + con[..., 2:3] * dy * dy
    alpha = torch.clamp(opac[..., None] * torch.exp(-0.5 * q), max=ALPHA_MAX)  # [Tc, K, P]
    keep = _decisions(q, opac)  # [Tc, K, P] bool: Gaussian composited at the pixel
    alpha = torch.where(keep, alpha, torch.zeros_like(alpha))
    t_incl = torch.cumprod(1.0 - alpha, dim=1)  # [Tc, K, P]
    t_excl = torch.cat([torch.ones_like(t_incl[:, :1]), t_incl[:, :-1]], dim=1)
    w = alpha * t_excl  # [Tc, K, P] blending weights w_i = alpha_i T_i
    t_final = t_incl[:, -1]  # [Tc, P]
    color = torch.einsum("tkp,tkc->tpc", w, cols) + t_final[..., None] * background
    depth = torch.einsum("tkp,tk->tp", w, z)
    return color, depth, w.sum(1)


@torch.no_grad()
def _decisions(q: torch.Tensor, opac: torch.Tensor) -> torch.Tensor:
    """Which Gaussians a pixel composites: alpha >= 1/255, q >= 0 (3DGS skips power > 0),
    and T stays >= 1e-4 (forward.cu renderCUDA). Decided with float32 operations in the
    same order as the C++ kernel (Cephes exp, sequential T product), so that both
    backends take identical discrete decisions on identical inputs; float64 inputs are
    decided in float64. q [Tc, K, P], opac [Tc, K] -> [Tc, K, P] bool."""
    exp = _exp_cephes if q.dtype == torch.float32 else torch.exp
    alpha = torch.clamp(opac[..., None] * exp(-0.5 * q), max=ALPHA_MAX)
    ok = (alpha >= ALPHA_MIN) & (q >= 0.0)  # [Tc, K, P]
    one_minus = 1.0 - alpha
    T = torch.ones_like(q[:, 0])  # [Tc, P]
    done = torch.zeros_like(ok[:, 0])
    for k in range(q.shape[1]):
        okk = ok[:, k] & ~done
        tn = T * one_minus[:, k]
        done |= okk & (tn < T_MIN)  # stop before the Gaussian that brings T under 1e-4
        okk &= ~done
        ok[:, k] = okk
        T = torch.where(okk, tn, T)
    return ok


def _exp_cephes(x: torch.Tensor) -> torch.Tensor:
    """float32 exp, operation for operation the kernel's vexp (csrc/raster_kernel.inc;
    Cephes expf, S. Moshier): used only for the discrete decisions above."""
    x = torch.clamp(x, min=-87.0)
    magic = torch.tensor(12582912.0, dtype=torch.float32)
    t = x * 1.44269504088896341 + magic
    n = t - magic
    ni = t.view(torch.int32) - magic.view(torch.int32)
    r = x - n * 0.693359375
    r = r - n * -2.12194440e-4
    p = torch.full_like(x, 1.9875691500e-4)
    for c in (1.3981999507e-3, 8.3334519073e-3, 4.1665795894e-2, 1.6666665459e-1,
              5.0000001201e-1):
        p = p * r + c
    y = p * (r * r) + r + 1.0
    e = torch.bitwise_left_shift(ni + 127, 23).view(torch.float32)
    return y * e


def _untile(x: torch.Tensor, tiles_x: int, tiles_y: int, camera: Camera) -> torch.Tensor:
    """[tiles, 256, C] -> [H, W, C]."""
    c = x.shape[-1]
    x = x.reshape(tiles_y, tiles_x, TILE, TILE, c).permute(0, 2, 1, 3, 4)
    x = x.reshape(tiles_y * TILE, tiles_x * TILE, c)
    return x[: camera.height, : camera.width]


def pixel_centres(camera: Camera, dtype=torch.float32):
    """Pixel centre coordinates u [H, W], v [H, W] (centre of pixel (i, j) = (i+.5, j+.5))."""
    j, i = torch.meshgrid(
        torch.arange(camera.height, dtype=dtype), torch.arange(camera.width, dtype=dtype),
        indexing="ij",
    )
    return i + 0.5, j + 0.5



