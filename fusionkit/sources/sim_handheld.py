"""``sim_handheld``: a seeded handheld IMU turned through every attitude, with BROAD's disturbances.

The motion (:mod:`fusionkit.sim.handheld`, preset ``all_attitudes``) turns the body through every
heading, pitch +88 and -90 deg, over the top and upside down, walks 2 m north and back, then swings
about the vertical; the disturbances (:mod:`fusionkit.sim.disturbances`) are those of the BROAD dataset:

* ``attached_*``: a magnet fixed to the body (BROAD trials "attached magnet", 1 to 5 cm from the IMU),
  a dipole of ``attached_moment`` (A m^2, body FRD) at ``attached_offset`` (m, body FRD, from the
  sensor), with the soft-iron change ``attached_soft_iron`` (added to the soft-iron matrix), on during
  ``attached_interval``. A hard- and soft-iron change that turns with the body.
* ``magnets``: stationary magnets (BROAD "stationary magnet"): dipoles at NED positions (m, from the
  body's starting point) with NED moments; the field at the sensor depends on where the body is.
* ``taps`` and ``vibration``: impulses and a band of sinusoids in the motion (BROAD "tapping",
  "vibrating"), so that specific force, rates and the true attitude stay consistent; directions and
  phases are drawn from the seed.

Sensors (a consumer-grade MEMS IMU and magnetometer, the error model of :mod:`fusionkit.sim.sensors`):
the defaults are of the order of BROAD's IMU (white gyro noise 0.01 deg/s/sqrt(Hz), turn-on gyro
bias 0.3 deg/s 1 sigma, accelerometer noise 0.001 m/s^2/sqrt(Hz), magnetometer noise 0.3 uT); the
Earth field of Berlin, where BROAD was recorded (49.8 uT, inclination 67.9 deg, declination 4 deg).
Randomness: one stream per purpose spawned from ``seed`` (append new ones, never reorder), so that
switching a disturbance on leaves the sensor noise of the run unchanged.
"""

from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np

from ..node import NodeContext, Param, Port
from ..records import ACCEL, ATTITUDE, GYRO, GYRO_BIAS, MAG, Chunk
from ..sim import disturbances as dist
from ..sim import handheld as hh
from ..sim import sensors as sn
from ..units import STANDARD_GRAVITY
from ._recorded import RecordedSource
from .sim_vehicle import _rows, _times

STREAMS = (
    "gyro_constants",
    "gyro_drift",
    "gyro_noise",
    "accel_constants",
    "accel_drift",
    "accel_noise",
    "mag_noise",
    "taps",
    "vibration",
)

_DEG = math.pi / 180.0


class SimHandheld(RecordedSource):
    """Seeded handheld IMU with magnetometer, turned through every attitude, with BROAD's disturbances."""

    name = "sim_handheld"
    summary = (
        "simulated handheld IMU through every attitude (pitch +-90 deg) with BROAD's disturbances: "
        "attached and stationary magnets, taps, vibration"
    )
    params = (
        Param("preset", "str", "all_attitudes", choices=tuple(hh.PRESETS), doc=hh.PRESETS["all_attitudes"]["doc"]),
        Param(
            "duration",
            "float",
            None,
            unit="s",
            minimum=0.0,
            nullable=True,
            doc="run length, at most the preset's; empty: the preset's whole length",
        ),
        Param("seed", "int", 0, minimum=0, doc="seed of every random draw"),
        Param(
            "imu_rate",
            "float",
            100.0,
            unit="Hz",
            minimum=1.0,
            maximum=4000.0,
            doc="gyro, accelerometer and magnetometer rate",
        ),
        # sensors
        Param(
            "gyro_noise_density",
            "float",
            0.01 * _DEG,
            unit="rad/s/sqrt(Hz)",
            minimum=0.0,
            doc="white rate noise, one-sided density",
        ),
        Param(
            "gyro_turn_on_bias", "float", 0.3 * _DEG, unit="rad/s", minimum=0.0, doc="turn-on bias, 1 sigma per axis"
        ),
        Param("gyro_bias_instability", "float", 0.005 * _DEG, unit="rad/s", minimum=0.0, doc="Gauss-Markov 1 sigma"),
        Param(
            "gyro_scale_factor",
            "float",
            0.0,
            unit="",
            minimum=0.0,
            maximum=0.5,
            doc="scale-factor error, 1 sigma per axis",
        ),
        Param(
            "accel_noise_density",
            "float",
            1e-3,
            unit="m/s^2/sqrt(Hz)",
            minimum=0.0,
            doc="white noise, one-sided density",
        ),
        Param("accel_turn_on_bias", "float", 0.02, unit="m/s^2", minimum=0.0, doc="turn-on bias, 1 sigma per axis"),
        Param("mag_field", "float", 49.8, unit="uT", minimum=0.0, doc="Earth field magnitude"),
        Param(
            "mag_inclination",
            "float",
            67.9 * _DEG,
            unit="rad",
            minimum=-math.pi / 2,
            maximum=math.pi / 2,
            doc="field inclination (dip), positive down",
        ),
        Param(
            "mag_declination",
            "float",
            0.0,
            unit="rad",
            minimum=-math.pi,
            maximum=math.pi,
            doc="declination, east of true north (0: headings against magnetic north, as the peers assume)",
        ),
        Param("mag_hard_iron", "floats", (0.0, 0.0, 0.0), unit="uT", length=3, doc="hard-iron offset, body FRD"),
        Param(
            "mag_soft_iron",
            "floats",
            (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0),
            unit="",
            length=9,
            doc="soft-iron matrix S, row-major (measured = S m_body + hard iron)",
        ),
        Param("mag_noise", "float", 0.3, unit="uT", minimum=0.0, doc="white noise, per-sample 1 sigma"),
        # (a) a magnet fixed to the body
        Param(
            "attached_moment",
            "floats",
            (0.0, 0.0, 0.0),
            unit="A m^2",
            length=3,
            doc="dipole moment of a magnet fixed to the body, body FRD (0.02 A m^2 at 5 cm: about 30 uT)",
        ),
        Param(
            "attached_offset",
            "floats",
            (0.05, 0.0, 0.0),
            unit="m",
            length=3,
            doc="where that magnet sits, body FRD, from the sensor",
        ),
        Param(
            "attached_soft_iron",
            "floats",
            (0.0,) * 9,
            unit="",
            length=9,
            doc="soft-iron change that comes with it (added to S while attached), row-major",
        ),
        Param("attached_interval", "floats", (), unit="s", doc="start, end: when the magnet is attached; empty: never"),
        # (b) stationary magnets
        Param(
            "magnets",
            "floats",
            (),
            unit="",
            doc="stationary magnets: flat list of sextuples north, east, down (m, from the start point), "
            "moment north, east, down (A m^2)",
        ),
        # (c) tapping and vibration
        Param(
            "taps",
            "floats",
            (),
            unit="",
            doc="taps: flat list of triples time (s), peak acceleration (m/s^2), peak rate (rad/s); "
            "random push and knock directions",
        ),
        Param("tap_width", "float", 0.01, unit="s", minimum=1e-4, maximum=1.0, doc="Gaussian width of a tap"),
        Param(
            "vibration",
            "floats",
            (),
            unit="",
            doc="vibration: flat list of triples frequency (Hz), acceleration amplitude (m/s^2), rate "
            "amplitude (rad/s); random directions and phases",
        ),
        Param("vibration_interval", "floats", (), unit="s", doc="start, end of the vibration"),
    )
    outputs = (
        Port("gyro", "gyro", doc="measured angular rate, body FRD"),
        Port("accel", "accel", doc="measured specific force, body FRD"),
        Port("mag", "mag", doc="measured magnetic field, body FRD"),
        Port("reference", "attitude", doc="true attitude at the IMU times"),
        Port("truth_bias", "gyro_bias", doc="true additive gyro bias at the IMU times (uncertainty 0)"),
    )

    def __init__(self, params: Mapping[str, Any], ctx: NodeContext) -> None:
        super().__init__(params, ctx)
        p = self.p
        self.moves = hh.preset_moves(p["preset"])
        full = float(sum(m.duration for m in self.moves))
        duration = full if p["duration"] is None else float(p["duration"])
        if not 0 < duration <= full:
            raise ValueError(
                f"{ctx.name}: duration {duration:g} s must be in (0, {full:g}] s, the length of preset {p['preset']!r}"
            )
        self.duration = duration
        self.attached_interval = self._interval("attached_interval")
        self.vibration_interval = self._interval("vibration_interval")
        self.magnets = _rows(p["magnets"], 6, "magnets")
        self.taps = _rows(p["taps"], 3, "taps")
        self.vibration = _rows(p["vibration"], 3, "vibration")
        if self.attached_interval is not None and np.any(p["attached_moment"]) and not np.any(p["attached_offset"]):
            raise ValueError(f"{ctx.name}: attached_offset must not be 0: a dipole has no finite field at itself")
        if len(self.vibration) and self.vibration_interval is None:
            raise ValueError(f"{ctx.name}: parameter 'vibration' needs 'vibration_interval' (start, end s)")
        if len(self.vibration) and np.any(self.vibration[:, 0] <= 0):
            raise ValueError(f"{ctx.name}: vibration frequencies must be > 0 Hz, got {self.vibration[:, 0].tolist()}")
        seeds = np.random.SeedSequence(p["seed"]).spawn(len(STREAMS))
        self._rngs = dict(zip(STREAMS, (np.random.default_rng(s) for s in seeds)))
        self._set_streams(self._generate(), sanitized=())
        for chunk in self._streams.values():
            chunk.t.setflags(write=False)
            chunk.values.setflags(write=False)

    def _interval(self, name: str) -> tuple[float, float] | None:
        v = list(self.p[name] or ())
        if not v:
            return None
        if len(v) != 2 or not v[1] > v[0]:
            raise ValueError(f"{self.ctx.name}: parameter {name!r} must be two numbers start < end (s), got {v}")
        return float(v[0]), float(v[1])

    def _perturbation(self) -> hh.Perturbation:
        rng_t, rng_v = self._rngs["taps"], self._rngs["vibration"]
        nt, nv = len(self.taps), len(self.vibration)
        return hh.Perturbation(
            taps=self.taps,
            tap_directions=sn.random_unit_vectors(nt, rng_t),
            tap_axes=sn.random_unit_vectors(nt, rng_t),
            tap_width=float(self.p["tap_width"]),
            vibration=self.vibration,
            vibration_directions=sn.random_unit_vectors(nv, rng_v),
            vibration_axes=sn.random_unit_vectors(nv, rng_v),
            vibration_phases=rng_v.uniform(0, 2 * np.pi, nv),
            vibration_interval=self.vibration_interval or (0.0, 0.0),
        )

    def _generate(self) -> dict[str, Chunk]:
        p, rng = self.p, self._rngs
        rate = p["imu_rate"]
        t = _times(self.duration, rate)
        self.perturbation = self._perturbation()
        truth = hh.evaluate(self.moves, t, self.perturbation)
        gyro_spec = sn.TriadSpec(
            p["gyro_noise_density"],
            p["gyro_bias_instability"],
            100.0,
            p["gyro_turn_on_bias"],
            p["gyro_scale_factor"],
            0.0,
            2000 * _DEG,
        )
        accel_spec = sn.TriadSpec(
            p["accel_noise_density"], 0.0, 100.0, p["accel_turn_on_bias"], 0.0, 0.0, 16 * STANDARD_GRAVITY
        )
        self.gyro_errors = sn.draw_triad_errors(gyro_spec, rng["gyro_constants"])
        self.accel_errors = sn.draw_triad_errors(accel_spec, rng["accel_constants"])
        gyro, gyro_bias = sn.simulate_triad(
            truth.body_rate, rate, gyro_spec, self.gyro_errors, rng["gyro_drift"], rng["gyro_noise"]
        )
        accel, _ = sn.simulate_triad(
            truth.specific_force, rate, accel_spec, self.accel_errors, rng["accel_drift"], rng["accel_noise"]
        )
        self.truth = truth
        self.field_ned = sn.earth_field_ned(p["mag_field"], p["mag_inclination"], p["mag_declination"])
        self.mag_parts = self.magnetic_parts(truth)
        noise = p["mag_noise"] * rng["mag_noise"].standard_normal((len(t), 3))
        mag = self.mag_parts["total"] + noise
        return {
            "gyro": Chunk(GYRO, t, gyro),
            "accel": Chunk(ACCEL, t, accel),
            "mag": Chunk(MAG, t, mag),
            "reference": Chunk(ATTITUDE, t, np.column_stack([truth.euler, truth.quat])),
            "truth_bias": Chunk(GYRO_BIAS, t, np.column_stack([gyro_bias, np.zeros_like(gyro_bias)])),
        }

    def magnetic_parts(self, truth: hh.HandheldMotion) -> dict[str, np.ndarray]:
        """The noise-free field the magnetometer sees and its parts, body FRD, uT, each (n, 3).

        earth: R^T B_earth; stationary: R^T (sum of the stationary dipoles at the body's position);
        attached: the attached magnet's field (0 while detached); total: S_eff (earth + stationary) +
        hard iron + attached, with S_eff = S (+ attached_soft_iron while attached).
        """
        p = self.p
        n = len(truth.t)
        soft = np.asarray(p["mag_soft_iron"], float).reshape(3, 3)
        hard = np.asarray(p["mag_hard_iron"], float).reshape(3)
        earth = np.einsum("nji,j->ni", truth.dcm, self.field_ned)
        ned = (
            dist.dipoles_field(self.magnets[:, :3], self.magnets[:, 3:], truth.position)
            if len(self.magnets)
            else np.zeros((n, 3))
        )
        stationary = np.einsum("nji,nj->ni", truth.dcm, ned)
        on = np.zeros(n, bool)
        if self.attached_interval is not None:
            on = (truth.t >= self.attached_interval[0]) & (truth.t < self.attached_interval[1])
        b_att = dist.dipole_field(np.asarray(p["attached_moment"], float), -np.asarray(p["attached_offset"], float))
        attached = np.where(on[:, None], b_att, 0.0)
        external = earth + stationary
        d_soft = np.asarray(p["attached_soft_iron"], float).reshape(3, 3)
        total = external @ soft.T + np.where(on[:, None], external @ d_soft.T, 0.0) + hard + attached
        return {"earth": earth, "stationary": stationary, "attached": attached, "total": total, "attached_on": on}

    def state_metadata(self) -> dict[str, Any]:
        """The true constants of the run."""
        return {
            "preset": self.p["preset"],
            "duration_s": self.duration,
            "seed": int(self.p["seed"]),
            "rest_intervals_s": [
                [a, min(b, self.duration)] for a, b in hh.rest_intervals(self.moves) if a < self.duration
            ],
            "mag_field_ned_uT": self.field_ned.tolist(),
            "attached_interval_s": list(self.attached_interval) if self.attached_interval else None,
            "attached_field_body_uT": dist.dipole_field(
                np.asarray(self.p["attached_moment"], float), -np.asarray(self.p["attached_offset"], float)
            ).tolist(),
            "magnets": self.magnets.tolist(),
            "taps": self.taps.tolist(),
            "vibration": self.vibration.tolist(),
            "gyro_turn_on_bias_rad_s": self.gyro_errors.turn_on_bias.tolist(),
            "accel_turn_on_bias_m_s2": self.accel_errors.turn_on_bias.tolist(),
        }
