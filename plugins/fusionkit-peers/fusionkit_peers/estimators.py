"""Peer attitude estimators wrapped as fusionkit estimators: ``vqf``, ``imufusion``, ``madgwick``.

Ports (all three): inputs ``gyro`` (rad/s), ``accel`` (m/s^2), optional ``mag`` (uT), body FRD;
output ``attitude``: the body FRD frame relative to NED, one record per gyro sample.

Frames. Each library works in frames of its own; the sensor axes are passed through unchanged (every
library accepts any right-handed sensor frame whose accelerometer reads "up" at rest, which FRD's
specific force ``[0, 0, -9.81]`` does), and only the earth frame is converted:

* VQF (2.1, C++ core): earth frame ENU (z up; 9D: y along the horizontal field, magnetic north). Its quaternion
  rotates sensor vectors into that frame; ``q_NED = q(ENU -> NED) * q_vqf`` with ``q(ENU -> NED)`` the
  180 deg turn about (x + y)/sqrt 2. Parameters: VQF's defaults.
* Fusion (imufusion 1.3): ``convention = NED``: its quaternion is already body -> NED with the
  accelerometer reading ``-g`` along down at rest (its NED gravity model). Units: gyro deg/s,
  accelerometer g. Settings: Fusion's documented example values (gain 0.5, gyroscope range 2000 deg/s,
  acceleration and magnetic rejection 10 deg, rejection timeout 5 s, given in samples) and its gyro bias (``Bias``)
  stage at the default stationary threshold and period.
* Madgwick (ahrs 0.4): earth frame NWU (z up along the accelerometer's rest reading, x along the
  horizontal field); ``q_NED = q(NWU -> NED) * q_madgwick`` with ``q(NWU -> NED)`` the 180 deg turn
  about x. Gains: ahrs's defaults (0.033 IMU, 0.041 MARG). Initialised from the first accelerometer
  (and magnetometer) sample.

Time. At every gyro sample the library is given the gyro sample and the accelerometer / magnetometer
samples that arrived since the previous one, once every event of that time has arrived (merge_order:
gyro first at equal times), so the result does not depend on the window length. The sample period is
``sample_period`` or, when that is null, the interval between the first two gyro samples.
"""

from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np

from fusionkit.math.rotations import matrix_to_quat, quat_mul, quat_to_euler
from fusionkit.node import Estimator, NodeContext, Param, Port
from fusionkit.records import ATTITUDE, Chunk, merge_order
from fusionkit.units import STANDARD_GRAVITY as G0

_SQ = math.sqrt(0.5)
Q_ENU_TO_NED = np.array([0.0, _SQ, _SQ, 0.0])  # v_ned = [v_n, v_e, -v_u]: 180 deg about (x + y)/sqrt 2
Q_NWU_TO_NED = np.array([0.0, 1.0, 0.0, 0.0])  # v_ned = [v_n, -v_w, -v_u]: 180 deg about x
PRIORITY = ("gyro", "accel", "mag")


def initial_attitude_ned(f: np.ndarray, m: np.ndarray | None) -> np.ndarray:
    """Body FRD -> NED attitude from one specific-force sample (and a field sample: heading 0 = magnetic north).

    TRIAD: down = -f/|f| in body axes, east = down x m, north = east x down.
    """
    down = -f / np.linalg.norm(f)
    if m is None or np.linalg.norm(np.cross(down, m)) < 1e-9:
        ref = np.array([1.0, 0.0, 0.0]) if abs(down[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        east = np.cross(down, ref)
    else:
        east = np.cross(down, m)
    east /= np.linalg.norm(east)
    north = np.cross(east, down)
    return matrix_to_quat(np.vstack([north, east, down]))  # rows: NED axes in body coordinates


class PeerEstimator(Estimator):
    """Shared event handling of the wrappers; subclasses implement :meth:`step`."""

    inputs = (
        Port("gyro", ("gyro",), doc="angular rate, body FRD, rad/s"),
        Port("accel", ("accel",), doc="specific force, body FRD, m/s^2"),
        Port("mag", ("mag",), required=False, doc="magnetic field, body FRD, uT"),
    )
    outputs = (Port("attitude", ("attitude",), doc="body FRD relative to NED, one record per gyro sample"),)
    params = (
        Param(
            "sample_period",
            "float",
            None,
            "s",
            1e-5,
            10.0,
            nullable=True,
            doc="gyro sample period; null: the interval between the first two gyro samples",
        ),
    )

    def __init__(self, params: Mapping[str, Any], ctx: NodeContext) -> None:
        super().__init__(params, ctx)
        self.dt: float | None = self.p.get("sample_period")
        self.t_gyro = math.nan
        self.gyro: np.ndarray | None = None
        self.accel: np.ndarray | None = None  # samples since the last step (None: none new)
        self.mag: np.ndarray | None = None
        self.has_mag = False

    def step(self, gyro: np.ndarray, accel: np.ndarray | None, mag: np.ndarray | None, dt: float) -> np.ndarray | None:
        """One library update; returns the body FRD -> NED quaternion, or None before initialisation."""
        raise NotImplementedError

    def process(self, inputs: Mapping[str, Chunk], t_end: float) -> dict[str, Chunk]:
        chunks = {k: inputs[k] for k in PRIORITY if k in inputs}
        self.has_mag = self.has_mag or "mag" in chunks
        ports, rows = merge_order(chunks, PRIORITY)
        out_t, out_q = [], []
        for port, row in zip(ports.tolist(), rows.tolist()):
            name = PRIORITY[port]
            t = float(chunks[name].t[row])
            if self.gyro is not None and t > self.t_gyro:
                self._flush(out_t, out_q)
            v = chunks[name].values[row]
            if not np.isfinite(v).all():
                self.ctx.count(f"{name}.nan")
                continue
            if port == 0:
                if self.dt is None and not math.isnan(self.t_gyro) and t > self.t_gyro:
                    self.dt = t - self.t_gyro
                self.t_gyro_prev, self.t_gyro, self.gyro = self.t_gyro, t, v.copy()
            elif port == 1:
                self.accel = v.copy()
            else:
                self.mag = v.copy()
        if self.gyro is not None:
            self._flush(out_t, out_q)
        if not out_t:
            return {"attitude": Chunk.empty(ATTITUDE)}
        q = np.array(out_q)
        q = np.where(q[:, :1] < 0, -q, q)
        return {"attitude": Chunk(ATTITUDE, np.array(out_t), np.column_stack([quat_to_euler(q), q]))}

    def _flush(self, out_t: list, out_q: list) -> None:
        gyro, self.gyro = self.gyro, None
        if self.dt is None:
            # the first gyro sample only tells the time; the period is known from the second one
            self.ctx.count("samples_before_period_known")
            self.accel = self.mag = None
            return
        q = self.step(gyro, self.accel, self.mag, self.dt)
        self.accel = self.mag = None
        if q is not None:
            out_t.append(self.t_gyro)
            out_q.append(q)


class VqfEstimator(PeerEstimator):
    """VQF (Laidig and Seel 2023), C++ implementation with its default parameters."""

    name = "vqf"
    summary = "VQF 2.1 (dlaidig/vqf) with default parameters: 9D with a magnetometer, 6D without"

    def __init__(self, params: Mapping[str, Any], ctx: NodeContext) -> None:
        super().__init__(params, ctx)
        self.vqf = None

    def step(self, gyro, accel, mag, dt):
        if self.vqf is None:
            from vqf import VQF

            self.vqf = VQF(dt)
        v = self.vqf
        v.updateGyr(np.ascontiguousarray(gyro, dtype=float))
        if accel is not None:
            v.updateAcc(np.ascontiguousarray(accel, dtype=float))
        if mag is not None:
            v.updateMag(np.ascontiguousarray(mag, dtype=float))
        q = v.getQuat9D() if self.has_mag else v.getQuat6D()
        return quat_mul(Q_ENU_TO_NED, q)


class ImufusionEstimator(PeerEstimator):
    """Fusion AHRS (x-io Technologies), imufusion bindings, NED convention, with its gyro bias stage."""

    name = "imufusion"
    summary = "Fusion AHRS (imufusion 1.3): NED convention, example settings, gyro bias stage"

    def __init__(self, params: Mapping[str, Any], ctx: NodeContext) -> None:
        super().__init__(params, ctx)
        self.ahrs = None
        self.accel_last: np.ndarray | None = None

    def step(self, gyro, accel, mag, dt):
        import imufusion

        if self.ahrs is None:
            rate = 1.0 / dt
            self.ahrs = imufusion.Ahrs()
            settings = imufusion.AhrsSettings()
            # set one by one: imufusion 1.3.3's constructor ignores its convention keyword (tested)
            settings.sample_rate = rate
            settings.convention = imufusion.CONVENTION_NED
            settings.gain = 0.5
            settings.gyroscope_range = 2000.0
            settings.acceleration_rejection = 10.0
            settings.magnetic_rejection = 10.0
            # in samples, although a float: 5.0 here let a magnet attached to the IMU pull the heading by 66 deg
            # on BROAD trial 32 (measured); 5 s as in Fusion's example is 5 * sample_rate
            settings.rejection_timeout = 5.0 * rate
            self.ahrs.set_settings(settings)
            self.ahrs.set_sample_period(dt)
            self.bias = imufusion.Bias()
            self.bias.set_settings(imufusion.BiasSettings(sample_rate=rate))
        if accel is not None:
            self.accel_last = accel
        if self.accel_last is None:
            return None
        g = self.bias.update(np.degrees(gyro))
        a = self.accel_last / G0
        if mag is not None:
            self.ahrs.update(g, a, np.ascontiguousarray(mag, dtype=float))
        else:
            self.ahrs.update_no_magnetometer(g, a)
        return np.array(self.ahrs.get_quaternion(), dtype=float)


class MadgwickEstimator(PeerEstimator):
    """Madgwick's gradient-descent filter, ahrs 0.4 implementation, default gains."""

    name = "madgwick"
    summary = "Madgwick filter (ahrs 0.4), default gains (0.033 IMU, 0.041 MARG)"

    def __init__(self, params: Mapping[str, Any], ctx: NodeContext) -> None:
        super().__init__(params, ctx)
        self.filter = None
        self.q_nwu: np.ndarray | None = None
        self.accel_last: np.ndarray | None = None
        self.mag_last: np.ndarray | None = None

    def step(self, gyro, accel, mag, dt):
        if self.filter is None:
            from ahrs.filters import Madgwick

            self.filter = Madgwick(Dt=dt) if not self.has_mag else Madgwick(Dt=dt, gain=0.041)
        if accel is not None:
            self.accel_last = accel
        if mag is not None:
            self.mag_last = mag
        if self.accel_last is None:
            return None
        if self.q_nwu is None:
            if self.has_mag and self.mag_last is None:
                return None
            self.q_nwu = quat_mul(Q_NWU_TO_NED, initial_attitude_ned(self.accel_last, self.mag_last))
        elif self.has_mag and self.mag_last is not None:
            self.q_nwu = self.filter.updateMARG(self.q_nwu, gyro, self.accel_last, self.mag_last, dt=dt)
        else:
            self.q_nwu = self.filter.updateIMU(self.q_nwu, gyro, self.accel_last, dt=dt)
        return quat_mul(Q_NWU_TO_NED, self.q_nwu)
