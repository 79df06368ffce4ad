"""The fast CPU backend: C++ / OpenMP kernels (csrc/) with hand-written backward passes,
wrapped in two autograd Functions (projection, rasterisation) so that ``means2d`` is a
real graph node whose ``.grad`` feeds adaptive density control.

The extension is compiled at first use with ``torch.utils.cpp_extension.load`` into
``$REEFMAP_EXT_DIR`` (default ``~/.cache/reefmap/torch_extensions``) and reused
afterwards, from a copy of the sources in a folder named by their hash (shared by every
checkout of the same kernels). The kernels are compiled for AVX-512, AVX2+FMA and baseline x86-64 in one
binary and chosen at run time (``REEFMAP_RENDER_ISA=auto|avx512|avx2|generic``).
float32 only.

Allocator: on load, glibc's malloc is told to keep freed blocks below 32 MiB for reuse
(``M_MMAP_THRESHOLD`` 32 MiB, ``M_TRIM_THRESHOLD`` 64 MiB) instead of mapping fresh pages
for every buffer of every render step; that cut a 320x180 / 30k training step from 12.6 to
10.2 ms (median, measured). It is process-wide and costs up to 64 MiB of freed memory kept
by the process. ``REEFMAP_MALLOC_TUNE=0`` leaves malloc alone, and so does an explicit
``GLIBC_TUNABLES`` / ``MALLOC_*_`` malloc setting of the user's.
"""
from __future__ import annotations

import hashlib
import logging
import os
import threading
import time
from pathlib import Path

import torch

from storage.errors import RenderError

from .types import Camera, Projected

__all__ = ["load_extension", "built_extension", "project_cpu", "rasterize_cpu", "kernel_isa", "ssim_cpu"]

logger = logging.getLogger(__name__)

_CSRC = Path(__file__).parent / "csrc"
_SOURCES = ("render_cpu.cpp", "raster_kernel.inc", "ssim_cpu.cpp", "cull_cpu.cpp")
# the kernels enter the code fingerprint of every stage that reaches this module (storage/hashing.py)
__fingerprint_files__ = ("csrc/*.cpp", "csrc/*.inc")
_lock = threading.Lock()
_ext = None
_ext_error: RenderError | None = None


def _build_dir() -> Path:
    root = os.environ.get("REEFMAP_EXT_DIR") or str(Path.home() / ".cache/reefmap/torch_extensions")
    return Path(root)


def _stage_sources() -> tuple[str, Path, Path]:
    """The module name, its build folder and a copy of the sources inside it, all named by
    the sources' hash. Compiling the copy, not the checkout's files, keeps ninja's command
    lines (which name the source and include paths) the same for every checkout of the same
    sources, so a second checkout or a worktree reuses the build instead of redoing it
    (measured: 120-186 s per switch when the checkout's own paths were compiled)."""
    blobs = {n: (_CSRC / n).read_bytes() for n in _SOURCES}
    digest = hashlib.sha256()
    for n in _SOURCES:
        digest.update(blobs[n])
    name = f"reefmap_render_cpu_{digest.hexdigest()[:12]}"  # new sources -> new module
    build = _build_dir() / name
    src = build / "src"
    src.mkdir(parents=True, exist_ok=True)
    for n, blob in blobs.items():
        dst = src / n
        if dst.is_file() and dst.read_bytes() == blob:
            continue  # unchanged: keep its mtime, or ninja would rebuild
        tmp = dst.with_name(f".{n}.{os.getpid()}.tmp")
        tmp.write_bytes(blob)
        os.replace(tmp, dst)  # atomic: a concurrent build never reads half a file
    return name, build, src


def _load():
    """Compile (or load the cached build of) the extension. Replaced in tests."""
    from torch.utils import cpp_extension

    name, build, src = _stage_sources()
    os.environ.setdefault("TORCH_EXTENSIONS_DIR", str(_build_dir()))
    t0 = time.perf_counter()
    cpp_extension.load(
        name=name,
        sources=[str(src / n) for n in _SOURCES if n.endswith(".cpp")],
        extra_include_paths=[str(src)],
        # No -march=native and no -ffast-math: wide ISAs only inside the dispatched kernels,
        # exact IEEE semantics (the rounding trick in vexp) and no FMA contraction, so that the
        # kernel's discrete decisions (alpha >= 1/255, T >= 1e-4) are bit-for-bit those of
        # reference._decisions on the same inputs.
        extra_cflags=["-O3", "-fopenmp", "-ffp-contract=off", "-Wno-psabi"],
        extra_ldflags=["-fopenmp"],
        build_directory=str(build),
        verbose=False,
        # the kernels register torch operators (TORCH_LIBRARY), not a pybind11 module: the
        # library is loaded with torch.ops.load_library and its ops are torch.ops.<name>.<op>
        is_python_module=False,
    )
    mod = getattr(torch.ops, name)
    logger.info("cpu render extension %s ready in %.1f s (kernels: %s)", name,
                time.perf_counter() - t0, mod.get_isa())
    return mod


def load_extension():
    """The compiled module; raises RenderError (once built or failed, remembered)."""
    global _ext, _ext_error
    if _ext is not None:
        return _ext
    if _ext_error is not None:
        raise _ext_error
    with _lock:
        if _ext is None and _ext_error is None:
            try:
                mod = _load()
                want = os.environ.get("REEFMAP_RENDER_ISA", "auto")
                mod.set_isa(want)
                _tune_malloc(mod)
                _ext = mod
            except RenderError as exc:
                _ext_error = exc
            except Exception as exc:  # compiler missing, build failure, bad import
                _ext_error = RenderError(
                    f"cannot build the cpu render extension in {_build_dir()} "
                    f"(needs a C++ compiler with OpenMP, e.g. g++): {type(exc).__name__}: "
                    f"{str(exc).strip()[-800:]}"
                )
    if _ext_error is not None:
        raise _ext_error
    return _ext


MALLOC_MMAP_THRESHOLD = 32 << 20  # [B] blocks below this come from the reusable heap
MALLOC_TRIM_THRESHOLD = 64 << 20  # [B] freed heap top kept up to this


def _tune_malloc(mod) -> bool:
    """Raise glibc's mmap/trim thresholds unless the user opted out or set their own."""
    if os.environ.get("REEFMAP_MALLOC_TUNE", "1") == "0":
        return False
    user = ("malloc" in os.environ.get("GLIBC_TUNABLES", "")
            or any(k.startswith("MALLOC_") and k.endswith("_") for k in os.environ))
    if user:
        logger.info("malloc left as set by the environment (GLIBC_TUNABLES / MALLOC_*_)")
        return False
    done = bool(mod.tune_malloc(MALLOC_MMAP_THRESHOLD, MALLOC_TRIM_THRESHOLD))
    if done:
        logger.debug("glibc malloc: mmap threshold %d MiB, trim threshold %d MiB",
                     MALLOC_MMAP_THRESHOLD >> 20, MALLOC_TRIM_THRESHOLD >> 20)
    return done


def built_extension():
    """The compiled module, or None where it cannot be built (no compiler): for callers with a
    torch fallback of their own (stages.splat.losses.ssim, stages.splat.track.local_map)."""
    try:
        return load_extension()
    except RenderError:
        return None


def kernel_isa() -> str:
    """Which kernel variant the cpu backend runs: 'avx512', 'avx2' or 'generic'."""
    return load_extension().get_isa()


def _cam_list(camera: Camera) -> list[float]:
    return [camera.fx, camera.fy, camera.cx, camera.cy, camera.width, camera.height,
            camera.near, camera.far]


def _threads() -> int:
    return max(1, torch.get_num_threads())


def _f32(t: torch.Tensor, name: str) -> torch.Tensor:
    if t.dtype != torch.float32:
        raise RenderError(f"cpu render backend is float32 only; {name} is {t.dtype} "
                          f"(use backend='reference' for float64)")
    if t.device.type != "cpu":
        raise RenderError(f"cpu render backend needs CPU tensors; {name} is on {t.device}")
    return t.contiguous()


class _Project(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means, scale2, rot, trans, camera):
        ext = load_extension()
        cam = _cam_list(camera)
        m2, con, dep, rad = ext.project_forward(means, scale2, rot, trans, cam, _threads())
        ctx.save_for_backward(means, scale2, rot, trans)
        ctx.cam = cam
        ctx.mark_non_differentiable(rad)
        return m2, con, dep, rad

    @staticmethod
    def backward(ctx, g_m2, g_con, g_dep, _g_rad):
        means, scale2, rot, trans = ctx.saved_tensors
        z = lambda g, ref: torch.zeros_like(ref) if g is None else g.contiguous()  # noqa
        g_means, g_ls, g_rot, g_t = load_extension().project_backward(
            means, scale2, rot, trans, ctx.cam, z(g_m2, means[:, :2]),
            z(g_con, means), z(g_dep, means[:, 0]), _threads())
        return g_means, g_ls, g_rot, g_t, None


class _Rasterize(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means2d, conics, opac, colors, depths, radii, background, camera):
        ext = load_extension()
        out = ext.raster_forward(means2d, conics, opac, colors, depths, radii, background,
                                 camera.width, camera.height, _threads())
        color, depth, alpha = out[:3]
        ctx.state = out[3:]  # packed, sorted ids, tile offsets/lists, gmaj, goff, T, last, blocks
        ctx.n = means2d.shape[0]
        ctx.save_for_backward(background)
        ctx.set_materialize_grads(False)  # unused outputs arrive as None (no zero fills)
        return color, depth, alpha

    @staticmethod
    def backward(ctx, g_color, g_depth, g_alpha):
        (background,) = ctx.saved_tensors
        packed, sid, toff, tlist, gmaj, goff, tfin, last, blk, boff = ctx.state
        h, w = tfin.shape
        # An output without a gradient goes in as an empty tensor (read as zeros by the
        # kernel), saving an [H, W] fill per unused output.
        none = torch.empty(0)
        g_color = torch.zeros((h, w, 3)) if g_color is None else g_color.contiguous()
        g_depth = none if g_depth is None else g_depth.contiguous()
        g_alpha = none if g_alpha is None else g_alpha.contiguous()
        g_m2, g_con, g_op, g_col, g_z = load_extension().raster_backward(
            packed, sid, toff, tlist, gmaj, goff, tfin, last, blk, boff, background, g_color,
            g_depth, g_alpha, ctx.n, _threads())
        g_bg = None
        if ctx.needs_input_grad[6]:
            g_bg = (tfin[..., None] * g_color).sum((0, 1))  # d color / d bg = T_final
        ctx.state = None
        return g_m2, g_con, g_op, g_col, g_z, None, g_bg, None


def project_cpu(means, log_scales, rot, trans, camera: Camera) -> Projected:
    """C++ twin of :func:`stages.render.reference.project_reference`."""
    args = [_f32(t, n) for t, n in ((means, "means"), (log_scales, "log_scales"),
                                     (rot, "T_cam_world"), (trans, "T_cam_world"))]
    scale2 = torch.exp(2.0 * args[1][:, 0])  # [N] in torch: same bits as the reference
    m2, con, dep, rad = _Project.apply(args[0], scale2, args[2], args[3], camera)
    return Projected(m2, con, dep, rad)


def rasterize_cpu(proj: Projected, opacities, colors, background, camera: Camera):
    """C++ twin of :func:`stages.render.reference.rasterize_reference`."""
    return _Rasterize.apply(
        _f32(proj.means2d, "means2d"), _f32(proj.conics, "conics"),
        _f32(opacities, "opacities"), _f32(colors, "colors"), _f32(proj.depths, "depths"),
        proj.radii.contiguous(), _f32(background, "background"), camera)


class _SSIM(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, y, window):
        s, mom = load_extension().ssim_forward(x, y, window, _threads())
        ctx.save_for_backward(x, y, window, mom)
        return s

    @staticmethod
    def backward(ctx, g):
        x, y, window, mom = ctx.saved_tensors
        return load_extension().ssim_backward(x, y, window, mom, float(g), _threads()), None, None


def ssim_cpu(x: torch.Tensor, y: torch.Tensor, window: torch.Tensor) -> torch.Tensor:
    """Mean SSIM of two [H, W, 3] float32 images with the 1-D Gaussian ``window`` [K]
    (csrc/ssim_cpu.cpp; differentiable in ``x`` only). H, W >= K."""
    return _SSIM.apply(_f32(x, "ssim x"), _f32(y, "ssim y").detach(), _f32(window, "ssim window"))


def main() -> int:
    """``python -m stages.render.cpu``: build (or find) the extension now, as `make setup`
    does, so the first render does not wait ~15 s for the compiler. Never fails the
    set-up: without a compiler the reference backend is used, and this says so."""
    import sys

    try:
        mod = load_extension()
    except RenderError as exc:
        print(f"WARNING: cpu render backend not built; renders will use the slow reference "
              f"backend. {exc}", file=sys.stderr)
        return 0
    print(f"cpu render backend ready (kernels: {mod.get_isa()}; build cache {_build_dir()})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
