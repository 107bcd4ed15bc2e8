"""`ros2` source: real bags written by mcap-ros2-support's ROS 2 writer, read back in NED/FRD."""

import math

import numpy as np
import pytest
from mcap_ros2.writer import Writer

from fusionkit import ros2
from fusionkit.errors import ConfigError
from fusionkit.math.rotations import euler_to_matrix, quat_rotate, quat_to_matrix
from fusionkit.node import NodeContext
from fusionkit.sources.ros2_bag import Ros2BagSource

T0_NS = 1_700_000_000_123_456_789  # 2023-11-14, a stamp whose ns a float of seconds would lose
G = 9.81
NOCOV = [0.0] * 9


def header(ns, frame="imu_link"):
    return {"stamp": ros2.ns_to_stamp(ns), "frame_id": frame}


def imu_msg(ns, w=(0, 0, 0), f=(0, 0, G), q_xyzw=(0, 0, 0, 1), q_cov=None, w_cov=NOCOV, f_cov=NOCOV):
    q_cov = [-1.0] + [0.0] * 8 if q_cov is None else q_cov
    return {
        "header": header(ns),
        "orientation": dict(zip("xyzw", q_xyzw)),
        "orientation_covariance": q_cov,
        "angular_velocity": dict(zip("xyz", w)),
        "angular_velocity_covariance": w_cov,
        "linear_acceleration": dict(zip("xyz", f)),
        "linear_acceleration_covariance": f_cov,
    }


class Bag:
    """A ROS 2 bag being written: ``add(topic, type, message, ns)``; written on ``close``."""

    def __init__(self, path):
        self.path = path
        self.fh = open(path, "wb")
        self.w = Writer(self.fh)
        self.schemas = {}

    def add(self, topic, short, msg, ns):
        if short not in self.schemas:
            self.schemas[short] = self.w.register_msgdef(ros2.schema_name(short), ros2.msgdef(short))
        self.w.write_message(topic, self.schemas[short], msg, log_time=ns, publish_time=ns)

    def close(self):
        self.w.finish()
        self.fh.close()
        return self.path


def source(path, **params):
    full = {p.name: p.default for p in Ros2BagSource.params if not p.required}
    return Ros2BagSource({**full, "path": str(path), **params}, NodeContext("bag"))


def imu_bag(tmp_path, n=50, rate=100.0, topic="/imu/data", name="imu.mcap", **kw):
    bag = Bag(tmp_path / name)
    for k in range(n):
        bag.add(topic, "sensor_msgs/Imu", imu_msg(T0_NS + round(k * 1e9 / rate), **kw), T0_NS + k * 10_000_000)
    return bag


def test_msgdef_has_each_nested_type_once():
    text = ros2.msgdef("nav_msgs/Odometry")
    assert text.count("MSG: geometry_msgs/Vector3") == 1 and text.count("MSG: builtin_interfaces/Time") == 1
    assert text.startswith("std_msgs/Header header\n")


def test_multi_topic_bag_frames_units_time(tmp_path):
    bag = imu_bag(tmp_path, w=(0.1, 0.2, 0.3), f=(0.5, -0.25, G))
    for k in range(10):
        ns = T0_NS + k * 100_000_000
        bag.add(
            "/imu/mag",
            "sensor_msgs/MagneticField",
            {
                "header": header(ns),
                "magnetic_field": {"x": 2e-5, "y": -1e-5, "z": -4e-5},
                "magnetic_field_covariance": NOCOV,
            },
            ns,
        )
        bag.add(
            "/gps/fix",
            "sensor_msgs/NavSatFix",
            {
                "header": header(ns, "gps"),
                "status": {"status": -1 if k < 3 else 0, "service": 1},
                "latitude": 48.1,
                "longitude": 11.5,
                "altitude": 520.0,
                "position_covariance": [4.0, 0, 0, 0, 9.0, 0, 0, 0, 16.0],
                "position_covariance_type": 0 if k == 9 else 2,
            },
            ns,
        )  # 0: covariance unknown
        # east 1, north 2, up 0.5 m/s in ENU
        bag.add(
            "/gps/vel",
            "geometry_msgs/TwistStamped",
            {
                "header": header(ns + 1, "gps"),
                "twist": {"linear": {"x": 1.0, "y": 2.0, "z": 0.5}, "angular": {"x": 0, "y": 0, "z": 0}},
            },
            ns,
        )
    src = source(bag.close())
    assert src.topics == {"imu": "/imu/data", "mag": "/imu/mag", "velocity": "/gps/vel", "fix": "/gps/fix"}
    g, a, m, v, fix = (src.stream(p) for p in ("gyro", "accel", "mag", "gps", "fix"))
    # FLU -> FRD: y and z change sign; specific force z-up +g becomes -g on FRD z
    np.testing.assert_array_equal(g.values[0], [0.1, -0.2, -0.3])
    np.testing.assert_array_equal(a.values[0], [0.5, 0.25, -G])
    np.testing.assert_allclose(m.values[0], [20.0, 10.0, 40.0], rtol=1e-12)  # tesla -> uT
    # ENU velocity (1, 2, 0.5) is NED (2, 1, -0.5): course atan2(east, north)
    np.testing.assert_allclose(v.cols("vn", "ve", "vd")[0], [2.0, 1.0, -0.5])
    assert v.col("course")[0] == pytest.approx(math.atan2(1.0, 2.0))
    assert v.col("speed")[0] == pytest.approx(math.sqrt(5.0))
    np.testing.assert_array_equal(v.col("valid"), [0, 0, 0] + [1] * 7)  # valid once the fix is
    assert fix.col("lat")[0] == pytest.approx(math.radians(48.1))
    assert fix.col("sigma_h")[0] == pytest.approx(math.sqrt(6.5)) and fix.col("sigma_v")[0] == 4.0
    assert len(fix) == 10 and np.isnan(fix.col("sigma_h")[9])  # kept, its accuracy unknown
    # time: stamps minus the first, exact in integer ns
    assert src.origin_ns == T0_NS and src.time_origin().unix_ns == T0_NS and g.t[0] == 0.0
    np.testing.assert_allclose(g.t[:3], [0.0, 0.01, 0.02], atol=1e-12)
    assert v.t[0] == pytest.approx(1e-9, abs=1e-15)
    meta = src.state_metadata()
    assert meta["time_origin_unix_ns"] == T0_NS and meta["frame_ids"]["imu"] == ["imu_link"]
    assert len(src.stream("reference")) == 0  # orientation_covariance[0] = -1: not provided


def test_missing_topic_is_a_clear_error(tmp_path):
    path = imu_bag(tmp_path).close()
    with pytest.raises(ConfigError, match=r"no topic '/imu/mag'.*its topics: /imu/data \(sensor_msgs/Imu\)"):
        source(path, topics={"mag": "/imu/mag"})
    with pytest.raises(ConfigError, match=r"'/imu/data' carries sensor_msgs/Imu, not sensor_msgs/MagneticField"):
        source(path, topics={"mag": "/imu/data"})
    with pytest.raises(ConfigError, match="unknown kind"):
        source(path, topics={"camera": "/imu/data"})


def test_not_an_mcap_file(tmp_path):
    p = tmp_path / "x.mcap"
    p.write_bytes(b"not a bag at all")
    with pytest.raises(ConfigError, match="not a readable MCAP file"):
        source(p)


def test_two_imus_need_a_choice(tmp_path):
    bag = imu_bag(tmp_path, topic="/imu_a/data", w=(1.0, 0, 0))
    for k in range(20):
        bag.add("/imu_b/data", "sensor_msgs/Imu", imu_msg(T0_NS + k * 5_000_000, w=(2.0, 0, 0)), T0_NS + k)
    path = bag.close()
    with pytest.raises(
        ConfigError,
        match=r"2 sensor_msgs/Imu topics \(/imu_a/data, /imu_b/data\); choose one "
        r"with topics.imu",
    ):
        source(path)
    b = source(path, topics={"imu": "/imu_b/data"})
    assert len(b.stream("gyro")) == 20 and np.all(b.stream("gyro").col("wx") == 2.0)


def test_orientation_enu_flu_against_known_rotations(tmp_path):
    """ROS roll r, pitch p, yaw y (ZYX, FLU relative to ENU) is FRD relative to NED roll r, pitch -p, heading pi/2 - y;
    and the converted attitude turns the converted specific force into NED gravity's reaction."""
    roll, pitch, yaw = math.radians(20.0), math.radians(-35.0), math.radians(30.0)
    r_enu_flu = euler_to_matrix(roll, pitch, yaw)  # Rz(yaw) Ry(pitch) Rx(roll), independent of ros2.py
    f_flu = r_enu_flu.T @ np.array([0.0, 0.0, G])  # at rest: specific force = up, seen in the body
    # the quaternion of r_enu_flu from its matrix by hand (x, y, z, w), no fusionkit conversion involved
    w = 0.5 * math.sqrt(1 + np.trace(r_enu_flu))
    q_xyzw = [
        (r_enu_flu[2, 1] - r_enu_flu[1, 2]) / (4 * w),
        (r_enu_flu[0, 2] - r_enu_flu[2, 0]) / (4 * w),
        (r_enu_flu[1, 0] - r_enu_flu[0, 1]) / (4 * w),
        w,
    ]
    bag = Bag(tmp_path / "att.mcap")
    for k in range(5):
        bag.add(
            "/imu",
            "sensor_msgs/Imu",
            imu_msg(T0_NS + k * 10_000_000, f=f_flu, q_xyzw=q_xyzw, q_cov=[1e-4, 0, 0, 0, 2e-4, 0, 0, 0, 9e-4]),
            T0_NS,
        )
    src = source(bag.close())
    ref = src.stream("reference")
    np.testing.assert_allclose(ref.cols("roll", "pitch", "heading")[0], [roll, -pitch, math.pi / 2 - yaw], atol=1e-12)
    q = ref.cols("qw", "qx", "qy", "qz")[0]
    np.testing.assert_allclose(quat_rotate(q, src.stream("accel").values[0]), [0, 0, -G], atol=1e-12)
    # orientation covariance about ENU x, y, z -> NED (north = ENU y): diag (2e-4, 1e-4, 9e-4)
    np.testing.assert_allclose(np.diag(src.state_metadata()["covariance"]["reference"]["matrix"]), [2e-4, 1e-4, 9e-4])
    assert np.allclose(quat_to_matrix(q), [[0, 1, 0], [1, 0, 0], [0, 0, -1]] @ r_enu_flu @ np.diag([1, -1, -1]))


def test_odometry_velocity_is_turned_into_the_world(tmp_path):
    # body facing north (ENU yaw +90 deg), moving forward 3 m/s and left 1 m/s (FLU body frame)
    bag = Bag(tmp_path / "odom.mcap")
    s = math.sqrt(0.5)
    for k in range(4):
        ns = T0_NS + k * 50_000_000
        bag.add(
            "/odom",
            "nav_msgs/Odometry",
            {
                "header": header(ns, "odom"),
                "child_frame_id": "base_link",
                "pose": {
                    "pose": {"position": {"x": 0, "y": 0, "z": 0}, "orientation": {"x": 0, "y": 0, "z": s, "w": s}},
                    "covariance": [0.0] * 36,
                },
                "twist": {
                    "twist": {"linear": {"x": 3.0, "y": 1.0, "z": 0}, "angular": {"x": 0, "y": 0, "z": 0}},
                    "covariance": [0.0] * 36,
                },
            },
            ns,
        )
    v = source(bag.close()).stream("gps")
    # forward = north, left = west: NED (3, -1, 0)
    np.testing.assert_allclose(v.cols("vn", "ve", "vd")[0], [3.0, -1.0, 0.0], atol=1e-12)
    assert v.col("course")[0] == pytest.approx(2 * math.pi - math.atan2(1.0, 3.0))


def test_covariances_converted_and_reported(tmp_path):
    w_cov = [1e-4, 5e-5, 0, 5e-5, 2e-4, 0, 0, 0, 3e-4]
    bag = imu_bag(tmp_path, n=101, rate=200.0, w_cov=w_cov, f_cov=[-1.0] + [0.0] * 8)
    for k in range(5):
        bag.add(
            "/mag",
            "sensor_msgs/MagneticField",
            {
                "header": header(T0_NS + k),
                "magnetic_field": {"x": 2e-5, "y": 0, "z": 0},
                "magnetic_field_covariance": [1e-14, 0, 0, 0, 1e-14, 0, 0, 0, 4e-14],
            },
            T0_NS + k,
        )
    cov = source(bag.close()).state_metadata()["covariance"]
    g = np.array(cov["gyro"]["matrix"])
    # FLU -> FRD flips y and z: the xy term changes sign, the diagonal stays
    np.testing.assert_allclose(g, [[1e-4, -5e-5, 0], [-5e-5, 2e-4, 0], [0, 0, 3e-4]])
    np.testing.assert_allclose(cov["gyro"]["sigma"], np.sqrt([1e-4, 2e-4, 3e-4]))
    np.testing.assert_allclose(cov["gyro"]["noise_density"], np.sqrt([1e-4, 2e-4, 3e-4]) / math.sqrt(100.0))
    assert cov["gyro"]["varies"] is False and cov["gyro"]["rate_hz"] == pytest.approx(200.0)
    assert cov["accel"] == {"provided": False}  # -1 in element 0
    np.testing.assert_allclose(np.diag(cov["mag"]["matrix"]), [1e-2, 1e-2, 4e-2])  # T^2 -> uT^2


def test_gaps_and_reordered_stamps(tmp_path):
    bag = Bag(tmp_path / "gap.mcap")
    ks = list(range(50)) + list(range(150, 200))  # 100 Hz with a 1 s hole
    ks[10], ks[11] = ks[11], ks[10]  # two messages received out of order
    for i, k in enumerate(ks):  # received (log time) in the order written
        bag.add("/imu", "sensor_msgs/Imu", imu_msg(T0_NS + k * 10_000_000), T0_NS + i * 10_000_000)
    src = source(bag.close())
    g = src.stream("gyro")
    assert len(g) == 100 and np.all(np.diff(g.t) > 0)
    assert src.ctx.counters["gyro.gaps"] == 1 and src.ctx.counters["/imu.reordered"] == 2
    assert any("gap" in w for w in src.ctx.warnings)


def test_a_graph_runs_on_a_bag(tmp_path):
    from fusionkit.graph import load_graph
    from fusionkit.plugins import Registry
    from fusionkit.runtime import run_graph

    bag = imu_bag(tmp_path, n=400, rate=100.0)
    cfg = tmp_path / "g.yaml"
    cfg.write_text(f"""
name: bag
nodes:
  bag: {{plugin: ros2, params: {{path: {bag.close()}}}}}
  ekf:
    plugin: ekf
    inputs: {{gyro: bag.gyro, accel: bag.accel}}
""")
    reg = Registry.load()
    summary = run_graph(load_graph(cfg, reg), reg, None)
    assert summary.status == "ok" and summary.samples["/ekf/attitude"] >= 300
