"""RAW sensor model and DNG writer (pidng), plus the reference develop used by the tests.

Colour chain (all linear):
    x      = exposure_gain * I                 scene radiance, linear sRGB primaries
    cam    = S x                               camera native RGB (S = CAM_FROM_SRGB)
    raw    = black + cam_cfa * (white - black) RGGB mosaic, + Poisson-Gaussian noise
DNG tags: ColorMatrix1 = S * M_srgb_from_xyz (XYZ -> camera, D65), AsShotNeutral n = S w / max,
with w the downwelling light colour, so a white object under that light develops to grey.
Reference develop: (raw - black)/(white - black) -> demosaic -> / n -> M_dev = S^-1 diag(S 1)
(LibRaw's matrix for a DNG: cam_xyz_coeff normalises the rows of ColorMatrix1 * xyz_rgb)
-> white-balanced linear sRGB; truth/clean/ holds exactly this of the noise-free, undistorted frame.
Noise: photon shot noise (Poisson, Gaussian approximation var = e-) + read noise
(EMVA 1288 standard linear camera model).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pidng.core import RAW2DNG
from pidng.defs import CalibrationIlluminant, CFAPattern, Orientation, PhotometricInterpretation, PreviewColorSpace
from pidng.dng import DNGTags, Tag

from .config import CameraConfig, WaterConfig

# camera native RGB from linear sRGB: a plausible CMOS response (green most sensitive,
# channels overlapping) — any well-conditioned matrix works, the DNG carries it.
CAM_FROM_SRGB = np.array([[0.62, 0.30, 0.06],
                          [0.12, 0.82, 0.16],
                          [0.03, 0.22, 0.70]])
# IEC 61966-2-1 (sRGB, D65) matrices
SRGB_FROM_XYZ = np.array([[3.2404542, -1.5371385, -0.4985314],
                          [-0.9692660, 1.8760108, 0.0415560],
                          [0.0556434, -0.2040259, 1.0572252]])


@dataclass(frozen=True)
class ColourModel:
    cam_from_srgb: np.ndarray  # [3, 3] S
    neutral: np.ndarray  # [3] AsShotNeutral (camera RGB of the light's white, max 1)
    white_srgb: np.ndarray  # [3] linear sRGB of that white, scaled so max(S w) = 1
    srgb_from_wbcam: np.ndarray  # [3, 3] M_dev: white-balanced camera RGB -> linear sRGB
    color_matrix1: np.ndarray  # [3, 3] XYZ -> camera (DNG ColorMatrix1)


def colour_model(water: WaterConfig) -> ColourModel:
    S = CAM_FROM_SRGB
    ill = np.asarray(water.illuminant_rgb, np.float64)
    cam_w = S @ ill
    n = cam_w / cam_w.max()
    w = ill / cam_w.max()
    # LibRaw's DNG matrix (cam_xyz_coeff: rows of S normalised to sum 1, inverted), so that
    # rawpy.postprocess(use_camera_wb=True) develops to the same linear sRGB as ours
    M = np.linalg.inv(S) @ np.diag(S @ np.ones(3))
    return ColourModel(S, n, w, M, S @ SRGB_FROM_XYZ)  # XYZ -> sRGB -> camera


def srgb_encode(lin: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 transfer function, input clipped to [0, 1]."""
    x = np.clip(lin, 0, 1)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def srgb_decode(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, np.float64)
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)


def white_level(cam: CameraConfig) -> int:
    return (1 << cam.bit_depth) - 1


def mosaic(cam_rgb: np.ndarray) -> np.ndarray:
    """[H, W, 3] -> [H, W] RGGB: R at (even, even), B at (odd, odd)."""
    H, W, _ = cam_rgb.shape
    out = np.empty((H, W), cam_rgb.dtype)
    out[0::2, 0::2] = cam_rgb[0::2, 0::2, 0]
    out[0::2, 1::2] = cam_rgb[0::2, 1::2, 1]
    out[1::2, 0::2] = cam_rgb[1::2, 0::2, 1]
    out[1::2, 1::2] = cam_rgb[1::2, 1::2, 2]
    return out


def expose_raw(x_srgb: np.ndarray, cam: CameraConfig, col: ColourModel, rng: np.random.Generator) -> np.ndarray:
    """Linear sRGB x [H, W, 3] (after exposure) -> noisy RAW mosaic [H, W] uint16."""
    wl, bl = white_level(cam), cam.black_level_dn
    span = wl - bl
    cfa = mosaic(np.einsum("ij,hwj->hwi", col.cam_from_srgb.astype(np.float32), x_srgb))
    e_per_dn = cam.full_well_e / span
    electrons = np.clip(cfa, 0, None) * cam.full_well_e
    electrons = electrons + np.sqrt(electrons) * rng.standard_normal(electrons.shape, dtype=np.float32)
    dn = bl + electrons / e_per_dn + cam.read_noise_dn * rng.standard_normal(electrons.shape, dtype=np.float32)
    return np.clip(np.rint(dn), 0, wl).astype(np.uint16)


def _rational(v: float, den: int = 1_000_000) -> list[int]:
    return [int(round(v * den)), den]


def dng_tags(cam: CameraConfig, col: ColourModel) -> DNGTags:
    t = DNGTags()
    t.set(Tag.ImageWidth, cam.width)
    t.set(Tag.ImageLength, cam.height)
    t.set(Tag.TileWidth, cam.width)
    t.set(Tag.TileLength, cam.height)
    t.set(Tag.Orientation, Orientation.Horizontal)
    t.set(Tag.PhotometricInterpretation, PhotometricInterpretation.Color_Filter_Array)
    t.set(Tag.SamplesPerPixel, 1)
    t.set(Tag.BitsPerSample, 16)  # bit_depth-bit ADC values in 16-bit containers
    t.set(Tag.CFARepeatPatternDim, [2, 2])
    t.set(Tag.CFAPattern, CFAPattern.RGGB)
    t.set(Tag.BlackLevel, cam.black_level_dn)
    t.set(Tag.WhiteLevel, white_level(cam))
    t.set(Tag.ColorMatrix1, [_rational(v, 10000) for v in col.color_matrix1.ravel()])
    t.set(Tag.CalibrationIlluminant1, CalibrationIlluminant.D65)
    t.set(Tag.AsShotNeutral, [_rational(v) for v in col.neutral])
    t.set(Tag.BaselineExposure, [[0, 100]])
    t.set(Tag.Make, "ReefMapGS")
    t.set(Tag.Model, "Synthetic reef camera")
    t.set(Tag.UniqueCameraModel, "ReefMapGS synthetic")
    t.set(Tag.PreviewColorSpace, PreviewColorSpace.sRGB)
    return t


class DngWriter:
    def __init__(self, cam: CameraConfig, col: ColourModel, folder: Path):
        self._w = RAW2DNG()
        self._w.options(dng_tags(cam, col), path=str(folder), compress=False)

    def write(self, raw: np.ndarray, stem: str) -> None:  # raw [H, W] uint16
        self._w.convert(np.ascontiguousarray(raw), filename=stem)


def develop_reference(raw: np.ndarray, black: float, white: float, col: ColourModel) -> np.ndarray:
    """Simple reference develop: RAW [H, W] uint16 -> white-balanced linear sRGB [H, W, 3] float32."""
    import cv2

    rgb = cv2.cvtColor(raw, cv2.COLOR_BayerBG2RGB)  # OpenCV's "BayerBG" code = RGGB from the top-left
    cam = (rgb.astype(np.float32) - black) / (white - black)
    wb = cam / col.neutral.astype(np.float32)
    return np.einsum("ij,hwj->hwi", col.srgb_from_wbcam.astype(np.float32), wb)


def develop_linear(x_srgb: np.ndarray, col: ColourModel) -> np.ndarray:
    """What the reference develop makes of noise-free scene radiance x [H, W, 3]: M (S x / n)."""
    A = (col.srgb_from_wbcam @ np.diag(1 / col.neutral) @ col.cam_from_srgb).astype(np.float32)
    return np.einsum("ij,hwj->hwi", A, x_srgb)
