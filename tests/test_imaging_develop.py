"""develop + rectify on synthetic DNGs with known colour, cast and lens distortion."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from stages import develop as dev
from stages import rectify as rect
from test_imaging_synth import (CASTS, camera_block, gain_aligned, psnr, synth_frame,
                                write_bayer_dng)


def test_import_colour_keeps_numpy_print_options():
    before = np.get_printoptions()
    dev._colour_constants.cache_clear()
    dev._colour_constants()
    dev.decode_srgb(np.zeros((2, 2, 3), np.uint8))
    assert np.get_printoptions() == before


def test_srgb_lut_matches_colour_reference():
    """The 16-bit LUT encoder agrees with colour.cctf_encoding on every value within 1 level."""
    x = np.random.default_rng(0).uniform(0, 1, (200, 300, 3)).astype(np.float32)
    x[0, :4, 0] = [0.0, 0.0031308, 1.0, 0.5]  # the IEC 61966-2-1 linear / power breakpoint
    assert np.abs(dev.encode_srgb(x).astype(int) - dev.encode_srgb_reference(x).astype(int)).max() <= 1
    lin = dev.decode_srgb(np.arange(256, dtype=np.uint8).reshape(16, 16)[..., None].repeat(3, 2))
    assert np.array_equal(dev.encode_srgb(lin), np.arange(256, dtype=np.uint8).reshape(16, 16)[..., None].repeat(3, 2))


def test_camera_matrix_maps_neutral_to_white():
    m = dev.srgb_from_camera_matrix(np.array([[1.1, -0.25, -0.1], [-0.35, 1.3, 0.1], [0.05, -0.15, 0.95]]))
    assert np.allclose(m @ np.ones(3), 1.0, atol=1e-9)


def test_decode_is_exact_on_a_flat_field(tmp_path):
    cam = np.ones((32, 48, 3)) * np.array([0.2, 0.4, 0.3])
    p = write_bayer_dng(tmp_path / "f.dng", cam, as_shot_neutral=(0.5, 1.0, 0.75), noise=0.0)
    c = dev.decode_raw(p.read_bytes(), p.name)
    assert np.allclose(c.rgb[4:-4, 4:-4].reshape(-1, 3).mean(0), [0.2, 0.4, 0.3], atol=2e-4)
    assert np.allclose(c.as_shot_gains, [2.0, 1.0, 4 / 3], rtol=1e-3)
    assert c.matrix_source == "dng_color_matrix"


@pytest.mark.parametrize("model", ["opencv", "fisheye"])
def test_develop_rectify_matches_clean_render(tmp_path, model):
    """Developed + rectified frame vs the clean undistorted render it was made from.

    Compared: 8-bit sRGB of the full rectified frame (K = the calibration's) against the
    clean render encoded the same way, on pixels that sample inside the distorted source
    (eroded 2 px). as_shot: direct comparison (the DNG's AsShotNeutral is the true cast).
    gray_world: after a per-channel linear gain fit ("after white balance": gray world
    removes the cast but also tints a scene whose mean is not grey)."""
    rgb, clean, _ = synth_frame(model, 0, seed=3)
    p = write_bayer_dng(tmp_path / "a.dng", rgb, as_shot_neutral=CASTS)
    r = rect.make_rectifier(camera_block(model), rect.RectifySection())
    ref = dev.encode_srgb(clean.astype(np.float32))
    mask = cv2.erode(rect.valid_mask(r).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    assert mask.mean() > 0.9
    out = {}
    for wb in ("as_shot", "gray_world"):
        d = dev.develop_bytes(p.read_bytes(), p.name, dev.DevelopSection(white_balance=wb))
        full = rect.rectify(d.srgb8, r).full
        out[wb] = (psnr(full, ref, mask), psnr(gain_aligned(full, ref, mask), ref, mask))
    print(f"{model}: PSNR as_shot direct {out['as_shot'][0]:.2f} dB, gray_world gain-aligned {out['gray_world'][1]:.2f} dB")
    assert out["as_shot"][0] >= 30.0
    assert out["gray_world"][1] >= 30.0
    # gray world undoes most of the cast: red gain near 1 / 0.35
    gw = dev.develop_bytes(p.read_bytes(), p.name, dev.DevelopSection()).wb_gains
    assert 2.0 < gw[0] < 3.6 and gw[1] == 1.0


def test_fixed_gains_equal_as_shot(tmp_path):
    rgb, _, _ = synth_frame("pinhole", 1, width=160, height=96)
    p = write_bayer_dng(tmp_path / "a.dng", rgb, as_shot_neutral=CASTS)
    a = dev.develop_bytes(p.read_bytes(), p.name, dev.DevelopSection(white_balance="as_shot"))
    b = dev.develop_bytes(p.read_bytes(), p.name,
                          dev.DevelopSection(white_balance="fixed", fixed_gains=tuple(1 / CASTS)))
    assert np.abs(a.srgb8.astype(int) - b.srgb8.astype(int)).max() <= 1


def test_exposure_percentile_hits_target(tmp_path):
    rgb, _, _ = synth_frame("pinhole", 2, width=160, height=96)
    p = write_bayer_dng(tmp_path / "a.dng", rgb * 0.3, as_shot_neutral=CASTS)
    cfg = dev.DevelopSection(white_balance="as_shot", exposure="percentile", exposure_percentile=99, exposure_target=0.5)
    d = dev.develop_bytes(p.read_bytes(), p.name, cfg)
    lum = d.linear.reshape(-1, 3) @ np.array([0.2126, 0.7152, 0.0722])
    assert d.exposure_gain > 1.5
    assert abs(np.percentile(lum, 99) - 0.5) < 0.02


def test_developed_png_passes_through(tmp_path):
    img = np.random.default_rng(0).integers(0, 256, (20, 30, 3), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "1.png"), img[..., ::-1])
    d = dev.develop_bytes((tmp_path / "1.png").read_bytes(), "1.png", dev.DevelopSection())
    assert d.source == "developed" and np.array_equal(d.srgb8, img)


@pytest.mark.parametrize("data,name,reason", [
    (b"", "1.dng", "empty file"),
    (b"II*\x00" + bytes(100), "1.dng", "LibRaw cannot decode"),
    (b"\x89PNG\r\n", "1.png", "OpenCV cannot decode"),
    (b"abc", "1.xyz", "no reader can decode it"),
])
def test_bad_frames_raise_badframe_with_reason(data, name, reason):
    with pytest.raises(dev.BadFrame) as e:
        dev.develop_bytes(data, name, dev.DevelopSection())
    assert reason in e.value.reason and e.value.name == name


@pytest.mark.parametrize("full_camera", ["same", "valid", "whole"])
def test_crop_intrinsics_follow_the_pixels(full_camera):
    """A 3D point projected with the full K and with the crop K lands on the same content."""
    cam = camera_block("opencv", 640, 360)
    r = rect.make_rectifier(cam, rect.RectifySection(full_camera=full_camera, crop_fraction=0.5, working_width=200))
    (x0, y0, cw, ch), (ow, oh) = r.crop_box, r.crop_size
    assert (cw, ch) == (320, 180) and (ow, oh) == (200, 112)
    assert abs(ow / oh - 640 / 360) < 0.01
    img = np.zeros((360, 640, 3), np.uint8)
    X = np.array([0.13, -0.07, 1.0])
    u, v = (r.K_full @ X)[:2]
    cv2.circle(img, (int(round(u)), int(round(v))), 6, (255, 255, 255), -1)
    full = img  # geometry of the crop only: rectify a pinhole copy
    crop = cv2.resize(full[y0:y0 + ch, x0:x0 + cw], (ow, oh), interpolation=cv2.INTER_AREA)
    m = cv2.moments(crop[..., 0].astype(np.float32))
    uc, vc = (r.K_crop @ X)[:2]
    assert abs(m["m10"] / m["m00"] - (uc + (round(u) - u) * ow / cw)) < 0.1
    assert abs(m["m01"] / m["m00"] - (vc + (round(v) - v) * oh / ch)) < 0.1
    if full_camera == "whole":
        assert r.valid_fraction < 1.0
    elif full_camera == "valid":
        assert r.valid_fraction > 0.999


def test_rectify_rejects_wrong_size():
    r = rect.make_rectifier(camera_block("opencv", 640, 360), rect.RectifySection())
    with pytest.raises(Exception, match="calibration is 640x360"):
        rect.rectify(np.zeros((100, 100, 3), np.uint8), r)
