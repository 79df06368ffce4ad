# Tektite-like survey: HALF a 32-pass rosette (16 passes, 90 deg of pass directions),
# R = 10 m, ~2 m altitude, ~0.21 m/s mean -> ~340 m, ~27 min, ~4,800 frames at 3 Hz.
# Visual difficulty on. Only values that differ from stages/simulate/config.py are listed.
name: tektite-synthetic
scene:
  margin_m: 4.0
  texel_m: 0.01
  site_depth_m: 14.0
  coral_density_per_m2: 0.07
trajectory:
  radius_m: 10.0
  lines: 32
  lines_flown: 16     # half rosette
  altitude_m: 2.0
  speed_mps: 0.23
  max_yaw_rate_radps: 0.3
camera:
  model: fisheye
  width: 960
  height: 540
  hfov_deg: 120.0
  distortion: [0.02, -0.005, 0.0, 0.0]
  rate_hz: 3.0
  psf_sigma_px: 1.2   # dome-port softness
  full_well_e: 2500.0  # small pixels at high gain: noisy, as in dim water
  read_noise_dn: 6.0
  exposure_s: 0.02
dvl:
  rate_hz: 8.0
  extrinsic: {translation: [-0.15, 0.0, -0.25], rotation_wxyz: [1.0, 0.0, 0.0, 0.0]}
difficulty:
  sand_patch_fraction: 0.3
  turbidity: 1.4
  flicker_std: 0.05
  caustics: 0.25
  light_falloff: 0.3
  motion_blur: true
  frame_drop_fraction: 0.03
reference:
  points: 200000
truth:
  depth_every: 3      # 1 Hz depth maps (2 MB each)
