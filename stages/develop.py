"""develop: RAW frame -> white-balanced sRGB (docs/ARCHITECTURE.md "Stage graph").

Pipeline (the paper: "The RAW linear imagery is white-balanced and converted to sRGB"):

1. decode (LibRaw via rawpy): black level subtracted, scaled by the white level, demosaiced,
   *no* white balance (``user_wb=[1, 1, 1, 1]``), *no* colour conversion
   (``output_color=raw``), linear (``gamma=(1, 1)``), no auto brightness, 16 bit  ->
   linear camera RGB in [0, 1].
2. white balance in camera RGB: gray world (Buchsbaum 1980, "A spatial processor model for
   object colour perception", J. Franklin Inst. 310(1)), the file's as-shot neutral
   (DNG AsShotNeutral, gains = 1 / neutral), or fixed gains.
3. camera RGB -> linear sRGB with the file's colour matrix (XYZ -> camera, DNG ColorMatrix):
   rows of ``cam_xyz @ M_XYZ<-sRGB`` normalised to sum 1, so that a white-balanced camera
   neutral maps to the sRGB white (dcraw's ``cam_xyz_coeff``, D. Coffin; DNG spec 1.4 ch. 6);
   its inverse maps camera RGB -> sRGB. The matrix, first found wins (``matrix`` figure):
   ``rgb_xyz_matrix`` (LibRaw's cam_xyz: its table or the file), ``dng_color_matrix`` (the
   DNG's ColorMatrix1/2 read with tifffile), ``libraw_rgb_cam`` (LibRaw's own
   camera -> sRGB matrix, which it has for cameras with neither, e.g. the Kodak DC50; rawpy
   does not expose ``rgb_cam``, so it is measured: see :func:`libraw_rgb_cam`), else
   ``identity`` (logged).
4. optional exposure normalisation (a luminance percentile to a target level).
5. sRGB transfer function (IEC 61966-2-1, via ``colour.cctf_encoding``) -> 8-bit.

Formats: whatever LibRaw opens is a RAW frame; otherwise OpenCV's readers (PNG, TIFF, JPEG,
…) take it as an already-developed frame; what neither reads is a :class:`BadFrame` that
says so. No extension list: the bytes decide.

Pure: functions take bytes / arrays and return named results. ``import colour`` changes
numpy's print options, so colour-science is imported lazily and the options restored.
"""
from __future__ import annotations

import functools
import io
import logging
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import Field

from storage.config_base import Section
from storage.errors import StageError

logger = logging.getLogger(__name__)


class DevelopSection(Section):
    """Developing RAW frames into white-balanced 8-bit sRGB."""

    white_balance: Literal["gray_world", "as_shot", "fixed"] = "gray_world"  # gray_world: per-frame channel means equalised (Buchsbaum 1980); as_shot: the file's AsShotNeutral; fixed: fixed_gains
    fixed_gains: tuple[float, float, float] = (1.0, 1.0, 1.0)  # camera-RGB multipliers R G B for white_balance=fixed (normalised to G = 1)
    gray_world_saturation: float = Field(0.98, gt=0.1, le=1.0)  # pixels with any channel at or above this (of white) are left out of the gray-world means
    max_gain: float = Field(16.0, ge=1.0)  # cap on any white-balance gain (a red channel absorbed by water is amplified at most this much)
    demosaic: Literal["AHD", "AAHD", "DCB", "DHT", "LINEAR", "PPG", "VNG"] = "AHD"  # LibRaw demosaic algorithm
    exposure: Literal["none", "percentile"] = "none"  # none: keep the RAW scale; percentile: scale each frame so that exposure_percentile of luminance lands on exposure_target
    exposure_percentile: float = Field(99.0, gt=0, le=100)  # [%] luminance percentile used by exposure=percentile
    exposure_target: float = Field(0.9, gt=0, le=1.0)  # linear sRGB level that percentile is mapped to
    max_exposure_gain: float = Field(8.0, ge=1.0)  # cap on the exposure gain (dark frames are not blown up into noise)
    write_linear_exr: bool = False  # also write linear sRGB as a half-float EXR (linear.exr)


@dataclass(frozen=True)
class CameraRGB:
    """A decoded RAW frame before white balance."""

    rgb: np.ndarray                    # [H, W, 3] float32 linear camera RGB, 1.0 = white level
    cam_xyz: np.ndarray | None         # [3, 3] XYZ -> camera (file's colour matrix), None if absent
    as_shot_gains: np.ndarray | None   # [3] camera-RGB WB gains from the file (1 / AsShotNeutral), G = 1
    matrix_source: str                 # MATRIX_SOURCES: which matrix develop uses (log / figures)
    rgb_cam: np.ndarray | None = None  # [3, 3] white-balanced camera RGB -> linear sRGB, used when cam_xyz is None

    def srgb_from_camera(self) -> np.ndarray:
        """[3, 3] white-balanced camera RGB -> linear sRGB: cam_xyz's, else rgb_cam, else identity."""
        if self.cam_xyz is not None:
            return srgb_from_camera_matrix(self.cam_xyz)
        return np.eye(3) if self.rgb_cam is None else np.asarray(self.rgb_cam, float)


# the ``matrix`` figure of a developed RAW frame, in the order they are tried
MATRIX_SOURCES = ("rgb_xyz_matrix", "dng_color_matrix", "libraw_rgb_cam", "identity")


@dataclass(frozen=True)
class Developed:
    srgb8: np.ndarray                  # [H, W, 3] uint8 sRGB (IEC 61966-2-1 encoded)
    linear: np.ndarray                 # [H, W, 3] float32 linear sRGB (after WB, colour, exposure)
    wb_gains: tuple[float, float, float]   # camera-RGB gains applied (G = 1)
    exposure_gain: float
    source: str                        # "raw" or "developed" (passed through)
    matrix_source: str


class BadFrame(StageError):
    """A frame that cannot be read; ``reason`` is what the frame table records."""

    def __init__(self, name: str, reason: str):
        self.name, self.reason = name, reason
        super().__init__(f"frame {name}: {reason}")


# -- colour maths (cached colour-science constants) ----------------------------
@functools.lru_cache(maxsize=1)
def _colour_constants() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(M_XYZ<-sRGB [3,3], M_sRGB<-XYZ [3,3], encode LUT [65536] float32); lazy colour import."""
    opts = np.get_printoptions()
    try:
        import colour
    finally:
        np.set_printoptions(**opts)
    cs = colour.RGB_COLOURSPACES["sRGB"]
    lut = colour.cctf_encoding(np.linspace(0.0, 1.0, 65536), function="sRGB").astype(np.float32)
    m_xyz_srgb = np.asarray(cs.matrix_RGB_to_XYZ, float)   # from the primaries and D65
    # the exact inverse, not IEC 61966-2-1's 4-decimal XYZ->RGB table: neutral stays neutral
    return m_xyz_srgb, np.linalg.inv(m_xyz_srgb), lut


def srgb_from_camera_matrix(cam_xyz: np.ndarray | None) -> np.ndarray:
    """[3, 3] linear camera RGB (white-balanced) -> linear sRGB.

    dcraw / DNG spec: A = cam_xyz @ M_XYZ<-sRGB (sRGB -> camera), rows normalised to 1 so
    the sRGB white maps to the camera neutral (1, 1, 1); camera -> XYZ is M_XYZ<-sRGB @ A⁻¹,
    then XYZ -> sRGB with M_sRGB<-XYZ (IEC 61966-2-1 primaries, D65)."""
    if cam_xyz is None:
        return np.eye(3)
    m_xyz_srgb, m_srgb_xyz, _ = _colour_constants()
    a = np.asarray(cam_xyz, float) @ m_xyz_srgb
    a = a / a.sum(axis=1, keepdims=True)
    cam_to_xyz = m_xyz_srgb @ np.linalg.inv(a)
    return m_srgb_xyz @ cam_to_xyz


def encode_srgb(linear: np.ndarray) -> np.ndarray:
    """[H, W, 3] linear in [0, 1] -> uint8 sRGB; a 16-bit LUT of colour.cctf_encoding (fast path)."""
    lut8 = _encode_lut8()
    idx = np.clip(linear, 0.0, 1.0) * np.float32(65535.0) + np.float32(0.5)
    return lut8[idx.astype(np.uint16)]


@functools.lru_cache(maxsize=1)
def _encode_lut8() -> np.ndarray:
    """[65536] uint8: 16-bit linear code -> 8-bit sRGB code."""
    return (_colour_constants()[2] * 255.0 + 0.5).astype(np.uint8)


def encode_srgb_reference(linear: np.ndarray) -> np.ndarray:
    """Slow reference of :func:`encode_srgb`: colour.cctf_encoding on every value."""
    opts = np.get_printoptions()
    try:
        import colour
    finally:
        np.set_printoptions(**opts)
    enc = colour.cctf_encoding(np.clip(linear.astype(np.float64), 0.0, 1.0), function="sRGB")
    return (enc * 255.0 + 0.5).astype(np.uint8)


def decode_srgb(srgb8: np.ndarray) -> np.ndarray:
    """uint8 / uint16 sRGB -> float32 linear (inverse IEC 61966-2-1, via a LUT)."""
    opts = np.get_printoptions()
    try:
        import colour
    finally:
        np.set_printoptions(**opts)
    levels = 255 if srgb8.dtype == np.uint8 else 65535
    lut = colour.cctf_decoding(np.arange(levels + 1) / levels, function="sRGB").astype(np.float32)
    return lut[srgb8]


# -- white balance -----------------------------------------------------------
def gray_world_gains(rgb: np.ndarray, saturation: float = 0.98, max_gain: float = 16.0) -> np.ndarray:
    """[3] gains (G = 1) equalising the channel means (Buchsbaum 1980) of unsaturated pixels.

    rgb: [H, W, 3] linear, 1 = white level. Pixels with any channel >= ``saturation`` or all
    channels ~0 are excluded (clipped highlights carry no colour information)."""
    flat = rgb.reshape(-1, 3)
    if flat.shape[0] > 400_000:  # a strided subsample is enough for three means
        flat = flat[:: flat.shape[0] // 400_000]
    keep = (flat.max(axis=1) < saturation) & (flat.sum(axis=1) > 1e-4)
    sel = flat[keep] if keep.sum() >= 100 else flat
    means = sel.astype(np.float64).mean(axis=0)
    if not np.all(means > 1e-6):
        logger.warning("gray world: a channel mean is ~0 (%s); using unit gains", means)
        return np.ones(3)
    return _normalise_gains(means[1] / means, max_gain)


def _normalise_gains(g: np.ndarray, max_gain: float) -> np.ndarray:
    g = np.asarray(g, float) / float(g[1])
    return np.clip(g, 1.0 / max_gain, max_gain)


def white_balance_gains(cam: CameraRGB, cfg: DevelopSection) -> np.ndarray:
    """[3] camera-RGB gains for ``cfg.white_balance`` (G = 1)."""
    if cfg.white_balance == "fixed":
        return _normalise_gains(np.asarray(cfg.fixed_gains), cfg.max_gain)
    if cfg.white_balance == "as_shot":
        if cam.as_shot_gains is not None:
            return _normalise_gains(cam.as_shot_gains, cfg.max_gain)
        logger.warning("white_balance=as_shot but the file has no as-shot neutral; using gray world")
    return gray_world_gains(cam.rgb, cfg.gray_world_saturation, cfg.max_gain)


def exposure_gain(linear: np.ndarray, cfg: DevelopSection) -> float:
    """Scalar gain for ``cfg.exposure``: the luminance percentile -> exposure_target."""
    if cfg.exposure == "none":
        return 1.0
    sub = linear.reshape(-1, 3)[:: max(1, linear.shape[0] * linear.shape[1] // 200_000)]
    lum = sub @ np.array([0.2126, 0.7152, 0.0722])  # Rec. 709 / sRGB luminance weights
    p = float(np.percentile(lum, cfg.exposure_percentile))
    if p <= 1e-6:
        return 1.0
    return float(np.clip(cfg.exposure_target / p, 1.0 / cfg.max_exposure_gain, cfg.max_exposure_gain))


def develop_camera_rgb(cam: CameraRGB, cfg: DevelopSection) -> Developed:
    """White balance + colour matrix + exposure + sRGB encoding of a decoded RAW frame."""
    gains = white_balance_gains(cam, cfg)
    m = cam.srgb_from_camera() @ np.diag(gains)                  # [3, 3] camera -> sRGB incl. WB
    import cv2

    linear = cv2.transform(cam.rgb, m.astype(np.float32))   # per-pixel 3x3 (multi-threaded)
    np.clip(linear, 0.0, 1.0, out=linear)   # out-of-gamut / clipped highlights
    g = exposure_gain(linear, cfg)
    if g != 1.0:
        linear *= np.float32(g)
        np.clip(linear, 0.0, 1.0, out=linear)
    return Developed(encode_srgb(linear), linear, tuple(float(x) for x in gains), g, "raw", cam.matrix_source)


def pass_through(rgb: np.ndarray, cfg: DevelopSection) -> Developed:
    """An already-developed frame ([H, W, 3] uint8/uint16 sRGB, or grey [H, W]): kept as is."""
    a = np.asarray(rgb)
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=2)
    srgb8 = a if a.dtype == np.uint8 else (a.astype(np.float32) / 257.0 + 0.5).astype(np.uint8)
    linear = decode_srgb(a if a.dtype in (np.uint8, np.uint16) else srgb8)
    return Developed(srgb8, linear, (1.0, 1.0, 1.0), 1.0, "developed", "none")


# -- decoding ----------------------------------------------------------------
_LINEAR_RAW = dict(gamma=(1, 1), no_auto_bright=True, output_bps=16, adjust_maximum_thr=0.0,
                   use_camera_wb=False, use_auto_wb=False, user_wb=[1.0, 1.0, 1.0, 1.0])


def open_raw(data: bytes):
    """LibRaw's open of ``data`` (identify: headers only, no unpack; ~0.4 ms for a 4 MB DNG).

    Returns a ``rawpy.RawPy`` (a context manager); raises ``rawpy.LibRawError`` when LibRaw
    does not recognise the bytes as a RAW it reads."""
    import rawpy

    return rawpy.imread(io.BytesIO(data))


def decode_raw(data: bytes, name: str, demosaic: str = "AHD") -> CameraRGB:
    """RAW file bytes -> linear camera RGB (LibRaw; no WB, no colour conversion)."""
    import rawpy

    if len(data) == 0:
        raise BadFrame(name, "empty file (0 bytes)")
    try:
        raw = open_raw(data)
    except rawpy.LibRawError as e:
        raise BadFrame(name, f"LibRaw cannot decode it ({type(e).__name__}: {_msg(e)}); not a RAW file LibRaw reads") from None
    with raw:
        return _camera_rgb(raw, data, name, demosaic)


def _camera_rgb(raw, data: bytes, name: str, demosaic: str) -> CameraRGB:
    """An opened ``rawpy.RawPy`` -> :class:`CameraRGB` (unpack, demosaic, colour matrix)."""
    import rawpy

    try:
        img = raw.postprocess(demosaic_algorithm=getattr(rawpy.DemosaicAlgorithm, demosaic),
                              output_color=rawpy.ColorSpace.raw, **_LINEAR_RAW)
        cam_wb = np.asarray(raw.camera_whitebalance, float)[:3]
        rgb_xyz = np.asarray(raw.rgb_xyz_matrix, float)[:3]
        colors = raw.num_colors
    except rawpy.LibRawError as e:
        raise BadFrame(name, f"LibRaw cannot decode it ({type(e).__name__}: {_msg(e)}); truncated or damaged RAW file") from None
    if img.ndim != 3 or img.shape[2] < 3 or colors < 3:
        raise BadFrame(name, f"not a 3-colour RAW (LibRaw gave {colors} colours, image shape {img.shape})")
    rgb = img[..., :3].astype(np.float32) * np.float32(1.0 / 65535.0)
    cam_xyz, rgb_cam = None, None
    if np.any(rgb_xyz) and abs(np.linalg.det(rgb_xyz)) > 1e-9:
        cam_xyz, source = rgb_xyz, "rgb_xyz_matrix"
    elif (cam_xyz := dng_color_matrix(data)) is not None:
        source = "dng_color_matrix"
    elif (rgb_cam := libraw_rgb_cam(raw)) is not None:
        source = "libraw_rgb_cam"
    else:
        source = "identity"
        logger.warning("%s: no colour matrix (neither in the file nor in LibRaw); camera RGB is taken as sRGB", name)
    gains = cam_wb / cam_wb[1] if np.all(cam_wb > 0) else None
    return CameraRGB(rgb, cam_xyz, gains, source, rgb_cam)


def libraw_rgb_cam(raw, min_pixels: int = 2000) -> np.ndarray | None:
    """[3, 3] LibRaw's own white-balanced camera RGB -> linear sRGB matrix (its ``rgb_cam``).

    LibRaw keeps a camera -> sRGB matrix for cameras without an XYZ matrix (``rgb_cam``, from
    its camera tables or the maker notes), but rawpy exposes only ``rgb_xyz_matrix`` and
    ``color_matrix`` (``cmatrix``), both zero for e.g. the Kodak DC50. LibRaw's
    ``convert_to_rgb`` maps each pixel linearly, ``out = rgb_cam @ cam`` for sRGB output
    (LibRaw src/postprocessing, dcraw ``convert_to_rgb``), so two linear half-size
    postprocesses of the same frame, one in camera space and one in sRGB, give it by least
    squares on pixels no channel of which is clipped in either (exact up to 16-bit rounding:
    max residual ~1 level on the DC50). Rows are normalised to sum 1 (dcraw's rgb_cam
    convention: a white-balanced neutral maps to white; the truncation to integers leaves
    them 3e-5 short). None when the frame has too few unclipped, colour-spanning pixels.
    ``color_matrix`` (cmatrix), when LibRaw has one, is what it uses for sRGB (rawpy's
    default ``use_camera_matrix``), so the measurement covers it too."""
    import rawpy

    kw = dict(_LINEAR_RAW, half_size=True, demosaic_algorithm=rawpy.DemosaicAlgorithm.LINEAR)
    try:
        cam = raw.postprocess(output_color=rawpy.ColorSpace.raw, **kw)[..., :3].reshape(-1, 3).astype(np.float64)
        srgb = raw.postprocess(output_color=rawpy.ColorSpace.sRGB, **kw).reshape(-1, 3).astype(np.float64)
    except rawpy.LibRawError:
        return None
    lo, hi = 64.0, 65535.0 * 0.95   # away from 0 (negative sRGB clipped) and from the white clip
    keep = (cam.min(1) >= lo) & (cam.max(1) <= hi) & (srgb.min(1) >= lo) & (srgb.max(1) <= hi)
    a, b = cam[keep], srgb[keep]
    if len(a) < min_pixels or np.linalg.cond(a.T @ a) > 1e8:   # too few, or no colour spread
        return None
    m = np.linalg.lstsq(a, b, rcond=None)[0].T                 # [3, 3] sRGB <- camera
    if not np.all(np.isfinite(m)) or np.any(np.abs(m.sum(axis=1)) < 1e-6):
        return None
    return m / m.sum(axis=1, keepdims=True)


_D65_ILLUMINANTS = (21, 23)   # EXIF LightSource: D65, (D50 = 23 as a near second)


def dng_color_matrix(data: bytes) -> np.ndarray | None:
    """[3, 3] XYZ -> camera from a DNG's ColorMatrix1/2 (tags 50721/50722), the one
    calibrated nearest D65 (CalibrationIlluminant1/2, tags 50778/50779); None if absent."""
    import tifffile

    try:
        with tifffile.TiffFile(io.BytesIO(data)) as tf:
            tags = tf.pages[0].tags
            mats = {}
            for i, (tm, ti) in enumerate(((50721, 50778), (50722, 50779)), start=1):
                if tm in tags:
                    v = np.asarray(tags[tm].value, float)
                    if v.size >= 18:   # SRATIONAL as (num, den) pairs
                        v = v.reshape(-1, 2)
                        v = v[:, 0] / np.where(v[:, 1] == 0, 1, v[:, 1])
                    if v.size >= 9:
                        mats[i] = (v[:9].reshape(3, 3), int(tags[ti].value) if ti in tags else 0)
    except Exception:  # tifffile raises many types on odd files; the matrix is optional
        return None
    if not mats:
        return None
    for ill in _D65_ILLUMINANTS:
        for m, i in mats.values():
            if i == ill:
                return m
    return mats[min(mats)][0]


def _msg(e: Exception) -> str:
    a = e.args[0] if e.args else ""
    return a.decode(errors="replace") if isinstance(a, bytes) else str(a)


def decode_developed(data: bytes, name: str) -> np.ndarray:
    """PNG / TIFF / JPEG (any OpenCV reader) bytes -> [H, W, 3] RGB in the file's bit depth (uint8 / uint16)."""
    if len(data) == 0:
        raise BadFrame(name, "empty file (0 bytes)")
    a = _imdecode(data)
    if a is None:
        raise BadFrame(name, "OpenCV cannot decode it (truncated or not an image)")
    return a


def _imdecode(data: bytes) -> np.ndarray | None:
    import cv2

    a = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if a is None:
        return None
    if a.dtype not in (np.uint8, np.uint16):
        a = np.clip(a.astype(np.float32), 0, 1)
        a = (a * 65535 + 0.5).astype(np.uint16)
    if a.ndim == 3:
        a = cv2.cvtColor(a, cv2.COLOR_BGRA2RGB if a.shape[2] == 4 else cv2.COLOR_BGR2RGB)
    return a


def develop_bytes(data: bytes, name: str, cfg: DevelopSection) -> Developed:
    """Any frame file's bytes -> :class:`Developed`; raises :class:`BadFrame`.

    LibRaw first (whatever it opens is a RAW frame: a TIFF-based RAW also opens in OpenCV,
    as its thumbnail), then OpenCV's readers for an already-developed image. A RAW that
    LibRaw opens but cannot unpack is a damaged RAW, not handed to OpenCV."""
    import rawpy

    if len(data) == 0:
        raise BadFrame(name, "empty file (0 bytes)")
    try:
        raw = open_raw(data)
    except rawpy.LibRawError as e:
        a = _imdecode(data)
        if a is None:
            raise BadFrame(name, f"no reader can decode it: LibRaw cannot decode it ({type(e).__name__}: {_msg(e)}) "
                                 "and OpenCV cannot decode it (not a PNG/TIFF/JPEG/… image, or truncated); "
                                 "replace or remove the file") from None
        return pass_through(a, cfg)
    with raw:
        cam = _camera_rgb(raw, data, name, cfg.demosaic)
    return develop_camera_rgb(cam, cfg)
