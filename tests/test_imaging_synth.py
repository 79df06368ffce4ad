"""Synthetic ground truth for the imaging stages (develop, rectify, landmark).

* :func:`render_tag_view`: a downward camera looking at an AprilTag lying on textured sand,
  rendered by a homography at 4x supersampling and box-filtered down (anti-aliased edges),
  with the exact T_cam_tag it was rendered from.
* :func:`write_bayer_dng`: a known linear sRGB image -> camera RGB through a known colour
  matrix, a per-channel colour cast, optional lens distortion, an RGGB mosaic and a 14-bit
  DNG (pidng) with BlackLevel / WhiteLevel / AsShotNeutral / ColorMatrix1.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

# XYZ -> camera of the synthetic sensor (a plausible, well-conditioned, non-identity matrix)
CAM_XYZ = np.array([[1.10, -0.25, -0.10], [-0.35, 1.30, 0.10], [0.05, -0.15, 0.95]])
TAG_CELLS = 8          # tag36h11: 6 data bits + 2 border cells across the black square


def tag_bitmap(tag_id: int = 0, cell_px: int = 32, margin_cells: int = 2) -> tuple[np.ndarray, int]:
    """([S, S] uint8 tag with white quiet zone, margin in px)."""
    import cv2

    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    side = TAG_CELLS * cell_px
    m = cv2.aruco.generateImageMarker(d, tag_id, side, borderBits=1)
    pad = margin_cells * cell_px
    return cv2.copyMakeBorder(m, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=255), pad


def look_down_pose(x: float, y: float, height: float, yaw: float, roll: float = 0.0, pitch: float = 0.0):
    """(R_cam_tag [3,3], t_cam_tag [3]) of a camera at (x, y, height) in the tag frame looking down."""
    from scipy.spatial.transform import Rotation

    R_world_cam = (Rotation.from_euler("z", yaw) * Rotation.from_euler("x", np.pi)
                   * Rotation.from_euler("xy", [roll, pitch])).as_matrix()
    p = np.array([x, y, height])
    R = R_world_cam.T
    return R, -R @ p


def render_tag_view(K: np.ndarray, width: int, height: int, R_cam_tag: np.ndarray, t_cam_tag: np.ndarray,
                    size_m: float = 0.30, tag_id: int = 0, ss: int = 4, noise: float = 1.5,
                    seed: int = 0) -> np.ndarray:
    """[H, W] uint8 image of the tag (black-square edge ``size_m``) on sand."""
    import cv2

    rng = np.random.default_rng(seed)
    bmp, pad = tag_bitmap(tag_id)
    side = bmp.shape[0] - 2 * pad
    # bitmap pixel centres at integers; the black square spans [pad - 0.5, pad + side - 0.5]
    A = np.array([[size_m / side, 0, -(pad - 0.5) * size_m / side - size_m / 2],
                  [0, -size_m / side, (pad - 0.5) * size_m / side + size_m / 2],
                  [0, 0, 1.0]])
    Ks = np.array(K, float).copy()
    Ks[:2, :2] *= ss
    Ks[:2, 2] = (Ks[:2, 2] + 0.5) * ss - 0.5
    Hm = Ks @ np.column_stack([R_cam_tag[:, 0], R_cam_tag[:, 1], t_cam_tag]) @ A
    W, Hh = width * ss, height * ss
    sand = cv2.resize(rng.uniform(60, 160, (height // 4 + 1, width // 4 + 1)).astype(np.float32), (W, Hh),
                      interpolation=cv2.INTER_CUBIC)
    tag = cv2.warpPerspective(bmp.astype(np.float32), Hm, (W, Hh), flags=cv2.INTER_LINEAR)
    mask = cv2.warpPerspective(np.ones_like(bmp, np.float32), Hm, (W, Hh), flags=cv2.INTER_LINEAR)
    img = sand * (1 - mask) + (tag * 0.8 + 20) * mask
    img = cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)
    img = img + rng.normal(0, noise, img.shape)
    return np.clip(img + 0.5, 0, 255).astype(np.uint8)


def tag_corners_truth(K, R_cam_tag, t_cam_tag, size_m=0.30) -> np.ndarray:
    from stages.landmark import object_points, project

    return project(R_cam_tag, t_cam_tag, K, object_points(size_m))


# -- colour scene, lens distortion, DNG ------------------------------------------
def srgb_to_camera_matrix(cam_xyz: np.ndarray = CAM_XYZ) -> np.ndarray:
    """[3, 3] linear sRGB -> white-balanced camera RGB (the inverse of develop's matrix)."""
    from stages.develop import srgb_from_camera_matrix

    return np.linalg.inv(srgb_from_camera_matrix(cam_xyz))


def scene_linear(K: np.ndarray, width: int, height: int, pose=None, size_m: float = 0.30,
                 seed: int = 0, ss: int = 2) -> np.ndarray:
    """[H, W, 3] float32 linear sRGB: smooth coloured 'reef' texture (+ the tag at ``pose``)."""
    import cv2

    rng = np.random.default_rng(seed)
    W, H = width * ss, height * ss
    img = np.zeros((H, W, 3), np.float32)
    for scale, amp in ((64, 0.35), (16, 0.2), (5, 0.1)):
        n = rng.normal(0, 1, (H // (scale * ss) + 2, W // (scale * ss) + 2, 3)).astype(np.float32)
        img += amp * cv2.resize(n, (W, H), interpolation=cv2.INTER_CUBIC)
    base = np.array([0.30, 0.26, 0.20], np.float32)             # sandy mean albedo
    img = np.clip(base * (1 + img), 0.02, 0.85)
    if pose is not None:
        R, t = pose
        bmp, pad = tag_bitmap()
        side = bmp.shape[0] - 2 * pad
        A = np.array([[size_m / side, 0, -(pad - 0.5) * size_m / side - size_m / 2],
                      [0, -size_m / side, (pad - 0.5) * size_m / side + size_m / 2], [0, 0, 1.0]])
        Ks = np.array(K, float).copy()
        Ks[:2, :2] *= ss
        Ks[:2, 2] = (Ks[:2, 2] + 0.5) * ss - 0.5
        Hm = Ks @ np.column_stack([R[:, 0], R[:, 1], t]) @ A
        alb = 0.03 + 0.77 * bmp.astype(np.float32) / 255.0
        tag = cv2.warpPerspective(alb, Hm, (W, H), flags=cv2.INTER_LINEAR)
        mask = cv2.warpPerspective(np.ones_like(alb), Hm, (W, H), flags=cv2.INTER_LINEAR)
        img = img * (1 - mask[..., None]) + tag[..., None] * mask[..., None]
    return cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)


def distort(clean_fn, K: np.ndarray, D: np.ndarray, model: str, width: int, height: int,
            margin: int) -> tuple[np.ndarray, np.ndarray]:
    """(distorted [H, W, 3], clean [H, W, 3]): the clean pinhole image (intrinsics K) is
    rendered on a canvas ``margin`` px larger on each side by ``clean_fn(K_canvas, w, h)``
    and sampled where each distorted pixel's ray lands (cv2 (fisheye.)undistortPoints)."""
    import cv2

    Kc = np.array(K, float).copy()
    Kc[:2, 2] += margin
    canvas = clean_fn(Kc, width + 2 * margin, height + 2 * margin)
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    pts = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
    if model == "fisheye":
        und = cv2.fisheye.undistortPoints(pts, K, D.reshape(4, 1), P=Kc)
    elif model == "opencv":
        und = cv2.undistortPoints(pts, K, D, P=Kc,
                                  criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-9))
    else:
        und = pts + margin
    mx = und[:, 0, 0].reshape(height, width).astype(np.float32)
    my = und[:, 0, 1].reshape(height, width).astype(np.float32)
    dist = cv2.remap(canvas, mx, my, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    clean = canvas[margin:margin + height, margin:margin + width]
    return np.clip(dist, 0, 1), clean


def write_bayer_dng(path: Path, cam_rgb: np.ndarray, as_shot_neutral=(1.0, 1.0, 1.0),
                    cam_xyz: np.ndarray = CAM_XYZ, black: int = 512, white: int = 16383,
                    noise: float = 0.0015, seed: int = 0) -> Path:
    """cam_rgb: [H, W, 3] linear camera RGB in [0, 1] (1 = white level) -> RGGB DNG."""
    from pidng.core import RAW2DNG, DNGTags, Tag
    from pidng.defs import CalibrationIlluminant, CFAPattern, DNGVersion, Orientation, PhotometricInterpretation

    rng = np.random.default_rng(seed)
    from stages.simulate.raw import mosaic as rggb_mosaic

    h, w, _ = cam_rgb.shape
    mosaic = rggb_mosaic(np.asarray(cam_rgb, np.float64))
    mosaic = mosaic + rng.normal(0, noise, mosaic.shape)
    dn = np.clip(np.round(black + mosaic * (white - black)), 0, white).astype(np.uint16)

    def rat(x, den=10000):
        return [int(round(x * den)), den]

    t = DNGTags()
    t.set(Tag.ImageWidth, w)
    t.set(Tag.ImageLength, h)
    t.set(Tag.TileWidth, w)
    t.set(Tag.TileLength, h)
    t.set(Tag.Orientation, Orientation.Horizontal)
    t.set(Tag.PhotometricInterpretation, PhotometricInterpretation.Color_Filter_Array)
    t.set(Tag.SamplesPerPixel, 1)
    t.set(Tag.BitsPerSample, 16)
    t.set(Tag.CFARepeatPatternDim, [2, 2])
    t.set(Tag.CFAPattern, CFAPattern.RGGB)
    t.set(Tag.BlackLevel, black)
    t.set(Tag.WhiteLevel, white)
    t.set(Tag.ColorMatrix1, [rat(x) for x in np.asarray(cam_xyz).ravel()])
    t.set(Tag.CalibrationIlluminant1, CalibrationIlluminant.D65)
    t.set(Tag.AsShotNeutral, [rat(x) for x in as_shot_neutral])
    t.set(Tag.Make, "ReefMapGS")
    t.set(Tag.Model, "synthetic")
    t.set(Tag.DNGVersion, DNGVersion.V1_4)
    t.set(Tag.DNGBackwardVersion, DNGVersion.V1_2)
    r = RAW2DNG()
    r.options(t, path="", compress=False)
    Path(path).write_bytes(bytes(r.convert(dn)))
    return Path(path)


def psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None, peak: float = 255.0) -> float:
    d = (a.astype(np.float64) - b.astype(np.float64)) ** 2
    if mask is not None:
        d = d[mask]
    return float(10 * np.log10(peak ** 2 / max(d.mean(), 1e-12)))


def gain_aligned(dev8: np.ndarray, ref8: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """dev8 with per-channel linear gains fitted (least squares, linear light) to ref8:
    compares images 'after white balance' without judging the WB algorithm's choice."""
    from stages.develop import decode_srgb, encode_srgb

    a, b = decode_srgb(dev8), decode_srgb(ref8)
    g = [(a[..., c][mask] @ b[..., c][mask]) / max(a[..., c][mask] @ a[..., c][mask], 1e-12) for c in range(3)]
    return encode_srgb(a * np.asarray(g, np.float32))


def test_renderer_corners_match_projection():
    """The tag renderer puts the black square's edges where the pinhole projection says."""
    W, H, f = 640, 360, 300.0
    K = np.array([[f, 0, W / 2 - 0.5], [0, f, H / 2 - 0.5], [0, 0, 1]])
    R, t = look_down_pose(0.1, -0.05, 2.0, 0.3)
    img = render_tag_view(K, W, H, R, t, noise=0.0)
    c = tag_corners_truth(K, R, t)
    # just outside each corner (diagonally) is white quiet zone, just inside is black
    cen = c.mean(axis=0)
    for p in c:
        d = (p - cen) / np.linalg.norm(p - cen)
        out, inn = np.round(p + 2.5 * d).astype(int), np.round(p - 2.5 * d).astype(int)
        assert img[out[1], out[0]] > 150 and img[inn[1], inn[0]] < 60


# -- a survey folder of synthetic DNG frames --------------------------------------
CASTS = np.array([0.35, 1.0, 0.75])   # camera-RGB cast of water (red absorbed), G = 1


def camera_block(model: str, width: int = 640, height: int = 360, f: float = 300.0) -> dict:
    D = {"opencv": [-0.12, 0.02, 0.0, 0.0, 0.0], "fisheye": [0.05, -0.01, 0.0, 0.0], "pinhole": []}[model]
    return {"model": model, "width": width, "height": height, "fx": f, "fy": f,
            "cx": width / 2, "cy": height / 2, "distortion": D}


def frame_pose(i: int, seed: int = 0):
    """Camera poses ~2 m above the tag, tag fully in view of a 640x360, f=300 camera."""
    rng = np.random.default_rng(seed * 1000 + i)
    return look_down_pose(rng.uniform(-0.5, 0.5), rng.uniform(-0.25, 0.25), rng.uniform(1.9, 2.1),
                          rng.uniform(-np.pi, np.pi), *np.radians(rng.uniform(-3, 3, 2)))


def synth_frame(model: str, i: int, seed: int = 0, width: int = 640, height: int = 360, f: float = 300.0):
    """(camera RGB [H, W, 3] distorted with the cast, clean linear sRGB [H, W, 3], (R, t) truth)."""
    cam = camera_block(model, width, height, f)
    K = np.array([[f, 0, cam["cx"]], [0, f, cam["cy"]], [0, 0, 1.0]])
    pose = frame_pose(i, seed)
    dist, clean = distort(lambda Kc, w, h: scene_linear(Kc, w, h, pose, seed=seed * 1000 + i),
                          K, np.asarray(cam["distortion"], float), model, width, height, margin=420)
    rgb = (dist.reshape(-1, 3) @ srgb_to_camera_matrix().T).reshape(height, width, 3) * CASTS
    return np.clip(rgb, 0, 1), clean, pose


def make_dng_survey(root: Path, model: str = "opencv", frames: int = 3, seed: int = 0, start: int = 0,
                    width: int = 640, height: int = 360) -> dict[str, dict]:
    """A survey folder (sensors from tests/survey_factory) whose images are synthetic DNGs.

    Returns {frame name: {"clean": [H, W, 3] linear sRGB, "R": .., "t": ..}}. Calling it again
    with ``start`` > 0 on an existing folder adds frames."""
    import yaml

    from survey_factory import make_survey

    root = Path(root)
    if not (root / "survey.yaml").exists():
        make_survey(root, frames=1, seconds=10.0, seed=seed)
        for p in (root / "images").iterdir():
            p.unlink()
        meta = yaml.safe_load((root / "survey.yaml").read_text())
        meta["camera"] = camera_block(model, width, height)
        (root / "survey.yaml").write_text(yaml.safe_dump(meta, sort_keys=False))
    truth = {}
    for i in range(start, start + frames):
        rgb, clean, (R, t) = synth_frame(model, i, seed, width, height)
        name = f"{int((1.0 + i / 3.0) * 1e9)}.dng"
        write_bayer_dng(root / "images" / name, rgb, as_shot_neutral=CASTS, seed=i)
        truth[name] = {"clean": clean, "R": R, "t": t}
    return truth
