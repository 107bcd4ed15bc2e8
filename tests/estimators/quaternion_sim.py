"""A simulated tumbling body with known truth, shared by the quaternion estimator tests (a helper, not a conftest).

Truth: rest, a full loop about the level body y axis (pitch exactly through +90 and -90 deg, up to
4.2 rad/s), then a smooth random body rate (sums of sinusoids, up to about 4 rad/s, with a strong pitch
component), integrated exactly (q * exp(omega dt), rate held over a fine 1/1000 s step). Rest phases
at the start (before the loop) and in the middle. Sensors at 100 Hz, body FRD, NED:
gyro = true rate + known bias + white noise; accelerometer = R^T (a_nav - g_nav) + noise with a small
smooth dynamic acceleration; magnetometer = R^T m_ref (+ an optional magnet's field near the sensor for a
few seconds) + noise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fusionkit.math import rotations as rot
from fusionkit.node import NodeContext
from fusionkit.records import ACCEL, GYRO, MAG, Chunk
from fusionkit.units import STANDARD_GRAVITY

G_NAV = np.array([0.0, 0.0, STANDARD_GRAVITY])
M_REF = np.array([18.0, 1.5, 46.0])  # uT, NED (Berlin-like: dip about 68 deg)
BIAS = np.array([0.02, -0.015, 0.012])  # rad/s, about 1 deg/s
FS = 100.0
GYRO_NOISE = 0.0005  # rad/s/sqrt(Hz), 0.03 deg/s/sqrt(Hz)
SUB = 10  # fine steps per sensor sample


@dataclass
class Sim:
    t: np.ndarray  # (n,) s
    q: np.ndarray  # (n, 4) truth, body FRD -> NED
    gyro: np.ndarray
    accel: np.ndarray
    mag: np.ndarray
    moving: np.ndarray  # (n,) bool
    magnet: np.ndarray  # (n,) bool, magnet near the sensor


def _smooth(rng, t, n_terms, f_lo, f_hi, amp):
    out = np.zeros((t.size, 3))
    for _ in range(n_terms):
        f = rng.uniform(f_lo, f_hi, 3)
        ph = rng.uniform(0, 2 * np.pi, 3)
        out += amp * rng.uniform(0.3, 1.0, 3) * np.sin(2 * np.pi * f * t[:, None] + ph)
    return out / math.sqrt(n_terms)


def _mul(p, q):
    """Hamilton product of two quaternions given as lists (the fine integration loop is long)."""
    pw, px, py, pz = p
    qw, qx, qy, qz = q
    return [
        pw * qw - px * qx - py * qy - pz * qz,
        pw * qx + px * qw + py * qz - pz * qy,
        pw * qy - px * qz + py * qw + pz * qx,
        pw * qz + px * qy - py * qx + pz * qw,
    ]


def simulate(duration=40.0, seed=3, magnet_window=None, rest=((0.0, 8.0), (24.0, 28.0)), loop=(4.0, 3.0)) -> Sim:
    rng = np.random.default_rng(seed)
    n = int(duration * FS)
    tf = np.arange(n * SUB) / (FS * SUB)
    w = _smooth(rng, tf, 6, 0.05, 0.4, np.array([2.0, 3.0, 2.0]))
    w[:, 1] += 1.2 * np.sin(2 * np.pi * 0.07 * tf)  # sweeps pitch through +-90 deg
    # smooth ramps into and out of rest (1 s), exactly zero rate at rest
    env = np.clip(
        np.minimum.reduce(
            [np.ones_like(tf)] + [np.maximum(np.abs(tf - (a + b) / 2) - (b - a) / 2, 0.0) for a, b in rest]
        ),
        0.0,
        1.0,
    )
    w *= env[:, None]
    if loop is not None:
        # a full turn about body y, with body y level: pitch passes exactly through +90 and -90 deg
        a, T = loop
        inside = (tf >= a) & (tf < a + T)
        w[inside] = 0.0
        w[inside, 1] = 4 * np.pi / T * np.sin(np.pi * (tf[inside] - a) / T) ** 2
        env = np.maximum(env, inside.astype(float))
    dt = 1.0 / (FS * SUB)
    steps = rot.rotvec_to_quat(w * dt).tolist()
    qk = rot.euler_to_quat(0.0, -0.2, 1.0).tolist()
    q = [qk]
    for k in range(1, tf.size):
        qk = _mul(qk, steps[k - 1])
        q.append(qk)
    q = rot.quat_normalize(np.array(q))
    idx = np.arange(n) * SUB
    # the gyro sample at t_k is the mean rate over (t_{k-1}, t_k], which is what the filters integrate
    w_mean = np.vstack([w[:SUB].mean(0)[None], w[: n * SUB].reshape(n, SUB, 3).mean(1)[:-1]])
    t = tf[idx]
    qs = q[idx]
    R = rot.quat_to_matrix(qs)
    a_nav = _smooth(rng, t, 5, 0.2, 1.5, 0.3) * env[idx, None]
    accel = np.einsum("nji,nj->ni", R, a_nav - G_NAV) + 0.02 * rng.standard_normal((n, 3))
    field = np.tile(M_REF, (n, 1))
    magnet = np.zeros(n, bool)
    if magnet_window is not None:
        a, b = magnet_window
        magnet = (t >= a) & (t < b)
        ramp = np.clip(np.minimum(t - a, b - t) / 0.5, 0.0, 1.0)
        field = field + ramp[:, None] * np.array([0.0, 35.0, -25.0])
    mag = np.einsum("nji,nj->ni", R, field) + 0.3 * rng.standard_normal((n, 3))
    gyro = w_mean + BIAS + GYRO_NOISE * math.sqrt(FS) * rng.standard_normal((n, 3))
    return Sim(t, qs, gyro, accel, mag, env[idx] > 0, magnet)


def run(cls, params, sim: Sim, window: float = 0.5, with_mag: bool = True):
    """Drive a node over the simulation in windows of ``window`` s; returns (node, outputs concatenated)."""
    node = cls(params, NodeContext(cls.name))
    outs = {}
    t0 = sim.t[0]
    edges = np.arange(t0, sim.t[-1] + window, window) + window
    start = 0
    for t_end in edges:
        stop = int(np.searchsorted(sim.t, t_end, side="left"))
        sl = slice(start, stop)
        inputs = {"gyro": Chunk(GYRO, sim.t[sl], sim.gyro[sl]), "accel": Chunk(ACCEL, sim.t[sl], sim.accel[sl])}
        if with_mag:
            inputs["mag"] = Chunk(MAG, sim.t[sl], sim.mag[sl])
        for k, c in node.process(inputs, float(t_end)).items():
            if len(c):
                assert c.t.min() >= (sim.t[start] if stop > start else t_end) - 1e-12 and c.t.max() < t_end
                outs.setdefault(k, []).append(c)
        start = stop
    return node, {k: Chunk.concat(v) for k, v in outs.items()}


def errors_deg(q_est: np.ndarray, q_ref: np.ndarray):
    """BROAD's metric: (total, heading, inclination) in degrees per sample, q_err = q_est * inv(q_ref).

    With NED the heading axis is down instead of up; the metric uses |z| only, so it is the same."""
    e = rot.quat_mul(q_est, rot.quat_conj(q_ref))
    w, z = np.abs(e[:, 0]), e[:, 3]
    total = 2 * np.arccos(np.clip(w, 0, 1))
    heading = 2 * np.arctan(np.abs(z / np.maximum(w, 1e-300)))
    incl = 2 * np.arccos(np.clip(np.sqrt(e[:, 0] ** 2 + z**2), 0, 1))
    return np.degrees(total), np.degrees(heading), np.degrees(incl)


DECL = float(np.arctan2(M_REF[1], M_REF[0]))  # rad: the declination of M_REF
SETTLED = 10.0  # s: rest (4 s) and the loop (3 s) are over


def clean_field_params(cls, **kw):
    """``cls``'s default params for this simulation's declination and clean field.

    The simulated field is clean (0.3 uT white noise on 18 uT horizontal at 100 Hz: 0.002 rad sqrt(s)),
    unlike an indoor field, for which the default is meant: a 4 s heading time constant, not 20 s.
    """
    from fusionkit.node import default_params

    p = default_params(cls)
    p["declination"] = DECL
    p["mag_noise"] = 0.06
    p.update(kw)
    return p


def attitude_errors(sim: Sim, out) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Times and BROAD-style (total, heading, inclination) errors, deg, of an estimator's attitude output."""
    a = out["attitude"]
    idx = np.searchsorted(sim.t, a.t)
    assert np.allclose(sim.t[idx], a.t)
    return a.t, errors_deg(a.cols("qw", "qx", "qy", "qz"), sim.q[idx])
