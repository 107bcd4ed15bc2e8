"""Write a small ROS 2 bag (MCAP) of a simulated drive, as a ROS driver would record it.

    python examples/ros2_bag/make_bag.py [OUT.mcap]

The IMU, magnetometer and velocity of fusionkit's `sim_vehicle` (NED/FRD inside) are written in ROS
conventions (REP-103: FLU body, ENU world; REP-145: specific force, tesla) as sensor_msgs/Imu on /imu/data,
sensor_msgs/MagneticField on /imu/mag and geometry_msgs/TwistStamped on /gps/vel, stamped from
2024-01-01T00:00:00Z; the simulator's true attitude is the Imu orientation (the reference for `fusionkit eval`). `graph.yaml` beside this file runs an estimator on it.
"""

import sys
from pathlib import Path

import numpy as np
from mcap_ros2.writer import Writer

from fusionkit import frames, ros2
from fusionkit.node import NodeContext
from fusionkit.sources.sim_vehicle import SimVehicle

T0_NS = 1_704_067_200 * 1_000_000_000


def main(out: Path) -> None:
    params = {p.name: p.default for p in SimVehicle.params if not p.required}
    sim = SimVehicle({**params, "duration": 60.0, "seed": 1}, NodeContext("sim"))
    gyro, accel, gps = sim.stream("gyro"), sim.stream("accel"), sim.stream("gps")
    mag = sim.stream("mag") if "mag" in {p.name for p in sim.outputs} else None
    cov = [1e-6, 0, 0, 0, 1e-6, 0, 0, 0, 1e-6]
    with open(out, "wb") as fh:
        w = Writer(fh)
        imu_s = w.register_msgdef(ros2.schema_name("sensor_msgs/Imu"), ros2.msgdef("sensor_msgs/Imu"))
        mag_s = w.register_msgdef(
            ros2.schema_name("sensor_msgs/MagneticField"), ros2.msgdef("sensor_msgs/MagneticField")
        )
        vel_s = w.register_msgdef(
            ros2.schema_name("geometry_msgs/TwistStamped"), ros2.msgdef("geometry_msgs/TwistStamped")
        )

        def header(t):
            ns = T0_NS + round(t * 1e9)
            return ns, {"stamp": ros2.ns_to_stamp(ns), "frame_id": "imu_link"}

        w_flu, f_flu = frames.frd_to_flu(gyro.values), frames.frd_to_flu(accel.values)
        # the simulator's true attitude as the IMU's orientation, so that `fusionkit eval` has a reference
        ref = sim.stream("reference")
        assert np.array_equal(ref.t, gyro.t)
        q_ros = ros2.ned_frd_to_ros_quat(ref.cols("qw", "qx", "qy", "qz"))
        for t, wv, fv, q in zip(gyro.t, w_flu, f_flu, q_ros):
            ns, h = header(t)
            w.write_message(
                "/imu/data",
                imu_s,
                {
                    "header": h,
                    "orientation": dict(zip("xyzw", q)),
                    "orientation_covariance": [1e-8, 0, 0, 0, 1e-8, 0, 0, 0, 1e-8],
                    "angular_velocity": dict(zip("xyz", wv)),
                    "angular_velocity_covariance": cov,
                    "linear_acceleration": dict(zip("xyz", fv)),
                    "linear_acceleration_covariance": cov,
                },
                ns,
                ns,
            )
        if mag is not None and len(mag):
            for t, b in zip(mag.t, frames.frd_to_flu(mag.values) * 1e-6):  # uT -> T
                ns, h = header(t)
                w.write_message(
                    "/imu/mag",
                    mag_s,
                    {"header": h, "magnetic_field": dict(zip("xyz", b)), "magnetic_field_covariance": [0.0] * 9},
                    ns,
                    ns,
                )
        v_enu = frames.ned_to_enu(gps.cols("vn", "ve", "vd"))
        for t, v in zip(gps.t, v_enu):
            ns, h = header(t)
            w.write_message(
                "/gps/vel",
                vel_s,
                {
                    "header": {**h, "frame_id": "gps"},
                    "twist": {"linear": dict(zip("xyz", v)), "angular": {"x": 0, "y": 0, "z": 0}},
                },
                ns,
                ns,
            )
        w.finish()
    print(f"wrote {out}: {len(gyro)} Imu, {len(mag) if mag is not None else 0} MagneticField, {len(gps)} TwistStamped")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).with_name("drive.mcap"))
