"""A simulated drive without standstill, for the GPS-aided quaternion filters (a helper, not a conftest).

Built from fusionkit.sim (route, sensor triads, GPS fixes) rather than the sim_vehicle source, whose
presets start with a stationary alignment: this car pulls away at once (0 to 8 m/s in the first 3 s),
turns 90 deg right within its first 20 s and never stops. Sensors as the paper's Table 1 (ADIS16407
class at 50 Hz: gyro white noise 0.05 deg/s/sqrt(Hz), turn-on bias 3 deg/s 1 sigma, bias instability
0.01 deg/s, scale factor 0.5 %; accelerometer 0.01 m/s^2 per sample, turn-on bias 0.02 g), GPS at 1 Hz
with 0.1 m/s velocity noise. Road grade +-2 deg and suspension roll 4 deg/g from the route model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fusionkit.node import NodeContext
from fusionkit.records import ACCEL, GPS, GYRO, HEADING, Chunk
from fusionkit.sim import sensors as sn
from fusionkit.sim import trajectory as tr
from fusionkit.units import STANDARD_GRAVITY

_DEG = math.pi / 180.0
IMU_RATE = 50.0
GPS_RATE = 1.0

# (duration s, speed at the end m/s, heading change deg): moving from the first second, a right turn
# between 5 and 15 s, then turns of both signs and a full loop, never below 4 m/s after the start
SEGMENTS = (
    (3, 8, 0),
    (2, 8, 0),
    (10, 8, 90),
    (15, 12, 0),
    (8, 6, -90),
    (12, 10, 0),
    (20, 7, 360),
    (15, 12, 0),
    (10, 12, -45),
    (20, 12, 0),
    (8, 6, 135),
    (15, 10, 0),
    (8, 5, -180),
    (20, 11, 0),
)


@dataclass
class Drive:
    t: np.ndarray
    q: np.ndarray  # true attitude (n, 4), body FRD -> NED
    gyro: np.ndarray
    accel: np.ndarray
    t_gps: np.ndarray
    gps: np.ndarray  # (m, 6): course, speed, vn, ve, vd, valid
    gyro_bias: np.ndarray  # true additive gyro bias (n, 3)
    accel_bias: np.ndarray  # turn-on accelerometer bias (3,)


def simulate_drive(
    seed: int = 1, initial_heading_deg: float = 30.0, segments=SEGMENTS, initial_speed: float = 0.0
) -> Drive:
    """The drive of :data:`SEGMENTS` (or of ``segments``, starting at ``initial_speed`` m/s)."""
    route = tr.Route(
        tuple(tr.Segment(float(d), float(v), math.radians(h)) for d, v, h in segments),
        initial_heading=math.radians(initial_heading_deg),
        initial_speed=float(initial_speed),
    )
    rngs = [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(7)]
    t = np.arange(int(route.duration * IMU_RATE)) / IMU_RATE
    truth = tr.evaluate(route, t)
    g = STANDARD_GRAVITY
    gyro_spec = sn.TriadSpec(0.05 * _DEG, 0.01 * _DEG, 100.0, 3.0 * _DEG, 0.005, 0.001, 150 * _DEG)
    accel_spec = sn.TriadSpec(0.01 / math.sqrt(0.5 * IMU_RATE), 0.0, 100.0, 0.02 * g, 0.005, 0.0, 18 * g)
    ge = sn.draw_triad_errors(gyro_spec, rngs[0])
    ae = sn.draw_triad_errors(accel_spec, rngs[1])
    gyro, gyro_bias = sn.simulate_triad(truth.body_rate, IMU_RATE, gyro_spec, ge, rngs[2], rngs[3])
    accel, _ = sn.simulate_triad(truth.specific_force, IMU_RATE, accel_spec, ae, rngs[4], rngs[5])
    t_gps = np.arange(0.0, route.duration, 1.0 / GPS_RATE)
    fix = sn.gps_fix(tr.evaluate(route, t_gps).velocity_ned, t_gps, 0.1, 0.2, np.empty((0, 2)), "nan", rngs[6])
    gps = np.column_stack([fix.course, fix.speed, fix.velocity_ned, fix.valid])
    return Drive(t, truth.quat, gyro, accel, t_gps, gps, gyro_bias, ae.turn_on_bias)


def run_drive(cls, params, drive: Drive, window: float = 1.0, gps: bool = True, heading=None):
    """Drive a node over the simulated drive in windows (gyro, accel, gps unless told; no magnetometer).

    heading: optional (t, values (m, 3)) of a ``heading`` record stream for the ``mag_heading`` port."""
    node = cls(params, NodeContext(cls.name))
    outs: dict[str, list] = {}
    for t_end in np.arange(window, drive.t[-1] + 2 * window, window):
        a, b = np.searchsorted(drive.t, [t_end - window, t_end])
        c, d = np.searchsorted(drive.t_gps, [t_end - window, t_end])
        inputs = {
            "gyro": Chunk(GYRO, drive.t[a:b], drive.gyro[a:b]),
            "accel": Chunk(ACCEL, drive.t[a:b], drive.accel[a:b]),
        }
        if gps:
            inputs["gps"] = Chunk(GPS, drive.t_gps[c:d], drive.gps[c:d])
        if heading is not None:
            e, f = np.searchsorted(heading[0], [t_end - window, t_end])
            inputs["mag_heading"] = Chunk(HEADING, heading[0][e:f], heading[1][e:f])
        for k, ch in node.process(inputs, float(t_end)).items():
            if len(ch):
                outs.setdefault(k, []).append(ch)
    return node, {k: Chunk.concat(v) for k, v in outs.items()}
