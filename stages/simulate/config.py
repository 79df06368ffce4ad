"""Typed config of the survey simulator (``reefmap simulate``) and the preset loader.

Every field carries its meaning and unit. Presets live in ``configs/presets/<name>.yaml``
and hold only the values that differ from the defaults below; ``load_preset`` applies
dotted overrides (``{"trajectory.radius_m": 3.0}``) on top and validates the result.

Frames (see also ``stages/simulate/__init__.py``):
  world  = the tag's frame: origin at the tag centre on the seafloor, x to the right of
           the tag bitmap, y towards its top row, z up out of the seafloor (OpenCV
           ArUco object-point convention, so ``solvePnP`` on the tag returns T_cam_world).
  body   = x forward, y left, z up (REP-103 FLU), origin at the vehicle's reference point
           (where the pressure sensor is).
  camera = OpenCV (x right, y down, z forward = down when the vehicle is level).
"""
from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, ValidationError, model_validator

from storage.config_base import Section, YamlProblem, format_validation_error, load_yaml, read_yaml_mapping, safe_repr
from storage.errors import SimulationError
from storage.paths import data_dir

PRESET_DIR = data_dir("configs") / "presets"   # the checkout's configs/presets, or the wheel's copy

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


class Extrinsic(Section):
    """T_body_sensor: the sensor's pose in the body frame."""

    translation: Vec3 = (0.0, 0.0, 0.0)  # [m] sensor origin in body (FLU) coordinates
    rotation_wxyz: Quat = (1.0, 0.0, 0.0, 0.0)  # unit quaternion w x y z, R_body_sensor


class SceneConfig(Section):
    """The procedural reef around the tag."""

    margin_m: float = Field(4.0, gt=0)  # [m] terrain beyond the rosette radius on each side
    texel_m: float = Field(0.01, gt=0.001, le=0.05)  # [m] heightfield / albedo grid spacing
    site_depth_m: float = Field(12.0, gt=0)  # [m] water depth of the tag (seafloor at origin)
    undulation_m: float = Field(0.15, ge=0)  # [m] amplitude of the 2-10 m sand undulation
    ripple_amplitude_m: float = Field(0.015, ge=0)  # [m] sand ripple amplitude
    ripple_wavelength_m: float = Field(0.12, gt=0)  # [m] sand ripple wavelength
    coral_density_per_m2: float = Field(0.06, ge=0)  # [1/m²] coral heads per square metre
    coral_max_height_m: float = Field(0.9, ge=0)  # [m] tallest coral head
    coral_max_radius_m: float = Field(1.2, gt=0)  # [m] widest coral head (base radius)
    seagrass_fraction: float = Field(0.15, ge=0, le=1)  # area fraction of seagrass patches
    tag_clear_radius_m: float = Field(0.6, gt=0)  # [m] flat sand around the tag (no corals)
    tag_margin_cells: int = Field(1, ge=1)  # white quiet zone around the tag [tag cells]


class LandmarkConfig(Section):
    """The AprilTag at the world origin (written to survey.yaml ``landmark``)."""

    family: Literal["tag36h11"] = "tag36h11"  # AprilTag family (OpenCV DICT_APRILTAG_36h11)
    id: int = Field(0, ge=0, le=586)  # tag id in the family
    size_m: float = Field(0.30, gt=0)  # [m] edge of the black square (nominal: written to survey.yaml)
    # [fraction] realism error (issue 12; simulator only): the PRINTED black square is size_m * (1 + e),
    # survey.yaml keeps size_m. A tag printed on an office printer and taken as its nominal size: printer
    # scaling of 0.2-1 % ("fit to page" much more), which is why calibration-target guides say to measure the
    # print (Kalibr wiki "Calibration targets").
    # Every tag-derived position scales by 1 + e about the tag.
    print_scale_error: float = Field(0.0, ge=-0.05, le=0.05)

    def printed(self) -> "LandmarkConfig":
        """The tag as printed (the true size the scene is rendered with)."""
        return self.model_copy(update={"size_m": self.size_m * (1 + self.print_scale_error)})


class TrajectoryConfig(Section):
    """Rosette: straight passes through the centre joined by U-turns at the petal tips."""

    radius_m: float = Field(10.0, gt=0.5)  # [m] petal tip distance from the tag (R)
    lines: int = Field(32, ge=1)  # passes through the centre in the FULL rosette; spacing pi/lines
    lines_flown: int | None = Field(None, ge=1)  # passes actually flown (None = all; half = lines/2)
    altitude_m: float = Field(2.0, gt=0.3)  # [m] commanded height of the body above the seafloor
    terrain_follow_s: float = Field(6.0, gt=0)  # [s] low-pass (Gaussian sigma) of the altitude loop
    speed_mps: float = Field(0.25, gt=0)  # [m/s] cruise speed along the path
    max_yaw_rate_radps: float = Field(0.3, gt=0)  # [rad/s] caps speed in turns: v <= w_max * rho
    min_speed_mps: float = Field(0.04, gt=0)  # [m/s] speed at the start / end of the survey
    corner_smoothing_m: float = Field(0.35, gt=0)  # [m] Gaussian sigma that rounds the polyline
    roll_pitch_amplitude_deg: float = Field(1.5, ge=0)  # [deg] slow roll / pitch oscillation
    roll_pitch_period_s: float = Field(9.0, gt=0)  # [s] period of that oscillation
    start_epoch_s: float = Field(1709290000.0, ge=0)  # [s] true time of the survey start (UNIX)
    lead_s: float = Field(2.0, ge=0)  # [s] sensors run this long before the first / after the last frame

    @property
    def n_lines(self) -> int:
        return self.lines if self.lines_flown is None else self.lines_flown


class CameraConfig(Section):
    """The downward camera: calibration written to survey.yaml and the RAW sensor model."""

    model: Literal["opencv", "fisheye", "pinhole"] = "opencv"  # distortion model
    width: int = Field(640, ge=32, le=8192)  # [px] RAW frame width (even)
    height: int = Field(360, ge=32, le=8192)  # [px] RAW frame height (even)
    hfov_deg: float = Field(105.0, gt=10, lt=170)  # [deg] horizontal FOV of the DISTORTED image
    distortion: tuple[float, ...] = (-0.12, 0.02, 0.0, 0.0, 0.0)  # opencv k1 k2 p1 p2 k3 | fisheye k1..k4
    rate_hz: float = Field(3.0, gt=0, le=30)  # [Hz] frame rate
    exposure_s: float = Field(0.004, gt=0, le=0.2)  # [s] exposure time (motion blur length)
    exposure_gain: float = Field(1.0, gt=0)  # scene radiance -> fraction of full scale
    bit_depth: Literal[12, 14, 16] = 14  # ADC bits (stored in 16-bit DNG samples)
    black_level_dn: int = Field(512, ge=0)  # [DN] black level
    full_well_e: float = Field(12000.0, gt=0)  # [e-] electrons at the white level (shot noise)
    read_noise_dn: float = Field(3.0, ge=0)  # [DN] Gaussian read noise std
    vignetting: float = Field(0.5, ge=0, le=1)  # blend 0 (none) .. 1 (full cos^4 falloff)
    psf_sigma_px: float = Field(0.0, ge=0, le=5)  # [px] Gaussian lens/dome-port blur (0 = sharp)
    # ---- defocus (thin lens; 0 = pinhole, the default): circle of confusion c_px = A fx |1/z - 1/z_f|
    # (Potmesil & Chakravarty 1981), rendered per pixel from the z-depth (stages/simulate/render.py
    # defocus_blur). [m] effective entrance-pupil diameter A = focal length / f-number: e.g. a 4.4 mm
    # f/2.8 action-camera lens 1.6 mm, a 16 mm f/5.6 lens behind a dome port ~3 mm (Shortis 2015: the
    # dome's virtual image lies close, so near-focus and depth of field matter underwater).
    aperture_m: float = Field(0.0, ge=0, le=0.05)
    focus_distance_m: float = Field(2.0, gt=0.05)  # [m] z-depth in focus (in water, along the optical axis)
    extrinsic: Extrinsic = Extrinsic(
        translation=(0.113, 0.060, -0.192), rotation_wxyz=(0.0, 0.70710678, -0.70710678, 0.0)
    )  # T_body_camera: camera x = -body y (right), y = -body x (image top = forward), z = down
    clock_offset_s: float = 0.0  # [s] nominal offset written to survey.yaml: true time = file stamp + offset
    stamp_jitter_s: float = Field(0.0, ge=0)  # [s] std of the stamp error (not the exposure time)
    # ---- calibration and sync errors: applied to the simulated camera only; survey.yaml keeps the
    # nominal values above, as a real survey's does (a calibration is never exactly the truth).
    # [s] true offset - nominal offset (residual sync error, NOT in survey.yaml). Software-stamped
    # cameras (USB3 / GigE, stamped on arrival) lag the exposure by ~10-50 ms (transfer + driver
    # latency; e.g. Furgale et al. 2013 "Unified temporal and spatial calibration", IROS: camera-IMU
    # delays of several ms to tens of ms found by Kalibr).
    clock_offset_error_s: float = 0.0
    # [deg] roll, pitch, yaw (x, y, z of the CAMERA frame) of the real mount against survey.yaml's:
    # R_body_cam_true = R_body_cam_nominal @ R_xyz(err). CAD / hand-measured mounts err by ~0.2-1 deg
    # (Kalibr-class calibration: ~0.05-0.1 deg; Furgale et al. 2013).
    extrinsic_error_rpy_deg: Vec3 = (0.0, 0.0, 0.0)
    extrinsic_error_m: Vec3 = (0.0, 0.0, 0.0)  # [m] lever-arm error in body (FLU) axes: t_true = t_nominal + err (tape measure: ~1-2 cm)
    # fx_true = fx (1 + focal_error), fy likewise. In-water calibrations of a dome-port camera drift by
    # ~0.2-1 % with water temperature / salinity and dome position (Shortis 2015, "Calibration
    # techniques for accurate measurements by underwater camera systems", Sensors 15).
    focal_error: float = Field(0.0, gt=-0.1, lt=0.1)
    principal_point_error_px: tuple[float, float] = (0.0, 0.0)  # [px of this frame] (cx, cy)_true - nominal (Shortis 2015: a few px)

    @model_validator(mode="after")
    def _check(self) -> "CameraConfig":
        if self.width % 2 or self.height % 2:
            raise ValueError(f"width and height must be even for a Bayer mosaic, got {self.width}x{self.height}")
        need = {"opencv": (4, 5), "fisheye": (4,), "pinhole": (0, 4, 5)}[self.model]
        if len(self.distortion) not in need:
            raise ValueError(f"camera.model={self.model} needs {need} distortion coefficients, got {len(self.distortion)}")
        if self.model == "pinhole" and any(self.distortion):
            raise ValueError("camera.model=pinhole needs all-zero distortion")
        return self


class ImuConfig(Section):
    """MEMS IMU (defaults: TDK ICM-20602 datasheet noise densities; Kalibr noise model)."""

    rate_hz: float = Field(100.0, gt=0, le=2000)  # [Hz] sample rate
    gyro_noise_density: float = Field(6.98e-5, ge=0)  # [rad/s/√Hz] 0.004 °/s/√Hz (ICM-20602)
    gyro_random_walk: float = Field(2.0e-5, ge=0)  # [rad/s²/√Hz] bias random walk
    gyro_bias_std: float = Field(0.005, ge=0)  # [rad/s] std of the turn-on bias per axis
    acc_noise_density: float = Field(9.8e-4, ge=0)  # [m/s²/√Hz] 100 µg/√Hz (ICM-20602)
    acc_random_walk: float = Field(3.0e-4, ge=0)  # [m/s³/√Hz] bias random walk
    acc_bias_std: float = Field(0.05, ge=0)  # [m/s²] std of the turn-on bias per axis
    gravity_mps2: float = Field(9.80665, gt=0)  # [m/s²] local gravity
    extrinsic: Extrinsic = Extrinsic()  # T_body_imu
    clock_offset_s: float = -0.012  # [s] true time = file stamp + offset
    stamp_jitter_s: float = Field(0.0002, ge=0)  # [s] std of the stamp error
    # ---- errors beyond white noise + bias random walk (all 0 = the ideal IMU above)
    # gyro scale-factor error per IMU axis [fraction]: gyro = (1 + s) omega + bias + noise.
    # TDK ICM-20602 datasheet: sensitivity scale factor tolerance +-1 % (25 C), +-2 % over temperature;
    # a factory-calibrated AHRS (VectorNav VN-100, Xsens MTi-3) keeps it below ~0.5 %.
    gyro_scale_error: Vec3 = (0.0, 0.0, 0.0)
    # [rad/s] in-run bias instability, a first-order Gauss-Markov process per axis (std; Maybeck 1979
    # ch. 4.9: b_k = b_{k-1} e^(-dt/tau) + std sqrt(1 - e^(-2 dt/tau)) w_k) on top of the random walk.
    # MEMS of the class small AUVs carry: 5-10 deg/h (VectorNav VN-100 datasheet < 10 deg/h; ADIS16470
    # 8 deg/h); 10 deg/h = 4.85e-5 rad/s.
    gyro_bias_instability_radps: float = Field(0.0, ge=0)
    gyro_bias_corr_s: float = Field(300.0, gt=0)  # [s] correlation time tau of that process


class DvlConfig(Section):
    """Doppler velocity log: bottom-track velocity of the DVL point in the DVL frame."""

    rate_hz: float = Field(10.0, gt=0, le=100)  # [Hz] ping rate (4-15 Hz typical)
    vel_noise_std_mps: float = Field(0.004, ge=0)  # [m/s] white noise per axis
    vel_noise_rel: float = Field(0.01, ge=0)  # fraction of |v| added to the noise std
    invalid_fraction: float = Field(0.02, ge=0, lt=1)  # fraction of pings flagged valid=0
    dropout_at_fraction: float | None = Field(0.6, ge=0, le=1)  # where in the survey the dropout starts (None = none)
    dropout_s: float = Field(8.0, ge=0)  # [s] length of the dropout (no rows at all)
    altitude_noise_std_m: float = Field(0.01, ge=0)  # [m] altitude noise
    altitude_glitch_prob: float = Field(0.005, ge=0, lt=1)  # probability of a near-zero altitude
    extrinsic: Extrinsic = Extrinsic(translation=(0.0, 0.0, 0.1))  # T_body_dvl
    clock_offset_s: float = 0.035  # [s] true time = file stamp + offset
    stamp_jitter_s: float = Field(0.001, ge=0)  # [s] std of the stamp error
    # ---- systematic errors (all 0 / off = the ideal DVL above); survey.yaml keeps the nominal mount.
    # [fraction] scale-factor error: vel = (1 + scale_error)(1 + sound_speed_error) v_true + noise.
    # Teledyne RDI Pathfinder datasheet: long-term accuracy +-0.4 % +-0.2 cm/s (600 kHz);
    # Nortek DVL1000: +-0.1 % +-0.1 cm/s.
    scale_error: float = Field(0.0, gt=-0.1, lt=0.1)
    # [fraction] (c_true - c_assumed) / c_assumed: a piston-transducer DVL's velocity scales with the
    # sound speed it assumes. Medwin 1975 (c = 1449.2 + 4.6T - 0.055T^2 + 0.00029T^3 + (1.34 - 0.01T)(S - 35)
    # + 0.016z): at 28 C, dc/dT = 2.2 m/s/K and dc/dS = 1.1 m/s/PSU, so a 2 K thermistor error or a
    # 4 PSU salinity setting error gives 0.3 %; a fixed 1500 m/s in 28 C sea water (c = 1541) gives 2.7 %.
    sound_speed_error: float = Field(0.0, gt=-0.1, lt=0.1)
    # [deg] roll, pitch, yaw (x, y, z of the DVL frame) of the real mount against survey.yaml's:
    # R_body_dvl_true = R_body_dvl_nominal @ R_xyz(err). Uncalibrated mounts are off by ~0.5-2 deg
    # (Kinsey & Whitcomb 2007, "In situ alignment calibration of attitude and Doppler sensors for
    # precision underwater vehicle navigation", IEEE J. Oceanic Eng. 32(2)).
    misalignment_rpy_deg: Vec3 = (0.0, 0.0, 0.0)
    # ---- bottom lock from the beam geometry (off = every ping in lock): a Janus 4-beam DVL needs 3
    # beams with a bottom echo; a beam fails when its range is below min_range_m or it hits the
    # seafloor at a grazing angle (coral-head flanks: the echo is spread and weak). After a loss the
    # DVL needs reacquire_s of good pings to report again.
    bottom_lock_model: bool = False
    beam_angle_deg: float = Field(30.0, gt=5, lt=60)  # [deg] beam tilt from the DVL's -z axis (Pathfinder: 30; Nortek DVL1000: 25)
    beam_min_range_m: float = Field(0.3, ge=0)  # [m] shortest slant range with a bottom echo (Pathfinder 600 kHz: ~0.3 m altitude)
    beam_max_incidence_deg: float = Field(75.0, gt=10, le=90)  # [deg] beam vs seafloor-normal angle beyond which the echo is lost
    reacquire_s: float = Field(1.0, ge=0)  # [s] lock needs this long of good beams after a loss
    # [fraction] pings flagged valid but wrong (beam on a fish / moving seagrass / side-lobe), and the
    # std [m/s] of their error per axis: the EKF's innovation gate must reject them.
    outlier_fraction: float = Field(0.0, ge=0, lt=0.5)
    outlier_std_mps: float = Field(0.2, ge=0)
    # Water-track fallback (off = a ping without bottom lock is valid=0): a ping that lost bottom lock
    # (bottom_lock_model) reports the water-mass velocity instead, i.e. the DVL's velocity through the
    # water (v_ground - water.current_mps), flagged valid=1, with the same scale / mount errors and noise.
    # Teledyne RDI DVLs output both (PD6 records :BI bottom-track and :WI water-mass, instrument frame;
    # "WorkHorse Navigator / Pathfinder DVL Guide"); a driver that forwards "the best available
    # velocity" without its reference puts velocities through the water into sensors/dvl.csv, which has
    # no reference column. The product's motion model cannot tell them apart.
    water_track_fallback: bool = False


class PressureConfig(Section):
    """Pressure depth of the body origin (no extrinsic in survey.yaml)."""

    rate_hz: float = Field(22.0, gt=0, le=200)  # [Hz]
    depth_noise_std_m: float = Field(0.004, ge=0)  # [m] white noise (Bar30-class sensor)
    clock_offset_s: float = 0.08  # [s] true time = file stamp + offset
    stamp_jitter_s: float = Field(0.001, ge=0)  # [s]


class WaterConfig(Section):
    """Water optics (Akkaynak & Treibitz 2018 revised image-formation model) and density."""

    density_kg_m3: float = Field(1025.0, gt=900)  # [kg/m³] written to survey.yaml
    surface_pressure_pa: float = Field(101325.0, gt=0)  # [Pa] written to survey.yaml
    illuminant_rgb: Vec3 = (0.55, 0.95, 1.0)  # linear sRGB of the downwelling light at the seafloor
    attenuation_per_m: Vec3 = (0.45, 0.10, 0.14)  # [1/m] beta^D (direct signal) per R G B
    backscatter_per_m: Vec3 = (0.35, 0.12, 0.12)  # [1/m] beta^B per R G B
    veiling_rgb: Vec3 = (0.02, 0.10, 0.13)  # B^inf: backscatter at infinite range, linear sRGB
    # ---- water current (issue 12; all 0 = still water, the default). The vehicle keeps its track over
    # ground and points its nose into the flow it moves through: heading = direction of the velocity
    # through the water (v_ground - current), so a cross-current turns the heading off the course by
    # the crab angle asin(c_cross / |v_water|) and the body-frame ground velocity gains a sideslip.
    # A bottom-track DVL still measures velocity over ground (the current changes it only through
    # that attitude); dvl.water_track_fallback makes the current enter the DVL itself.
    # Reef-flat and fore-reef flows of 0.05-0.3 m/s, wave- and tide-driven, varying over minutes to
    # hours (Monismith 2007, "Hydrodynamics of coral reefs", Annu. Rev. Fluid Mech. 39:37-55).
    current_mps: tuple[float, float] = (0.0, 0.0)  # [m/s] mean current, world x, y (towards)
    current_variation_mps: float = Field(0.0, ge=0)  # [m/s] amplitude of the slow sinusoidal variation per axis
    current_period_s: float = Field(900.0, gt=0)  # [s] period of that variation on x (y: 1.31x, random phases)


class DifficultyConfig(Section):
    """Visual difficulty of benthic imagery; every knob off = easy imagery."""

    sand_patch_fraction: float = Field(0.0, ge=0, le=1)  # area fraction of texture-less sand
    turbidity: float = Field(1.0, ge=0.1)  # multiplies attenuation and backscatter coefficients
    flicker_std: float = Field(0.0, ge=0)  # relative std of the per-frame light level
    caustics: float = Field(0.0, ge=0, le=1)  # contrast of moving sunlight caustics
    caustic_scale_m: float = Field(0.5, gt=0)  # [m] cell size of the caustic network
    light_falloff: float = Field(0.0, ge=0, le=1)  # strength of an off-centre lamp hot spot
    motion_blur: bool = False  # integrate the image over exposure_s
    frame_drop_fraction: float = Field(0.0, ge=0, lt=1)  # dropped frames (less overlap)


class ReferenceConfig(Section):
    """reference/: a Metashape-like trajectory and COLMAP sparse model."""

    pose_noise_m: float = Field(0.01, ge=0)  # [m] position noise of the reference poses
    pose_noise_deg: float = Field(0.1, ge=0)  # [deg] rotation noise
    # [frames] correlation length of the position noise: a bundle-adjusted reference
    # (Metashape/COLMAP) errs smoothly along the path, not independently per frame;
    # white noise of 1 cm per frame would add ~5 % to the path length at 3 Hz. 0 = white.
    pose_noise_corr_frames: float = Field(30.0, ge=0)
    points: int = Field(20000, ge=0)  # 3D points sampled on the seafloor
    point_noise_m: float = Field(0.015, ge=0)  # [m] point noise (≈1-2 cm)
    obs_noise_px: float = Field(0.3, ge=0)  # [px] 2D observation noise
    max_obs_per_image: int = Field(400, ge=1)  # cap of 2D observations per image
    occlusion_tol_m: float = Field(0.03, gt=0)  # [m] depth test: a point is visible if within this of the depth map


class TruthConfig(Section):
    """truth/: what only evaluation may read."""

    clean: bool = True  # write truth/clean/<stamp_ns>.png (undistorted noise-free sRGB)
    depth: bool = True  # write truth/depth/<stamp_ns>.npy (float32 z-depth, undistorted, K of survey.yaml)
    depth_every: int = Field(1, ge=1)  # write the depth map of every n-th frame (disk: 4 B/px each)


# ---- transient distractors (issue 15; all off by default: then every file is byte-identical to a
# survey without these fields, truth/config.yaml included). Rendered by stages/simulate/distractors.py
# into the scene radiance before the sensor model; truth/distractors/<stem>.png masks them.
class FishConfig(Section):
    """Fish crossing the view: 3D ellipsoids swimming straight through the water column between the
    camera and the reef (world-consistent, so they keep their place over consecutive frames but are
    not static in the world)."""

    rate_per_s: float = Field(0.0, ge=0)  # [1/s] mean fish crossings of the view per second (Poisson); 0 = off
    # [m] body length, uniform. Small and medium diurnal reef fish (damselfish, wrasses, juvenile parrot-
    # and surgeonfish) that mill between a survey vehicle and the reef are ~10-30 cm long (reasoning from
    # belt-transect visual censuses, which bin reef fish in 5-10 cm classes; not a fitted distribution).
    length_m: tuple[float, float] = (0.10, 0.30)
    # [m/s] swimming speed, uniform: cruising at ~1-3 body lengths per second, below the sustained speeds
    # of tens of cm/s measured for reef fish (Fulton, Bellwood & Wainwright 2005, Proc. R. Soc. B 272).
    speed_mps: tuple[float, float] = (0.15, 0.5)
    colour_min: Vec3 = (0.03, 0.03, 0.03)  # linear sRGB albedo, lower bound per channel (uniform per fish)
    colour_max: Vec3 = (0.60, 0.55, 0.45)  # linear sRGB albedo, upper bound per channel
    depth_below_camera_m: tuple[float, float] = (0.4, 1.4)  # [m] z-depth below the camera where a fish crosses
    clearance_m: float = Field(0.15, ge=0)  # [m] smallest height of a fish's centre above the seafloor

    @model_validator(mode="after")
    def _check(self) -> "FishConfig":
        for name in ("length_m", "speed_mps", "depth_below_camera_m"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise ValueError(f"distractors.fish.{name} must be (low, high) with 0 < low <= high, got {(lo, hi)}")
        if any(a > b for a, b in zip(self.colour_min, self.colour_max)):
            raise ValueError(f"distractors.fish.colour_min {self.colour_min} exceeds colour_max {self.colour_max}")
        return self


class ParticleConfig(Section):
    """Marine snow: drifting aggregates in the water column (a procedural, world-consistent field)."""

    # [1/m³] aggregates per cubic metre (0 = off). Marine snow = aggregates > 0.5 mm (Alldredge & Silver
    # 1988, Prog. Oceanogr. 20:41-82); productive coastal water carries of order 1-100 per litre,
    # clear tropical reef water far fewer.
    density_per_m3: float = Field(0.0, ge=0)
    diameter_m: tuple[float, float] = (0.0005, 0.004)  # [m] aggregate diameter, log-uniform
    albedo: tuple[float, float] = (0.3, 0.8)  # grey-level albedo (translucent white flocs), uniform
    drift_mps: Vec3 = (0.02, 0.01, -0.0005)  # [m/s] mean drift in world x, y, z (current; z: sinking ~40 m/day)
    wobble_m: float = Field(0.02, ge=0)  # [m] amplitude of each aggregate's bounded turbulent wobble per axis
    wobble_period_s: float = Field(5.0, gt=0)  # [s] mean period of that wobble
    near_m: float = Field(0.12, gt=0)  # [m] nearest z-depth drawn (closer: inside the dome port's near field)
    far_m: float = Field(3.0, gt=0)  # [m] farthest z-depth drawn (farther: sub-pixel, below the mask threshold)


class ShadowConfig(Section):
    """The vehicle's shadow (strength < 0) or strobe hot spot (> 0): a smooth multiplicative blob on the
    reef around an axis through the vehicle (body origin), so it moves with the vehicle, not the world."""

    strength: float = Field(0.0, ge=-0.95, le=3.0)  # factor at the blob's centre = 1 + strength; 0 = off
    strength_std: float = Field(0.0, ge=0)  # relative per-frame std of the strength (wave-modulated light)
    radius_m: float = Field(0.4, gt=0)  # [m] Gaussian sigma of the blob across its axis (on the reef)
    axis_frame: Literal["world", "body"] = "world"  # world: sun shadow (moves in the image as the vehicle yaws); body: strobe (fixed in the image)
    axis_tilt_deg: float = Field(15.0, ge=0, lt=80)  # [deg] axis angle from straight down (sun: its zenith angle in water)
    axis_azimuth_deg: float = 40.0  # [deg] axis direction in the horizontal plane of axis_frame, from +x towards +y


class DistractorsConfig(Section):
    """Transient distractors (fish, marine snow, shadow / hot spot) and their truth masks."""

    fish: FishConfig = FishConfig()
    particles: ParticleConfig = ParticleConfig()
    shadow: ShadowConfig = ShadowConfig()
    # a pixel is masked where a distractor changes its linear radiance by more than this fraction in any
    # channel (for the shadow: where its factor departs from 1 by more than this)
    mask_threshold: float = Field(0.05, gt=0, lt=1)

    @property
    def enabled(self) -> bool:
        return self.fish.rate_per_s > 0 or self.particles.density_per_m3 > 0 or self.shadow.strength != 0


class SimulateConfig(Section):
    """Everything the simulator needs; one preset = one of these."""

    name: str = "synthetic"  # survey name (survey.yaml ``name``)
    scene: SceneConfig = SceneConfig()
    landmark: LandmarkConfig = LandmarkConfig()
    trajectory: TrajectoryConfig = TrajectoryConfig()
    camera: CameraConfig = CameraConfig()
    imu: ImuConfig = ImuConfig()
    dvl: DvlConfig = DvlConfig()
    pressure: PressureConfig = PressureConfig()
    water: WaterConfig = WaterConfig()
    difficulty: DifficultyConfig = DifficultyConfig()
    reference: ReferenceConfig = ReferenceConfig()
    truth: TruthConfig = TruthConfig()
    distractors: DistractorsConfig = DistractorsConfig()  # transient distractors (all off by default)
    max_frames: int | None = Field(None, ge=1)  # stop the survey after this many frames (tests)


def available_presets() -> list[str]:
    return sorted(p.stem for p in PRESET_DIR.glob("*.yaml"))


def _set_dotted(tree: dict, key: str, value: object, model: type[Section]) -> None:
    """Set ``a.b.c`` in a nested dict, checking every level against the pydantic model."""
    parts = key.split(".")
    node, cls = tree, model
    for i, part in enumerate(parts):
        fields = cls.model_fields
        if part not in fields:
            where = ".".join(parts[:i]) or "top level"
            raise SimulationError(
                f"unknown simulator parameter {key!r}: {part!r} is not a key of {where}; "
                f"allowed: {', '.join(sorted(fields))}"
            )
        ann = fields[part].annotation
        if i == len(parts) - 1:
            if isinstance(value, str) and ann is not str:
                try:
                    value = load_yaml(value)  # CLI --set k=v passes strings
                except YamlProblem as e:   # bad syntax, and values PyYAML refuses with a plain exception
                    raise SimulationError(f"cannot parse value {safe_repr(value)} of {key}: {e.reason}") from None
            node[part] = value
            return
        if not (isinstance(ann, type) and issubclass(ann, Section)):
            raise SimulationError(f"simulator parameter {key!r}: {'.'.join(parts[:i + 1])} is a value, not a section")
        node = node.setdefault(part, {})
        if not isinstance(node, dict):
            raise SimulationError(f"preset value at {'.'.join(parts[:i + 1])} must be a mapping")
        cls = ann


def load_preset(name: str, overrides: dict[str, object] | None = None) -> SimulateConfig:
    """Read ``configs/presets/<name>.yaml``, apply dotted overrides, validate.

    Raises SimulationError naming the unknown preset / key / bad value and what is allowed.
    """
    path = PRESET_DIR / f"{name}.yaml"
    if not path.is_file():
        raise SimulationError(f"unknown simulator preset {name!r}; available: {', '.join(available_presets())}")
    tree = read_yaml_mapping(path, SimulationError, "preset")
    for key, value in (overrides or {}).items():
        _set_dotted(tree, key, value, SimulateConfig)
    try:
        return SimulateConfig.model_validate(tree)
    except ValidationError as e:
        raise SimulationError(format_validation_error(e, source=f"preset {name!r} (+ overrides)")) from e
