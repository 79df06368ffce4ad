"""cpu backend (C++ kernels, hand-written backward) against the autograd reference.

Tolerances: forward atol 1e-5 (both float32; the only differences are exp() ulps and the
summation order of at most a few hundred blended terms). Gradients: rtol 1e-4 plus
atol = 2e-6 * max|reference gradient| of that tensor: a parameter's gradient is a float32
sum over the pixels and tiles it touches, accumulated in different orders by the two
backends (autograd: per tile chunk; C++: per 4x4 block, then per tile slot), so entries
that cancel to near zero carry an absolute error of ~eps * sqrt(terms) * max|g|.
"""
from __future__ import annotations

import logging
import math

import pytest
import torch

import stages.render.cpu as cpu_mod
from storage.errors import RenderError
from stages.render import Camera, Gaussians, render
from test_render_reference import random_scene


@pytest.fixture(scope="module")
def ext():
    try:
        return cpu_mod.load_extension()
    except RenderError as exc:  # pragma: no cover - a machine without a compiler
        pytest.skip(f"cpu backend unavailable: {exc}")


def _available_isas(ext):
    isas = []
    for isa in ("avx512", "avx2", "generic"):
        if ext.set_isa(isa) == isa:
            isas.append(isa)
    ext.set_isa("auto")
    return isas


def _run(gs, cam, T, bg, backend, delta, weights):
    params = [t.clone().requires_grad_(True) for t in gs]
    d = delta.clone().requires_grad_(True)
    out = render(Gaussians(*params), cam, T, bg, backend=backend, pose_delta=d)
    wc, wd, wa = weights
    loss = (out.color * wc).sum() + (out.depth * wd).sum() + (out.alpha * wa).sum()
    loss.backward()
    grads = {n: p.grad for n, p in zip(("means", "log_scales", "opacity", "colors"), params)}
    grads["pose_delta"] = d.grad
    grads["means2d"] = out.means2d.grad
    return out, grads


CASES = [  # (seed, n, width, height, kwargs)
    (0, 1, 40, 28, {}),
    (1, 60, 40, 28, dict(behind=0.2, huge=0.05)),
    (2, 600, 96, 72, dict(log_scale=(-4.5, -2.0), behind=0.1, huge=0.02)),
    (3, 3000, 160, 90, dict(log_scale=(-5.0, -2.5), behind=0.05, huge=0.003)),
    # > 4096 Gaussians: projection and culling split over threads (chunks not multiples
    # of the 16-lane vectors)
    (4, 5003, 72, 40, dict(log_scale=(-5.0, -3.0), behind=0.05, huge=0.002)),
    # odd image size: partial 4x4 blocks and partial sub-blocks in x and y
    (5, 300, 37, 23, dict(behind=0.1, huge=0.02)),
]


@pytest.mark.parametrize("seed,n,w,h,kw", CASES)
def test_cpu_matches_reference(ext, seed, n, w, h, kw):
    cam = Camera(fx=0.8 * w, fy=0.8 * w, cx=w / 2 + 0.3, cy=h / 2 - 0.2, width=w, height=h)
    gs = random_scene(n, cam, seed, **kw)
    g = torch.Generator().manual_seed(seed + 100)
    weights = (torch.rand(h, w, 3, generator=g), torch.rand(h, w, generator=g),
               torch.rand(h, w, generator=g) - 0.5)
    T = torch.eye(4)
    T[:3, 3] = torch.tensor([0.02, -0.01, 0.03])
    bg = torch.tensor([0.2, 0.6, 0.1])
    delta = torch.tensor([0.01, 0.02, -0.01, 0.01, -0.005, 0.02])
    ref, g_ref = _run(gs, cam, T, bg, "reference", delta, weights)
    for isa in _available_isas(ext):
        ext.set_isa(isa)
        try:
            out, g_cpu = _run(gs, cam, T, bg, "cpu", delta, weights)
        finally:
            ext.set_isa("auto")
        assert out.backend == "cpu"
        assert torch.equal(out.radii, ref.radii), isa
        for name in ("color", "depth", "alpha"):
            torch.testing.assert_close(getattr(out, name), getattr(ref, name), rtol=0,
                                       atol=1e-5, msg=lambda m: f"{isa} {name}: {m}")
        for name, gr in g_ref.items():
            atol = 2e-6 * float(gr.abs().max()) + 1e-12
            torch.testing.assert_close(g_cpu[name], gr, rtol=1e-4, atol=atol,
                                       msg=lambda m: f"{isa} grad {name}: {m}")


def test_cpu_background_gradient_and_partial_outputs(ext):
    cam = Camera(fx=40.0, fy=40.0, cx=24.0, cy=16.0, width=48, height=32)
    gs = random_scene(80, cam, 7)
    grads = {}
    for backend in ("reference", "cpu"):
        bg = torch.tensor([0.3, 0.3, 0.3], requires_grad=True)
        out = render(gs, cam, torch.eye(4), bg, backend=backend)
        out.color.sum().backward()  # depth / alpha unused: their grads are None
        grads[backend] = bg.grad
    torch.testing.assert_close(grads["cpu"], grads["reference"], rtol=1e-5, atol=1e-4)


def test_cpu_pose_gradient_matches_finite_differences(ext):
    # Central differences of the float64 reference render (float32 would drown a small
    # step in rounding noise; a large step crosses the jumps where a pixel leaves a 1/255
    # contour or a 3-sigma tile). A few large Gaussians keep the render smooth over 1e-4.
    cam = Camera(fx=30.0, fy=30.0, cx=24.0, cy=16.0, width=48, height=32)
    target = torch.rand(32, 48, 3, generator=torch.Generator().manual_seed(3))

    def loss(gs, delta, backend):
        dt = gs.means.dtype
        out = render(gs, cam, torch.eye(4, dtype=dt), torch.zeros(3, dtype=dt),
                     backend=backend, pose_delta=delta)
        return ((out.color - target.to(dt)) ** 2).sum()

    d = torch.zeros(6, requires_grad=True)
    loss(random_scene(6, cam, 5, log_scale=(-2.5, -1.8)), d, "cpu").backward()
    gs64 = random_scene(6, cam, 5, log_scale=(-2.5, -1.8), dtype=torch.float64)
    eps = 1e-4
    fd = torch.zeros(6, dtype=torch.float64)
    for k in range(6):
        e = torch.zeros(6, dtype=torch.float64)
        e[k] = eps
        fd[k] = (loss(gs64, e, "reference") - loss(gs64, -e, "reference")) / (2 * eps)
    torch.testing.assert_close(d.grad.double(), fd, rtol=1e-3, atol=1e-3 * float(fd.abs().max()))


def test_cpu_rejects_float64_and_bad_shapes(ext):
    cam = Camera(fx=20.0, fy=20.0, cx=8.0, cy=8.0, width=16, height=16)
    gs = random_scene(5, cam, 0, dtype=torch.float64)
    with pytest.raises(RenderError, match="float32"):
        render(gs, cam, torch.eye(4, dtype=torch.float64), torch.zeros(3, dtype=torch.float64),
               backend="cpu")
    bad = Gaussians(torch.zeros(4, 3), torch.zeros(4), torch.zeros(4, 1), torch.zeros(4, 3))
    with pytest.raises(RenderError, match="log_scales"):
        render(bad, cam, torch.eye(4), torch.zeros(3), backend="cpu")
    with pytest.raises(RenderError, match="unknown render backend 'vulkan'"):
        render(random_scene(2, cam, 0), cam, torch.eye(4), torch.zeros(3), backend="vulkan")


def test_auto_falls_back_to_reference_loudly(monkeypatch, caplog):
    def broken():
        raise OSError("g++: command not found")

    monkeypatch.setattr(cpu_mod, "_load", broken)
    monkeypatch.setattr(cpu_mod, "_ext", None)
    monkeypatch.setattr(cpu_mod, "_ext_error", None)
    cam = Camera(fx=20.0, fy=20.0, cx=8.0, cy=8.0, width=16, height=16)
    gs = random_scene(5, cam, 0)
    with caplog.at_level(logging.WARNING, logger="stages.render"):
        out = render(gs, cam, torch.eye(4), torch.zeros(3), backend="auto")
    assert out.backend == "reference"
    assert any(r.levelno == logging.WARNING and "falling back" in r.getMessage()
               and "g++: command not found" in r.getMessage() for r in caplog.records)
    with pytest.raises(RenderError, match="cannot build the cpu render extension"):
        render(gs, cam, torch.eye(4), torch.zeros(3), backend="cpu")


def test_auto_picks_cpu_when_built(ext):
    cam = Camera(fx=20.0, fy=20.0, cx=8.0, cy=8.0, width=16, height=16)
    out = render(random_scene(5, cam, 0), cam, torch.eye(4), torch.zeros(3), backend="auto")
    assert out.backend == "cpu"


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the no-CUDA error")
def test_gsplat_backend_without_cuda_raises():
    cam = Camera(fx=20.0, fy=20.0, cx=8.0, cy=8.0, width=16, height=16)
    with pytest.raises(RenderError, match="gsplat backend needs CUDA"):
        render(random_scene(5, cam, 0), cam, torch.eye(4), torch.zeros(3), backend="gsplat")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="gsplat backend needs CUDA; none on this machine")
def test_gsplat_matches_cpu(ext):  # pragma: no cover - needs a GPU
    pytest.importorskip("gsplat")
    cam = Camera(fx=128.0, fy=128.0, cx=80.0, cy=45.0, width=160, height=90)
    # Opacities below gsplat's 0.999 clamp and above ours? keep them under 0.99 so both
    # clamps are inactive; gsplat also culls with an opacity-aware radius (exact).
    gs = random_scene(2000, cam, 4, log_scale=(-4.5, -3.0))
    gs = gs._replace(opacity_logits=gs.opacity_logits.clamp(max=4.0))
    bg = torch.tensor([0.1, 0.2, 0.3])
    cpu = render(gs, cam, torch.eye(4), bg, backend="cpu")
    gpu = render(Gaussians(*(t.cuda() for t in gs)), cam, torch.eye(4).cuda(), bg.cuda(),
                 backend="gsplat")
    torch.testing.assert_close(gpu.color.cpu(), cpu.color, rtol=0, atol=2e-3)
    torch.testing.assert_close(gpu.alpha.cpu(), cpu.alpha, rtol=0, atol=2e-3)
    torch.testing.assert_close(gpu.depth.cpu(), cpu.depth, rtol=0, atol=1e-2)


def test_means2d_grad_is_exposed_for_density_control(ext):
    cam = Camera(fx=40.0, fy=40.0, cx=24.0, cy=16.0, width=48, height=32)
    gs = random_scene(50, cam, 2)
    params = [t.clone().requires_grad_(True) for t in gs]
    out = render(Gaussians(*params), cam, torch.eye(4), torch.zeros(3), backend="cpu")
    out.color.mean().backward()
    assert out.means2d.grad is not None and out.means2d.grad.shape == (50, 2)
    assert (out.means2d.grad[~out.visible] == 0).all()
    assert math.isfinite(float(out.means2d.grad.norm()))


def test_malloc_tuning_respects_the_opt_out_and_the_users_own_settings(monkeypatch):
    calls = []

    class FakeExt:
        def tune_malloc(self, mmap_threshold, trim_threshold):
            calls.append((mmap_threshold, trim_threshold))
            return True

    # every MALLOC_*_ of the environment too: distributed's nanny exports MALLOC_TRIM_THRESHOLD_
    # into the process that started a LocalCluster (tests/test_dask.py runs before this file)
    import os

    for var in ("REEFMAP_MALLOC_TUNE", "GLIBC_TUNABLES", *[k for k in os.environ if k.startswith("MALLOC_")]):
        monkeypatch.delenv(var, raising=False)
    assert cpu_mod._tune_malloc(FakeExt()) is True
    assert calls == [(cpu_mod.MALLOC_MMAP_THRESHOLD, cpu_mod.MALLOC_TRIM_THRESHOLD)]
    monkeypatch.setenv("REEFMAP_MALLOC_TUNE", "0")
    assert cpu_mod._tune_malloc(FakeExt()) is False
    monkeypatch.delenv("REEFMAP_MALLOC_TUNE")
    monkeypatch.setenv("GLIBC_TUNABLES", "glibc.malloc.trim_threshold=1")
    assert cpu_mod._tune_malloc(FakeExt()) is False
    monkeypatch.delenv("GLIBC_TUNABLES")
    monkeypatch.setenv("MALLOC_ARENA_MAX_", "2")
    assert cpu_mod._tune_malloc(FakeExt()) is False
    assert len(calls) == 1


def test_real_malloc_tuning_call_succeeds_on_glibc(ext):
    import platform

    if platform.libc_ver()[0] != "glibc":
        pytest.skip("mallopt thresholds are a glibc feature")
    assert ext.tune_malloc(cpu_mod.MALLOC_MMAP_THRESHOLD, cpu_mod.MALLOC_TRIM_THRESHOLD) is True


def test_cpu_renders_an_empty_scene_as_background(ext):
    cam = Camera(fx=30.0, fy=30.0, cx=18.0, cy=11.0, width=37, height=23)
    gs = random_scene(10, cam, 0)
    empty = Gaussians(*(t[:0].clone().requires_grad_(True) for t in gs))
    bg = torch.tensor([0.1, 0.2, 0.3])
    out = render(empty, cam, torch.eye(4), bg, backend="cpu")
    assert torch.equal(out.color, bg.expand(23, 37, 3)) and out.alpha.abs().max() == 0
    out.color.sum().backward()  # no Gaussians: gradients of shape [0, k], no crash
    assert empty.means.grad.shape == (0, 3)


def test_two_checkouts_of_the_same_kernels_share_one_build(monkeypatch, tmp_path):
    """The extension is compiled from a copy of the sources inside its hash-named build
    folder, so the compile commands (which name the source paths) are the same from any
    checkout and a second checkout reuses the build instead of recompiling it."""
    monkeypatch.setenv("REEFMAP_EXT_DIR", str(tmp_path / "ext"))
    staged = []
    for co in ("checkout-a", "checkout-b"):
        csrc = tmp_path / co / "csrc"
        csrc.mkdir(parents=True)
        for name in cpu_mod._SOURCES:
            (csrc / name).write_bytes((cpu_mod._CSRC / name).read_bytes())
        monkeypatch.setattr(cpu_mod, "_CSRC", csrc)
        staged.append(cpu_mod._stage_sources())
    (name_a, build_a, src_a), (name_b, build_b, src_b) = staged
    assert (name_a, build_a, src_a) == (name_b, build_b, src_b)
    assert src_a.parent == build_a and build_a.parent == tmp_path / "ext"
    for name in cpu_mod._SOURCES:
        assert (src_a / name).read_bytes() == (cpu_mod._CSRC / name).read_bytes()
    # unchanged sources are not rewritten (a new mtime would make ninja rebuild)
    mtimes = {n: (src_a / n).stat().st_mtime_ns for n in cpu_mod._SOURCES}
    cpu_mod._stage_sources()
    assert {n: (src_a / n).stat().st_mtime_ns for n in cpu_mod._SOURCES} == mtimes
    # changed kernels get their own module and folder
    (cpu_mod._CSRC / "raster_kernel.inc").write_bytes(b"// edited\n")
    name_c, build_c, src_c = cpu_mod._stage_sources()
    assert name_c != name_a and build_c != build_a
    assert (src_c / "raster_kernel.inc").read_bytes() == b"// edited\n"
    assert not list(src_c.glob(".*.tmp"))
