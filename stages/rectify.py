"""rectify: undistort with the vehicle's calibration, then take the centre crop.

The paper: "We rectify the images using the vehicle's default calibration … utilize only
the center crop of the image, maintaining the same aspect ratio."

* Models: ``opencv`` (Brown–Conrady k1 k2 p1 p2 [k3 …], ``cv2.initUndistortRectifyMap``),
  ``fisheye`` (Kannala–Brandt k1..k4, ``cv2.fisheye.initUndistortRectifyMap``), ``pinhole``
  (pass-through).
* The full rectified frame is an ideal pinhole camera of the calibration's size. Its K
  (``full_camera``): ``same`` keeps the calibration's fx fy cx cy (default: the centre of the
  image keeps its scale, so the centre crop loses nothing; a barrel / fisheye periphery
  falls outside and is cut), ``valid`` / ``whole`` use OpenCV's optimal new camera matrix
  with alpha (fisheye: balance) 0 (only valid pixels) / 1 (every source pixel, black corners).
* The crop: a centre window of ``crop_fraction`` of the full width and the same aspect
  ratio, resized to ``working_width``. Its K follows from the full K by the shift and the
  scale, with OpenCV's resize convention (pixel centres: x_out = (x_in + 0.5) s - 0.5).

Pure: arrays in, arrays and named results out. Undistortion maps are memoised per
calibration (computing them costs more than remapping one frame).
"""
from __future__ import annotations

import functools
import logging
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from pydantic import Field

from storage.config_base import Section
from storage.errors import StageError

logger = logging.getLogger(__name__)

_INTERP = {"linear": 1, "cubic": 2, "lanczos": 4}   # cv2.INTER_LINEAR / CUBIC / LANCZOS4


class RectifySection(Section):
    """Undistortion and centre crop of developed frames."""

    full_camera: Literal["same", "valid", "whole"] = "same"  # pinhole K of the full rectified frame: same = calibration fx fy cx cy; valid = OpenCV optimal K, alpha 0 (no black border); whole = alpha 1 (all source pixels kept)
    crop_fraction: float = Field(0.5, gt=0.05, le=1.0)  # centre crop width as a fraction of the full width; the height follows from the same aspect ratio
    working_width: int | None = Field(None, ge=16, le=16384)  # [px] the crop is resized to this width (height keeps the aspect); null = keep the crop's own size
    interpolation: Literal["linear", "cubic", "lanczos"] = "linear"  # remap interpolation of the undistortion


@dataclass(frozen=True)
class Rectifier:
    """Everything needed to rectify frames of one calibration (memoised)."""

    model: str
    size: tuple[int, int]              # (width, height) [px] of input and full output
    K_full: np.ndarray                 # [3, 3] pinhole K of the full rectified frame
    maps: tuple[np.ndarray, np.ndarray] | None   # cv2.remap maps (CV_16SC2), None = pass-through
    crop_box: tuple[int, int, int, int]  # (x0, y0, w, h) [px] of the crop in the full frame
    crop_size: tuple[int, int]         # (width, height) [px] of the crop after resizing
    K_crop: np.ndarray                 # [3, 3] pinhole K of the resized crop
    valid_fraction: float              # share of full-frame pixels that sample inside the source


@dataclass(frozen=True)
class Rectified:
    full: np.ndarray                   # [H, W, C] undistorted full frame
    crop: np.ndarray                   # [h, w, C] centre crop, resized


def calibration_arrays(camera: dict[str, Any]) -> tuple[str, int, int, np.ndarray, np.ndarray]:
    """survey.json ``camera`` -> (model, width, height, K [3,3], D [n])."""
    from storage.survey import CameraCalibration

    c = CameraCalibration.model_validate(camera)
    return c.model, c.width, c.height, c.K(), np.asarray(c.distortion, float)


def crop_geometry(width: int, height: int, K_full: np.ndarray, fraction: float,
                  working_width: int | None) -> tuple[tuple[int, int, int, int], tuple[int, int], np.ndarray]:
    """(crop box (x0, y0, w, h), output size (w, h), K of the resized crop)."""
    cw = max(2, int(round(width * fraction)))
    ch = max(2, int(round(cw * height / width)))   # same aspect ratio
    x0, y0 = (width - cw) // 2, (height - ch) // 2
    ow = int(working_width) if working_width else cw
    oh = max(2, int(round(ow * ch / cw)))
    sx, sy = ow / cw, oh / ch
    K = np.array(K_full, float)
    Kc = np.array([
        [K[0, 0] * sx, 0.0, (K[0, 2] - x0 + 0.5) * sx - 0.5],
        [0.0, K[1, 1] * sy, (K[1, 2] - y0 + 0.5) * sy - 0.5],
        [0.0, 0.0, 1.0],
    ])
    return (x0, y0, cw, ch), (ow, oh), Kc


def make_rectifier(camera: dict[str, Any], cfg: RectifySection) -> Rectifier:
    """The (memoised) rectifier for a survey.json ``camera`` block and a config."""
    key = (tuple(sorted((k, tuple(v) if isinstance(v, list) else v) for k, v in camera.items())),
           cfg.full_camera, cfg.crop_fraction, cfg.working_width)
    return _rectifier(key)


@functools.lru_cache(maxsize=8)
def _rectifier(key) -> Rectifier:
    import cv2

    camera = {k: list(v) if isinstance(v, tuple) else v for k, v in key[0]}
    full_camera, fraction, working_width = key[1:]
    model, w, h, K, D = calibration_arrays(camera)
    size = (w, h)
    maps = None
    if model == "pinhole" or not np.any(D):
        K_new = K.copy()
    elif model == "opencv":
        if full_camera == "same":
            K_new = K.copy()
        else:
            K_new, _ = cv2.getOptimalNewCameraMatrix(K, D, size, 0.0 if full_camera == "valid" else 1.0,
                                                     size, centerPrincipalPoint=True)
        maps = cv2.initUndistortRectifyMap(K, D, None, K_new, size, cv2.CV_16SC2)
    elif model == "fisheye":
        D4 = D.reshape(4, 1)
        if full_camera == "same":
            K_new = K.copy()
        else:
            K_new = cv2.fisheye.estimateNewCameraMatrixForUndistortRectify(
                K, D4, size, np.eye(3), balance=0.0 if full_camera == "valid" else 1.0)
        maps = cv2.fisheye.initUndistortRectifyMap(K, D4, np.eye(3), K_new, size, cv2.CV_16SC2)
    else:  # pragma: no cover - CameraCalibration validates the model
        raise StageError(f"camera model {model!r} is not one of opencv, fisheye, pinhole")
    valid = 1.0
    if maps is not None:
        ones = np.full((h, w), 255, np.uint8)
        valid = float((cv2.remap(ones, maps[0], maps[1], cv2.INTER_NEAREST, borderValue=0) > 0).mean())
    box, out_size, Kc = crop_geometry(w, h, K_new, fraction, working_width)
    logger.info("rectify: %s %dx%d, full fx=%.1f cx=%.1f (%s), %.1f%% valid, crop %s -> %dx%d",
                model, w, h, K_new[0, 0], K_new[0, 2], full_camera, 100 * valid, box, *out_size)
    return Rectifier(model, size, np.asarray(K_new, float), maps, box, out_size, Kc, valid)


def rectify(image: np.ndarray, r: Rectifier, interpolation: str = "linear") -> Rectified:
    """image: [H, W, C] developed frame of the calibration's size -> full + crop."""
    import cv2

    h, w = image.shape[:2]
    if (w, h) != r.size:
        raise StageError(f"frame is {w}x{h} px but the calibration is {r.size[0]}x{r.size[1]} px; "
                         "fix camera.width/height in survey.yaml or remove the odd frame")
    if r.maps is None:
        full = image
    else:
        full = cv2.remap(image, r.maps[0], r.maps[1], _INTERP[interpolation],
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    x0, y0, cw, ch = r.crop_box
    crop = full[y0:y0 + ch, x0:x0 + cw]
    if (cw, ch) != r.crop_size:
        shrink = r.crop_size[0] < cw
        crop = cv2.resize(crop, r.crop_size, interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    return Rectified(full, np.ascontiguousarray(crop))


def intrinsics_json(r: Rectifier) -> dict[str, Any]:
    """The per-frame intrinsics.json of CONTRIBUTING-stages.md."""
    return {
        "full": {"K": r.K_full.tolist(), "width": r.size[0], "height": r.size[1]},
        "crop": {"K": r.K_crop.tolist(), "width": r.crop_size[0], "height": r.crop_size[1]},
    }


def valid_mask(r: Rectifier) -> np.ndarray:
    """[H, W] bool: full-frame pixels that sample inside the distorted source image."""
    import cv2

    w, h = r.size
    if r.maps is None:
        return np.ones((h, w), bool)
    ones = np.full((h, w), 255, np.uint8)
    return cv2.remap(ones, r.maps[0], r.maps[1], cv2.INTER_NEAREST, borderValue=0) > 0
