"""Sensors from a ROS 2 bag (rosbags) instead of sensors/*.csv (docs/ARCHITECTURE.md "Survey folder")."""
from __future__ import annotations

import numpy as np
import pytest
import yaml

from storage.errors import SurveyError
from storage.survey import read_survey
from survey_factory import make_survey


def _write_bag(path, n_imu=50, n_dvl=5, n_p=10):
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]
    V3, Q = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]

    def hdr(t):
        return Header(stamp=Time(sec=int(t), nanosec=int(round((t % 1) * 1e9))), frame_id="base")

    with Writer(path, version=8) as w:
        ci = w.add_connection("/imu/data", "sensor_msgs/msg/Imu", typestore=ts)
        cd = w.add_connection("/dvl/twist", "geometry_msgs/msg/TwistStamped", typestore=ts)
        cp = w.add_connection("/pressure", "sensor_msgs/msg/FluidPressure", typestore=ts)
        z9 = np.zeros(9)
        for i in range(n_imu):
            t = 1.0 + i * 0.01
            m = T["sensor_msgs/msg/Imu"](header=hdr(t), orientation=Q(x=0, y=0, z=0, w=1), orientation_covariance=z9,
                                         angular_velocity=V3(x=0.01 * i, y=0, z=0), angular_velocity_covariance=z9,
                                         linear_acceleration=V3(x=0, y=0, z=9.81), linear_acceleration_covariance=z9)
            w.write(ci, int(t * 1e9), ts.serialize_cdr(m, m.__msgtype__))
        for i in range(n_dvl):
            t = 1.0 + i * 0.1
            m = T["geometry_msgs/msg/TwistStamped"](header=hdr(t), twist=T["geometry_msgs/msg/Twist"](
                linear=V3(x=0.2, y=0, z=0), angular=V3(x=0, y=0, z=0)))
            w.write(cd, int(t * 1e9), ts.serialize_cdr(m, m.__msgtype__))
        for i in range(n_p):
            t = 1.0 + i / 22
            m = T["sensor_msgs/msg/FluidPressure"](header=hdr(t), fluid_pressure=101325.0 + 5 * 1025 * 9.80665, variance=0.0)
            w.write(cp, int(t * 1e9), ts.serialize_cdr(m, m.__msgtype__))


def test_survey_with_ros2_bag(tmp_path):
    root = make_survey(tmp_path / "s")
    for p in (root / "sensors").glob("*.csv"):
        p.unlink()
    _write_bag(root / "sensors" / "survey")
    meta = yaml.safe_load((root / "survey.yaml").read_text())
    meta["ros"] = {"bag": "sensors/survey", "topics": {"imu": "/imu/data", "dvl": "/dvl/twist", "pressure": "/pressure"}}
    (root / "survey.yaml").write_text(yaml.safe_dump(meta))
    s = read_survey(root)
    assert len(s.sensors["imu"]) == 50 and len(s.sensors["dvl"]) == 5 and len(s.sensors["pressure"]) == 10
    assert s.sensors["imu"]["gyro_x"].iloc[10] == pytest.approx(0.1)
    assert s.sensors["imu"]["stamp_s"].iloc[1] == pytest.approx(1.01)
    from stages.ingest import pressure_to_depth_m

    d = pressure_to_depth_m(s.sensors["pressure"]["pressure_pa"], 1025.0, 101325.0)
    assert np.allclose(d, 5.0)

    meta["ros"]["topics"]["imu"] = "/imu/missing"
    (root / "survey.yaml").write_text(yaml.safe_dump(meta))
    with pytest.raises(SurveyError, match="topic /imu/missing not in the bag"):
        read_survey(root)
