# survey.yaml template for a real expedition: copy it to <survey>/survey.yaml and fill it in.
# Units in brackets. Contract: docs/ARCHITECTURE.md "Survey folder".
name: my-site-2026-01              # free text, used in reports
camera:
  model: opencv                    # opencv (k1 k2 p1 p2 [k3]) | fisheye (k1..k4) | pinhole
  width: 3840                      # [px] of the developed RAW frame
  height: 2160                     # [px]
  fx: 1020.9                       # [px] focal length
  fy: 1020.9                       # [px]
  cx: 1920.0                       # [px] principal point
  cy: 1080.0                       # [px]
  distortion: [0.0, 0.0, 0.0, 0.0, 0.0]
extrinsics:                        # T_body_<sensor>: translation [m], rotation quaternion w x y z
  camera: {translation: [0.113, 0.060, -0.192], rotation_wxyz: [0.0, 0.7071, -0.7071, 0.0]}
  imu:    {translation: [0.0, 0.0, 0.0], rotation_wxyz: [1.0, 0.0, 0.0, 0.0]}
  dvl:    {translation: [0.0, 0.0, 0.1], rotation_wxyz: [1.0, 0.0, 0.0, 0.0]}
clock_offsets_s: {camera: 0.0, imu: 0.0, dvl: 0.0, pressure: 0.0}   # [s] added to that stream's stamps
landmark: {family: tag36h11, id: 0, size_m: 0.30}                   # size = black square's edge [m]
water: {density_kg_m3: 1025.0, surface_pressure_pa: 101325.0}       # [kg/m³], [Pa]
# ros:                             # optional: sensors from a ROS 1/2 bag instead of sensors/*.csv
#   bag: sensors/survey.mcap
#   topics: {imu: /imu/data, dvl: /dvl/twist, pressure: /pressure}
# tag:                             # optional: where the tag is on Earth; the reef products are then also written in UTM
#   latitude_deg: 18.3186          # [deg] WGS 84
#   longitude_deg: -64.7225        # [deg] WGS 84
#   heading_deg: 90.0              # [deg] azimuth of the tag frame's +x axis (the tag bitmap's right), clockwise from true north; default 90 (+x east)
