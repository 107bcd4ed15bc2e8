"""A synthetic ground-vehicle drive with known truth, for the Euler-angle estimator tests (bplpo, ekf).

Fixtures ``drive`` (a 60 s drive) and ``tools`` (the helpers below, for test modules).

The truth is analytic: ZYX Euler angles as smooth closed-form functions of time with closed-form
derivatives. From them:

* gyro (50 Hz by default): the body rate ``omega = E(x)^-1 x'`` (written out here, independently of
  :mod:`fusionkit.models.ahrs`), taken at the middle of the interval each sample closes (as an integrating
  gyro reports it), plus white noise of the paper's density 0.05 deg/s/sqrt(Hz);
* specific force at the gyro times: ``R(x)^T [0, 0, -g]`` via :mod:`fusionkit.math.rotations` (the
  translational acceleration is taken as compensated, as the paper does with GPS velocity), plus noise;
* magnetometer heading at 10 Hz (2 deg noise), GPS course at 1 Hz (0.5 deg noise), valid only above
  2 m/s, so that the stationary start is aided by the magnetometer and the drive by GPS (paper Eq. 9).

Motion: 8 s at rest with a small static tilt, speed-up to 10 m/s, five turns (one through +-180 deg),
body roll in the turns proportional to speed times turn rate, and road-like pitch and roll undulation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from fusionkit.node import NodeContext
from types import SimpleNamespace as _Namespace

from fusionkit.math.rotations import euler_to_matrix as _euler_to_matrix, wrap_pi as _wrap_pi
from fusionkit.math.rotations import euler_to_quat, quat_mul, quat_to_euler, quat_to_matrix, rotvec_to_quat
from fusionkit.records import ACCEL as _ACCEL, GYRO as _GYRO, HEADING as _HEADING, Chunk as _Chunk

_G = 9.80665
_DEG = math.pi / 180.0
_TURNS = (
    (15.0, 6.0, math.pi / 2),
    (28.0, 8.0, -math.pi / 2),
    (40.0, 5.0, math.pi / 3),
    (52.0, 10.0, math.pi),
    (68.0, 6.0, -math.pi / 2),
)


def _smooth_step(u):
    """Smooth step 0 -> 1 on [0, 1] and its first two derivatives (with respect to u)."""
    u = np.clip(u, 0.0, 1.0)
    inside = (u > 0) & (u < 1)
    s = u - np.sin(2 * np.pi * u) / (2 * np.pi)
    ds = np.where(inside, 1 - np.cos(2 * np.pi * u), 0.0)
    dds = np.where(inside, 2 * np.pi * np.sin(2 * np.pi * u), 0.0)
    return s, ds, dds


def drive_truth(t, psi0: float = 2.8, t_move: float = 8.0):
    """Euler angles (n, 3) rad (heading unwrapped), their rates (n, 3) rad/s, speed (n,) m/s at ``t``."""
    t = np.asarray(t, float)
    psi = np.full_like(t, psi0)
    dpsi = np.zeros_like(t)
    ddpsi = np.zeros_like(t)
    for t0, d, a in _TURNS:
        s, ds, dds = _smooth_step((t - t0) / d)
        psi += a * s
        dpsi += a * ds / d
        ddpsi += a * dds / d**2
    m, dm, _ = _smooth_step((t - t_move) / 5.0)
    dm = dm / 5.0
    v, dv = 10.0 * m, 10.0 * dm
    k_lean, a_r, a_p = 0.01, 1.5 * _DEG, 2.0 * _DEG
    phi = 2.0 * _DEG + k_lean * v * dpsi + a_r * m * np.sin(1.3 * t)
    dphi = k_lean * (dv * dpsi + v * ddpsi) + a_r * (dm * np.sin(1.3 * t) + 1.3 * m * np.cos(1.3 * t))
    theta = -1.5 * _DEG + a_p * m * np.sin(0.4 * t + 1.0)
    dtheta = a_p * (dm * np.sin(0.4 * t + 1.0) + 0.4 * m * np.cos(0.4 * t + 1.0))
    return np.column_stack([phi, theta, psi]), np.column_stack([dphi, dtheta, dpsi]), v


def euler_body_rate(x, xd):
    """omega = E(x)^-1 x' for ZYX Euler angles, (n, 3) rad/s, body FRD."""
    sp, cp = np.sin(x[:, 0]), np.cos(x[:, 0])
    st, ct = np.sin(x[:, 1]), np.cos(x[:, 1])
    return np.column_stack(
        [xd[:, 0] - xd[:, 2] * st, xd[:, 1] * cp + xd[:, 2] * ct * sp, -xd[:, 1] * sp + xd[:, 2] * ct * cp]
    )


def rest_specific_force(x, g: float = _G):
    """R(x)^T [0, 0, -g]: specific force of a body at rest (or acceleration-compensated), (n, 3)."""
    R = _euler_to_matrix(x[:, 0], x[:, 1], x[:, 2])
    return np.einsum("nji,j->ni", R, np.array([0.0, 0.0, -g]))


@dataclass
class Drive:
    """A synthetic run: input chunks per estimator port and the truth (n, 3) at the gyro times."""

    chunks: dict
    truth: np.ndarray

    @property
    def t(self) -> np.ndarray:
        return self.chunks["gyro"].t


def make_drive(
    duration: float = 80.0,
    dt: float = 0.02,
    seed: int = 1,
    dt_jitter: float = 0.0,
    gyro_noise: float = 0.05 * _DEG * math.sqrt(50.0),
    accel_noise: float = 0.05,
    mag_noise: float = 2.0 * _DEG,
    gps_noise: float = 0.5 * _DEG,
) -> Drive:
    """The drive above; ``dt_jitter`` makes the gyro intervals uniform in ``dt * [1 - j, 1 + j]``."""
    rng = np.random.default_rng(seed)
    n = int(round(duration / dt))
    steps = dt * (1.0 + dt_jitter * rng.uniform(-1.0, 1.0, n)) if dt_jitter else np.full(n, dt)
    t = np.cumsum(steps)
    xm, xdm, _ = drive_truth(t - 0.5 * steps)
    gyro = euler_body_rate(xm, xdm) + gyro_noise * rng.standard_normal((n, 3))
    x, _, _ = drive_truth(t)
    accel = rest_specific_force(x) + accel_noise * rng.standard_normal((n, 3))
    t_mag = np.arange(0.005, t[-1], 0.1)
    xmag, _, _ = drive_truth(t_mag)
    mag = np.column_stack(
        [
            _wrap_pi(xmag[:, 2] + mag_noise * rng.standard_normal(t_mag.size)),
            np.ones(t_mag.size),
            np.full(t_mag.size, 2.0),
        ]
    )
    t_gps = np.arange(0.013, t[-1], 1.0)
    xgps, _, v = drive_truth(t_gps)
    gps = np.column_stack(
        [
            _wrap_pi(xgps[:, 2] + gps_noise * rng.standard_normal(t_gps.size)),
            (v > 2.0).astype(float),
            np.ones(t_gps.size),
        ]
    )
    chunks = {
        "gyro": _Chunk(_GYRO, t, gyro),
        "accel": _Chunk(_ACCEL, t, accel),
        "gps_heading": _Chunk(_HEADING, t_gps, gps),
        "mag_heading": _Chunk(_HEADING, t_mag, mag),
    }
    return Drive(chunks, np.column_stack([x[:, :2], _wrap_pi(x[:, 2])]))


def params_for(cls, **overrides):
    """Every param of ``cls`` at its default, with overrides (given in canonical units)."""
    p = {q.name: q.default for q in cls.params}
    unknown = set(overrides) - set(p)
    assert not unknown, f"unknown params {unknown}"
    p.update(overrides)
    return p


def run_windows(cls, params, chunks, window: float | None = None, name: str = "est"):
    """Run an estimator over ``chunks`` in windows of ``window`` s (None: one window).

    Returns ``(outputs, ctx)``, outputs concatenated per port; asserts the runtime contract that every
    output is stamped inside its window.
    """
    ctx = NodeContext(name)
    node = cls(params, ctx)
    t0 = min(float(c.t[0]) for c in chunks.values() if len(c))
    t1 = max(float(c.t[-1]) for c in chunks.values() if len(c)) + 1e-9
    edges = [t1] if window is None else list(np.arange(t0 + window, t1, window)) + [t1]
    rest = dict(chunks)
    outs: dict = {}
    t_start = -math.inf
    for t_end in edges:
        win = {}
        for k, c in rest.items():
            win[k], rest[k] = c.split_at(t_end)
        res = node.process(win, t_end)
        for k, c in res.items():
            if len(c):
                assert c.t[0] >= t_start and c.t[-1] < t_end, f"{k} stamped outside [{t_start}, {t_end})"
            outs.setdefault(k, []).append(c)
        t_start = t_end
    for k, c in node.finish().items():
        outs.setdefault(k, []).append(c)
    return {k: _Chunk.concat(v) for k, v in outs.items()}, ctx


def drive_errors(att, drive: Drive):
    """(t, error (n, 3) rad): estimate minus truth at the output times, heading wrapped."""
    idx = np.searchsorted(drive.t, att.t)
    assert np.all(drive.t[idx] == att.t)
    err = att.cols("roll", "pitch", "heading") - drive.truth[idx]
    err[:, 2] = _wrap_pi(err[:, 2])
    return att.t, err


def rms_after(att, drive: Drive, t_from: float) -> np.ndarray:
    """RMS error (3,) rad of roll, pitch, heading over ``t >= t_from``."""
    t, err = drive_errors(att, drive)
    return np.sqrt(np.mean(err[t >= t_from] ** 2, axis=0))


def pitch_over(top_deg: float, dt: float = 0.02, rate: float = 0.5, side_rates=(0.05, 0.0, 0.1)):
    """Pitch up about body y to ``top_deg`` (through 90 deg when > 90), hold, and back, with small rates
    about x and z at the top; truth by quaternion integration; specific force at rest; magnetometer
    heading from the truth."""
    t_up = math.radians(top_deg) / rate
    t = np.arange(1, int((3.0 + 2 * t_up) / dt) + 1) * dt
    up = (t > 1) & (t <= 1 + t_up)
    top = (t > 1 + t_up) & (t <= 2 + t_up)
    down = (t > 2 + t_up) & (t <= 2 + 2 * t_up)
    w = np.zeros((t.size, 3))
    w[:, 1] = rate * up - rate * down
    w[top] += np.array(side_rates)
    q = [euler_to_quat(0.0, 0.0, 0.3)]
    for k in range(t.size):
        q.append(quat_mul(q[-1], rotvec_to_quat(w[k] * dt)))
    q = np.array(q[1:])
    f = np.einsum("nji,j->ni", quat_to_matrix(q), np.array([0.0, 0.0, -9.80665]))
    eul = quat_to_euler(q)
    ch = {
        "gyro": _Chunk(_GYRO, t, w),
        "accel": _Chunk(_ACCEL, t, f),
        "mag_heading": _Chunk(
            _HEADING, t[::5], np.column_stack([eul[::5, 2], np.ones(t[::5].size), np.full(t[::5].size, 2.0)])
        ),
    }
    return ch, q


@pytest.fixture(scope="session")
def drive() -> Drive:
    return make_drive(duration=60.0)


@pytest.fixture(scope="session")
def tools():
    """The drive helpers, for the test modules (a fixture rather than ``import conftest``, which is
    ambiguous when several test folders have a conftest)."""
    return _Namespace(
        make_drive=make_drive,
        params_for=params_for,
        run_windows=run_windows,
        errors=drive_errors,
        rms_after=rms_after,
        truth=drive_truth,
        body_rate=euler_body_rate,
        specific_force=rest_specific_force,
        pitch_over=pitch_over,
        DEG=_DEG,
        G=_G,
    )
