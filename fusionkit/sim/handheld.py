"""The true motion of a handheld IMU: rotations through every attitude (pitch +-90 deg included) and walks.

A motion is a list of :class:`Move` s. Over each move the body turns by ``angle`` about a fixed
body-frame ``axis`` and its position moves by ``displacement`` (NED), both along the quintic smoothstep
``S(tau)`` of :func:`fusionkit.sim.trajectory.smoothstep` (zero rate and acceleration at both ends, so
moves join smoothly). A rotation about a fixed body axis has the exact body rate ``axis * angle S' / T``
and the attitude ``q = q_start * exp(axis * angle S / 2)``, so everything is closed-form.

On top of that base motion go the taps and the vibration (:mod:`fusionkit.sim.disturbances`): a
rotation vector ``delta(t)`` (body frame) and a displacement ``d(t)`` (NED), each a sum of components
along fixed unit directions with analytic profiles. The true attitude is ``q_base * exp(delta)``, its
body rate ``R(delta)^T w_base + J_r(delta) delta'`` (exact), the position ``p_base + d`` and the specific
force ``R^T (p'' - g_ned)``. Frames NED and body FRD; units rad, rad/s, m, m/s^2, s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..math.rotations import quat_mul, quat_to_euler, quat_to_matrix, rotvec_to_quat
from ..units import STANDARD_GRAVITY
from . import disturbances as ds
from .trajectory import smoothstep

__all__ = ["Move", "Perturbation", "HandheldMotion", "evaluate", "PRESETS", "preset_moves", "rest_intervals"]


@dataclass(frozen=True)
class Move:
    """Turn by ``angle`` (rad) about the body-frame ``axis`` and move by ``displacement`` (m, NED) in
    ``duration`` s. A zero angle or displacement holds still in that respect."""

    duration: float
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    angle: float = 0.0
    displacement: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Perturbation:
    """Taps and vibration on top of the base motion.

    taps: rows (time s, peak acceleration m/s^2, peak rate rad/s); tap_directions, tap_axes: a unit
    direction (NED) of each tap's push and a unit body axis of its knock. tap_width: s, the Gaussian
    width. vibration: rows (frequency Hz, acceleration amplitude m/s^2, rate amplitude rad/s);
    vibration_directions (NED), vibration_axes (body), vibration_phases (rad) per row; vibration_interval:
    (start, end) s, ramped in and out over vibration_ramp s.
    """

    taps: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    tap_directions: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    tap_axes: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    tap_width: float = 0.01
    vibration: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    vibration_directions: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    vibration_axes: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    vibration_phases: np.ndarray = field(default_factory=lambda: np.zeros(0))
    vibration_interval: tuple[float, float] = (0.0, 0.0)
    vibration_ramp: float = 0.5


@dataclass
class HandheldMotion:
    """The true state at times ``t`` (n,): quat (n, 4) body to NED, dcm (n, 3, 3), euler (n, 3) roll,
    pitch, heading (rad), body_rate (n, 3) rad/s, position, velocity, accel (n, 3) NED, specific_force (n, 3)
    body, m/s^2."""

    t: np.ndarray
    quat: np.ndarray
    dcm: np.ndarray
    euler: np.ndarray
    body_rate: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    accel: np.ndarray
    specific_force: np.ndarray


def _unit(v) -> np.ndarray:
    v = np.asarray(v, float)
    n = np.linalg.norm(v)
    return v / n if n > 0 else v


def _base(moves: tuple[Move, ...], t: np.ndarray):
    """Base attitude, body rate, position, velocity, acceleration at t, from the moves."""
    dur = np.array([m.duration for m in moves])
    t0 = np.concatenate([[0.0], np.cumsum(dur)[:-1]])
    axes = np.array([_unit(m.axis) for m in moves])
    ang = np.array([m.angle for m in moves])
    disp = np.array([m.displacement for m in moves], float)
    q_start: Any = [np.array([1.0, 0.0, 0.0, 0.0])]  # a list while it grows, then one array
    p_start: Any = [np.zeros(3)]
    for k in range(len(moves) - 1):
        q_start.append(quat_mul(q_start[-1], rotvec_to_quat(axes[k] * ang[k])))
        p_start.append(p_start[-1] + disp[k])
    q_start, p_start = np.array(q_start), np.array(p_start)
    i = np.clip(np.searchsorted(t0, t, side="right") - 1, 0, len(moves) - 1)
    tau = np.clip((t - t0[i]) / dur[i], 0.0, 1.0)
    _, s, ds_, dds = smoothstep(tau)
    q = quat_mul(q_start[i], rotvec_to_quat(axes[i] * (ang[i] * s)[:, None]))
    w = axes[i] * (ang[i] * ds_ / dur[i])[:, None]
    pos = p_start[i] + disp[i] * s[:, None]
    vel = disp[i] * (ds_ / dur[i])[:, None]
    acc = disp[i] * (dds / dur[i] ** 2)[:, None]
    return q, w, pos, vel, acc


def _perturbation(pert: Perturbation, t: np.ndarray):
    """delta, delta' (body rotation vector) and d, d', d'' (NED displacement) at t."""
    n = t.size
    rot, drot = np.zeros((n, 3)), np.zeros((n, 3))
    d, dd, ddd = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3))
    for (tk, a_peak, w_peak), e_push, e_knock in zip(pert.taps, pert.tap_directions, pert.tap_axes):
        g, dg, ddg = ds.tap_profile(t, tk, pert.tap_width)
        amp = -a_peak * pert.tap_width**2  # displacement amplitude whose g'' peaks at +a_peak
        d += amp * g[:, None] * e_push
        dd += amp * dg[:, None] * e_push
        ddd += amp * ddg[:, None] * e_push
        ang = w_peak * pert.tap_width * math.exp(0.5)  # angle amplitude whose rate peaks at w_peak
        rot += ang * g[:, None] * e_knock
        drot += ang * dg[:, None] * e_knock
    start, end = pert.vibration_interval
    for (f, a_amp, w_amp), e_push, e_rot, ph in zip(
        pert.vibration, pert.vibration_directions, pert.vibration_axes, pert.vibration_phases
    ):
        x, dx, ddx = ds.vibration_profile(t, f, ph, start, end, pert.vibration_ramp)
        d += a_amp * x[:, None] * e_push
        dd += a_amp * dx[:, None] * e_push
        ddd += a_amp * ddx[:, None] * e_push
        k = w_amp * 2.0 * math.pi * f  # angle = w_amp 2 pi f x: rate amplitude w_amp
        rot += k * x[:, None] * e_rot
        drot += k * dx[:, None] * e_rot
    return rot, drot, d, dd, ddd


def evaluate(
    moves: tuple[Move, ...], t: np.ndarray, perturbation: Perturbation | None = None, gravity: float = STANDARD_GRAVITY
) -> HandheldMotion:
    """The true motion at times ``t`` (s); after the last move the body holds still."""
    t = np.asarray(t, float).reshape(-1)
    q, w, pos, vel, acc = _base(moves, t)
    if perturbation is not None:
        rot, drot, d, dd, ddd = _perturbation(perturbation, t)
        q_p = rotvec_to_quat(rot)
        r_p = quat_to_matrix(q_p)
        q = quat_mul(q, q_p)
        w = np.einsum("nji,nj->ni", r_p, w) + np.einsum("nij,nj->ni", ds.right_jacobian(rot), drot)
        pos, vel, acc = pos + d, vel + dd, acc + ddd
    dcm = quat_to_matrix(q)
    f = np.einsum("nji,nj->ni", dcm, acc - np.array([0.0, 0.0, gravity]))
    return HandheldMotion(t, q, dcm, quat_to_euler(q), w, pos, vel, acc, f)


def rest_intervals(moves: tuple[Move, ...]) -> list[tuple[float, float]]:
    """The [start, end] intervals (s) of moves that neither turn nor move (merged where adjacent)."""
    out: list[tuple[float, float]] = []
    t0 = 0.0
    for m in moves:
        if m.angle == 0 and not any(m.displacement):
            if out and out[-1][1] == t0:
                out[-1] = (out[-1][0], t0 + m.duration)
            else:
                out.append((t0, t0 + m.duration))
        t0 += m.duration
    return out


_X, _Y, _Z = (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)
_D = math.radians

# (duration s, body axis, angle deg, displacement NED m)
_ALL_ATTITUDES = (
    (10, _Z, 0, (0, 0, 0)),  # at rest: the filters initialise and learn the gyro bias
    (8, _Z, 360, (0, 0, 0)),  # every heading, level
    (4, _Y, 88, (0, 0, 0)),  # nose up to pitch 88 deg
    (6, _X, 180, (0, 0, 0)),  # about the (nearly vertical) body x: in gimbal lock's region
    (4, _Y, 88, (0, 0, 0)),  # over the top: level and upside down
    (6, _X, 180, (0, 0, 0)),  # upright again
    (4, _Y, -90, (0, 0, 0)),  # nose down: pitch -90 deg
    (2, _Z, 0, (0, 0, 0)),
    (4, _Y, 90, (0, 0, 0)),
    (6, _X, 180, (0, 0, 0)),  # upside down
    (3, _Z, 0, (0, 0, 0)),
    (6, _X, 180, (0, 0, 0)),  # and back
    (5, (1, 1, 0), 120, (0, 0, 0)),  # an oblique axis
    (5, (1, 1, 0), -120, (0, 0, 0)),
    (10, _Z, -180, (2.0, 0, 0)),  # walk 2 m north while turning (past magnets placed there)
    (10, _Z, 180, (-2.0, 0, 0)),  # and back
    (4, _Z, 0, (0, 0, 0)),
)
# slow swings about the vertical with some tilt, back to level after each: the heading keeps changing,
# so a field that turns with the body is told from a homogeneous one, and a heading error shows
_SWING = (
    (5, _Z, 120, (0, 0, 0)),
    (3, _X, 30, (0, 0, 0)),
    (3, _X, -30, (0, 0, 0)),
    (5, _Z, -200, (0, 0, 0)),
    (3, _Y, 25, (0, 0, 0)),
    (3, _Y, -25, (0, 0, 0)),
    (4, _Z, 80, (0, 0, 0)),
)
_SWINGS = _SWING * 4

PRESETS: dict[str, dict] = {
    "all_attitudes": {
        "moves": _ALL_ATTITUDES + _SWINGS + ((10, _Z, 0, (0, 0, 0)),),
        "doc": "211 s: rest 10 s, every heading, pitch to +88 and -90 deg, over the top, upside down, an oblique "
        "axis, a 2 m walk north and back while turning, 104 s of swings about the vertical, rest 10 s",
    },
}


def preset_moves(name: str) -> tuple[Move, ...]:
    """The moves of a preset (a key of :data:`PRESETS`)."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; presets: {', '.join(PRESETS)}")
    return tuple(Move(float(d), _vec3(ax), _D(ang), _vec3(disp)) for d, ax, ang, disp in PRESETS[name]["moves"])


def _vec3(v) -> tuple[float, float, float]:
    x, y, z = (float(c) for c in v)
    return x, y, z
