# Demo survey: 3 petals of R = 4 m, ~150 frames at 640x360, ~105 deg horizontal FOV.
# Small enough to simulate (< 1 min) and run the whole pipeline in minutes on 2 cores.
# Only values that differ from stages/simulate/config.py's defaults are listed.
name: demo-rosette
scene:
  margin_m: 3.5
  texel_m: 0.012
trajectory:
  radius_m: 4.0
  lines: 3            # 3 passes through the tag = 3 petals, 60 deg apart
  altitude_m: 2.0
  speed_mps: 0.3
  max_yaw_rate_radps: 0.5
camera:
  model: opencv
  width: 640
  height: 360
  hfov_deg: 105.0
  distortion: [-0.12, 0.02, 0.0, 0.0, 0.0]
  rate_hz: 0.85        # demo only: ~150 frames (real surveys: 3 Hz)
reference:
  points: 8000
dvl:
  extrinsic: {translation: [-0.15, 0.0, -0.25], rotation_wxyz: [1.0, 0.0, 0.0, 0.0]}
