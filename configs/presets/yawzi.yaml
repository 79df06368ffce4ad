# Yawzi-like survey: FULL 32-pass rosette, R = 10 m, ~0.27 m/s -> ~690 m, ~43 min.
# Realism targets from the real Yawzi rosette: DVL 10 Hz with altitude median ~1.3 m and
# occasional near-zero range glitches; tag seen at 1.3-1.8 m range at every return to the
# centre, gaps up to ~80 s on a petal. Visual difficulty on.
name: yawzi-synthetic
scene:
  margin_m: 4.0
  texel_m: 0.01
  site_depth_m: 10.0
  coral_density_per_m2: 0.09
  coral_max_height_m: 1.0
trajectory:
  radius_m: 10.0
  lines: 32
  altitude_m: 1.5
  speed_mps: 0.3
  max_yaw_rate_radps: 0.35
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
  exposure_s: 0.015
dvl:
  rate_hz: 10.0
  altitude_glitch_prob: 0.002   # ~1 per 50 s
  extrinsic: {translation: [-0.15, 0.0, -0.25], rotation_wxyz: [1.0, 0.0, 0.0, 0.0]}
difficulty:
  sand_patch_fraction: 0.25
  turbidity: 1.6
  flicker_std: 0.08
  caustics: 0.35
  light_falloff: 0.25
  motion_blur: true
  frame_drop_fraction: 0.05
reference:
  points: 300000
truth:
  depth_every: 3
