"""A complementary attitude filter, packaged as a third-party fusionkit plugin.

The gyro is integrated on the quaternion; the tilt is pulled toward the accelerometer's gravity
direction with time constant ``tau_tilt`` and the heading toward each valid heading aid by the share (aid interval / ``tau_heading``) of its error.
Frames: body FRD, navigation NED; the accelerometer gives specific force (about [0, 0, -g] at rest).
"""

from __future__ import annotations

import numpy as np

from fusionkit import hookimpl
from fusionkit.math.rotations import quat_mul, quat_normalize, quat_rotate, quat_to_euler, rotvec_to_quat, wrap_pi
from fusionkit.node import Estimator, Param, Port
from fusionkit.records import ATTITUDE, Chunk, merge_order

# aids first: a gyro step uses the accelerometer and heading samples stamped at or before it
_PORTS = ("accel", "heading", "gyro")


class ComplementaryFilter(Estimator):
    name = "complementary"
    summary = "Complementary filter: gyro integration, tilt from the accelerometer, heading from an aid."
    params = (
        Param("tau_tilt", "float", 2.0, unit="s", minimum=1e-3, doc="time constant of the tilt correction"),
        Param("tau_heading", "float", 5.0, unit="s", minimum=1e-3, doc="time constant of the heading correction"),
    )
    inputs = (
        Port("gyro", "gyro", doc="angular rate, body FRD"),
        Port("accel", "accel", doc="specific force, body FRD"),
        Port("heading", "heading", required=False, doc="heading aid (used when valid)"),
    )
    outputs = (Port("attitude", "attitude", doc="body FRD relative to NED"),)

    def __init__(self, params, ctx):
        super().__init__(params, ctx)
        self.q = None
        self.t = None
        self.f = None
        self.aid = None
        self.t_aid = None

    def process(self, inputs, t_end):
        ports, rows = merge_order(inputs, _PORTS)
        out_t, out_q = [], []
        gyro = inputs["gyro"]
        for port, row in zip(ports.tolist(), rows.tolist()):
            if port == 0:
                self.f = inputs["accel"].values[row]
                continue
            if port == 1:
                h = inputs["heading"].values[row]
                if h[1] > 0.5 and self.q is not None:
                    self._heading_update(h[0], inputs["heading"].t[row])
                elif h[1] > 0.5:
                    self.aid = h[0]
                continue
            t, w = gyro.t[row], gyro.values[row]
            if self.q is None:
                if self.f is None:
                    continue
                self.q = _level(self.f, self.aid or 0.0)
            else:
                self.q = self._step(self.q, w, t - self.t)
            self.t = t
            out_t.append(t)
            out_q.append(self.q)
        if not out_t:
            return {}
        q = np.array(out_q)
        return {"attitude": Chunk(ATTITUDE, np.array(out_t), np.column_stack([quat_to_euler(q), q]))}

    def _step(self, q, w, dt):
        correction = np.zeros(3)
        if self.f is not None and np.all(np.isfinite(self.f)):
            down_meas = -self.f / max(np.linalg.norm(self.f), 1e-9)  # gravity direction, body axes
            down_est = quat_rotate(np.array([q[0], -q[1], -q[2], -q[3]]), [0.0, 0.0, 1.0])
            # d(down_est)/dt = down_est x omega: this rate turns down_est toward down_meas
            correction += np.cross(down_meas, down_est) / self.p["tau_tilt"]
        if not np.all(np.isfinite(w)):
            self.ctx.count("gyro.nan")
            return q
        return quat_normalize(quat_mul(q, rotvec_to_quat((w + correction) * dt)))

    def _heading_update(self, heading, t):
        """Turn about NED down by the share of the heading error that one aid interval earns."""
        share = 1.0 if self.t_aid is None else min(1.0, (t - self.t_aid) / self.p["tau_heading"])
        self.t_aid = t
        err = wrap_pi(heading - quat_to_euler(self.q)[2])
        self.q = quat_normalize(quat_mul(rotvec_to_quat(np.array([0.0, 0.0, share * err])), self.q))


def _level(f, heading):
    roll = np.arctan2(-f[1], -f[2])
    pitch = np.arctan2(f[0], np.hypot(f[1], f[2]))
    from fusionkit.math.rotations import euler_to_quat

    return euler_to_quat(roll, pitch, heading)


@hookimpl
def fusionkit_estimators():
    return [ComplementaryFilter]
