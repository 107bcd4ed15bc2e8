"""``sim_vehicle``: a seeded simulation of the paper's reference experiment (Keighobadi et al. 2021, section 4
and Table 1; bplpo-math.md section 7).

A ground vehicle on an urban route (:mod:`fusionkit.sim.trajectory`, presets ``test1``, ``test2`` and
``moving_start``, a drive with no standstill),
carrying an ADIS16407-class IMU, an HMC1022-class magnetometer and a Garmin-35-class GPS
(:mod:`fusionkit.sim.sensors`). Everything is generated at construction, vectorised (a 580 s run at
50 Hz takes well under a second), and handed out by :meth:`SimVehicle.read` in whatever windows the
runtime asks for, so the output does not depend on the window length.

Randomness: ``numpy.random.SeedSequence(seed)`` spawns one independent stream per purpose (gyro
constants, gyro drift, gyro noise, accelerometer ..., magnetometer noise, disturbance directions, GPS
noise), so changing one sensor's rate or figures leaves the others' draws unchanged, and a shorter run is
a prefix of a longer one.

Figure choices where the paper's Table 1 is silent or ambiguous (each is a parameter):

* gyro white noise 0.05 deg/s/sqrt(Hz) is a one-sided density, as the ADIS16407 datasheet gives it;
  per-sample 1 sigma = density sqrt(imu_rate / 2) (0.25 deg/s at 50 Hz), Allan deviation
  density / sqrt(2 tau) (0.035 deg/s at 1 s; angle random walk 2.1 deg/sqrt(h)).
* gyro bias instability 0.01 deg/s: the steady-state 1 sigma of a first-order Gauss-Markov process with
  a 100 s correlation time (a random walk would grow without bound over a run; a Gauss-Markov process
  has the flat Allan floor a datasheet's "in-run bias stability" describes).
* scale-factor error 0.5 % 1 sigma per axis for both triads: an assumption of the order of the
  ADIS1640x datasheets' initial sensitivity tolerance; the paper gives none.
* accelerometer noise 0.01 m/s^2 is taken as the per-sample 1 sigma at imu_rate (the paper prints a
  plain m/s^2 figure, not a density).
* accelerometer bias stability 0.05 m/s^2 (5 mg) is as the paper prints it: far larger than the
  ADIS16407 datasheet's in-run figure (about 0.2 mg); kept for faithfulness, modelled as Gauss-Markov
  with a 100 s correlation time. Turn-on bias 0.02 g 1 sigma, nonlinearity 0.2 % FS, range +-18 g (the
  ADIS16407 datasheet range).
* GPS velocity noise 0.1 m/s 1 sigma per horizontal axis, 0.2 m/s down: the Garmin GPS 35 specifies
  0.1 knot RMS (0.05 m/s) in steady state; twice that allows for vehicle dynamics.
* magnetometer: Earth field 47 uT, inclination 55 deg, declination 5 deg east, approximate World Magnetic
  Model values for northern Iran (the authors' region); hard iron [6, -4, 2.5] uT and a symmetric soft
  iron within 5 % of identity (a vehicle's own steel), noise 0.1 uT per sample, range +-200 uT.

The gyro measures the body rate relative to NED, plus, with ``earth_rate`` on, the Earth's rotation
(7.29e-5 rad/s, 0.004 deg/s, below the bias instability) at ``latitude``; transport rate is ignored.
"""

from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np

from ..math.rotations import euler_to_quat
from ..node import NodeContext, Param, Port
from ..records import ACCEL, ATTITUDE, GPS, GYRO, GYRO_BIAS, MAG, Chunk
from ..sim import sensors as sn
from ..sim import trajectory as tr
from ..units import STANDARD_GRAVITY
from ._recorded import RecordedSource

EARTH_RATE = 7.292115e-5  # rad/s, WGS 84

# One random stream per purpose, by position in this tuple: append new ones, never reorder.
STREAMS = (
    "gyro_constants",
    "gyro_drift",
    "gyro_noise",
    "accel_constants",
    "accel_drift",
    "accel_noise",
    "mag_noise",
    "mag_disturbance",
    "gps_noise",
)

_DEG = math.pi / 180.0
_G = STANDARD_GRAVITY


def _times(duration: float, rate: float) -> np.ndarray:
    """Sample times k / rate (s) in [0, duration); computed from k, so they do not drift."""
    k = np.arange(int(math.ceil(duration * rate)) + 1)
    t = k / rate
    return t[t < duration]


def _rows(values: Any, width: int, name: str) -> np.ndarray:
    """A flat list of numbers (or a list of rows) as an array of rows of ``width`` numbers."""
    a = np.asarray(values if values is not None else [], float).reshape(-1)
    if a.size % width:
        raise ValueError(f"parameter {name!r}: needs groups of {width} numbers, got {a.size} numbers")
    return a.reshape(-1, width)


class SimVehicle(RecordedSource):
    """Seeded simulator of the paper's ground-vehicle experiment: IMU, magnetometer, GPS and the truth."""

    name = "sim_vehicle"
    summary = "simulated ground vehicle of the paper's experiment (ADIS16407 IMU, HMC1022 magnetometer, Garmin 35 GPS)"
    params = (
        Param(
            "preset",
            "str",
            "test1",
            choices=tuple(tr.PRESETS),
            doc="route: test1 (580 s, stationary for the first 55 s), test2 (550 s, many manoeuvres, about 100 s "
            "stationary) or moving_start (348 s, no standstill: moving from the first sample, a 105 deg "
            "turn in the first 13 s, as the KITTI drives)",
        ),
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
            "imu_rate", "float", 50.0, unit="Hz", minimum=1.0, maximum=4000.0, doc="gyro and accelerometer sample rate"
        ),
        Param("mag_rate", "float", 50.0, unit="Hz", minimum=0.1, maximum=4000.0, doc="magnetometer sample rate"),
        Param("gps_rate", "float", 1.0, unit="Hz", minimum=0.1, maximum=100.0, doc="GPS fix rate"),
        # trajectory
        Param(
            "grade_amplitude",
            "float",
            2.0 * _DEG,
            unit="rad",
            minimum=0.0,
            maximum=0.3,
            doc="largest road grade, which is the vehicle's pitch",
        ),
        Param(
            "body_roll_per_g",
            "float",
            4.0 * _DEG,
            unit="rad",
            minimum=0.0,
            maximum=0.3,
            doc="suspension roll angle per g of lateral acceleration",
        ),
        # gyroscope (ADIS16407, paper Table 1)
        Param(
            "gyro_noise_density",
            "float",
            0.05 * _DEG,
            unit="rad/s/sqrt(Hz)",
            minimum=0.0,
            doc="white rate noise density, one-sided as datasheets give it (per-sample sigma = density sqrt(imu_rate/2))",
        ),
        Param(
            "gyro_bias_instability",
            "float",
            0.01 * _DEG,
            unit="rad/s",
            minimum=0.0,
            doc="in-run bias: Gauss-Markov steady-state 1 sigma",
        ),
        Param(
            "gyro_bias_correlation_time", "float", 100.0, unit="s", minimum=1e-3, doc="Gauss-Markov correlation time"
        ),
        Param(
            "gyro_turn_on_bias", "float", 3.0 * _DEG, unit="rad/s", minimum=0.0, doc="turn-on bias, 1 sigma per axis"
        ),
        Param(
            "gyro_scale_factor",
            "float",
            0.005,
            unit="",
            minimum=0.0,
            maximum=0.5,
            doc="scale-factor error, 1 sigma per axis",
        ),
        Param(
            "gyro_nonlinearity",
            "float",
            0.001,
            unit="",
            minimum=0.0,
            maximum=0.5,
            doc="nonlinearity, fraction of full scale",
        ),
        Param("gyro_range", "float", 150.0 * _DEG, unit="rad/s", minimum=1e-3, doc="saturation, +-"),
        Param("earth_rate", "bool", False, doc="add the Earth's rotation rate to the gyro"),
        Param(
            "latitude",
            "float",
            35.7 * _DEG,
            unit="rad",
            minimum=-math.pi / 2,
            maximum=math.pi / 2,
            doc="latitude, for the Earth rate",
        ),
        # accelerometer (ADIS16407, paper Table 1)
        Param(
            "accel_noise", "float", 0.01, unit="m/s^2", minimum=0.0, doc="white noise, per-sample 1 sigma at imu_rate"
        ),
        Param(
            "accel_bias_instability",
            "float",
            0.05,
            unit="m/s^2",
            minimum=0.0,
            doc="in-run bias (as the paper prints it): Gauss-Markov steady-state 1 sigma",
        ),
        Param(
            "accel_bias_correlation_time", "float", 100.0, unit="s", minimum=1e-3, doc="Gauss-Markov correlation time"
        ),
        Param(
            "accel_turn_on_bias", "float", 0.02 * _G, unit="m/s^2", minimum=0.0, doc="turn-on bias, 1 sigma per axis"
        ),
        Param(
            "accel_scale_factor",
            "float",
            0.005,
            unit="",
            minimum=0.0,
            maximum=0.5,
            doc="scale-factor error, 1 sigma per axis",
        ),
        Param(
            "accel_nonlinearity",
            "float",
            0.002,
            unit="",
            minimum=0.0,
            maximum=0.5,
            doc="nonlinearity, fraction of full scale",
        ),
        Param("accel_range", "float", 18.0 * _G, unit="m/s^2", minimum=1e-3, doc="saturation, +-"),
        # magnetometer (HMC1022 class)
        Param("mag_field", "float", 47.0, unit="uT", minimum=0.0, doc="Earth field magnitude"),
        Param(
            "mag_inclination",
            "float",
            55.0 * _DEG,
            unit="rad",
            minimum=-math.pi / 2,
            maximum=math.pi / 2,
            doc="field inclination (dip), positive down",
        ),
        Param(
            "mag_declination",
            "float",
            5.0 * _DEG,
            unit="rad",
            minimum=-math.pi,
            maximum=math.pi,
            doc="declination, east of true north",
        ),
        Param("mag_hard_iron", "floats", (6.0, -4.0, 2.5), unit="uT", length=3, doc="hard-iron offset, body FRD"),
        Param(
            "mag_soft_iron",
            "floats",
            (1.04, 0.02, -0.01, 0.02, 0.97, 0.015, -0.01, 0.015, 1.01),
            unit="",
            length=9,
            doc="soft-iron matrix S, row-major (measured = S m_body + hard iron)",
        ),
        Param("mag_noise", "float", 0.1, unit="uT", minimum=0.0, doc="white noise, per-sample 1 sigma"),
        Param("mag_range", "float", 200.0, unit="uT", minimum=1e-3, doc="saturation, +-"),
        Param(
            "mag_disturbances",
            "floats",
            (),
            unit="",
            doc="local disturbances: flat list of triples start s, end s, magnitude uT (random NED direction)",
        ),
        # GPS (Garmin 35 class)
        Param(
            "gps_velocity_noise", "float", 0.1, unit="m/s", minimum=0.0, doc="north and east velocity noise, 1 sigma"
        ),
        Param("gps_vertical_velocity_noise", "float", 0.2, unit="m/s", minimum=0.0, doc="down velocity noise, 1 sigma"),
        Param("gps_outages", "floats", (), unit="s", minimum=0.0, doc="outages: flat list of pairs start, end"),
        Param(
            "gps_outage_fill",
            "str",
            "nan",
            choices=("nan", "hold"),
            doc="values during an outage (valid = 0 either way): NaN, or the last valid fix held",
        ),
    )
    outputs = (
        Port("gyro", "gyro", doc="measured angular rate, body FRD"),
        Port("accel", "accel", doc="measured specific force, body FRD"),
        Port("mag", "mag", doc="measured magnetic field, body FRD"),
        Port("gps", "gps", doc="GPS course, speed and NED velocity"),
        Port("reference", "attitude", doc="true attitude at the IMU times"),
        Port("truth_bias", "gyro_bias", doc="true additive gyro bias at the IMU times (uncertainty 0)"),
    )

    @classmethod
    def check_config(cls, params, connected_inputs, given_params):
        """The duration against the preset's length; outage and disturbance intervals complete and in order."""
        problems: list[tuple[str, str]] = []
        full = tr.preset_route(params["preset"]).duration
        d = params.get("duration")
        if d is not None and not 0 < d <= full:
            problems.append(
                (
                    "params.duration",
                    f"{d:g} s must be in (0, {full:g}] s, the length of preset "
                    f"{params['preset']!r} (leave it out for the whole route)",
                )
            )
        for name, width, what in (("gps_outages", 2, "start, end"), ("mag_disturbances", 3, "start, end, magnitude")):
            flat = list(params.get(name) or ())
            if len(flat) % width:
                problems.append(
                    (f"params.{name}", f"a flat list of groups of {width} numbers ({what}); got {len(flat)} numbers")
                )
                continue
            for k in range(0, len(flat), width):
                a, b = flat[k], flat[k + 1]
                if not a < b:
                    problems.append(
                        (f"params.{name}", f"group {k // width + 1} [{a:g}, {b:g}] s: the start must be before the end")
                    )
        return problems

    def __init__(self, params: Mapping[str, Any], ctx: NodeContext) -> None:
        super().__init__(params, ctx)
        p = self.p
        problems = self.check_config(p, frozenset(), frozenset())
        if problems:
            raise ValueError(f"{ctx.name}: {problems[0][0].removeprefix('params.')} {problems[0][1]}")
        self.route = tr.preset_route(
            p["preset"], grade_amplitude=p["grade_amplitude"], body_roll_per_g=p["body_roll_per_g"]
        )
        full = self.route.duration
        duration = full if p["duration"] is None else float(p["duration"])
        if not 0 < duration <= full:
            raise ValueError(
                f"{ctx.name}: duration {duration:g} s must be in (0, {full:g}] s, the length of preset {p['preset']!r}"
            )
        self.duration = duration
        self._rngs = dict(
            zip(STREAMS, (np.random.default_rng(s) for s in np.random.SeedSequence(p["seed"]).spawn(len(STREAMS))))
        )
        # simulated streams are clean by construction: no bad-record policy to apply
        self._set_streams(self._generate(), sanitized=())
        for chunk in self._streams.values():
            # read() hands out views: a consumer that edits one in place must not change later reads
            chunk.t.setflags(write=False)
            chunk.values.setflags(write=False)

    # -- generation -------------------------------------------------------------------------------

    def _triad_spec(self, prefix: str, noise_density: float) -> sn.TriadSpec:
        p = self.p
        return sn.TriadSpec(
            noise_density=noise_density,
            bias_instability=p[f"{prefix}_bias_instability"],
            bias_correlation_time=p[f"{prefix}_bias_correlation_time"],
            turn_on_bias=p[f"{prefix}_turn_on_bias"],
            scale_factor=p[f"{prefix}_scale_factor"],
            nonlinearity=p[f"{prefix}_nonlinearity"],
            full_scale=p[f"{prefix}_range"],
        )

    def _generate(self) -> dict[str, Chunk]:
        p, rng = self.p, self._rngs
        rate = p["imu_rate"]
        t_imu = _times(self.duration, rate)
        truth = tr.evaluate(self.route, t_imu)

        gyro_spec = self._triad_spec("gyro", p["gyro_noise_density"])
        # the accelerometer's figure is a per-sample sigma at imu_rate: as a density, sigma / sqrt(rate / 2)
        accel_spec = self._triad_spec("accel", p["accel_noise"] / math.sqrt(0.5 * rate))
        self.gyro_errors = sn.draw_triad_errors(gyro_spec, rng["gyro_constants"])
        self.accel_errors = sn.draw_triad_errors(accel_spec, rng["accel_constants"])
        rate_true = truth.body_rate
        if p["earth_rate"]:
            lat = p["latitude"]
            w_ie = EARTH_RATE * np.array([math.cos(lat), 0.0, -math.sin(lat)])
            rate_true = rate_true + np.einsum("nji,j->ni", truth.dcm, w_ie)
        gyro, gyro_bias = sn.simulate_triad(
            rate_true, rate, gyro_spec, self.gyro_errors, rng["gyro_drift"], rng["gyro_noise"]
        )
        accel, _ = sn.simulate_triad(
            truth.specific_force, rate, accel_spec, self.accel_errors, rng["accel_drift"], rng["accel_noise"]
        )

        t_mag = _times(self.duration, p["mag_rate"])
        truth_mag = truth if np.array_equal(t_mag, t_imu) else tr.evaluate(self.route, t_mag)
        self.field_ned = sn.earth_field_ned(p["mag_field"], p["mag_inclination"], p["mag_declination"])
        self.disturbances = _rows(p["mag_disturbances"], 3, "mag_disturbances")
        directions = sn.random_unit_vectors(len(self.disturbances), rng["mag_disturbance"])
        field = self.field_ned + sn.disturbance_field(t_mag, self.disturbances, directions)
        self.soft_iron = np.asarray(p["mag_soft_iron"], float).reshape(3, 3)
        self.hard_iron = np.asarray(p["mag_hard_iron"], float).reshape(3)
        mag_noise = p["mag_noise"] * rng["mag_noise"].standard_normal((len(t_mag), 3))
        mag = sn.magnetometer(truth_mag.dcm, field, self.soft_iron, self.hard_iron, mag_noise, p["mag_range"])

        t_gps = _times(self.duration, p["gps_rate"])
        truth_gps = tr.evaluate(self.route, t_gps)
        self.outages = _rows(p["gps_outages"], 2, "gps_outages")
        fix = sn.gps_fix(
            truth_gps.velocity_ned,
            t_gps,
            p["gps_velocity_noise"],
            p["gps_vertical_velocity_noise"],
            self.outages,
            p["gps_outage_fill"],
            rng["gps_noise"],
        )

        self.truth = truth
        return {
            "gyro": Chunk(GYRO, t_imu, gyro),
            "accel": Chunk(ACCEL, t_imu, accel),
            "mag": Chunk(MAG, t_mag, mag),
            "gps": Chunk(GPS, t_gps, np.column_stack([fix.course, fix.speed, fix.velocity_ned, fix.valid])),
            # the quaternion of the record's own Euler angles (heading wrapped), so the two always agree
            "reference": Chunk(
                ATTITUDE,
                t_imu,
                np.column_stack(
                    [truth.roll, truth.pitch, truth.heading, euler_to_quat(truth.roll, truth.pitch, truth.heading)]
                ),
            ),
            "truth_bias": Chunk(GYRO_BIAS, t_imu, np.column_stack([gyro_bias, np.zeros_like(gyro_bias)])),
        }

    def state_metadata(self) -> dict[str, Any]:
        """The true constants of the run: magnetometer calibration, field, turn-on biases, scale factors."""
        return {
            "preset": self.p["preset"],
            "duration_s": self.duration,
            "seed": int(self.p["seed"]),
            "stationary_intervals_s": [
                [a, min(b, self.duration)] for a, b in tr.stationary_intervals(self.route) if a < self.duration
            ],
            "mag_hard_iron_uT": self.hard_iron.tolist(),
            "mag_soft_iron": self.soft_iron.tolist(),
            "mag_field_ned_uT": self.field_ned.tolist(),
            "mag_declination_rad": float(self.p["mag_declination"]),
            "mag_inclination_rad": float(self.p["mag_inclination"]),
            "mag_disturbances": self.disturbances.tolist(),
            "gyro_turn_on_bias_rad_s": self.gyro_errors.turn_on_bias.tolist(),
            "gyro_scale_factor": self.gyro_errors.scale_factor.tolist(),
            "gyro_nonlinearity_per_rad_s": self.gyro_errors.nonlinearity.tolist(),
            "accel_turn_on_bias_m_s2": self.accel_errors.turn_on_bias.tolist(),
            "accel_scale_factor": self.accel_errors.scale_factor.tolist(),
            "accel_nonlinearity_per_m_s2": self.accel_errors.nonlinearity.tolist(),
            "gps_outages_s": self.outages.tolist(),
        }
