"""Sensor error models: a MEMS IMU (ADIS16407 class), a magnetometer (HMC1022 class), a GPS velocity
receiver (Garmin 35 class), and the overlapping Allan deviation used to check them.

Inertial triad (gyroscope or accelerometer), per axis, in this order::

    measured = clip((1 + scale_factor) * true + nonlinearity * true^2 + turn_on_bias + drift(t) + noise,
                    -full_scale, +full_scale)

* ``turn_on_bias``: constant over a run, drawn once per axis, normal with the configured 1 sigma.
* ``drift``: bias instability, a first-order Gauss-Markov process with steady-state 1 sigma
  ``bias_instability`` and correlation time ``bias_correlation_time``, started in its stationary
  distribution and discretised exactly (``x_k = a x_(k-1) + sigma sqrt(1 - a^2) w_k``, ``a = exp(-dt/T)``).
  Its Allan deviation peaks at about 0.62 sigma near tau = 1.9 T (see :func:`gauss_markov_adev`), so the
  Allan floor of the simulated sensor sits somewhat below the configured figure.
* ``noise``: white, with noise density ``noise_density`` (units/sqrt(Hz)) read as a datasheet gives it: the
  square root of the one-sided power spectral density, so that rms noise = density * sqrt(bandwidth).
  Sampled at ``fs`` (bandwidth fs / 2) the per-sample 1 sigma is ``noise_density * sqrt(fs / 2)``, and the
  Allan deviation is ``noise_density / sqrt(2 tau)`` (angle random walk = density / sqrt(2)). Check on the
  ADIS16407 datasheet: 0.05 deg/s/sqrt(Hz) gives 0.9 deg/s rms over its 330 Hz bandwidth (datasheet:
  0.9 deg/s) and an angle random walk of 2.1 deg/sqrt(h) (datasheet: 2.0 deg/sqrt(h)).
* ``scale_factor``: drawn once per axis, normal with the configured 1 sigma (a fraction).
* ``nonlinearity``: a quadratic term whose coefficient is ``+-nonlinearity_fs / full_scale`` (sign drawn
  once per axis), so the error reaches ``nonlinearity_fs`` of full scale at full scale: the datasheet's
  worst-case figure taken literally (a best-fit-straight-line reading would be about a third smaller).
* ``clip``: range saturation.

The true bias reported as truth (record type GYRO_BIAS) is ``turn_on_bias + drift(t)``: the additive
part, so that ``true rate ~= measured - bias`` up to scale factor, nonlinearity and noise.

Every function takes its random generator explicitly; the plugin gives each sensor its own stream.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "TriadSpec",
    "TriadErrors",
    "draw_triad_errors",
    "gauss_markov",
    "white_noise",
    "apply_triad",
    "simulate_triad",
    "allan_deviation",
    "gauss_markov_adev",
    "earth_field_ned",
    "random_unit_vectors",
    "disturbance_field",
    "magnetometer",
    "GpsFix",
    "gps_fix",
    "outage_mask",
]


# ----------------------------------------------------------------------------------------------
# inertial triads
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TriadSpec:
    """Error figures of a three-axis inertial sensor, in its canonical unit U (rad/s or m/s^2).

    noise_density: U/sqrt(Hz). bias_instability: U, Gauss-Markov 1 sigma. bias_correlation_time: s.
    turn_on_bias: U, 1 sigma per axis. scale_factor: fraction, 1 sigma per axis. nonlinearity: fraction
    of full scale. full_scale: U, the saturation limit (symmetric).
    """

    noise_density: float
    bias_instability: float
    bias_correlation_time: float
    turn_on_bias: float
    scale_factor: float
    nonlinearity: float
    full_scale: float


@dataclass(frozen=True)
class TriadErrors:
    """One run's drawn constants: turn_on_bias (U, shape (3,)), scale_factor (fraction, (3,)),
    nonlinearity (coefficient of true^2, 1/U, (3,))."""

    turn_on_bias: np.ndarray
    scale_factor: np.ndarray
    nonlinearity: np.ndarray


def draw_triad_errors(spec: TriadSpec, rng: np.random.Generator) -> TriadErrors:
    """Draw the per-run constants of a triad (always the same number of draws, in the same order)."""
    z = rng.standard_normal((2, 3))
    sign = np.where(rng.random(3) < 0.5, -1.0, 1.0)
    return TriadErrors(
        turn_on_bias=spec.turn_on_bias * z[0],
        scale_factor=spec.scale_factor * z[1],
        nonlinearity=sign * spec.nonlinearity / spec.full_scale,
    )


def gauss_markov(n: int, dt: float, sigma: float, correlation_time: float, rng: np.random.Generator) -> np.ndarray:
    """n samples (shape (n, 3)) of a first-order Gauss-Markov process, steady-state 1 sigma ``sigma``,
    correlation time s, sample interval dt s, started in its stationary distribution.

    Draws 3 + 3 n normals; a shorter run is a prefix of a longer one with the same generator state.
    """
    x0 = sigma * rng.standard_normal(3)
    w = rng.standard_normal((n, 3))
    if n == 0:
        return np.empty((0, 3))
    if not math.isfinite(correlation_time):
        a = 1.0
        drive = np.zeros(3) * w  # a constant: the stationary draw held for ever
    else:
        a = math.exp(-dt / correlation_time)
        drive = sigma * math.sqrt(max(0.0, 1.0 - a * a)) * w
    # x_k = a x_(k-1) + drive_k with x_(-1) = x0 / a folded in as the filter's initial state
    from scipy.signal import lfilter  # scipy.signal costs ~1 s of import; only a simulation needs it

    return lfilter([1.0], [1.0, -a], drive, axis=0, zi=(a * x0)[None, :])[0]


def white_noise(n: int, density: float, rate: float, rng: np.random.Generator) -> np.ndarray:
    """n samples (n, 3) of white noise of one-sided density U/sqrt(Hz) sampled at rate Hz:
    1 sigma = density sqrt(rate / 2)."""
    return density * math.sqrt(0.5 * rate) * rng.standard_normal((n, 3))


def apply_triad(
    true: np.ndarray, errors: TriadErrors, drift: np.ndarray, noise: np.ndarray, full_scale: float
) -> np.ndarray:
    """The measured values (n, 3) from the true ones (n, 3) and the error terms (see the module doc)."""
    true = np.asarray(true, float)
    raw = (1.0 + errors.scale_factor) * true + errors.nonlinearity * true**2 + errors.turn_on_bias + drift + noise
    return np.clip(raw, -full_scale, full_scale)


def simulate_triad(
    true: np.ndarray,
    rate: float,
    spec: TriadSpec,
    errors: TriadErrors,
    drift_rng: np.random.Generator,
    noise_rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """Measured values (n, 3) of a triad sampled at rate Hz, and its true additive bias (n, 3)."""
    n = len(true)
    drift = gauss_markov(n, 1.0 / rate, spec.bias_instability, spec.bias_correlation_time, drift_rng)
    noise = white_noise(n, spec.noise_density, rate, noise_rng)
    return apply_triad(true, errors, drift, noise, spec.full_scale), errors.turn_on_bias + drift


# ----------------------------------------------------------------------------------------------
# Allan deviation
# ----------------------------------------------------------------------------------------------


def allan_deviation(x: np.ndarray, rate: float, m: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Overlapping Allan deviation of a rate signal ``x`` (shape (n,) or (n, k)) sampled at rate Hz.

    m: cluster sizes in samples (default: about 10 per decade up to n/4). Returns (tau s, adev in x's unit),
    adev shape (len(m),) or (len(m), k). With theta the integrated signal,
    ``avar(tau) = sum (theta_(i+2m) - 2 theta_(i+m) + theta_i)^2 / (2 tau^2 (N - 2m))``.
    """
    x = np.asarray(x, float)
    n = x.shape[0]
    if m is None:
        m = np.unique(
            np.round(np.logspace(0, np.log10(max(1, n // 4)), 10 * max(1, int(np.log10(max(n, 10)))))).astype(int)
        )
    m = np.asarray(m, int)
    if m.min() < 1 or 2 * m.max() >= n + 1:
        raise ValueError(f"cluster sizes must be in [1, {n // 2}] samples for {n} samples, got {m.min()}..{m.max()}")
    dt = 1.0 / rate
    theta = np.concatenate([np.zeros((1,) + x.shape[1:]), np.cumsum(x, axis=0)]) * dt
    out = []
    for mm in m:
        d = theta[2 * mm :] - 2.0 * theta[mm:-mm] + theta[: -2 * mm]
        tau = mm * dt
        out.append(np.sqrt(np.mean(d * d, axis=0) / (2.0 * tau * tau)))
    return m * dt, np.array(out)


def gauss_markov_adev(tau: np.ndarray, sigma: float, correlation_time: float) -> np.ndarray:
    """Analytic Allan deviation of a first-order Gauss-Markov process (steady-state 1 sigma, correlation time T).

    ``avar(tau) = (q T^2 / tau) (1 - T / (2 tau) (3 - 4 exp(-tau/T) + exp(-2 tau/T)))`` with
    ``q = 2 sigma^2 / T`` the driving noise intensity (the form of El-Sheimy, Hou, Niu, IEEE Trans.
    Instrum. Meas. 2008). Small tau: a rate random walk, ``sigma sqrt(2 tau / (3 T))``; large tau: white,
    ``sigma sqrt(2 T / tau)``.
    """
    tau = np.asarray(tau, float)
    T = correlation_time
    q = 2.0 * sigma**2 / T
    r = T / tau
    return np.sqrt(q * T * T / tau * (1.0 - 0.5 * r * (3.0 - 4.0 * np.exp(-1.0 / r) + np.exp(-2.0 / r))))


# ----------------------------------------------------------------------------------------------
# magnetometer
# ----------------------------------------------------------------------------------------------


def earth_field_ned(magnitude: float, inclination: float, declination: float) -> np.ndarray:
    """The Earth's field in NED, uT: magnitude uT, inclination (dip, positive down) and declination
    (east of true north) rad."""
    ci = math.cos(inclination)
    return magnitude * np.array([ci * math.cos(declination), ci * math.sin(declination), math.sin(inclination)])


def random_unit_vectors(n: int, rng: np.random.Generator) -> np.ndarray:
    """n directions (n, 3) uniform on the sphere."""
    v = rng.standard_normal((n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def disturbance_field(t: np.ndarray, intervals: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """A local field disturbance in NED (uT), shape (len(t), 3).

    intervals: (k, 3) rows [start s, end s, magnitude uT]; directions: (k, 3) unit vectors in NED. Each
    disturbance is constant on [start, end) (a parked truck, a steel bridge); overlapping ones add.
    """
    t = np.asarray(t, float)
    out = np.zeros((t.size, 3))
    for (start, end, magnitude), d in zip(np.asarray(intervals, float).reshape(-1, 3), directions):
        on = (t >= start) & (t < end)
        out[on] += magnitude * d
    return out


def magnetometer(
    dcm: np.ndarray,
    field_ned: np.ndarray,
    soft_iron: np.ndarray,
    hard_iron: np.ndarray,
    noise: np.ndarray,
    full_scale: float,
) -> np.ndarray:
    """Measured field (n, 3) in body FRD, uT: ``clip(S R^T m_ned + h + noise)``.

    dcm: (n, 3, 3) body to NED. field_ned: (3,) or (n, 3) uT (Earth field plus disturbances). soft_iron S:
    (3, 3), dimensionless. hard_iron h: (3,) uT. full_scale: uT.
    """
    m_body = np.einsum("nji,nj->ni", dcm, np.broadcast_to(field_ned, (len(dcm), 3)))
    raw = m_body @ np.asarray(soft_iron, float).T + np.asarray(hard_iron, float) + noise
    return np.clip(raw, -full_scale, full_scale)


# ----------------------------------------------------------------------------------------------
# GPS
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class GpsFix:
    """GPS velocity solutions: course (rad, from north clockwise, [0, 2 pi)), speed (m/s, horizontal),
    velocity_ned (n, 3) m/s, valid (n,) 1.0 or 0.0."""

    course: np.ndarray
    speed: np.ndarray
    velocity_ned: np.ndarray
    valid: np.ndarray


def outage_mask(t: np.ndarray, outages: np.ndarray) -> np.ndarray:
    """True where t (s) lies in one of the [start, end) outage intervals (rows of ``outages``, s)."""
    t = np.asarray(t, float)
    out = np.zeros(t.shape, bool)
    for start, end in np.asarray(outages, float).reshape(-1, 2):
        out |= (t >= start) & (t < end)
    return out


def gps_fix(
    velocity_ned: np.ndarray,
    t: np.ndarray,
    horizontal_noise: float,
    vertical_noise: float,
    outages: np.ndarray,
    fill: str,
    rng: np.random.Generator,
) -> GpsFix:
    """GPS fixes from the true NED velocity (n, 3) m/s at times t (s).

    Noise: white, 1 sigma ``horizontal_noise`` on north and east and ``vertical_noise`` on down (m/s).
    Speed and course are computed from the noisy horizontal velocity, as a receiver does, so below a few
    noise sigmas of speed the course is noise; it is reported raw (a consumer decides when to trust it).
    During an outage valid = 0 and, with fill "nan", every value is NaN; with fill "hold", the last valid
    fix is repeated (NaN before the first one).
    """
    n = len(velocity_ned)
    noise = rng.standard_normal((n, 3)) * np.array([horizontal_noise, horizontal_noise, vertical_noise])
    v = np.asarray(velocity_ned, float) + noise
    speed = np.hypot(v[:, 0], v[:, 1])
    course = np.mod(np.arctan2(v[:, 1], v[:, 0]), 2.0 * np.pi)
    values = np.column_stack([course, speed, v])
    lost = outage_mask(t, outages)
    if fill == "nan":
        values[lost] = np.nan
    elif fill == "hold":
        idx = np.where(~lost, np.arange(n), -1)
        idx = np.maximum.accumulate(idx) if n else idx
        held = np.where(idx[:, None] >= 0, values[np.maximum(idx, 0)], np.nan)
        values = held
    else:
        raise ValueError(f"outage fill {fill!r} is not one of nan, hold")
    # course lies in [0, 2 pi); mod can return 2 pi exactly for -0.0-ish inputs
    values[:, 0] = np.where(values[:, 0] >= 2.0 * np.pi, 0.0, values[:, 0])
    return GpsFix(course=values[:, 0], speed=values[:, 1], velocity_ned=values[:, 2:5], valid=(~lost).astype(float))
