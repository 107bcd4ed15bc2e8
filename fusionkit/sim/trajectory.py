"""The true motion of a ground vehicle, built from smooth profiles with analytic derivatives.

A route is a list of :class:`Segment` s. Over each segment the speed goes from its value at the segment's
start (for the first segment ``Route.initial_speed``, 0 unless the drive starts moving) to ``speed_end`` and the heading turns by ``heading_change``, both along the quintic smoothstep
``S(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5`` (``tau`` in [0, 1] across the segment). ``S`` has zero first and
second derivatives at both ends, so speed, longitudinal acceleration, heading, heading rate and heading
acceleration are continuous across segments, and the body rates are continuous too.

Everything else follows analytically:

* distance travelled ``s(t)`` is the exact integral of the speed (``integral S = 2.5 tau^4 - 3 tau^5 + tau^6``);
* pitch equals the road grade ``gamma(s)``, a sum of sinusoids in distance (so pitch changes only when the
  vehicle moves, and a stopped vehicle on a slope keeps a constant pitch): ``theta' = gamma'(s) v``;
* roll is the body roll of the suspension under lateral (centripetal) acceleration,
  ``phi = -k v psi'`` with ``k = body_roll_per_g / g``: in a right turn (``psi' > 0``) the body leans
  left, outwards, which is a negative roll in FRD. ``phi' = -k (v' psi' + v psi'')``;
* the velocity is along body x (no sideslip, no angle of attack):
  ``v_ned = v [cos theta cos psi, cos theta sin psi, -sin theta]`` (body x in NED does not depend on roll);
* the NED acceleration is the exact time derivative of that, and the specific force is
  ``f_body = R^T (a_ned - g_ned)`` with ``g_ned = [0, 0, +g]``;
* the body rates come from the Euler rates through the inverse of the ZYX kinematics
  (bplpo-math.md section 1): ``w_x = phi' - psi' sin theta``,
  ``w_y = theta' cos phi + psi' sin phi cos theta``, ``w_z = psi' cos phi cos theta - theta' sin phi``.

The body rates are relative to the NED frame; Earth and transport rates are added (or not) by the sensor
model. Position is not modelled (nothing in fusionkit needs it, and it has no closed form here).
Frames NED and body FRD; units rad, rad/s, m/s, m/s^2, m, s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..math.rotations import euler_to_matrix, euler_to_quat, wrap_pi
from ..units import STANDARD_GRAVITY

__all__ = [
    "Segment",
    "Route",
    "TrueMotion",
    "smoothstep",
    "evaluate",
    "PRESETS",
    "preset_route",
    "stationary_intervals",
]


@dataclass(frozen=True)
class Segment:
    """One piece of a route.

    duration: s (> 0). speed_end: m/s (>= 0), the speed at the segment's end (the start speed is the
    previous segment's end speed, 0 for the first). heading_change: rad, positive clockwise seen from
    above (a right turn in NED).
    """

    duration: float
    speed_end: float
    heading_change: float = 0.0


@dataclass(frozen=True)
class GradeComponent:
    """One sinusoid of the road grade: ``weight * amplitude * sin(2 pi s / wavelength + phase)``; wavelength m."""

    weight: float
    wavelength: float
    phase: float


# Two sinusoids of a few hundred metres: hills and dips of an urban road. Weights sum to 1, so the
# grade never exceeds `Route.grade_amplitude`.
DEFAULT_GRADE = (GradeComponent(0.7, 900.0, 0.3), GradeComponent(0.3, 260.0, 1.9))


@dataclass(frozen=True)
class Route:
    """A route: the segments, the initial heading (rad, from north clockwise), the grade and body roll.

    initial_speed: m/s (>= 0), the speed at t = 0: 0 for a drive that starts with a standstill, more for
    one that is already moving in its first sample (as the KITTI drives are). grade_amplitude: rad, the largest road grade (pitch) angle. body_roll_per_g: rad, the suspension roll
    angle under 1 g of lateral acceleration (passenger cars: about 3 to 7 deg/g). gravity: m/s^2.
    """

    segments: tuple[Segment, ...]
    initial_heading: float = 0.0
    grade_amplitude: float = math.radians(2.0)
    grade: tuple[GradeComponent, ...] = DEFAULT_GRADE
    body_roll_per_g: float = math.radians(4.0)
    gravity: float = STANDARD_GRAVITY
    initial_speed: float = 0.0

    def __post_init__(self) -> None:
        if not self.segments:
            raise ValueError("a route needs at least one segment")
        if not (self.initial_speed >= 0 and math.isfinite(self.initial_speed)):
            raise ValueError(f"initial_speed must be a finite number >= 0 m/s, got {self.initial_speed!r}")
        v_prev = self.initial_speed
        for i, seg in enumerate(self.segments):
            if not (seg.duration > 0 and math.isfinite(seg.duration)):
                raise ValueError(f"segment {i}: duration must be a finite number > 0 s, got {seg.duration!r}")
            if not seg.speed_end >= 0:
                raise ValueError(f"segment {i}: speed_end must be >= 0 m/s, got {seg.speed_end!r}")
            # A ground vehicle cannot turn on the spot: a heading change needs speed throughout.
            if seg.heading_change != 0 and (v_prev == 0 or seg.speed_end == 0):
                raise ValueError(f"segment {i}: a heading change needs a non-zero speed at both ends")
            v_prev = seg.speed_end

    @property
    def duration(self) -> float:
        """Total duration of the segments, s."""
        return float(sum(s.duration for s in self.segments))


@dataclass
class TrueMotion:
    """The true state at times ``t`` (shape (n,)); vectors shape (n, 3), body FRD or NED as named.

    roll, pitch: rad. heading: rad wrapped to (-pi, pi]; heading_unwrapped: continuous. euler_rate:
    (roll', pitch', heading') rad/s. body_rate: rad/s, body relative to NED, body FRD. speed: m/s along
    body x. speed_rate: m/s^2. distance: m. velocity_ned: m/s. accel_ned: m/s^2 (d velocity_ned / dt).
    specific_force: m/s^2, body FRD (about [0, 0, -g] at rest level). quat: scalar-first, body to NED.
    """

    t: np.ndarray
    roll: np.ndarray
    pitch: np.ndarray
    heading: np.ndarray
    heading_unwrapped: np.ndarray
    euler_rate: np.ndarray
    body_rate: np.ndarray
    speed: np.ndarray
    speed_rate: np.ndarray
    distance: np.ndarray
    velocity_ned: np.ndarray
    accel_ned: np.ndarray
    specific_force: np.ndarray
    quat: np.ndarray
    dcm: np.ndarray = field(repr=False)


def smoothstep(tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Quintic smoothstep on tau in [0, 1]: (integral from 0, S, S', S''), derivatives with respect to tau."""
    tau = np.asarray(tau, float)
    t2 = tau * tau
    t3 = t2 * tau
    integral = t2 * t2 * (2.5 - 3.0 * tau + t2)
    s = t3 * (10.0 - 15.0 * tau + 6.0 * t2)
    ds = 30.0 * t2 * (1.0 - tau) ** 2
    dds = 60.0 * tau * (1.0 - tau) * (1.0 - 2.0 * tau)
    return integral, s, ds, dds


@dataclass(frozen=True)
class _SegmentTable:
    """Per-segment start values, so that any time can be evaluated without integration."""

    t0: np.ndarray
    dur: np.ndarray
    v0: np.ndarray
    dv: np.ndarray
    psi0: np.ndarray
    dpsi: np.ndarray
    s0: np.ndarray


def _table(route: Route) -> _SegmentTable:
    dur = np.array([s.duration for s in route.segments])
    v_end = np.array([s.speed_end for s in route.segments])
    dpsi = np.array([s.heading_change for s in route.segments])
    v0 = np.concatenate([[route.initial_speed], v_end[:-1]])
    t0 = np.concatenate([[0.0], np.cumsum(dur)[:-1]])
    psi0 = route.initial_heading + np.concatenate([[0.0], np.cumsum(dpsi)[:-1]])
    # distance over a whole segment: T (v0 + dv * integral_0^1 S) = T (v0 + dv / 2)
    ds = dur * (v0 + 0.5 * (v_end - v0))
    s0 = np.concatenate([[0.0], np.cumsum(ds)[:-1]])
    return _SegmentTable(t0, dur, v0, v_end - v0, psi0, dpsi, s0)


def _grade(route: Route, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Road grade (rad) at distance s (m), and its derivative d gamma / d s (rad/m)."""
    gamma = np.zeros_like(s)
    dgamma = np.zeros_like(s)
    for c in route.grade:
        k = 2.0 * np.pi / c.wavelength
        a = c.weight * route.grade_amplitude
        gamma += a * np.sin(k * s + c.phase)
        dgamma += a * k * np.cos(k * s + c.phase)
    return gamma, dgamma


def evaluate(route: Route, t: np.ndarray) -> TrueMotion:
    """The true motion at times ``t`` (s, >= 0). After the last segment the vehicle keeps its final
    speed and heading."""
    t = np.asarray(t, float).reshape(-1)
    if t.size and t.min() < 0:
        raise ValueError(f"the route starts at t = 0 s; got a time {t.min()!r} s")
    tab = _table(route)
    i = np.clip(np.searchsorted(tab.t0, t, side="right") - 1, 0, len(tab.t0) - 1)
    dur = tab.dur[i]
    elapsed = t - tab.t0[i]
    tau = np.clip(elapsed / dur, 0.0, 1.0)
    beyond = np.maximum(elapsed - dur, 0.0)  # time past the last segment's end (0 elsewhere)
    int_s, s_, ds_, dds_ = smoothstep(tau)

    v = tab.v0[i] + tab.dv[i] * s_
    v_dot = tab.dv[i] * ds_ / dur
    distance = tab.s0[i] + dur * (tab.v0[i] * tau + tab.dv[i] * int_s) + v * beyond
    psi = tab.psi0[i] + tab.dpsi[i] * s_
    psi_dot = tab.dpsi[i] * ds_ / dur
    psi_ddot = tab.dpsi[i] * dds_ / dur**2

    theta, dgamma = _grade(route, distance)
    theta_dot = dgamma * v
    k_roll = route.body_roll_per_g / route.gravity
    phi = -k_roll * v * psi_dot
    phi_dot = -k_roll * (v_dot * psi_dot + v * psi_ddot)

    sphi, cphi, sth, cth, spsi, cpsi = np.sin(phi), np.cos(phi), np.sin(theta), np.cos(theta), np.sin(psi), np.cos(psi)
    body_rate = np.column_stack(
        [
            phi_dot - psi_dot * sth,
            theta_dot * cphi + psi_dot * sphi * cth,
            psi_dot * cphi * cth - theta_dot * sphi,
        ]
    )
    u = np.column_stack([cth * cpsi, cth * spsi, -sth])  # body x in NED
    du = np.column_stack(
        [
            -sth * cpsi * theta_dot - cth * spsi * psi_dot,
            -sth * spsi * theta_dot + cth * cpsi * psi_dot,
            -cth * theta_dot,
        ]
    )
    velocity = v[:, None] * u
    accel = v_dot[:, None] * u + v[:, None] * du
    dcm = euler_to_matrix(phi, theta, psi)
    g_ned = np.array([0.0, 0.0, route.gravity])
    specific_force = np.einsum("nji,nj->ni", dcm, accel - g_ned)  # R^T (a - g)
    return TrueMotion(
        t=t,
        roll=phi,
        pitch=theta,
        heading=np.asarray(wrap_pi(psi)).reshape(-1),
        heading_unwrapped=psi,
        euler_rate=np.column_stack([phi_dot, theta_dot, psi_dot]),
        body_rate=body_rate,
        speed=v,
        speed_rate=v_dot,
        distance=distance,
        velocity_ned=velocity,
        accel_ned=accel,
        specific_force=specific_force,
        quat=euler_to_quat(phi, theta, psi),
        dcm=dcm,
    )


def stationary_intervals(route: Route) -> list[tuple[float, float]]:
    """The [start, end] intervals (s) in which the speed is exactly zero (merged where adjacent)."""
    out: list[tuple[float, float]] = []
    t0, v_prev = 0.0, route.initial_speed
    for seg in route.segments:
        if v_prev == 0.0 and seg.speed_end == 0.0:
            if out and out[-1][1] == t0:
                out[-1] = (out[-1][0], t0 + seg.duration)
            else:
                out.append((t0, t0 + seg.duration))
        t0 += seg.duration
        v_prev = seg.speed_end
    return out


def _deg(d: float) -> float:
    return math.radians(d)


# The two experiments of the paper (section 4): urban routes of right and left turns, stops and a full
# loop each, so that every heading is visited (the magnetometer's swing calibration needs it).
# (duration s, speed at the end m/s, heading change deg)
_TEST1 = (
    (55, 0, 0),  # alignment: stationary for the first 55 s
    (12, 8, 0),
    (20, 8, 0),
    (8, 8, 90),
    (15, 12, 0),
    (30, 12, 0),
    (8, 5, 0),
    (8, 5, -90),
    (10, 10, 0),
    (40, 10, 0),
    (10, 0, 0),
    (20, 0, 0),  # traffic light
    (10, 7, 0),
    (30, 7, 360),  # an interchange loop: every heading once
    (15, 12, 0),
    (80, 12, 0),
    (10, 12, -45),
    (40, 12, 0),
    (8, 6, 0),
    (10, 6, 135),
    (15, 10, 0),
    (40, 10, 0),
    (8, 6, 0),
    (14, 6, -180),
    (12, 11, 0),
    (35, 11, 0),
    (10, 0, 0),
    (7, 0, 0),  # parked at the end
)
_TEST2 = (
    (40, 0, 0),  # alignment
    (10, 7, 0),
    (8, 7, -90),
    (10, 11, 0),
    (25, 11, 0),
    (7, 7, 0),
    (7, 7, 90),
    (8, 0, 0),
    (20, 0, 0),  # stop
    (8, 6, 0),
    (6, 6, 90),
    (8, 9, 0),
    (8, 9, -60),
    (8, 9, 60),
    (10, 5, 0),
    (10, 5, -180),
    (8, 10, 0),
    (6, 10, 30),
    (6, 10, -30),
    (6, 10, 30),
    (6, 10, -30),
    (8, 0, 0),
    (15, 0, 0),  # stop
    (8, 6, 0),
    (26, 6, -360),  # a tight roundabout taken full circle, left
    (8, 10, 0),
    (12, 10, 0),
    (7, 6, 0),
    (6, 6, 90),
    (6, 6, -90),
    (8, 12, 0),
    (36, 12, 0),
    (10, 0, 0),
    (15, 0, 0),  # stop
    (8, 7, 0),
    (8, 7, 120),
    (8, 10, 0),
    (6, 10, -45),
    (6, 10, 45),
    (10, 10, 0),
    (6, 6, 0),
    (14, 6, 270),
    (10, 11, 0),
    (15, 11, 0),
    (6, 6, 0),
    (6, 6, -90),
    (10, 10, 0),
    (28, 10, 0),
    (9, 0, 0),
    (10, 0, 0),  # parked at the end
)

# A drive without standstill, like the KITTI drives: moving at 8 m/s in the first sample, a right turn of
# 105 deg within the first 20 s, then urban driving with slow-downs but no stop, and a loop so that
# every heading is visited. (duration s, speed at the end m/s, heading change deg)
_MOVING_START = (
    (5, 9, 0),
    (8, 9, 105),
    (7, 11, 0),  # the turn: 105 deg between 5 and 13 s
    (30, 11, 0),
    (8, 5, 0),
    (8, 5, -90),
    (10, 10, 0),
    (40, 10, 0),
    (8, 6, 0),
    (30, 6, 360),  # a loop: every heading once
    (10, 12, 0),
    (60, 12, 0),
    (8, 6, 0),
    (10, 6, -135),
    (10, 10, 0),
    (40, 10, 0),
    (8, 4, 0),
    (8, 4, 90),
    (10, 9, 0),
    (30, 9, 0),
)

PRESETS: dict[str, dict] = {
    "test1": {"segments": _TEST1, "initial_heading": 30.0, "doc": "paper test 1: 580 s, stationary for the first 55 s"},
    "test2": {
        "segments": _TEST2,
        "initial_heading": 200.0,
        "doc": "paper test 2: 550 s, many manoeuvres, stationary about 100 s in total",
    },
    "moving_start": {
        "segments": _MOVING_START,
        "initial_heading": 250.0,
        "initial_speed": 8.0,
        "doc": "a drive with no standstill (348 s): moving at 8 m/s from the first sample, "
        "a 105 deg right turn in its first 13 s, as the KITTI drives",
    },
}


def preset_route(
    name: str, *, grade_amplitude: float = math.radians(2.0), body_roll_per_g: float = math.radians(4.0)
) -> Route:
    """The route of a preset (a key of :data:`PRESETS`); grade_amplitude and body_roll_per_g in rad."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; presets: {', '.join(PRESETS)}")
    p = PRESETS[name]
    segs = tuple(Segment(float(d), float(v), _deg(h)) for d, v, h in p["segments"])
    return Route(
        segs,
        initial_heading=_deg(p["initial_heading"]),
        grade_amplitude=grade_amplitude,
        body_roll_per_g=body_roll_per_g,
        initial_speed=float(p.get("initial_speed", 0.0)),
    )
