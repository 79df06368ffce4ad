"""RAW formats by their bytes, not their extension, and LibRaw's camera matrix as fallback.

The real non-DNG RAW: ../shared/data/raw/RAW_KODAK_DC50.KDC (see its README: LibRaw decodes
it, rgb_xyz_matrix all zeros, camera_whitebalance [1, 1, 1, 1]).
"""
from __future__ import annotations

import dataclasses
import shutil
import time

import numpy as np
import pytest

from conftest import ROOT
from stages import develop as dev
from storage.errors import SurveyError
from storage.survey import probe_image, read_survey
from survey_factory import make_survey

KDC = ROOT.parent / "shared" / "data" / "raw" / "RAW_KODAK_DC50.KDC"
needs_kdc = pytest.mark.skipif(not KDC.is_file(), reason=f"{KDC} absent (a checkout without ../shared)")


def _chromaticity(x: np.ndarray) -> np.ndarray:
    """[N, 3] linear RGB -> [N, 3] r, g, b / (r + g + b): colour without brightness."""
    return x / x.sum(axis=1, keepdims=True)


@needs_kdc
@pytest.mark.parametrize("name", ["100.KDC", "100.kdc", "100.bin", "100"])
def test_kdc_develops_whatever_its_extension(name):
    """LibRaw decides, not a list of extensions: the DC50 develops under any name."""
    d = dev.develop_bytes(KDC.read_bytes(), name, dev.DevelopSection())
    assert d.source == "raw" and d.srgb8.shape == (512, 768, 3)
    assert d.matrix_source == "libraw_rgb_cam"


@needs_kdc
def test_kdc_colour_matches_libraw_postprocess():
    """Our linear develop of the DC50 vs LibRaw's own postprocess(), in chromaticity.

    Same white balance on both sides: fixed gains 1 = LibRaw's daylight multipliers for this
    camera (asserted), so only the colour matrix can differ. Pixels where any channel is
    below 2 % or above 95 % on either side are left out (clipping changes chromaticity).

    Measured (LibRaw 0.22, rawpy 0.28): against the linear 16-bit postprocess, per-pixel
    chromaticity |Δ| median 5.4e-6, p99 5.7e-5 (16-bit rounding of LibRaw's integer
    pipeline); the identity fallback gives median 0.037, p99 0.14. Against the default 8-bit
    postprocess() (BT.709 gamma, auto-bright; linearised with the BT.709 inverse): median
    7.2e-4, p99 3.3e-3 (8-bit steps and LibRaw's own curve constants); identity 0.036.
    Tolerances: 10x the measured with LibRaw's camera matrix, still 10x below identity's."""
    import rawpy

    data = KDC.read_bytes()
    cam = dev.decode_raw(data, KDC.name)
    assert cam.cam_xyz is None and cam.matrix_source == "libraw_rgb_cam"
    assert np.allclose(cam.rgb_cam.sum(axis=1), 1.0)       # a white-balanced neutral stays neutral
    cfg = dev.DevelopSection(white_balance="fixed", fixed_gains=(1.0, 1.0, 1.0))
    ours = dev.develop_camera_rgb(cam, cfg).linear.reshape(-1, 3).astype(np.float64)
    ident = dev.develop_camera_rgb(dataclasses.replace(cam, rgb_cam=None), cfg).linear.reshape(-1, 3).astype(np.float64)
    with rawpy.imread(str(KDC)) as r:
        assert np.allclose(np.asarray(r.daylight_whitebalance)[:3], 1.0)
        lin = r.postprocess(gamma=(1, 1), no_auto_bright=True, output_bps=16).reshape(-1, 3) / 65535.0
    with rawpy.imread(str(KDC)) as r:
        v = r.postprocess().reshape(-1, 3) / 255.0
    # BT.709 inverse (ITU-R BT.709-6 item 1.2), LibRaw's default gamma=(1/2.222, 4.5)
    default = np.where(v < 0.081, v / 4.5, ((v + 0.099) / 1.099) ** (1 / 0.45))

    def ok(x, lo=0.02, hi=0.95):
        return (x.min(axis=1) > lo) & (x.max(axis=1) < hi)

    def delta(x, ref, keep):
        d = np.abs(_chromaticity(x[keep]) - _chromaticity(ref[keep]))
        return float(np.median(d)), float(np.percentile(d, 99))

    k_lin = ok(ours) & ok(lin)
    k_def = ok(ours) & ok(lin) & ok(v, 0.05, 0.98)
    assert k_lin.mean() > 0.8 and k_def.mean() > 0.5
    med, p99 = delta(ours, lin, k_lin)
    med_i, p99_i = delta(ident, lin, k_lin)
    med_d, p99_d = delta(ours, default, k_def)
    med_di, _ = delta(ident, default, k_def)
    print(f"DC50 chromaticity |d| vs linear postprocess: median {med:.2e} p99 {p99:.2e} "
          f"(identity {med_i:.2e} / {p99_i:.2e}); vs default postprocess(): median {med_d:.2e} "
          f"p99 {p99_d:.2e} (identity {med_di:.2e})")
    assert med < 1e-4 and p99 < 1e-3
    assert med_d < 1e-2 and p99_d < 3e-2
    assert med_i > 2e-2                                     # the check can tell a grey, flat develop
    # saturation (mean distance from grey in chromaticity) is LibRaw's, not the identity's
    sat = lambda x: float(np.abs(_chromaticity(x[k_lin]) - 1 / 3).sum(axis=1).mean())  # noqa: E731
    assert abs(sat(ours) - sat(lin)) < 0.01 * sat(lin) and sat(ident) < 0.5 * sat(lin)


def test_identity_only_when_libraw_has_no_matrix():
    """A frame with no colour spread (all grey) cannot give LibRaw's matrix: identity, said so."""
    class _Grey:
        def postprocess(self, **kw):
            return np.full((40, 40, 3), 20000, np.uint16)

    assert dev.libraw_rgb_cam(_Grey()) is None
    cam = dev.CameraRGB(np.full((4, 4, 3), 0.5, np.float32), None, None, "identity")
    assert np.array_equal(cam.srgb_from_camera(), np.eye(3))


def test_nothing_reads_it_names_the_file():
    with pytest.raises(dev.BadFrame) as e:
        dev.develop_bytes(b"not an image at all", "123.kdc", dev.DevelopSection())
    assert e.value.name == "123.kdc" and "no reader can decode it" in e.value.reason
    assert "LibRaw cannot decode it" in e.value.reason and "OpenCV cannot decode it" in e.value.reason
    assert "123.kdc" in str(e.value)


@needs_kdc
def test_survey_lists_kdc_and_refuses_what_nothing_reads(tmp_path):
    root = make_survey(tmp_path / "s", frames=2)
    shutil.copy(KDC, root / "images" / "2000000000.KDC")
    shutil.copy(KDC, root / "images" / "2100000000.raw_from_camera")
    s = read_survey(root)
    assert {f.path.name for f in s.frames} >= {"2000000000.KDC", "2100000000.raw_from_camera"}
    (root / "images" / "2200000000.txt").write_text("notes from the dive\n")
    with pytest.raises(SurveyError) as e:
        read_survey(root)
    (bad,) = [p for p in e.value.problems if "2200000000.txt" in p]
    assert "no reader can read it" in bad and "LibRaw" in bad and "OpenCV" in bad


@needs_kdc
def test_survey_probe_reads_headers_only(tmp_path):
    """Validation never decodes pixels: a KDC cut after its headers still probes as a RAW
    (decoding it fails), and probing is a small fraction of a develop."""
    data = KDC.read_bytes()
    cut = tmp_path / "1.kdc"
    cut.write_bytes(data[: len(data) // 3])
    assert probe_image(cut).kind == "raw"
    with pytest.raises(dev.BadFrame, match="LibRaw cannot decode"):
        dev.develop_bytes(cut.read_bytes(), cut.name, dev.DevelopSection())
    whole = tmp_path / "2.kdc"
    whole.write_bytes(data)
    t0 = time.perf_counter()
    for _ in range(20):
        assert probe_image(whole).kind == "raw"
    probe_s = (time.perf_counter() - t0) / 20
    t0 = time.perf_counter()
    dev.develop_bytes(data, whole.name, dev.DevelopSection())
    develop_s = time.perf_counter() - t0
    print(f"probe {probe_s * 1e3:.2f} ms, develop {develop_s * 1e3:.0f} ms")
    assert probe_s < 0.1 * develop_s


def test_survey_probe_kinds(tmp_path):
    import cv2

    cv2.imwrite(str(tmp_path / "1.png"), np.zeros((8, 8, 3), np.uint8))
    cv2.imwrite(str(tmp_path / "2.jpeg"), np.zeros((8, 8, 3), np.uint8))
    (tmp_path / "3.dng").write_bytes(b"")
    (tmp_path / "4.png").write_bytes(b"garbage")
    assert [probe_image(tmp_path / n).kind for n in ("1.png", "2.jpeg", "3.dng", "4.png")] == \
        ["developed", "developed", "empty", None]


@needs_kdc
def test_kdc_survey_develops_through_the_nodes(tmp_path):
    """A survey of KDC frames (a new user's camera) through ingest and the develop nodes: every
    frame develops, and the aggregate's figures say which colour matrix was used."""
    from flows.config import IngestSection
    from flows.nodes.imaging import develop_aggregate, develop_frame, frame_plan
    from flows.nodes.ingest import ingest
    from flows.runs import new_run

    root = make_survey(tmp_path / "s", frames=2)
    for i in range(2):
        shutil.copy(KDC, root / "images" / f"{3000000000 + i * 333333333}.KDC")
    ctx = new_run(tmp_path / "work", "{}", ["ingest", "develop"], ["test"])
    ing = ingest.run(ctx, IngestSection(), survey=root)
    plan = frame_plan(ing)
    cfg = dev.DevelopSection()
    frames = [develop_frame.run(ctx, cfg, item=n, frame=p, ext=e) for n, p, e in zip(plan.names, plan.paths, plan.exts)]
    agg = develop_aggregate.run(ctx, cfg, ingest=ing, frames=frames).figures
    assert agg["frames_ok"] == 4 and agg["frames_failed"] == 0
    assert agg["matrices"] == {"libraw_rgb_cam": 2}
    assert sorted(m.figures["source"] for m in frames) == ["developed", "developed", "raw", "raw"]
