# Demo-size survey with TYPICAL navigation errors (issue 12; demo-hard has the largest plausible ones): the imagery stays consistent with
# the true poses, while the sensors and survey.yaml's calibration are as wrong as real hardware's,
# so the pose graph alone is off by about as much as on a real reef. ~190 frames at 640x360;
# simulates in < 1 min and runs through navigation in minutes on 2 cores.
# Every error field is documented (unit, datasheet / paper) in stages/simulate/config.py; the
# values below are typical sizes, not worst cases. survey.yaml keeps the nominal calibration.
name: demo-typical-rosette
scene:
  margin_m: 3.5
  texel_m: 0.012
  coral_density_per_m2: 0.09
trajectory:
  radius_m: 7.0       # longer petals than the demo: ~50 s between tag sightings (real logs: up to 83 s)
  lines: 3
  altitude_m: 2.0
  speed_mps: 0.3
  max_yaw_rate_radps: 0.5
camera:
  model: opencv
  width: 640
  height: 360
  hfov_deg: 105.0
  distortion: [-0.12, 0.02, 0.0, 0.0, 0.0]
  rate_hz: 0.85
  clock_offset_s: 0.12            # nominal camera clock offset, in survey.yaml (issue 13: a non-zero one)
  clock_offset_error_s: 0.02      # residual sync error: software-stamped camera
  stamp_jitter_s: 0.003
  extrinsic_error_rpy_deg: [0.3, -0.4, 0.5]
  extrinsic_error_m: [0.01, -0.01, 0.015]
  focal_error: 0.004
  principal_point_error_px: [2.0, -1.5]
imu:
  gyro_scale_error: [0.005, -0.004, 0.008]   # within the ICM-20602's +-1 % tolerance
  gyro_bias_instability_radps: 4.85e-5       # 10 deg/h
dvl:
  extrinsic: {translation: [-0.15, 0.0, -0.25], rotation_wxyz: [1.0, 0.0, 0.0, 0.0]}
  scale_error: 0.004
  sound_speed_error: 0.003
  misalignment_rpy_deg: [0.3, 0.5, 1.0]
  bottom_lock_model: true
  outlier_fraction: 0.01
reference:
  points: 8000
