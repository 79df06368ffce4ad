"""``simulate``: one synthetic rosette survey folder in the exact form of an expedition's.

Everything is validated before anything is written; files go into a partial folder beside
``out_dir`` (``.<name>.partial``) that is renamed into place at the end. Frames are rendered and
written one at a time (memory is bounded by the scene grid).

Resume: every ``checkpoint_every`` frames (and at least once a minute) the frame loop's state
— the random generators' states, the sparse model's observations, the per-frame truth rows — is
saved atomically in the partial folder, after the frames it covers are synced to disk. A killed or
failed run, started again with the same config, seed and simulator code, continues from the last
checkpoint and writes a survey byte-identical to an uninterrupted run. A partial folder from another
config, seed or code version is discarded (and logged); delete it to force a fresh start.
"""
from __future__ import annotations

import fcntl
import hashlib
import json
import logging
import os
import pickle
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import yaml

from storage.errors import SimulationError

from .camera import Intrinsics, distorted_rays, intrinsics_from_config, perturbed_intrinsics, project, undistort_maps
from .config import SimulateConfig
from .distractors import FISH, PARTICLES, SHADOW, Distractors, change_mask, composite, distractor_rngs
from .geometry import invert_T, make_T, matrix_to_quat_wxyz, quat_wxyz_to_matrix
from .raw import DngWriter, colour_model, develop_linear, expose_raw, srgb_encode, white_level
from .reference import SparseBuilder, noisy_poses
from .render import Lighting, cast, defocus_blur, defocus_sigma_px, motion_blur, shade, vignette
from .scene import TAG_PX_PER_CELL, Scene, make_scene
from .sensors import rpy_deg_matrix, simulate_dvl, simulate_imu, simulate_pressure
from .trajectory import Trajectory, WaterCurrent
from .truth_rasters import tag_frame_rasters, write_truth_rasters

logger = logging.getLogger(__name__)

# one random stream per part; "errors" (appended last, so the others keep their draws) feeds the
# systematic error sources, each from its own child so switching one off changes nothing else.
_STREAMS = ("scene", "trajectory", "imu", "dvl", "pressure", "camera", "reference", "frames", "errors")
_ERROR_STREAMS = ("imu", "dvl", "current")  # appended: earlier children keep their draws (SeedSequence.spawn)


@dataclass(frozen=True)
class SimulationSummary:
    out_dir: str  # the survey folder written
    seed: int
    frames: int  # images written
    frames_dropped: int  # frames removed by difficulty.frame_drop_fraction
    duration_s: float  # [s] survey duration (sensor span)
    path_length_m: float  # [m] horizontal path length of the body
    tag_visible_frames: int  # frames whose tag corners are all in view and unoccluded
    tag_range_median_m: float  # [m] camera-to-tag distance in those frames (NaN if none)
    tag_max_gap_s: float  # [s] longest time between two tag-visible frames
    imu_samples: int
    dvl_samples: int
    dvl_valid_fraction: float
    pressure_samples: int
    altitude_median_m: float  # [m] true DVL altitude, median
    sparse_points: int  # reference/sparse points3D
    sparse_observations: int
    bytes_written: int
    wall_s: float  # [s] generation time
    stage_s: dict = field(default_factory=dict)  # [s] wall time per part
    # fraction of all frames' pixels masked per distractor source (fish, particles, shadow, any); {} = off
    distractor_fraction: dict = field(default_factory=dict)


def error_rngs(seed: int) -> dict[str, np.random.Generator]:
    """One generator per systematic error source, children of the "errors" stream."""
    errors = np.random.SeedSequence(int(seed)).spawn(len(_STREAMS))[-1]
    return dict(zip(_ERROR_STREAMS, (np.random.default_rng(s) for s in errors.spawn(len(_ERROR_STREAMS)))))


def _check_out_dir(out_dir: Path) -> None:
    if out_dir.exists():
        if not out_dir.is_dir():
            raise SimulationError(f"output path {out_dir} exists and is not a folder")
        if any(out_dir.iterdir()):
            raise SimulationError(f"output folder {out_dir} exists and is not empty; choose a new --out or remove it")
    parent = out_dir.parent
    if parent.exists() and not os.access(parent, os.W_OK):
        raise SimulationError(f"cannot write into {parent}")


def _frame_times(cfg: SimulateConfig, duration_s: float, rng: np.random.Generator) -> tuple[np.ndarray, int]:
    lead = min(cfg.trajectory.lead_s, duration_s / 4)
    t = np.arange(lead, duration_s - lead, 1.0 / cfg.camera.rate_hz)
    if cfg.max_frames is not None:
        t = t[: cfg.max_frames]
    keep = rng.random(len(t)) >= cfg.difficulty.frame_drop_fraction
    keep[0] = True
    return t[keep], int((~keep).sum())


def _extrinsic_T(ext) -> np.ndarray:
    return make_T(quat_wxyz_to_matrix(ext.rotation_wxyz), np.asarray(ext.translation, np.float64))


def true_camera_extrinsic(cam) -> np.ndarray:
    """[4, 4] the real T_body_cam: survey.yaml's rotated by ``extrinsic_error_rpy_deg`` (camera
    axes) and shifted by ``extrinsic_error_m`` (body axes)."""
    T = _extrinsic_T(cam.extrinsic)
    T[:3, :3] = T[:3, :3] @ rpy_deg_matrix(cam.extrinsic_error_rpy_deg)
    T[:3, 3] += np.asarray(cam.extrinsic_error_m, np.float64)
    return T


def camera_stamp_ns(frame_t: np.ndarray, epoch: float, cam, jitter: np.ndarray | float) -> np.ndarray:
    """[F] int64 image stamps [ns, camera clock] of true times ``epoch + frame_t``: the camera clock
    runs behind true time by the REAL offset (nominal clock_offset_s + clock_offset_error_s)."""
    # integer ns (float64 cannot hold 1.7e18 ns exactly): epoch part + small part
    epoch_ns = int(np.floor(epoch)) * 10**9 + int(round((epoch - np.floor(epoch)) * 1e9))
    offset = cam.clock_offset_s + cam.clock_offset_error_s
    return epoch_ns + np.rint((frame_t - offset + jitter) * 1e9).astype(np.int64)


def _ns_to_s_text(stamp_ns: np.ndarray) -> np.ndarray:
    """Exact decimal seconds of integer ns stamps (strings: float64 would round the last digits)."""
    return np.array([f"{int(s) // 10**9}.{int(s) % 10**9:09d}" for s in stamp_ns], object)


def _validate(cfg: SimulateConfig, intr: Intrinsics, rays_raw: np.ndarray) -> None:
    R_bc = quat_wxyz_to_matrix(cfg.camera.extrinsic.rotation_wxyz)
    for name, ext in (("camera", cfg.camera.extrinsic), ("imu", cfg.imu.extrinsic), ("dvl", cfg.dvl.extrinsic)):
        if abs(np.linalg.norm(ext.rotation_wxyz) - 1) > 1e-3:
            raise SimulationError(f"{name}.extrinsic.rotation_wxyz {ext.rotation_wxyz} is not a unit quaternion")
    axis_b = R_bc[:, 2]
    if axis_b[2] > -0.5:
        raise SimulationError(f"camera.extrinsic must make the camera look down (optical axis in body = {axis_b.round(3).tolist()})")
    dirs_b = rays_raw.reshape(-1, 3) @ R_bc.T
    tilt = np.deg2rad(cfg.trajectory.roll_pitch_amplitude_deg) * 1.2
    worst = np.degrees(np.arccos(np.clip(-dirs_b[:, 2], -1, 1)).max() + tilt)  # [deg] from straight down
    if worst > 84:
        raise SimulationError(f"camera rays reach {worst:.1f} deg from straight down (limit 84): lower camera.hfov_deg")
    n = 2 * int(np.ceil((cfg.trajectory.radius_m + cfg.scene.margin_m) / cfg.scene.texel_m)) + 1
    gb = n * n * 40 / 1e9
    if gb > 3.0:
        raise SimulationError(f"scene grid {n}x{n} needs ~{gb:.1f} GB; raise scene.texel_m or lower radius_m/margin_m")


def _write_csv(path: Path, header: list[str], cols: list[np.ndarray], fmts: list[str]) -> None:
    cols = [np.asarray(c) for c in cols]
    if all(c.dtype.kind == "f" for c in cols):
        arr = np.column_stack(cols)
    else:  # keep int64 columns (stamp_ns) exact: float64 cannot hold 1.7e18
        arr = np.empty((len(cols[0]), len(cols)), object)
        for j, c in enumerate(cols):
            arr[:, j] = c
    np.savetxt(path, arr, fmt=fmts, delimiter=",", header=",".join(header), comments="")


def _pose_rows(T: np.ndarray) -> list[np.ndarray]:
    q = matrix_to_quat_wxyz(T[:, :3, :3])
    return [T[:, 0, 3], T[:, 1, 3], T[:, 2, 3], q[:, 0], q[:, 1], q[:, 2], q[:, 3]]


def _tag_px_per_cell(cfg: SimulateConfig, intr: Intrinsics) -> int:
    """Tag texture resolution ≈ 2 texels per image pixel at nadir (box-filtered, no aliasing)."""
    cell_m = cfg.landmark.printed().size_m / 8
    px_per_cell = cell_m * intr.fx / max(cfg.trajectory.altitude_m - 0.2, 0.3)
    return int(np.clip(round(2 * px_per_cell), 2, TAG_PX_PER_CELL))


def survey_yaml(cfg: SimulateConfig, intr: Intrinsics) -> dict:
    ext = lambda e: {"translation": [float(v) for v in e.translation], "rotation_wxyz": [float(v) for v in e.rotation_wxyz]}
    return {
        "name": cfg.name,
        "camera": {
            "model": intr.model,
            "width": intr.width,
            "height": intr.height,
            "fx": float(intr.K[0, 0]),
            "fy": float(intr.K[1, 1]),
            "cx": float(intr.K[0, 2]),
            "cy": float(intr.K[1, 2]),
            "distortion": [float(v) for v in intr.D] if intr.model != "pinhole" else [0.0, 0.0, 0.0, 0.0, 0.0],
        },
        "extrinsics": {"camera": ext(cfg.camera.extrinsic), "imu": ext(cfg.imu.extrinsic), "dvl": ext(cfg.dvl.extrinsic)},
        "clock_offsets_s": {"camera": cfg.camera.clock_offset_s, "imu": cfg.imu.clock_offset_s,
                            "dvl": cfg.dvl.clock_offset_s, "pressure": cfg.pressure.clock_offset_s},
        "landmark": {"family": cfg.landmark.family, "id": cfg.landmark.id, "size_m": cfg.landmark.size_m},
        "water": {"density_kg_m3": cfg.water.density_kg_m3, "surface_pressure_pa": cfg.water.surface_pressure_pa},
    }


_SURVEY_HEADER = """\
# Synthetic survey written by `reefmap simulate` (stages/simulate).
# Frames: world = tag frame (origin = tag centre on the seafloor, x = tag bitmap right,
#   y = tag bitmap up, z up out of the seafloor); body = x forward, y left, z up (FLU);
#   camera = OpenCV (x right, y down, z forward). extrinsics are T_body_sensor.
# Pixel centres at integer coordinates (OpenCV). Stamps: each stream's own clock;
#   true time = stamp + clock_offsets_s[stream]. pressure depth_m is the body origin's.
# DVL: velocity of the DVL point in the DVL frame; valid=0 rows carry 0 velocity;
#   altitude_m = range along the DVL's -z axis.
"""


_DISTRACTOR_README = (
    "truth/distractors/<stem>.png uint8 on the RAW image's own pixel grid (same W x H and distortion as "
    "images/<stem>.*; rectify it like the image, with nearest interpolation): 255 where fish, marine snow or "
    "the vehicle's shadow / hot spot change the radiance reaching the sensor by more than {tau:g} (relative, any "
    "channel), 0 elsewhere. truth/distractor_types/<stem>.png: bits 1 fish, 2 marine snow, 4 shadow (|factor - 1| "
    "> {tau:g}), each the change of its own compositing step. truth/clean, truth/depth and reference/ show the "
    "static scene without distractors. truth/distractors.csv: per-frame masked fractions; truth/fish.csv: the "
    "fish in view (world x y z [m], RAW pixel u v of the centre, covered pixels)")


_RESUME_FILE = ".resume.pkl"


def _resume_key(cfg: SimulateConfig, seed: int) -> str:
    """What a partial folder must match to be resumed: config, seed, the simulator's code, numpy."""
    h = hashlib.sha256(json.dumps({"cfg": cfg.model_dump(mode="json"), "seed": int(seed),
                                   "numpy": np.__version__}, sort_keys=True).encode())
    for f in sorted(Path(__file__).parent.glob("*.py")):
        h.update(f.name.encode() + f.read_bytes())
    return h.hexdigest()


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class _partial_folder:
    """The partial folder, locked by a sibling ``.lock`` file; yields the checkpoint to resume from (or
    None). On failure the folder stays, so that the next run resumes it."""

    def __init__(self, path: Path, key: str):
        self.path, self.key = path, key
        self.lock_path = path.with_name(path.name + ".lock")

    def __enter__(self):
        self._lock = open(self.lock_path, "a")
        try:
            fcntl.flock(self._lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self._lock.close()
            raise SimulationError(f"another simulate is writing {self.path}; wait for it or stop it") from None
        self.path.mkdir(exist_ok=True)
        ck, f = None, self.path / _RESUME_FILE
        if f.is_file():
            try:
                with open(f, "rb") as fh:
                    ck = pickle.load(fh)
            except Exception as e:  # a torn file cannot happen (atomic rename); an old format can
                logger.warning("discarding unreadable checkpoint %s (%s)", f, e)
            if ck is not None and ck.get("key") != self.key:
                logger.warning("discarding %s: it was written with another config, seed or simulator version",
                               self.path)
                ck = None
        if ck is None:  # start afresh
            shutil.rmtree(self.path)
            self.path.mkdir()
        else:
            logger.info("resuming the survey in %s at frame %d of %d (delete that folder to start afresh)",
                        self.path, ck["next_frame"], ck["frames"])
        return ck

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.lock_path.unlink(missing_ok=True)
        elif self.path.exists():
            logger.warning("simulate stopped; %s keeps the frames written so far: run the same command again "
                           "to resume", self.path)
        fcntl.flock(self._lock, fcntl.LOCK_UN)
        self._lock.close()
        return False


def _save_checkpoint(root: Path, state: dict) -> None:
    """Atomic: frames on disk first (os.sync), then the state file by rename (+ the folder's fsync)."""
    os.sync()
    tmp = root / (_RESUME_FILE + ".tmp")
    with open(tmp, "wb") as f:
        pickle.dump(state, f, protocol=pickle.HIGHEST_PROTOCOL)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, root / _RESUME_FILE)
    _fsync_dir(root)


def simulate(cfg: SimulateConfig, out_dir: Path, seed: int,
             progress: Callable[[int, int], None] | None = None,
             checkpoint_every: int = 100) -> SimulationSummary:
    """Write one survey folder (see docs/ARCHITECTURE.md "Survey folder") plus truth/ to ``out_dir``.

    Resumes a killed run's ``.<name>.partial`` folder when config, seed and code match (module doc)."""
    wall0 = time.perf_counter()
    stage_s: dict[str, float] = {}
    out_dir = Path(out_dir)
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise SimulationError(f"seed must be a non-negative integer, got {seed!r}")
    _check_out_dir(out_dir)
    intr = intrinsics_from_config(cfg.camera)  # nominal: written to survey.yaml
    intr_true = perturbed_intrinsics(intr, cfg.camera.focal_error, cfg.camera.principal_point_error_px)
    rays_raw = distorted_rays(intr_true)  # [H, W, 3] of the real camera
    _validate(cfg, intr_true, rays_raw)
    rngs = dict(zip(_STREAMS, (np.random.default_rng(s) for s in np.random.SeedSequence(int(seed)).spawn(len(_STREAMS)))))

    t = time.perf_counter()
    scene = make_scene(cfg.scene, cfg.landmark.printed(), cfg.difficulty, cfg.trajectory.radius_m, rngs["scene"],
                       tag_px_per_cell=_tag_px_per_cell(cfg, intr))
    stage_s["scene"] = time.perf_counter() - t
    t = time.perf_counter()
    erngs = error_rngs(seed)
    traj = Trajectory(cfg.trajectory, scene, rngs["trajectory"], WaterCurrent.from_config(cfg.water, erngs["current"]))
    frame_t, n_dropped = _frame_times(cfg, traj.duration_s, rngs["frames"])
    if len(frame_t) < 2:
        raise SimulationError(f"the survey yields {len(frame_t)} frame(s) (duration {traj.duration_s:.1f} s at "
                              f"{cfg.camera.rate_hz} Hz, max_frames={cfg.max_frames}); need at least 2")
    epoch = cfg.trajectory.start_epoch_s
    imu = simulate_imu(traj, cfg.imu, epoch, rngs["imu"], erngs["imu"])
    dvl = simulate_dvl(traj, scene, cfg.dvl, epoch, rngs["dvl"], erngs["dvl"])
    prs = simulate_pressure(traj, cfg.pressure, cfg.scene.site_depth_m, epoch, rngs["pressure"])
    stage_s["trajectory_sensors"] = time.perf_counter() - t

    tmp = out_dir.parent / f".{out_dir.name}.partial"
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    key = _resume_key(cfg, seed)
    with _partial_folder(tmp, key) as resume:
        summary = _write_all(cfg, seed, tmp, intr, intr_true, rays_raw, scene, traj, frame_t, n_dropped,
                             imu, dvl, prs, rngs, progress, stage_s, resume, checkpoint_every, key)
        if out_dir.exists():
            out_dir.rmdir()  # empty (checked above)
        os.rename(tmp, out_dir)
        _fsync_dir(out_dir.parent)
    summary = SimulationSummary(**{**asdict(summary), "out_dir": str(out_dir), "wall_s": time.perf_counter() - wall0})
    logger.info("simulated %d frames, %.0f m, %.0f s survey into %s in %.1f s", summary.frames,
                summary.path_length_m, summary.duration_s, out_dir, summary.wall_s)
    return summary


def _render_view(scene: Scene, cfg: SimulateConfig, intr: Intrinsics, rays: np.ndarray, T_wc: np.ndarray,
                 light: Lighting, blur_poses: tuple[np.ndarray, np.ndarray] | None):
    """Radiance [H, W, 3] (incl. vignetting, blur) and z-depth [H, W] of one view."""
    R, c = T_wc[:3, :3], T_wc[:3, 3]
    dirs = (rays[..., 0:1] * R[:, 0] + rays[..., 1:2] * R[:, 1] + rays[..., 2:3] * R[:, 2]).astype(np.float32)  # no BLAS
    rng_m = cast(scene, c, dirs)
    I = shade(scene, cfg.water, cfg.difficulty, light, c, dirs, rays, rng_m)
    I *= vignette(rays, cfg.camera.vignetting)[..., None]
    if blur_poses is not None:  # image motion over the exposure, on a 1/8 grid (it is smooth)
        st = 8
        P = (c + np.nan_to_num(rng_m[::st, ::st], nan=50.0)[..., None] * dirs[::st, ::st]).reshape(-1, 3)
        uvs = []
        for T in blur_poses:
            Tcw = invert_T(T)
            pc = P @ Tcw[:3, :3].T + Tcw[:3, 3]
            pc[:, 2] = np.maximum(pc[:, 2], 1e-3)
            uvs.append(project(intr, pc))
        H, W = rng_m.shape
        d = (uvs[1] - uvs[0]).reshape(-(-H // st), -(-W // st), 2).astype(np.float32)
        d = cv2.resize(d, (d.shape[1] * st, d.shape[0] * st), interpolation=cv2.INTER_LINEAR)[:H, :W]
        I = motion_blur(I, d)
    return I, (rng_m * rays[..., 2]).astype(np.float32)


def _write_all(cfg, seed, root: Path, intr, intr_true, rays_raw, scene, traj, frame_t, n_dropped,
               imu, dvl, prs, rngs, progress, stage_s, resume: dict | None = None, checkpoint_every: int = 100,
               resume_key: str = "") -> SimulationSummary:
    t = time.perf_counter()
    for sub in ("images", "sensors", "reference", "truth"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    if cfg.truth.clean:
        (root / "truth" / "clean").mkdir(exist_ok=True)
    if cfg.truth.depth:
        (root / "truth" / "depth").mkdir(exist_ok=True)
    dis_on = cfg.distractors.enabled
    if dis_on:
        (root / "truth" / "distractors").mkdir(exist_ok=True)
        (root / "truth" / "distractor_types").mkdir(exist_ok=True)
    epoch = cfg.trajectory.start_epoch_s
    with open(root / "survey.yaml", "w") as f:
        f.write(_SURVEY_HEADER)
        yaml.safe_dump(survey_yaml(cfg, intr), f, sort_keys=False, default_flow_style=None)

    # ---- sensors/ ------------------------------------------------------------------
    f9, f6 = "%.9f", "%.6f"
    _write_csv(root / "sensors" / "imu.csv", ["stamp_s", "gyro_x", "gyro_y", "gyro_z", "acc_x", "acc_y", "acc_z"],
               [imu.stamp_s, *imu.gyro.T, *imu.acc.T], [f6] + ["%.7e"] * 6)
    _write_csv(root / "sensors" / "dvl.csv", ["stamp_s", "vel_x", "vel_y", "vel_z", "valid", "altitude_m"],
               [dvl.stamp_s, *dvl.vel.T, dvl.valid.astype(int), dvl.altitude_m], [f6, "%.5f", "%.5f", "%.5f", "%d", "%.4f"])
    _write_csv(root / "sensors" / "pressure.csv", ["stamp_s", "depth_m"], [prs.stamp_s, prs.depth_m], [f6, "%.5f"])
    stage_s["sensor_files"] = time.perf_counter() - t

    # ---- frames ----------------------------------------------------------------------
    T_bc = true_camera_extrinsic(cfg.camera)  # the real mount (survey.yaml keeps the nominal one)
    col = colour_model(cfg.water)
    dng = DngWriter(cfg.camera, col, root / "images")
    e = cfg.camera.exposure_gain
    crng, frng = rngs["camera"], rngs["frames"]
    caustic_phase = frng.uniform(0, 2 * np.pi, (2, 3))
    sparse = SparseBuilder(cfg.reference, scene, rays_raw, rngs["reference"])
    n = len(frame_t)
    st_all = traj.sample(frame_t)
    T_wc_all = make_T(st_all.R_wb, st_all.p) @ T_bc
    jitter = crng.normal(0, cfg.camera.stamp_jitter_s, n) if cfg.camera.stamp_jitter_s > 0 else 0.0
    stamp_ns = camera_stamp_ns(frame_t, epoch, cfg.camera, jitter)
    if np.any(np.diff(stamp_ns) <= 0):
        raise SimulationError("camera stamps are not strictly increasing; lower camera.stamp_jitter_s")
    names = [f"{s}.dng" for s in stamp_ns]
    s_tag = cfg.landmark.printed().size_m / 2  # the real tag (survey.yaml: the nominal size)
    tag_c = np.array([[-s_tag, s_tag, 0], [s_tag, s_tag, 0], [s_tag, -s_tag, 0], [-s_tag, -s_tag, 0]])
    tag_visible = np.zeros(n, bool)
    tag_range = np.full(n, np.nan)
    half_exp = cfg.camera.exposure_s / 2
    undist_maps = undistort_maps(intr_true, intr.K)  # real camera -> pinhole view with survey.yaml's K
    t_render = t_io = 0.0
    dis = None
    tau = cfg.distractors.mask_threshold
    dis_rows, fish_rows = [], []
    if dis_on:  # own random streams (appended after _STREAMS): the draws above are unchanged
        def T_wc_at(tq):  # [F, 4, 4] true camera poses at trajectory times tq [F] s
            sq = traj.sample(tq)
            return make_T(sq.R_wb, sq.p) @ T_bc

        dis = Distractors(cfg.distractors, cfg.water, cfg.difficulty, scene, intr_true, rays_raw,
                          vignette(rays_raw, cfg.camera.vignetting), T_wc_at, frame_t, distractor_rngs(seed, len(_STREAMS)))

    def optics(I):  # thin-lens defocus from the reef's z-depth, then the lens / dome-port PSF (before the sensor)
        if cfg.camera.aperture_m > 0:
            I = defocus_blur(I, defocus_sigma_px(depth_raw, cfg.camera.aperture_m, float(intr_true.K[0, 0]),
                                                 cfg.camera.focus_distance_m))
        if cfg.camera.psf_sigma_px > 0:
            I = cv2.GaussianBlur(I, (0, 0), cfg.camera.psf_sigma_px)
        return I
    # the frame loop's whole mutable state: what a checkpoint saves and a resume restores
    gens = {**{f"sim.{k}": g for k, g in rngs.items()}, **({f"dis.{k}": g for k, g in dis.rngs.items()} if dis else {})}
    k0 = 0
    if resume is not None:
        if resume["frames"] != n:
            raise SimulationError(f"checkpoint in {root} is for {resume['frames']} frames, not {n}; delete {root}")
        for name, st in resume["generators"].items():
            gens[name].bit_generator.state = st
        sparse.obs, sparse.colours = resume["sparse_obs"], resume["sparse_colours"]
        dis_rows, fish_rows = resume["dis_rows"], resume["fish_rows"]
        tag_visible, tag_range = resume["tag_visible"], resume["tag_range"]
        t_render, t_io = resume["t_render"], resume["t_io"]
        k0 = resume["next_frame"]
    last_ck = time.monotonic()
    for k in range(k0, n):
        if k > k0 and (k % max(1, checkpoint_every) == 0 or time.monotonic() - last_ck > 60.0):
            _save_checkpoint(root, {"key": resume_key, "frames": n, "next_frame": k,
                                    "generators": {name: g.bit_generator.state for name, g in gens.items()},
                                    "sparse_obs": sparse.obs, "sparse_colours": sparse.colours,
                                    "dis_rows": dis_rows, "fish_rows": fish_rows, "tag_visible": tag_visible,
                                    "tag_range": tag_range, "t_render": t_render, "t_io": t_io})
            last_ck = time.monotonic()
        t0 = time.perf_counter()
        T_wc = T_wc_all[k]
        light = Lighting(gain=float(max(0.2, 1 + cfg.difficulty.flicker_std * frng.standard_normal())),
                         caustic_phase=caustic_phase, time_s=float(frame_t[k]))
        blur = None
        if cfg.difficulty.motion_blur:
            sb = traj.sample(np.array([frame_t[k] - half_exp, frame_t[k] + half_exp]))
            Tb = make_T(sb.R_wb, sb.p) @ T_bc
            blur = (Tb[0], Tb[1])
        I_raw, depth_raw = _render_view(scene, cfg, intr_true, rays_raw, T_wc, light, blur)
        if dis is not None:  # distractors join the scene radiance before the optics and the sensor
            layers = dis.render(T_wc, T_wc @ invert_T(T_bc), float(frame_t[k]), depth_raw, light.gain)
            I_dis, type_bits = composite(I_raw, layers, tau)
            I_dis, I_raw = optics(I_dis), optics(I_raw)  # I_raw: the static scene (truth/clean, the sparse model)
            dis_mask = change_mask(I_dis, I_raw, tau)  # what reaches the sensor, vs the scene without them
        else:
            I_raw = optics(I_raw)
            I_dis = I_raw
        # the undistorted pinhole view (same K): resample the RAW view's rays, as rectify does
        I_cl = cv2.remap(I_raw, *undist_maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        depth_cl = cv2.remap(depth_raw, *undist_maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                             borderValue=float("nan"))
        raw = expose_raw(e * I_dis, cfg.camera, col, crng)
        srgb_raw = (srgb_encode(develop_linear(e * I_raw, col)) * 255 + 0.5).astype(np.uint8)
        clean8 = (srgb_encode(develop_linear(e * I_cl, col)) * 255 + 0.5).astype(np.uint8)
        # tag visibility: all corners in the RAW frame and not hidden
        T_cw = invert_T(T_wc)
        pc = tag_c @ T_cw[:3, :3].T + T_cw[:3, 3]
        if np.all(pc[:, 2] > 0.1):
            uv = project(intr_true, pc)
            ui, vi = np.rint(uv[:, 0]).astype(int), np.rint(uv[:, 1]).astype(int)
            if np.all((ui >= 1) & (ui < intr.width - 1) & (vi >= 1) & (vi < intr.height - 1)):
                d = depth_raw[vi, ui]
                if np.all(np.abs(d - pc[:, 2]) < 0.05):
                    tag_visible[k] = True
                    tag_range[k] = float(np.linalg.norm(T_cw[:3, 3]))
        t1 = time.perf_counter()
        stem = str(stamp_ns[k])
        dng.write(raw, stem)
        if cfg.truth.clean:
            cv2.imwrite(str(root / "truth" / "clean" / f"{stem}.png"), clean8[..., ::-1])
        if cfg.truth.depth and k % cfg.truth.depth_every == 0:
            np.save(root / "truth" / "depth" / f"{stem}.npy", depth_cl)
        if dis is not None:  # masks on the RAW grid; 0/255 union, and one bit per source
            cv2.imwrite(str(root / "truth" / "distractors" / f"{stem}.png"), dis_mask.astype(np.uint8) * 255)
            cv2.imwrite(str(root / "truth" / "distractor_types" / f"{stem}.png"), type_bits)
            dis_rows.append([stamp_ns[k], len(layers.fish_seen), *((type_bits & b).astype(bool).mean()
                                                                 for b in (FISH, PARTICLES, SHADOW)), dis_mask.mean()])
            fish_rows += [[stamp_ns[k], i, *p, *uv, npx] for i, p, uv, npx in layers.fish_seen]
        sparse.observe(intr_true, T_wc, depth_raw, srgb_raw)
        t2 = time.perf_counter()
        t_render += t1 - t0
        t_io += t2 - t1
        if progress is not None:
            progress(k + 1, n)
    stage_s["render"] = t_render
    stage_s["frame_io"] = t_io

    # ---- reference/ and truth/ --------------------------------------------------------
    t = time.perf_counter()
    true_stamp = epoch + frame_t
    T_ref = noisy_poses(T_wc_all, cfg.reference, rngs["reference"])
    pose_hdr = ["stamp_s", "x", "y", "z", "qw", "qx", "qy", "qz"]
    pose_fmt = [f9] + ["%.6f"] * 3 + ["%.9f"] * 4
    # reference stamps are the images' own (camera clock; docs/ARCHITECTURE.md "Survey folder"), truth's are true time
    _write_csv(root / "reference" / "trajectory.csv", pose_hdr, [_ns_to_s_text(stamp_ns), *_pose_rows(T_ref)],
               ["%s"] + pose_fmt[1:])
    n_pts, n_obs = sparse.write(root / "reference" / "sparse", intr, names, T_ref)
    tr = root / "truth"
    # truth: common clock (true time); the optional `image` column names each row's frame exactly,
    # whatever the camera's residual clock error (docs/ARCHITECTURE.md "Survey folder")
    _write_csv(tr / "trajectory.csv", pose_hdr + ["image"], [true_stamp, *_pose_rows(T_wc_all), np.array(names, object)],
               pose_fmt + ["%s"])
    _write_csv(tr / "frames.csv", ["stamp_ns", "stamp_s", "tag_visible", "tag_range_m"],
               [stamp_ns, true_stamp, tag_visible.astype(int), tag_range], ["%d", f9, "%d", "%.4f"])
    st = imu.state
    T_wb = make_T(st.R_wb, st.p)
    _write_csv(tr / "body.csv", ["stamp_s", "x", "y", "z", "qw", "qx", "qy", "qz", "vx", "vy", "vz", "wx", "wy", "wz",
                                 "ax", "ay", "az"],
               [epoch + st.t, *_pose_rows(T_wb), *st.v.T, *st.omega_b.T, *st.a.T], [f6] + ["%.7e"] * 16)
    _write_csv(tr / "imu.csv", ["stamp_s", "stamp_true_s", "gyro_x", "gyro_y", "gyro_z", "acc_x", "acc_y", "acc_z",
                                "bg_x", "bg_y", "bg_z", "ba_x", "ba_y", "ba_z"],
               [imu.stamp_s, epoch + imu.t_true, *imu.gyro_true.T, *imu.acc_true.T, *imu.gyro_bias.T, *imu.acc_bias.T],
               [f6, f6] + ["%.7e"] * 12)
    wt = [] if dvl.water_track is None else [dvl.water_track.astype(np.float64)]  # column only when the fallback is on
    _write_csv(tr / "dvl.csv", ["stamp_s", "stamp_true_s", "vel_x", "vel_y", "vel_z", "altitude_m", "in_lock", "outlier"]
               + ["water_track"] * len(wt),
               [dvl.stamp_s, epoch + dvl.t_true, *dvl.vel_true.T, dvl.altitude_true_m,
                dvl.in_lock.astype(np.float64), dvl.outlier.astype(np.float64), *wt],
               [f6, f6] + ["%.6f"] * 4 + ["%d", "%d"] + ["%d"] * len(wt))
    if traj.current is not None:  # the water current at the IMU instants (world x, y; still water: no file)
        c = traj.current.velocity(imu.t_true)
        _write_csv(tr / "water_current.csv", ["stamp_s", "current_x", "current_y"], [epoch + imu.t_true, c[:, 0], c[:, 1]],
                   [f6, "%.6f", "%.6f"])
    dis_fraction = {}
    if dis_on:
        a = np.array([r[1:] for r in dis_rows], np.float64)
        _write_csv(tr / "distractors.csv", ["stamp_ns", "fish_in_view", "fish_fraction", "particles_fraction",
                                            "shadow_fraction", "masked_fraction"],
                   [stamp_ns, a[:, 0].astype(np.int64), a[:, 1], a[:, 2], a[:, 3], a[:, 4]],
                   ["%d", "%d", "%.6f", "%.6f", "%.6f", "%.6f"])
        f = np.array(fish_rows, object).reshape(-1, 8)
        _write_csv(tr / "fish.csv", ["stamp_ns", "fish_id", "x", "y", "z", "u", "v", "pixels"],
                   [f[:, 0].astype(np.int64), f[:, 1].astype(np.int64), *(f[:, j].astype(np.float64) for j in range(2, 7)),
                    f[:, 7].astype(np.int64)], ["%d", "%d", "%.4f", "%.4f", "%.4f", "%.2f", "%.2f", "%d"])
        dis_fraction = dict(zip(("fish", "particles", "shadow", "any"), (float(v) for v in a[:, 1:].mean(0))))
    _write_csv(tr / "pressure.csv", ["stamp_s", "stamp_true_s", "depth_m"],
               [prs.stamp_s, epoch + prs.t_true, prs.depth_true_m], [f6, f6, "%.6f"])
    (tr / "tag_pose.json").write_text(json.dumps({
        "frame": "world = tag frame; T_world_tag = identity",
        "T_world_tag": np.eye(4).tolist(),
        "family": cfg.landmark.family, "id": cfg.landmark.id, "size_m": cfg.landmark.printed().size_m,
        **({"size_m_nominal": cfg.landmark.size_m} if cfg.landmark.print_scale_error else {}),
        "corners_world_m": tag_c.tolist(),
        "corner_order": "top-left, top-right, bottom-right, bottom-left of the bitmap (OpenCV ArUco / IPPE_SQUARE)",
    }, indent=2))
    (tr / "sensors.json").write_text(json.dumps({
        "conventions": {
            "stamps": "sensor files carry the sensor's clock: true = stamp + clock_offset_s; truth/*.csv stamp_s "
                      "is true time except truth/{imu,dvl,pressure}.csv whose stamp_s matches the sensor file row",
            "depth": "truth/depth/<stamp_ns>.npy float32 z-depth [m] of the UNDISTORTED pinhole view with the "
                     "K of survey.yaml (NaN = no hit); truth/clean/<stamp_ns>.png the matching noise-free sRGB",
            "body": "x forward, y left, z up; pressure depth is the body origin's",
            **({"distractors": _DISTRACTOR_README.format(tau=cfg.distractors.mask_threshold)} if dis_on else {}),
        },
        "seed": int(seed),
        "clock_offsets_s": survey_yaml(cfg, intr)["clock_offsets_s"],
        "imu": {**cfg.imu.model_dump(mode="json"), "gyro_bias_initial": imu.gyro_bias[0].tolist(),
                "acc_bias_initial": imu.acc_bias[0].tolist(),
                "gyro_noise_std_discrete": cfg.imu.gyro_noise_density * np.sqrt(cfg.imu.rate_hz),
                "acc_noise_std_discrete": cfg.imu.acc_noise_density * np.sqrt(cfg.imu.rate_hz)},
        "dvl": {**cfg.dvl.model_dump(mode="json"), "dropout_true_s": None if dvl.dropout_s is None else
                [epoch + dvl.dropout_s[0], epoch + dvl.dropout_s[1]]},
        "pressure": cfg.pressure.model_dump(mode="json"),
        "errors": {  # the real sensors against survey.yaml's nominal calibration (simulator only)
            "T_body_cam_true": T_bc.tolist(), "K_true": intr_true.K.tolist(),
            "camera_clock_offset_true_s": cfg.camera.clock_offset_s + cfg.camera.clock_offset_error_s,
            **({"tag_size_true_m": cfg.landmark.printed().size_m} if cfg.landmark.print_scale_error else {}),
            "dvl_velocity_scale": (1 + cfg.dvl.scale_error) * (1 + cfg.dvl.sound_speed_error),
            "R_body_dvl_true": (quat_wxyz_to_matrix(cfg.dvl.extrinsic.rotation_wxyz)
                                @ rpy_deg_matrix(cfg.dvl.misalignment_rpy_deg)).tolist(),
            "dvl_in_lock_fraction": float(dvl.in_lock.mean()), "dvl_outliers": int(dvl.outlier.sum()),
            "gyro_scale": [1 + v for v in cfg.imu.gyro_scale_error],
        },
        "camera": {"K": intr.K.tolist(), "distortion": intr.D.tolist(), "model": intr.model,
                   "black_level": cfg.camera.black_level_dn, "white_level": white_level(cfg.camera),
                   "cfa": "RGGB", "exposure_gain": e, "full_well_e": cfg.camera.full_well_e,
                   "read_noise_dn": cfg.camera.read_noise_dn,
                   "cam_from_srgb_linear": col.cam_from_srgb.tolist(), "as_shot_neutral": col.neutral.tolist(),
                   "srgb_linear_from_wb_cam": col.srgb_from_wbcam.tolist(),
                   "white_srgb_linear": col.white_srgb.tolist(), "color_matrix1": col.color_matrix1.tolist()},
    }, indent=2))
    dump = cfg.model_dump(mode="json", exclude=None if dis_on else {"distractors"})  # off: the file as before
    (tr / "config.yaml").write_text(yaml.safe_dump({"seed": int(seed), **dump}, sort_keys=False))
    step = max(1, int(round(0.02 / scene.texel_m)))
    np.savez(tr / "heightfield.npz", height_m=scene.height_m[::step, ::step],
             x0_m=np.float64(-scene.extent_m), y0_m=np.float64(-scene.extent_m), spacing_m=np.float64(scene.texel_m * step))
    # the same seafloor and its albedo as tag-frame GeoTIFFs at the scene's texel (truth_rasters.py)
    write_truth_rasters(tr, tag_frame_rasters(scene.height_m, scene.albedo, scene.extent_m, scene.texel_m, np.eye(4),
                                              scene.tag_rgba, scene.tag_extent_m))
    stage_s["reference_truth"] = time.perf_counter() - t

    (root / _RESUME_FILE).unlink(missing_ok=True)  # complete: nothing to resume
    vis_t = frame_t[tag_visible]
    gaps = np.diff(np.concatenate([[frame_t[0]], vis_t, [frame_t[-1]]])) if len(vis_t) else np.array([frame_t[-1] - frame_t[0]])
    nbytes = sum(p.stat().st_size for p in root.rglob("*") if p.is_file())
    return SimulationSummary(
        out_dir=str(root), seed=int(seed), frames=n, frames_dropped=n_dropped, duration_s=traj.duration_s,
        path_length_m=traj.path_length_m, tag_visible_frames=int(tag_visible.sum()),
        tag_range_median_m=float(np.nanmedian(tag_range)) if tag_visible.any() else float("nan"),
        tag_max_gap_s=float(gaps.max()), imu_samples=len(imu.t_true), dvl_samples=len(dvl.t_true),
        dvl_valid_fraction=float(dvl.valid.mean()), pressure_samples=len(prs.t_true),
        altitude_median_m=float(np.median(dvl.altitude_true_m)), sparse_points=n_pts, sparse_observations=n_obs,
        bytes_written=int(nbytes), wall_s=0.0, stage_s=dict(stage_s), distractor_fraction=dis_fraction)
