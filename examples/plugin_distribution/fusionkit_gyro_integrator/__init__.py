"""An estimator plugin in one file: the attitude by integrating the gyro alone, from a given start.

It shows what a plugin declares (name, summary, parameters with units and ranges, typed ports) and
what the runtime asks of it (``process`` gets each window's records and returns this window's outputs;
state carries over, so the result does not depend on the window length). Frames: body FRD relative to
NED; the gyro gives rad/s. With no aiding sensor the attitude drifts with the gyro bias: a baseline to
compare real estimators with.
"""

from __future__ import annotations

import numpy as np

from fusionkit import hookimpl
from fusionkit.math.rotations import euler_to_quat, quat_mul, quat_normalize, quat_to_euler, rotvec_to_quat
from fusionkit.node import Estimator, Param, Port
from fusionkit.records import ATTITUDE, Chunk


class GyroIntegrator(Estimator):
    name = "gyro_integrator"
    summary = "Attitude from gyro integration alone (no aiding: drifts with the gyro bias)"
    params = (
        Param(
            "initial_attitude",
            "floats",
            [0.0, 0.0, 0.0],
            unit="rad",
            length=3,
            doc="roll, pitch, heading at the first gyro sample",
        ),
    )
    inputs = (Port("gyro", "gyro", doc="angular rate, body FRD, rad/s"),)
    outputs = (Port("attitude", ATTITUDE.name, doc="roll, pitch, heading and quaternion at each gyro time"),)

    def __init__(self, params, ctx):
        super().__init__(params, ctx)
        roll, pitch, heading = self.p["initial_attitude"]
        self.q = np.asarray(euler_to_quat(roll, pitch, heading), dtype=float)
        self.t_last: float | None = None

    def process(self, inputs, t_end):
        gyro = inputs["gyro"]
        rows_t, rows_q = [], []
        for t, w in zip(gyro.t, gyro.values):
            if not np.all(np.isfinite(w)):
                self.ctx.count("gyro.nan")  # the counter names of fusionkit's own estimators
                continue
            if self.t_last is not None:
                dt = t - self.t_last
                if dt <= 0:
                    self.ctx.count("gyro.non_increasing")
                    continue
                # body rate: q' = 1/2 q * [0, w], one exact step for a rate constant over dt
                self.q = quat_normalize(quat_mul(self.q, rotvec_to_quat(w * dt)))
            self.t_last = t
            rows_t.append(t)
            rows_q.append(self.q)
        if not rows_t:
            return {"attitude": Chunk.empty(ATTITUDE)}
        q = np.array(rows_q)  # the Euler angles of the whole window in one call (scipy underneath)
        return {"attitude": Chunk(ATTITUDE, np.array(rows_t), np.column_stack([quat_to_euler(q), q]))}


@hookimpl
def fusionkit_estimators():
    return [GyroIntegrator]
