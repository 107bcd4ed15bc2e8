"""`fusionkit log export RUN.mcap --ros2`: a run's attitudes as geometry_msgs/QuaternionStamped that ROS tools read."""

import math

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from fusionkit import frames, ros2
from fusionkit.cli import main
from fusionkit.math.rotations import euler_to_quat, quat_to_matrix
from fusionkit.mcaplog import read_metadata, read_streams
from fusionkit.timebase import DEFAULT_EPOCH_NS

GRAPH = """
name: export
nodes:
  sim: {plugin: sim_vehicle, params: {duration: 20 s, seed: 3}}
  ekf:
    plugin: ekf
    inputs: {gyro: sim.gyro, accel: sim.accel}
"""


@pytest.fixture(scope="module")
def run_log(tmp_path_factory):
    d = tmp_path_factory.mktemp("export")
    (d / "g.yaml").write_text(GRAPH)
    assert main(["run", str(d / "g.yaml"), "-q", "-o", str(d / "run.mcap")]) == 0
    return d / "run.mcap"


def decoded(path):
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        out = {}
        for schema, channel, _, msg in reader.iter_decoded_messages():
            out.setdefault(channel.topic, []).append((schema.name, msg))
        return out


def test_export_reads_back_as_the_runs_attitude(run_log, tmp_path, capsys):
    out = tmp_path / "ros.mcap"
    assert main(["log", "export", str(run_log), "--ros2", "-o", str(out)]) == 0
    assert "/ekf/attitude" in capsys.readouterr().out
    msgs = decoded(out)
    run = read_streams(run_log)
    assert set(msgs) == {t for t, ch in run.items() if ch.rtype.name == "attitude"}
    att = run["/ekf/attitude"]
    got = msgs["/ekf/attitude"]
    assert len(got) == len(att) and {s for s, _ in got} == {"geometry_msgs/msg/QuaternionStamped"}
    assert {m.header.frame_id for _, m in got} == {"map"}
    # stamped at the log's time origin (the documented epoch for a simulation) plus the record's time
    origin = read_metadata(run_log).get("log", {}).get("time_origin", {}).get("unix_ns", 0)
    assert origin == DEFAULT_EPOCH_NS
    t = (np.array([ros2.stamp_ns(m.header.stamp) for _, m in got]) - origin) * 1e-9
    np.testing.assert_allclose(t, att.t, atol=1e-9)
    q_ros = np.array([[m.quaternion.x, m.quaternion.y, m.quaternion.z, m.quaternion.w] for _, m in got])
    # back to NED/FRD by matrices, independent of the export's quaternion algebra:
    # R_ned_frd = C R_enu_flu M^T with C = ENU_TO_NED, M = FLU_TO_FRD
    r_enu_flu = quat_to_matrix(q_ros[:, [3, 0, 1, 2]])
    r_ned_frd = frames.ENU_TO_NED @ r_enu_flu @ frames.FLU_TO_FRD.T
    np.testing.assert_allclose(r_ned_frd, quat_to_matrix(att.cols("qw", "qx", "qy", "qz")), atol=1e-12)


def test_known_rotation_in_ros_convention():
    # heading 90 deg (body x east), level: in ENU/FLU the body x is ENU x, so the ROS orientation is identity
    q = ros2.ned_frd_to_ros_quat(euler_to_quat(0.0, 0.0, math.pi / 2))
    np.testing.assert_allclose(np.abs(q[0]), [0, 0, 0, 1], atol=1e-12)
    # heading 0 (north), nose up 10 deg: ROS yaw +90 deg, pitch -10 deg (ROS pitch is positive nose down)
    q = ros2.ned_frd_to_ros_quat(euler_to_quat(0.0, math.radians(10), 0.0))[0]
    w = euler_to_quat(0.0, math.radians(-10), math.pi / 2)  # ZYX Euler of FLU in ENU, same formula
    assert abs(abs(np.dot(q[[3, 0, 1, 2]], w)) - 1) < 1e-12


def test_export_errors(run_log, tmp_path, capsys):
    assert main(["log", "export", str(run_log), "--ros2", "--topic", "/sim/gyro", "-o", str(tmp_path / "x.mcap")]) == 2
    assert "carry no attitude records" in capsys.readouterr().err
    assert main(["log", "export", str(tmp_path / "none.mcap"), "--ros2", "-o", str(tmp_path / "y.mcap")]) == 2
    assert main(["log", "export", str(run_log), "-o", str(tmp_path / "z.mcap")]) == 2
