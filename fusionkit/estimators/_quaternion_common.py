"""Machinery shared by the quaternion estimators (``mekf`` and ``bplpo_quaternion``).

Both estimate the attitude ``q`` (body FRD -> NED) and the gyro bias ``b`` (rad/s) on the multiplicative
error-state model of :mod:`fusionkit.models.quaternion`; they differ only in how a correction gain is
obtained (discrete Kalman update, or the dual hybrid-function construction). Everything else lives here:

* the event loop over the ``gyro``, ``accel`` and optional ``mag`` and ``gps`` ports in time order
  (:func:`fusionkit.records.merge_order`), one output record per gyro sample, so that results do not
  depend on the window length;
* rest detection (:class:`RestDetector`): gyro and accelerometer within thresholds of their low-pass
  values for ``rest_min_time``, the low-passed rate minus the bias estimate within ``rest_max_rate`` plus
  3 sigma of the bias (:func:`rest_rate_limit`); at rest each gyro sample becomes a measurement of the bias
  (``omega_measured = b + n``, noise density ``rest_gyro_noise``), a far stronger bias update than the
  one the filter gets in motion through the accelerometer and magnetometer;
* dynamic acceleration: the tilt is measured on the specific force low-passed (time constant
  ``accel_filter_time``) in a gyro-stabilised frame, as VQF does: the filter state is kept in body axes
  and turned with the gyro at every sample, so gravity stays put and the dynamic accelerations of a body
  that moves back and forth average out; the direction noise density (:func:`accel_noise_density`) grows
  with the magnitude error ``| |f_lp| - g |`` of what is left, because a dynamic acceleration ``a`` tilts
  the direction by up to ``|a| / g``; while ``| |f_lp| - g |`` exceeds ``accel_gate`` (a sustained
  acceleration: a vehicle speeding up, a long swing) the tilt is not updated (flag ``accel_gated``);
* magnetic disturbances (:class:`MagFieldReference`), graceful, no reject/accept switch: field norm
  and dip are compared with their learnt reference and the heading noise density grows with the
  mismatch (:func:`mag_heading_noise_density`: a disturbance that changes the field by a fraction e
  turns its horizontal part by about e / cos(dip), correlated over ``mag_disturbance_time``), so the
  heading uncertainty grows while the field is disturbed and the magnetometer is never switched off;
  the reference follows undisturbed samples (``mag_ref_time``), moves to a disturbed field that stays
  consistent while the body turns (``mag_new_field_time``), and returns to the learnt earth field within
  ``mag_current_time`` once the recent field matches that again; ``mag_trust`` in the status record is
  mag_noise^2 / (the noise density used), 1 for a clean field, towards 0 for a disturbed one;
* GPS (:class:`GpsAid`, optional ``gps`` port, for vehicles): the course over ground is a heading aid
  for the body x axis above ``gps_min_speed`` (variance (gps_velocity_noise / speed)^2 +
  gps_course_noise^2, the first part inflated when the velocity error is correlated over
  ``gps_velocity_correlation_time``, :func:`course_variance`; predicted with the sideslip of a point ``gps_lever_arm``
  from the rear axle, :func:`course_prediction`), and the GPS velocity gives the dynamic acceleration: while
  fixes arrive (and the heading is known) the tilt is updated once per fix interval, not per sample, with
  gravity = (mean specific force over the interval, integrated in a gyro-stabilised frame) - R^T delta v /
  T, the interval's mean acceleration from two fixes, which holds the along-track, centripetal and
  vertical parts exactly, with no model and no lag (noise :func:`gps_tilt_noise_density`); the first such
  gravity sets the tilt (:func:`level_to_gravity`, the tilt covariance reset to its variance,
  :func:`reset_tilt_variance`), since the first accelerometer sample's tilt holds a moving vehicle's
  acceleration (tens of degrees in a turn, too far for a linear update); once a GPS
  record has arrived the body is at rest only while a fresh fix says it stands (:func:`rest_speed`),
  since a vehicle driving straight at a constant speed passes the inertial rest test; in an outage the
  turn's centripetal acceleration (perpendicular to gravity, it hardly changes the magnitude the gate tests)
  is removed from the low-passed specific force before the per-sample tilt update: the gyro rate times the
  speed along body x, set at each valid fix (signed: reversing is negative) and dead-reckoned in between
  from the along-track specific force with gravity removed at the filter's tilt and accelerometer bias,
  f_x - ba_x - g h_x, whose sigma grows by that acceleration's sigma from the covariance
  (:func:`along_track_row`, :meth:`QuaternionEstimator.along_track_variance`), low-passed like the specific
  force (:func:`centripetal_acceleration`); the update's noise grows with the speed's sigma times the turn
  rate and with the low-passed along-track acceleration (:func:`outage_noise_density`). With GPS
  and no magnetometer the heading comes from the first course fix; the gyro bias, a state, is observable
  without standstill through gravity (roll, pitch axes) and the course (yaw) while the vehicle drives.
  A course fix whose innovation fails a chi-square gate while the reversed heading passes it
  (:func:`course_gated`, ``gps_course_gate``: a reversing vehicle reports a course 180 deg off) is rejected, counted (``gps.course_rejected``) and warned
  of once (:data:`COURSE_REJECTED_WARNING`). A record needs only speed, vn, ve and valid finite
  (:data:`GPS_REQUIRED`): NMEA's RMC / VTG give no vd (vertical acceleration then 0,
  :func:`gps_acceleration`) and a standing receiver no course (no heading aid);
* accelerometer bias (``mekf`` only, ``accel_bias_sigma0`` > 0, from the first GPS record on): three
  body-fixed error states, their covariance and cross covariance kept beside the 6 x 6 P (the handheld
  path runs unchanged); the bias estimate is removed from every accelerometer sample, learnt from the
  per-fix gravity (:func:`accel_bias_jacobian`; observable as the vehicle turns, which rotates a body-fixed
  error against the tilt) and only considered (its gain rows 0) by the per-sample updates of an outage;
* 6D mode: without a magnetometer or GPS course (port not connected, or no sample for ``mag_timeout`` /
  ``gps_timeout``), the heading is propagated by the gyro alone and ``mag_available`` and
  ``course_available`` are 0 in the status record.

Status: per gyro sample in the ``status`` output record; events counted with ``ctx.count`` under the
names the Euler estimators and the sources use (``<port>.<event>``): ``gyro.nan``, ``accel.nan``,
``mag.nan`` (non-finite samples, ignored), ``gyro.out_of_order`` (a gyro time before the previous one:
dropped), ``accel.zero`` (a zero specific force: ignored), ``accel.gated`` (tilt not updated),
``mag.degenerate`` (a field along NED down: no heading), ``mag.rejected`` (a disturbed sample),
``gps.course_rejected`` (a course fix beyond the innovation gate).

The magnetometer enters as a heading-only measurement and the accelerometer as a tilt-only one: the
attitude part of each correction is projected (about NED down for the magnetometer, perpendicular to it
for the accelerometer, :func:`project_correction`), so magnetic errors never reach roll and pitch and
dynamic accelerations never reach the heading, even through the filter's correlations.

Backends: ``backend = "numpy"`` runs the event loop below, the readable reference. ``"c"`` runs the same
loop, detectors, updates and gains in the C99 core (:class:`fusionkit.native.quaternion.QuaternionCore`,
``core/src/quaternion.c``, which mirrors this module function by function): one call per window,
equal to the reference within 1e-9 rad in attitude and 1e-12 rad/s in bias with identical flags and
counters (tests/estimators/test_quaternion_c.py), and independent of the window length. ``"auto"``
(default) takes ``"c"`` when the library is available, else ``"numpy"`` with one warning.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from ..math.rotations import quat_to_euler
from ..models import quaternion as qm
from ..native import quaternion as native_quaternion
from ..node import Estimator, NodeContext, Param, Port, default_params  # noqa: F401 (re-exported)
from ..records import ATTITUDE, GYRO_BIAS, Chunk, diagnostics_type, merge_order
from ..units import STANDARD_GRAVITY

STATUS = diagnostics_type(
    "quaternion_status",
    (
        "rest",
        "accel_gated",
        "mag_trust",
        "mag_available",
        "course_available",
        "innovation_norm",
        "mag_innovation",
        "heading_sigma",
    ),
    doc="Quaternion estimator status per gyro sample: rest (1 at rest), accel_gated (1 when the last "
    "accelerometer sample was not used: strong dynamic acceleration), mag_trust (mag_noise^2 over the "
    "heading noise density of the last magnetometer sample: 1 for a clean field, towards 0 as the "
    "field's norm and dip depart from the reference; 0 without magnetometer), mag_available (1 while "
    "magnetometer samples arrive), course_available (1 while GPS course fixes are used as heading "
    "aid), innovation_norm (rad, angle between measured and predicted gravity direction at the last "
    "accelerometer sample), mag_innovation (rad, last magnetometer heading innovation), heading_sigma "
    "(rad, 1-sigma heading uncertainty about NED down; both availabilities 0: gyro-only heading, drifting).",
)

_DEG = math.pi / 180.0
BACKENDS = ("auto", "numpy", "c")

COMMON_PARAMS: tuple[Param, ...] = (
    Param("gravity", "float", STANDARD_GRAVITY, "m/s^2", 9.0, 10.5, doc="local gravity magnitude"),
    Param(
        "gyro_noise",
        "float",
        0.015,
        "rad/s/sqrt(Hz)",
        1e-6,
        1.0,
        doc="gyro rate noise density used in motion: white sensor noise plus the unmodelled scale-factor, "
        "misalignment and g-sensitivity errors that dominate at high rates (a 0.3 % scale error at "
        "10 rad/s is 0.03 rad/s; BROAD's IMU has a white noise of 1e-4); it sets how fast the aiding "
        "sensors pull the attitude: with accel_noise a tilt time constant of (accel_noise/g)/gyro_noise "
        "= 1.7 s at low rates (shorter in fast rotation: gyro_scale_noise)",
    ),
    Param(
        "gyro_scale_noise",
        "float",
        0.002,
        "sqrt(s)",
        0.0,
        1.0,
        doc="rate-proportional gyro noise k: in motion the rate noise density is sqrt(gyro_noise^2 + (k |omega|)^2) "
        "on every axis (:func:`gyro_noise_density`). A MEMS gyro's scale-factor and misalignment errors "
        "(0.1 to 1 %, each entry of the error matrix E in omega_m = (I + E) omega) give an error E omega "
        "of 1-sigma sigma_E |omega| on each axis, which white noise alone does not model; held for the time "
        "tau a hand keeps its rotation axis, it counts as a density sigma_E^2 tau: k = sigma_E sqrt(tau), "
        "0.0007 to 0.02 sqrt(s) (0.2 % and 1 s: 0.002). It shortens the tilt and heading time "
        "constants only while the body turns fast, where the gyro drifts most, and keeps the long averaging of "
        "the slow moments (0.002 doubles the noise variance over gyro_noise^2 at 7.5 rad/s); 0: off. 0.002: "
        "chosen by a two-level leave-one-trial-out over BROAD and the simulation from 0 / 0.002 / 0.005 / 0.01 "
        "(benchmarks/broad_quaternion.md); vehicles (configs/kitti.yaml) run with 0",
    ),
    Param(
        "gyro_bias_noise",
        "float",
        1e-4,
        "rad/s/sqrt(Hz)",
        0.0,
        1.0,
        doc="bias random-walk density, (rad/s)/sqrt(s): at the default 1e-4 the bias may wander by 0.044 deg/s (1 sigma) in a minute (1e-4 x sqrt(60 s))",
    ),
    Param("gyro_bias_sigma0", "float", 0.5 * _DEG, "rad/s", 0.0, 1.0, doc="initial 1-sigma bias uncertainty"),
    Param(
        "accel_noise",
        "float",
        0.25,
        "m/s^2/sqrt(Hz)",
        1e-4,
        100.0,
        doc="specific-force noise density seen by the tilt after the low-pass: sensor noise plus what the "
        "low-pass leaves of a body's dynamic acceleration; with gyro_noise it sets the tilt time "
        "constant (accel_noise/g)/gyro_noise = 1.7 s, short enough that the scale-factor drift of fast "
        "rotation (about 1 deg/s at 6 rad/s) does not build up. 0.25: chosen by leave-one-trial-out over "
        "BROAD and the simulation from 0.15 / 0.25 / 0.35 / 0.5 (1.0 / 1.7 / 2.4 / 3.4 s; "
        "benchmarks/broad_quaternion.md)",
    ),
    Param(
        "accel_filter_time",
        "float",
        2.0,
        "s",
        0.0,
        100.0,
        doc="time constant of the low-pass applied to the specific force in a gyro-stabilised frame "
        "before the tilt update (VQF's idea): the dynamic accelerations of a body that moves back and "
        "forth average out (what is left is about delta v / this time), gravity does not, the gyro's "
        "drift enters with this lag; 0: raw samples. 2 s: chosen by leave-one-trial-out over BROAD and "
        "the simulation from 1 / 2 / 4 s",
    ),
    Param(
        "accel_dynamic_time",
        "float",
        0.0,
        "s",
        0.0,
        10.0,
        doc="correlation time of dynamic acceleration: a magnitude error e = | |f| - g | of the low-passed "
        "specific force adds (e/g)^2 * accel_dynamic_time to the direction noise density squared. 0 (off): "
        "chosen by leave-one-trial-out over BROAD and the simulation from 0 / 0.2 s (0.2 raised the BROAD "
        "inclination at every best point: the magnitude error is a poor measure of the direction error "
        "the low-pass leaves, and it withholds the accelerometer in the fast motion where the gyro "
        "drifts most)",
    ),
    Param(
        "accel_gate",
        "float",
        1.5,
        "m/s^2",
        0.0,
        100.0,
        doc="no tilt update while the low-passed specific force's magnitude differs from g by more than this",
    ),
    Param(
        "mag_noise",
        "float",
        0.5,
        "",
        1e-5,
        10.0,
        doc="heading noise density of the magnetometer, rad*sqrt(s): sensor noise plus residual soft "
        "iron and the distortion of indoor fields (a few degrees, changing over a metre, so correlated "
        "over seconds while the body moves); with gyro_noise it sets a heading time constant of "
        "mag_noise / gyro_noise = 33 s, which averages such distortions while the gyro, "
        "its bias estimated, holds the heading. 0.5: chosen by leave-one-trial-out over BROAD and the "
        "simulation from 0.2 / 0.3 / 0.5 / 0.8 (heading time constants 13 / 20 / 33 / 53 s)",
    ),
    Param(
        "declination",
        "float",
        0.0,
        "rad",
        -math.pi,
        math.pi,
        doc="declination of the reference field (heading of horizontal north of the field), rad",
    ),
    Param(
        "mag_disturbance_time",
        "float",
        3.0,
        "s",
        0.0,
        1e6,
        doc="correlation time of a magnetic disturbance (a magnet passed by, a steel desk, a magnet on the "
        "body: seconds to minutes): a field whose norm differs from the reference by a fraction e_n and "
        "whose dip differs by e_d turns the horizontal field by about sqrt(e_n^2 + e_d^2) / cos(dip), "
        "which adds that squared times this time to the heading noise density (rad^2 s); 0: no "
        "down-weighting of disturbed fields. 3 s: chosen by leave-one-trial-out over BROAD and the "
        "simulation from 3 / 10 / 30 / 100 s (benchmarks/broad_quaternion.md)",
    ),
    Param(
        "mag_norm_threshold",
        "float",
        0.1,
        "",
        1e-4,
        10.0,
        doc="relative norm deviation that makes two fields different (scale of the mismatch measure: "
        "VQF's 10 %); a sample this far from the reference halves the reference's learning rate",
    ),
    Param(
        "mag_dip_threshold",
        "float",
        10.0 * _DEG,
        "rad",
        1e-4,
        math.pi,
        doc="dip deviation that makes two fields different (scale of the mismatch measure: VQF's 10 deg)",
    ),
    Param(
        "mag_ref_time",
        "float",
        20.0,
        "s",
        1e-3,
        1e6,
        doc="time constant with which the reference norm and dip follow undisturbed samples (slower in "
        "proportion to 1 + mismatch^2 for disturbed ones)",
    ),
    Param(
        "mag_current_time",
        "float",
        1.0,
        "s",
        1e-3,
        1e6,
        doc="time constant of the recent field against which a sample's consistency is judged: a body "
        "turning at mag_new_field_min_rate turns 20 deg in it, enough for the field of a magnet on the "
        "body to change",
    ),
    Param(
        "mag_new_field_time",
        "float",
        20.0,
        "s",
        1e-3,
        1e6,
        doc="time constant with which the reference moves to a disturbed field that stays consistent while "
        "the body turns (a homogeneous new field: another room, a vehicle's own field)",
    ),
    Param(
        "mag_new_field_min_rate",
        "float",
        20.0 * _DEG,
        "rad/s",
        0.0,
        100.0,
        doc="the move to a new field runs at full speed when turning at least this fast (in proportion "
        "below): a field that stays consistent while the body turns is homogeneous, not a magnet fixed "
        "to the body",
    ),
    Param("mag_timeout", "float", 1.0, "s", 0.0, 1e6, doc="no magnetometer sample for this long: mag_available = 0"),
    Param(
        "gps_min_speed",
        "float",
        2.0,
        "m/s",
        0.0,
        100.0,
        doc="the GPS course is a heading aid above this ground speed; its noise grows as gps_velocity_noise / "
        "speed (course_variance), so the threshold only keeps the update linear and away from a "
        "standing receiver's noise (0.3 m/s at 3 sigma): the paper's 2 m/s, or 5 sigma of the velocity "
        "noise (0.5 m/s, 11 deg); configs/kitti.yaml takes the leave-one-drive-out choice",
    ),
    Param(
        "gps_velocity_noise",
        "float",
        0.1,
        "m/s",
        1e-4,
        100.0,
        doc="1-sigma GPS velocity noise per horizontal component (a single-frequency receiver: 0.05 to "
        "0.2 m/s): the course noise is this over the speed",
    ),
    Param(
        "gps_course_noise",
        "float",
        1.0 * _DEG,
        "rad",
        0.0,
        math.pi,
        doc="1-sigma difference between course over ground and the heading of body x besides velocity "
        "noise: a car's sideslip angle and mounting misalignment (1 to 3 deg in ordinary driving; "
        "configs/kitti.yaml takes 1 deg, the leave-one-drive-out choice, benchmarks/accuracy.md)",
    ),
    Param(
        "gps_lever_arm",
        "float",
        0.0,
        "m",
        -10.0,
        10.0,
        doc="position along body x of the point whose GPS velocity is measured (the antenna; on KITTI the "
        "INS's reference point) ahead of the vehicle's non-skidding point (a car's rear-axle centre): "
        "turning at r rad/s, that point moves sideways at r * gps_lever_arm, so its course leads the "
        "heading of body x by atan(r * gps_lever_arm / speed), degrees at walking pace",
    ),
    Param(
        "gps_timeout",
        "float",
        2.5,
        "s",
        0.0,
        1e6,
        doc="a GPS fix older than this is not used (course_available = 0, no dynamic-acceleration "
        "compensation): two missed fixes at 1 Hz",
    ),
    Param(
        "gps_course_gate",
        "float",
        25.0,
        "",
        1.0,
        1e12,
        doc="chi-square gate (1 degree of freedom) of a course fix against a reversing vehicle, which reports "
        "a course 180 deg off its heading: a fix whose squared innovation exceeds this times its predicted "
        "variance (heading variance + course_variance) while its innovation from the reversed heading "
        "passes the same gate is rejected and counted (gps.course_rejected); a fix that fits neither is "
        "used (the heading is what is wrong: a gate on it alone would lock a confident, wrong filter out "
        "of its only heading aid, as it did on KITTI 2011_10_03_drive_0027 at gyro_noise 0.003). 25 "
        "(5 sigma): a consistent fix is rejected with probability 6e-7, and a heading sigma below 36 deg "
        "rejects a reversal; 1e12: no gate",
    ),
    Param(
        "accel_bias_sigma0",
        "float",
        0.0,
        "m/s^2",
        0.0,
        10.0,
        doc="initial 1-sigma of the accelerometer bias (body axes), estimated by mekf once a GPS record has "
        "arrived (the error state gains three body-fixed states, observable through the GPS velocity's "
        "dynamic acceleration and through turns, which rotate a body-fixed error against the navigation "
        "frame's tilt); 0 (default): not estimated. A MEMS turn-on bias: 0.02 g = 0.196 m/s^2 (the paper's "
        "Table 1, configs/kitti.yaml). Not in bplpo model quaternion (refused)",
    ),
    Param(
        "accel_bias_noise",
        "float",
        1e-4,
        "m/s^2/sqrt(s)",
        0.0,
        1.0,
        doc="random-walk density of the estimated accelerometer bias: 1e-4 drifts 2.4e-3 m/s^2 (0.25 mg) in "
        "10 min, a MEMS accelerometer's in-run bias stability (ADIS16407 class: 0.2 mg)",
    ),
    Param(
        "rest_gyro_threshold",
        "float",
        2.0 * _DEG,
        "rad/s",
        0.0,
        10.0,
        doc="rest: every gyro sample within this of its low-pass value, and the low-pass value below rest_max_rate",
    ),
    Param(
        "rest_max_rate",
        "float",
        2.0 * _DEG,
        "rad/s",
        0.0,
        10.0,
        doc="rest: largest low-pass gyro rate minus the bias estimate, beyond 3 sigma of the bias "
        "uncertainty (:func:`rest_rate_limit`)",
    ),
    Param(
        "rest_accel_threshold",
        "float",
        0.5,
        "m/s^2",
        0.0,
        100.0,
        doc="rest: every accelerometer sample within this of its low-pass value",
    ),
    Param("rest_filter_time", "float", 0.5, "s", 1e-3, 100.0, doc="time constant of the rest low-pass filters"),
    Param("rest_min_time", "float", 1.5, "s", 0.0, 100.0, doc="conditions held this long: rest"),
    Param(
        "rest_gyro_noise",
        "float",
        0.003,
        "rad/s/sqrt(Hz)",
        1e-6,
        1.0,
        doc="noise density of the gyro bias measurement at rest: 30 times the white noise of a MEMS gyro "
        "(BROAD's IMU: 1e-4), because a body the rest detector accepts may still turn by up to its "
        "thresholds (rest_gyro_threshold)",
    ),
    Param(
        "gyro_gap_noise",
        "float",
        0.0,
        "rad/s/sqrt(s)",
        0.0,
        100.0,
        doc="an unmeasured stretch of the gyro (an interval over 3 times the previous one: lost packets): the "
        "attitude is propagated over it with the mean of the rates at its ends, and its variance grows by "
        "gyro_gap_noise^2 T^3 / 12 per axis, the integral over the T s of a rate that random-walks with this "
        "density between the two measured ends (a Brownian bridge). 0 (default): no gap model, the new "
        "sample's rate over the interval as for any other. A car: 0.35 (20 deg/s/sqrt(s): a driver takes it "
        "from straight into a 30 deg/s turn within about 2 s; over a 1.5 s gap 10 deg at 1 sigma)",
    ),
    Param(
        "gps_velocity_correlation_time",
        "float",
        0.0,
        "s",
        0.0,
        1e4,
        doc="correlation time tau of the GPS velocity error (a first-order Gauss-Markov process of standard "
        "deviation gps_velocity_noise: a receiver's tracking loops and navigation filter, multipath that lasts "
        "while the scene does, an INS's velocity after an outage). Fixes dt s apart within tau repeat much of "
        "one error, so their velocity part of the course variance is taken as (1 + a) / (1 - a) times the "
        "white one, a = exp(-dt / tau), dt the fix interval as the update uses it (at most 1 s): then N "
        "fixes carry the information of their mean under that error, N dt / (2 tau) independent fixes, not N "
        "(course_variance). It matters at low speed, where the velocity part (gps_velocity_noise / speed)^2 "
        "dominates. 0 (default): white, independent fixes",
    ),
    Param(
        "backend",
        "str",
        "auto",
        choices=BACKENDS,
        doc="'numpy': the Python reference; 'c': the event loop over a window's samples in the C core "
        "(core/src/quaternion.c; same results to 1e-9 rad, far faster); 'auto': 'c' when the "
        "C library is available, else 'numpy' with one warning",
    ),
)


@dataclass(frozen=True)
class QuaternionSettings:
    """The common parameters, canonical units (see :data:`COMMON_PARAMS` for meanings)."""

    gravity: float
    gyro_noise: float
    gyro_scale_noise: float
    gyro_bias_noise: float
    gyro_bias_sigma0: float
    accel_noise: float
    accel_filter_time: float
    accel_dynamic_time: float
    accel_gate: float
    mag_noise: float
    declination: float
    mag_disturbance_time: float
    mag_norm_threshold: float
    mag_dip_threshold: float
    mag_ref_time: float
    mag_current_time: float
    mag_new_field_time: float
    mag_new_field_min_rate: float
    mag_timeout: float
    gps_min_speed: float
    gps_velocity_noise: float
    gps_course_noise: float
    gps_lever_arm: float
    gps_timeout: float
    gps_course_gate: float
    accel_bias_sigma0: float
    accel_bias_noise: float
    rest_gyro_threshold: float
    rest_max_rate: float
    rest_accel_threshold: float
    rest_filter_time: float
    rest_min_time: float
    rest_gyro_noise: float
    gyro_gap_noise: float
    gps_velocity_correlation_time: float

    @classmethod
    def from_params(cls, p: Mapping[str, Any]) -> QuaternionSettings:
        return cls(**{name: float(p[name]) for name in cls.__dataclass_fields__})

    def process_noise(self, omega_hat=(0.0, 0.0, 0.0)) -> np.ndarray:
        """Qw (6, 6) at the body rate omega_hat (rad/s): spectral density of w = [n_g, n_b], (rad/s)^2/Hz and
        (rad/s^2)^2/Hz; the rate part is :func:`gyro_noise_density`."""
        return np.diag([gyro_noise_density(omega_hat, self)] * 3 + [self.gyro_bias_noise**2] * 3)


# ------------------------------------------------------------------------------------------------
# small pure functions
# ------------------------------------------------------------------------------------------------


def gyro_noise_density(omega_hat, s: QuaternionSettings) -> float:
    """Rate noise density squared ((rad/s)^2/Hz, per axis) at the body rate omega_hat (rad/s): the white part
    gyro_noise^2 plus the scale-factor and misalignment part (gyro_scale_noise |omega_hat|)^2. With E's
    entries independent, E omega has the same variance sigma_E^2 |omega|^2 on every axis, so the noise stays
    isotropic (and the BPLPO gain, carried with the body rotation, stays valid)."""
    w0, w1, w2 = float(omega_hat[0]), float(omega_hat[1]), float(omega_hat[2])
    return s.gyro_noise**2 + s.gyro_scale_noise**2 * (w0 * w0 + w1 * w1 + w2 * w2)


def accel_noise_density(f_norm: float, s: QuaternionSettings) -> float:
    """Direction noise density squared (rad^2 s) of a normalised accelerometer sample of norm f_norm (m/s^2)."""
    e = (f_norm - s.gravity) / s.gravity
    return (s.accel_noise / s.gravity) ** 2 + e * e * s.accel_dynamic_time


def outage_noise_density(rate: float, speed_sigma: float, along_lp: float, s: QuaternionSettings) -> float:
    """Direction noise density (rad^2 s) added in a GPS outage to the low-passed specific force with the
    centripetal acceleration of the dead-reckoned speed removed (:meth:`QuaternionEstimator._on_accel`): the
    centripetal part's error, the turn rate about the body's y and z axes (rad/s) times the speed's sigma (m/s),
    and the along-track acceleration, whose low-passed estimate along_lp (m/s^2) is left in it (its body x
    component measures the speed's derivative, not gravity); each turns the measured gravity by its size over
    g, an error held over the low-pass's memory accel_filter_time."""
    e2 = ((rate * speed_sigma) ** 2 + along_lp * along_lp) / (s.gravity * s.gravity)
    return e2 * s.accel_filter_time


def project_correction(dtheta_rows: np.ndarray, q: np.ndarray, keep: str) -> np.ndarray:
    """Project the attitude rows (3, ...) of a gain or correction (body axes) with respect to NED down.

    keep="down": only the rotation about NED down is kept (magnetometer: heading only).
    keep="tilt": the rotation about NED down is removed (accelerometer: roll and pitch only).
    """
    w, x, y, z = q.tolist()
    d = np.array([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)])  # R^T e_3
    along = np.multiply.outer(d, d @ dtheta_rows)
    return along if keep == "down" else dtheta_rows - along


def heading_sigma(P: np.ndarray, q: np.ndarray) -> float:
    """1-sigma uncertainty (rad) of the rotation about NED down, from the attitude covariance P[:3, :3]."""
    d = qm.mag_heading_jacobian(q)[0]
    return math.sqrt(max(float(d @ P @ d), 0.0))


def reset_down_variance(P: np.ndarray, q: np.ndarray, var: float) -> np.ndarray:
    """P with the attitude variance about NED down set to var (rad^2) and that direction's correlations removed."""
    d = qm.mag_heading_jacobian(q)[0, :3]
    T = np.eye(6)
    T[:3, :3] -= np.outer(d, d)
    out = T @ P @ T.T
    out[:3, :3] += var * np.outer(d, d)
    return out


# ------------------------------------------------------------------------------------------------
# rest detection
# ------------------------------------------------------------------------------------------------


def rest_rate_limit(P: np.ndarray, s: QuaternionSettings) -> float:
    """Largest low-passed rate minus the bias estimate (rad/s) at rest: rest_max_rate, plus 3 sigma of the
    least known bias axis (P the error covariance). A body at rest does not turn; what the gyro reads there
    is its bias, known to that sigma: a 3 deg/s turn-on bias (Table 1) is taken for bias at a first
    standstill, and once learnt, a vehicle that starts to turn leaves rest at rest_max_rate."""
    v = max(P[3, 3], P[4, 4], P[5, 5])
    return s.rest_max_rate + 3.0 * math.sqrt(max(v, 0.0))


@dataclass
class RestDetector:
    """Rest from gyro and accelerometer statistics over a short window (first-order low-pass filters).

    A sample violates rest when it deviates from its low-pass value by more than the threshold (or, for
    the gyro, when the low-pass rate exceeds rest_max_rate: a larger bias is not plausible); rest holds
    once no sample of either sensor has violated it for rest_min_time. Floats, not arrays: it runs per sample.
    """

    gyro_lp: list[float] | None = None
    accel_lp: list[float] | None = None
    last_gyro_violation: float = -math.inf
    last_accel_violation: float = -math.inf

    @staticmethod
    def _step(lp: list[float], x, a: float) -> float:
        """Low-pass step in place; returns |x - lp|^2 (after the step)."""
        d2 = 0.0
        for i in range(3):
            lp[i] += a * (x[i] - lp[i])
            d = x[i] - lp[i]
            d2 += d * d
        return d2

    def update_gyro(
        self, t: float, w, dt: float, s: QuaternionSettings, b=(0.0, 0.0, 0.0), limit: float | None = None
    ) -> None:
        """b: the bias estimate (rad/s); limit: largest |low-pass - b| at rest (:func:`rest_rate_limit`)."""
        if self.gyro_lp is None:
            self.gyro_lp = [float(c) for c in w]
            self.last_gyro_violation = t
            return
        d2 = self._step(self.gyro_lp, w, min(dt / s.rest_filter_time, 1.0))
        lp = self.gyro_lp
        e0, e1, e2 = lp[0] - float(b[0]), lp[1] - float(b[1]), lp[2] - float(b[2])
        lim = s.rest_max_rate if limit is None else limit
        if d2 > s.rest_gyro_threshold**2 or e0 * e0 + e1 * e1 + e2 * e2 > lim * lim:
            self.last_gyro_violation = t

    def update_accel(self, t: float, f, dt: float, s: QuaternionSettings) -> None:
        if self.accel_lp is None:
            self.accel_lp = [float(c) for c in f]
            self.last_accel_violation = t
            return
        if self._step(self.accel_lp, f, min(dt / s.rest_filter_time, 1.0)) > s.rest_accel_threshold**2:
            self.last_accel_violation = t

    def at_rest(self, t: float, s: QuaternionSettings) -> bool:
        if self.gyro_lp is None or self.accel_lp is None:
            return False
        return t - max(self.last_gyro_violation, self.last_accel_violation) >= s.rest_min_time


# ------------------------------------------------------------------------------------------------
# magnetic disturbances: a continuous trust, no switch
# ------------------------------------------------------------------------------------------------


def mag_mismatch2(norm: float, dip: float, ref_norm: float, ref_dip: float, s: QuaternionSettings) -> float:
    """Squared mismatch of a field (norm uT, dip rad) with a reference, in units of the thresholds."""
    en = (norm - ref_norm) / (s.mag_norm_threshold * ref_norm)
    ed = (dip - ref_dip) / s.mag_dip_threshold
    return en * en + ed * ed


def mag_heading_noise_density(norm: float, dip: float, ref_norm: float, ref_dip: float, s: QuaternionSettings) -> float:
    """Heading noise density (rad^2 s) of a magnetometer sample whose field differs from the reference.

    A disturbance field of relative size e turns the horizontal field, of relative size cos(dip), by
    about e / cos(dip); norm and dip measure e along the field and in its vertical plane (the horizontal
    perpendicular part is not seen, and of the same order). As a noise correlated over
    mag_disturbance_time this adds (e / cos(dip))^2 * mag_disturbance_time to mag_noise^2.
    """
    en = (norm - ref_norm) / ref_norm
    ed = dip - ref_dip
    c = math.cos(ref_dip)
    return s.mag_noise**2 + (en * en + ed * ed) / max(c * c, 1e-2) * s.mag_disturbance_time


@dataclass
class MagFieldReference:
    """Learnt reference field norm (uT) and dip (rad), a recent-field low-pass, and each sample's noise.

    Per sample (:meth:`update`): the recent field (low-pass of norm and dip, mag_current_time) gives the
    heading noise density from its mismatch with the reference (:func:`mag_heading_noise_density`); then
    the reference moves towards the sample at the rate

        dt / min(mag_ref_time, age) * clean  +  dt / mag_new_field_time * min(1, new_time / mag_new_field_time)

    with clean = max(0, 1 - d_ref^2), d_ref^2 = :func:`mag_mismatch2` of the recent field against the
    reference, age the time since the first sample (a running mean at first), and new_time the evidence
    for a new field: it grows by dt * consistent * turning * (1 - clean), consistent = max(0, 1 - d_cur^2)
    of the sample against the recent field, turning = min(1, |omega| / mag_new_field_min_rate), and
    restarts at 0 when a sample is inconsistent with the recent field. Clean samples refine the
    reference, disturbed ones do not move it (beyond one threshold of mismatch), a passing disturbance
    barely moves it (t^2 / (2 mag_new_field_time^2) after t s of evidence: 3 % after 5 s), and a
    disturbed field that stays the same while the body turns (homogeneous, so not a magnet on the body)
    becomes the reference within about twice mag_new_field_time. Nothing is ever rejected: trust falls and returns continuously.

    The earth field is remembered besides: (earth_norm, earth_dip) follow only samples clean against
    themselves (the same rate as the clean term, never the new-field term). A disturbance that adapted the
    reference (a magnet on a body that turned, partly taken for a new field) leaves it off the earth field
    once the magnet comes off; the heading noise density is then the smaller of the two mismatches (the
    field is explained by either), and the reference returns to the earth field at the rate
    dt / mag_current_time * max(0, clean_earth - clean): the earth's norm and dip together are no
    coincidence, so their return needs no new-field evidence (tests/sim attached_long: heading 30 s after
    the magnet 4.9 -> 1.4 deg).
    """

    ref_norm: float = math.nan
    ref_dip: float = math.nan
    earth_norm: float = math.nan  # the field learnt from samples clean against it alone (never a new field)
    earth_dip: float = math.nan
    cur_norm: float = math.nan
    cur_dip: float = math.nan
    age: float = 0.0  # s of samples seen: the reference is their running mean until mag_ref_time
    new_time: float = 0.0  # s spent turning in one consistent, disturbed field (evidence for a new field)
    trust: float = 0.0  # mag_noise^2 / noise density of the last sample

    def update(self, norm: float, dip: float, dt: float, rate: float, s: QuaternionSettings) -> float:
        """Feed one sample (field norm uT, dip rad, time since the last sample s, body rate rad/s).

        Returns the heading noise density (rad^2 s) to use for this sample.
        """
        if math.isnan(self.ref_norm):
            self.ref_norm = self.cur_norm = self.earth_norm = norm
            self.ref_dip = self.cur_dip = self.earth_dip = dip
            self.trust = 1.0
            return s.mag_noise**2
        consistent = max(0.0, 1.0 - mag_mismatch2(norm, dip, self.cur_norm, self.cur_dip, s))
        a_cur = min(dt / s.mag_current_time, 1.0)
        self.cur_norm += a_cur * (norm - self.cur_norm)
        self.cur_dip += a_cur * (dip - self.cur_dip)
        # the recent field, not the sample, is compared: sensor noise is no disturbance
        # the field may be explained by the (adapted) reference or by the earth field: the better one counts
        r = min(
            mag_heading_noise_density(self.cur_norm, self.cur_dip, self.ref_norm, self.ref_dip, s),
            mag_heading_noise_density(self.cur_norm, self.cur_dip, self.earth_norm, self.earth_dip, s),
        )
        clean = max(0.0, 1.0 - mag_mismatch2(self.cur_norm, self.cur_dip, self.ref_norm, self.ref_dip, s))
        turning = min(1.0, rate / s.mag_new_field_min_rate) if s.mag_new_field_min_rate > 0 else 1.0
        self.age += dt
        self.new_time = 0.0 if consistent <= 0.0 else self.new_time + dt * consistent * turning * (1.0 - clean)
        evidence = min(1.0, self.new_time / s.mag_new_field_time)
        a_ref = dt / min(s.mag_ref_time, self.age)
        a = min(a_ref * clean + dt / s.mag_new_field_time * evidence, 1.0)
        self.ref_norm += a * (norm - self.ref_norm)
        self.ref_dip += a * (dip - self.ref_dip)
        # a recent field that agrees with the earth field better than with the adapted reference is the earth
        # field again (a disturbance that happens to give the earth's norm and dip together is improbable):
        # the reference returns to it within mag_current_time, without the new-field wait
        clean_earth = max(0.0, 1.0 - mag_mismatch2(self.cur_norm, self.cur_dip, self.earth_norm, self.earth_dip, s))
        a_back = min(dt / s.mag_current_time * max(0.0, clean_earth - clean), 1.0)
        self.ref_norm += a_back * (self.earth_norm - self.ref_norm)
        self.ref_dip += a_back * (self.earth_dip - self.ref_dip)
        a_earth = min(a_ref * clean_earth, 1.0)
        self.earth_norm += a_earth * (norm - self.earth_norm)
        self.earth_dip += a_earth * (dip - self.earth_dip)
        self.trust = s.mag_noise**2 / r if r > 0 else 1.0
        return r


# ------------------------------------------------------------------------------------------------
# GPS: course as heading aid, velocity for the dynamic acceleration
# ------------------------------------------------------------------------------------------------


def course_variance(speed: float, s: QuaternionSettings, dt: float = 1.0) -> float:
    """Variance (rad^2) of the GPS course as a measurement of the heading of body x, at ground speed (m/s), for
    a fix dt s after the previous one (s > 0, as the update takes it).

    The velocity part (gps_velocity_noise / speed)^2 is inflated by (1 + a) / (1 - a), a = exp(-dt / tau), when
    the velocity error is correlated over tau = gps_velocity_correlation_time: the variance of the mean of N
    samples of a first-order Gauss-Markov process is (1 + a) / (1 - a) / N times the process's (N >> 1), so
    white fixes of the inflated variance carry the information the correlated ones have. tau 0: white (factor
    1). dt much smaller than tau: the density var * dt tends to 2 tau (gps_velocity_noise / speed)^2.
    """
    v2 = (s.gps_velocity_noise / speed) ** 2
    tau = s.gps_velocity_correlation_time
    if tau > 0.0:
        a = math.exp(-dt / tau)
        v2 *= (1.0 + a) / (1.0 - a)
    return v2 + s.gps_course_noise**2


def rest_speed(s: QuaternionSettings) -> float:
    """Largest GPS speed (m/s) of a standing vehicle: 3 gps_velocity_noise. The speed of a zero velocity with
    noise sigma per horizontal component is Rayleigh distributed and exceeds 3 sigma with probability
    exp(-4.5) = 1.1 %."""
    return 3.0 * s.gps_velocity_noise


GPS_REQUIRED = (1, 2, 3, 5)
"""Columns of a gps record (course, speed, vn, ve, vd, valid) that must be finite for the record to be used:
speed, the horizontal velocity and valid. The course may be NaN (a standing receiver has none) and so may vd
(NMEA's RMC and VTG give no vertical velocity): :func:`gps_acceleration`."""

COURSE_REJECTED_WARNING = (
    "{node}: GPS course fixes rejected by the innovation gate (gps_course_gate): a course 180 deg off the "
    "heading, as a reversing vehicle reports; counted as gps.course_rejected"
)
"""The warning (once per node) when a course fix is rejected, numpy and C backends alike."""


def gps_usable(g) -> bool:
    """A gps record can be used: the columns of :data:`GPS_REQUIRED` are finite."""
    return all(math.isfinite(g[i]) for i in GPS_REQUIRED)


def gps_acceleration(v: np.ndarray, v_prev: np.ndarray, T: float) -> np.ndarray:
    """Mean NED acceleration (m/s^2) over T s between two fixes' velocities (NED, m/s).

    An unknown vertical velocity (NaN in either fix, as from NMEA) gives a vertical acceleration of 0: an
    error there lies along gravity, so it changes the measured gravity's magnitude, not its direction, to
    first order (a 0.5 m/s^2 error tilts it by 0.5 / g times the tilt, about 0.05 deg at 1 deg); a road
    vehicle's vertical acceleration over a fix interval is a grade change, tenths of m/s^2."""
    a = (v - v_prev) / T
    if not math.isfinite(a[2]):
        a[2] = 0.0
    return a


def accel_bias_jacobian(y: np.ndarray, norm: float) -> np.ndarray:
    """Ha (3, 3): d y / d ba of the normalised y = (f - ba_hat) / norm in the accelerometer-bias error ba (the
    true bias minus ba_hat, body axes): (I - y y^T) / norm; what is left of the bias along y changes the
    magnitude only."""
    return (np.eye(3) - np.outer(y, y)) / norm


def course_gated(nu: float, heading_var: float, course_var: float, s: QuaternionSettings) -> bool:
    """The course fix of innovation nu (rad, in [-pi, pi]) is a reversing vehicle's: it fails the chi-square
    gate, nu^2 > gps_course_gate * (the heading variance of the state + the course's variance), rad^2, and the
    innovation from the reversed heading, pi - |nu|, passes it."""
    lim = s.gps_course_gate * (heading_var + course_var)
    back = math.pi - abs(nu)
    return nu * nu > lim and back * back <= lim


def body_x_heading(q: np.ndarray) -> float:
    """Heading (rad, from north clockwise) of the body x axis of attitude q: atan2(R[1, 0], R[0, 0])."""
    w, x, y, z = q.tolist()
    return math.atan2(2 * (x * y + w * z), 1 - 2 * (y * y + z * z))


def centripetal_acceleration(omega_hat: np.ndarray, speed: float) -> np.ndarray:
    """omega x v (m/s^2, body axes) of a vehicle moving at speed (m/s, signed: negative reversing) along body x
    while turning at omega_hat (rad/s): the dynamic acceleration of a turn, which the gyro sees without lag;
    (0, r v, -q v). speed 0 (no GPS): 0."""
    return np.array([0.0, float(omega_hat[2]) * speed, -float(omega_hat[1]) * speed])


def along_track_row(h: np.ndarray, s: QuaternionSettings) -> np.ndarray:
    """The row (9,) of the along-track acceleration's error a_x = f_x - ba_x - g h_x (m/s^2) in the error state
    [dtheta, db, dba] at the predicted gravity direction h (:func:`fusionkit.models.quaternion.accel_prediction`):
    -g times accel_jacobian's first row, and -1 for the bias on body x (the sign of neither matters: a variance
    is formed from it)."""
    return np.array([0.0, s.gravity * float(h[2]), -s.gravity * float(h[1]), 0.0, 0.0, 0.0, -1.0, 0.0, 0.0])


def course_prediction(q: np.ndarray, omega_hat: np.ndarray, speed: float, s: QuaternionSettings) -> float:
    """Predicted GPS course (rad) at attitude q, body rate omega_hat (rad/s) and ground speed (m/s > 0).

    The heading of body x plus the sideslip of the measured point gps_lever_arm ahead of the non-skidding
    point: its velocity is that point's, along body x, plus r * gps_lever_arm to the right, with r the rate
    about NED down (the heading rate); of the ground speed, that sideways part is the sine of the slip.
    """
    w, x, y, z = q.tolist()
    r = (
        (2 * (x * z - w * y)) * omega_hat[0]
        + (2 * (y * z + w * x)) * omega_hat[1]
        + (1 - 2 * (x * x + y * y)) * omega_hat[2]
    )
    return body_x_heading(q) + math.asin(max(-1.0, min(1.0, r * s.gps_lever_arm / speed)))


def gps_tilt_noise_density(T: float, s: QuaternionSettings) -> float:
    """Direction noise density (rad^2 s) of the gravity measured over one GPS fix interval of T s.

    The mean acceleration delta v / T carries the noise of two velocity fixes (sqrt(2) gps_velocity_noise / T
    per axis) and the mean specific force that of the accelerometer and the vehicle's vibration
    (accel_noise^2 / T); as a direction, over g. Times T: a density, as every channel takes it.
    """
    var = (2.0 * s.gps_velocity_noise**2 / (T * T) + s.accel_noise**2 / T) / s.gravity**2
    return var * T


LEVEL_MAX_ITERATIONS = 50
"""Most fixed-point steps of :func:`level_to_gravity` (each shrinks the tilt error by about |a| / g)."""


def level_to_gravity(q: np.ndarray, f_mean: np.ndarray, a_nav: np.ndarray) -> tuple[np.ndarray, float]:
    """``(q', |y|)``: q rotated about a body axis so that its predicted gravity direction is y = f_mean - R(q')^T
    a_nav, normalised, the gravity that one GPS fix interval measures (:meth:`QuaternionEstimator._gps_tilt`).

    y depends on the tilt through R(q')^T a_nav, so the rotation is found by fixed-point steps, each the
    smallest rotation q <- q exp(dtheta) that takes the predicted direction h = accel_prediction(q) onto y
    (dtheta = angle(h, y) (y x h) / |y x h|: accel_jacobian's first order, made exact) followed by the rotation
    about NED down that restores the heading of body x (set by the course; the first rotation changes it to
    second order, which R^T a_nav would turn into a tilt error), until a step is below 1e-12 rad; each step
    shrinks the tilt error by about |a_nav| / g (0.45 for a car's 4.4 m/s^2 in a turn).
    """
    ln = 0.0
    psi = body_x_heading(q)
    for _ in range(LEVEL_MAX_ITERATIONS):
        R = qm.quat_matrix(q)
        y = f_mean - R.T @ a_nav
        ln = math.sqrt(float(y @ y))
        if ln < 1e-9:
            break
        y = y / ln
        h = qm.accel_prediction(q)
        cx, cy, cz = (
            float(y[1] * h[2] - y[2] * h[1]),
            float(y[2] * h[0] - y[0] * h[2]),
            float(y[0] * h[1] - y[1] * h[0]),
        )
        sn = math.sqrt(cx * cx + cy * cy + cz * cz)
        angle = math.atan2(sn, float(h @ y))
        if sn < 1e-300 or angle < 1e-12:
            break
        k = angle / sn
        q = qm._unit(qm._mul_floats(qm._floats(q), qm._exp_floats(k * cx, k * cy, k * cz)))
        # the heading of body x stays (the course set it): the rotation's second-order heading change undone
        q = qm.rotate_about_down(q, math.remainder(psi - body_x_heading(q), 2.0 * math.pi))
    return q, ln


def reset_tilt_variance(P: np.ndarray, q: np.ndarray, var: float) -> np.ndarray:
    """P with the attitude variance about the two horizontal axes set to var (rad^2) each and their
    correlations removed; the heading part (about NED down) and the bias block are kept."""
    d = qm.mag_heading_jacobian(q)[0, :3]
    T = np.eye(6)
    T[:3, :3] = np.outer(d, d)
    out = T @ P @ T.T
    out[:3, :3] += var * (np.eye(3) - np.outer(d, d))
    return 0.5 * (out + out.T)


@dataclass
class GpsAid:
    """The last valid GPS fix (time, speed, NED velocity) and when its course was last used."""

    t_fix: float = math.nan
    speed: float = 0.0
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))  # NED, m/s
    t_course_used: float = -math.inf
    course_r: float = math.nan  # noise density (rad^2 s) of the last course measurement: variance * interval
    seen: bool = False  # a GPS record (valid or not) has arrived: a vehicle, rest needs the GPS's word

    def fresh(self, t: float, s: QuaternionSettings) -> bool:
        return not math.isnan(self.t_fix) and t - self.t_fix <= s.gps_timeout

    def update(self, t: float, speed: float, vn: float, ve: float, vd: float, s: QuaternionSettings) -> None:
        self.t_fix, self.speed = t, speed
        self.velocity = np.array([vn, ve, vd])

    def standing(self, t: float, s: QuaternionSettings) -> bool:
        """A fresh fix says the vehicle stands: speed within 3 sigma of a zero velocity's noise
        (:func:`rest_speed`)."""
        return self.fresh(t, s) and self.speed <= rest_speed(s)


# ------------------------------------------------------------------------------------------------
# the estimator base
# ------------------------------------------------------------------------------------------------


@dataclass
class CommonState:
    """Nominal state and the bookkeeping every quaternion estimator keeps across windows."""

    q: np.ndarray | None = None  # attitude, body FRD -> NED; None until the first accel sample
    b: np.ndarray = field(default_factory=lambda: np.zeros(3))  # gyro bias, rad/s
    omega_hat: np.ndarray = field(default_factory=lambda: np.zeros(3))
    heading_initialized: bool = False
    t_gyro: float = math.nan  # time of the last gyro / accel / mag sample, s
    t_accel: float = math.nan
    t_mag: float = math.nan
    t_heading: float = math.nan
    t_mag_used: float = -math.inf
    dt_gyro: float = math.nan  # last gyro interval, s
    accel_gated: bool = False
    accel_lp: np.ndarray | None = None  # low-passed specific force, current body axes, m/s^2
    f_sum: np.ndarray = field(default_factory=lambda: np.zeros(3))  # integral of f dt since the last GPS fix,
    f_time: float = 0.0  # current body axes (m/s), and its duration (s)
    centripetal_lp: np.ndarray = field(default_factory=lambda: np.zeros(3))  # low-passed omega x v, body, m/s^2
    along_lp: float = 0.0  # low-passed along-track acceleration f_x - ba_x - g h_x (m/s^2), after a valid fix
    speed: float = 0.0  # speed along body x (m/s, signed), set at each valid fix, dead-reckoned in between
    speed_sigma: float = 0.0  # its 1-sigma (m/s): gps_velocity_noise at a fix, growing by the along-track sigma
    innovation_norm: float = 0.0
    mag_innovation: float = 0.0
    mag_r: float = math.nan  # heading noise density of the last mag sample, rad^2 s
    ba: np.ndarray = field(default_factory=lambda: np.zeros(3))  # accelerometer bias, body, m/s^2
    ba_active: bool = False  # ba is estimated (accel_bias_sigma0 > 0 and a GPS record has arrived)
    tilt_leveled: bool = False  # the tilt has been set from a GPS fix interval's gravity (_gps_tilt)
    rest: RestDetector = field(default_factory=RestDetector)
    mag: MagFieldReference = field(default_factory=MagFieldReference)
    gps: GpsAid = field(default_factory=GpsAid)


GAP_FACTOR = 3.0
"""A gyro interval over this many times the previous one is an unmeasured stretch (gyro_gap_noise)."""

GYRO_PORT = 0
ACCEL_PORT = 1
MAG_PORT = 2
GPS_PORT = 3
HEADING_PORT = 4
PRIORITY = ("gyro", "accel", "mag", "gps", "mag_heading")
_H_REST = np.hstack([np.zeros((3, 3)), np.eye(3)])


class QuaternionEstimator(Estimator):
    """Base of the quaternion estimators: the event loop, detectors and outputs (module docstring).

    Subclasses implement the covariance propagation and the gain, :meth:`predict` and :meth:`correct`;
    the error covariance (6, 6) is ``self.P`` (the filter's P, or the observer's Sigma).
    """

    inputs = (
        Port("gyro", ("gyro",), doc="angular rate, body FRD, rad/s"),
        Port("accel", ("accel",), doc="specific force, body FRD, m/s^2"),
        Port("mag", ("mag",), required=False, doc="magnetic field, body FRD, uT (optional: 6D mode without)"),
        Port(
            "gps",
            ("gps",),
            required=False,
            doc="GPS velocity (vehicles, optional): course as heading aid of body x, velocity for the dynamic "
            "acceleration; valid flag honoured",
        ),
        Port(
            "mag_heading",
            ("heading",),
            required=False,
            doc="a heading of body x computed by another node (a calibrated, tilt-compensated magnetometer "
            "heading: tilt_heading, heading_swing), used like the magnetometer with noise density "
            "mag_noise; valid flag honoured",
        ),
    )
    outputs = (
        Port("attitude", ("attitude",), doc="attitude, body FRD relative to NED, one record per gyro sample"),
        Port("bias", ("gyro_bias",), doc="gyro bias estimate and 1-sigma, rad/s"),
        Port("status", (STATUS.name,), doc="rest / gating / rejection flags and innovations"),
    )
    record_types = (STATUS,)

    def __init__(self, params: Mapping[str, Any], ctx: NodeContext) -> None:
        super().__init__(params, ctx)
        self.s = QuaternionSettings.from_params(self.p)
        self.st = CommonState()
        self.P = np.zeros((6, 6))
        self.backend, self._core = self._resolve_backend(self.p.get("backend", "numpy"))

    def _resolve_backend(self, backend: str):
        """``("numpy", None)`` or ``("c", QuaternionCore)`` for the ``backend`` param (module docstring)."""
        if backend == "numpy":
            return "numpy", None
        if not native_quaternion.quaternion_available():  # warns once per process, one line
            if backend == "c":
                raise ValueError(
                    f"{self.ctx.name}: backend 'c' requested, but the C core is unavailable "
                    f"({native_quaternion.quaternion_unavailable_reason()}); use backend 'numpy' or 'auto'"
                )
            return "numpy", None
        try:
            return "c", native_quaternion.QuaternionCore(self.name, self.p)
        except ValueError as exc:
            if backend == "c":
                raise ValueError(f"{self.ctx.name}: backend 'c': {exc}") from None
            self.ctx.warn(f"{self.ctx.name}: backend 'auto' uses numpy: the C core refuses these params ({exc})")
            return "numpy", None

    # ---- hooks for the subclasses --------------------------------------------------------------
    def predict(self, omega_hat: np.ndarray, dt: float) -> None:
        """Propagate the covariance over dt s at the bias-corrected rate (the nominal state is done here)."""
        raise NotImplementedError

    def correct(
        self,
        channel: str,
        H: np.ndarray,
        nu: np.ndarray,
        r: float,
        dt_meas: float,
        keep: str | None,
        Ha: np.ndarray | None = None,
        consider: bool = False,
    ) -> np.ndarray:
        """Correction dx (6,) for the innovation nu = H x + v of one channel ("accel", "mag", "course", "rest").

        r: isotropic noise density of v, (unit of nu)^2 s; dt_meas: the sample period, s, so that the
        discrete variance is r / dt_meas. keep: None, "down" or "tilt" (projection of the attitude part
        of the correction, :func:`project_correction`). Updates self.P; the caller updates the nominal state.
        While the accelerometer bias is estimated (st.ba_active): Ha (m, 3), the measurement's Jacobian in
        the accelerometer-bias error (None: 0), and dx (9,) holds its correction last; consider: the bias's
        uncertainty enters the update, the bias itself is not corrected (its gain rows 0: a Schmidt update).
        """
        raise NotImplementedError

    def start_accel_bias(self) -> None:
        """The accelerometer-bias states begin (mekf): prior accel_bias_sigma0, uncorrelated."""
        raise NotImplementedError

    def on_availability(self, available: dict[str, bool]) -> None:
        """Told, at each gyro sample, which measurement channels are currently in use."""

    def along_track_variance(self, row: np.ndarray) -> float:
        """Variance ((m/s^2)^2) of the along-track acceleration's error, row (9,) of :func:`along_track_row`, under
        the error covariance: its attitude and gyro-bias part of P (bplpo: Sigma); mekf adds its
        accelerometer-bias blocks while it estimates the bias."""
        r6 = row[:6]
        return float(r6 @ self.P @ r6)

    # ---- event loop -----------------------------------------------------------------------------
    def process(self, inputs: Mapping[str, Chunk], t_end: float) -> dict[str, Chunk]:
        if self._core is not None:
            return self._process_c(inputs)
        chunks = {k: inputs[k] for k in PRIORITY if k in inputs}
        ports, rows = merge_order(chunks, PRIORITY)
        vals = {k: c.values for k, c in chunks.items()}
        finite = {
            k: (np.isfinite(c.values[:, GPS_REQUIRED]) if k == "gps" else np.isfinite(c.values)).all(axis=1).tolist()
            for k, c in chunks.items()
        }
        times = {k: c.t.tolist() for k, c in chunks.items()}
        out: dict[str, list] = {"t": [], "q": [], "bias": [], "status": []}
        pending = False
        has_mag = "mag" in chunks or "mag_heading" in chunks
        handlers = (self._on_gyro, self._on_accel, self._on_mag, self._on_gps, self._on_heading)
        for port, row in zip(ports.tolist(), rows.tolist()):
            name = PRIORITY[port]
            t = times[name][row]
            if pending and t > self.st.t_gyro:
                self._emit(out, has_mag)
                pending = False
            if not finite[name][row]:
                if name not in ("gps", "mag_heading"):  # an outage's NaN is no fault of the data
                    self.ctx.count(f"{name}.nan")
                continue
            done = handlers[port](t, vals[name][row])
            pending = pending or bool(done)
        if pending:
            self._emit(out, has_mag)
        return self._outputs(out)

    def _process_c(self, inputs: Mapping[str, Chunk]) -> dict[str, Chunk]:
        """``backend = "c"``: the same event loop in one C call per window (:class:`native_quaternion.QuaternionCore`)."""
        chunks = {k: inputs[k] for k in PRIORITY if k in inputs}
        has_mag = "mag" in chunks or "mag_heading" in chunks
        streams = {k: (c.t, c.values) for k, c in chunks.items()}
        # the C core merges time-sorted streams itself (and checks that they are); otherwise it follows
        # merge_order's order
        done = self._core.drive(streams, has_mag)
        if done is None:
            done = self._core.drive(streams, has_mag, merge_order(chunks, PRIORITY))
            assert done is not None
        out, counts = done
        for name, n in counts.items():
            self.ctx.count(name, n)
        if "gps.course_rejected" in counts:
            self._warn_course_rejected()
        self._sync_from_c()
        t = out["t"]
        # the driver's own float64 buffers, shaped (k,) and (k, fields): no constructor checks needed
        return {
            "attitude": Chunk.of_arrays(ATTITUDE, t, out["attitude"]),
            "bias": Chunk.of_arrays(GYRO_BIAS, t, out["bias"]),
            "status": Chunk.of_arrays(STATUS, t, out["status"]),
        }

    def _sync_from_c(self) -> None:
        """The numpy-side views of the state (st.q, st.b, P) follow the C state, for introspection (read-only
        views of it: no copies per window)."""
        self.st.q, self.st.b, self.P = self._core.live_views()

    def _on_gyro(self, t: float, w: np.ndarray) -> bool:
        st, s = self.st, self.s
        dt = 0.0 if math.isnan(st.t_gyro) else t - st.t_gyro
        if dt < 0:
            self.ctx.count("gyro.out_of_order")
            return False
        st.t_gyro = t
        prev_dt = st.dt_gyro  # NaN before the second sample: no gap
        if dt > 0:
            st.dt_gyro = dt
        st.rest.update_gyro(t, w, dt, s, st.b, rest_rate_limit(self.P, s))
        if st.q is None:
            return False
        w_prev = st.omega_hat
        st.omega_hat = w - st.b
        if dt > 0:
            # an unmeasured stretch (gyro_gap_noise): the mean of the rates at its ends, the variance of what
            # the rate did in between added after the prediction
            gap = s.gyro_gap_noise > 0 and dt > GAP_FACTOR * prev_dt
            w_step = 0.5 * (w_prev + st.omega_hat) if gap else st.omega_hat
            st.q = qm.propagate(st.q, w_step, dt)
            if st.accel_lp is not None:
                # the low-passed specific force is fixed in the navigation frame: turn it with the body
                st.accel_lp = qm.rotate_into_new_body(st.accel_lp, w_step, dt)
                if not math.isnan(st.gps.t_fix):
                    st.centripetal_lp = qm.rotate_into_new_body(st.centripetal_lp, w_step, dt)
            if st.f_time > 0:
                st.f_sum = qm.rotate_into_new_body(st.f_sum, w_step, dt)
            self.predict(w_step, dt)
            if gap:
                self.ctx.count("gyro.gap")
                self.P[(0, 1, 2), (0, 1, 2)] += s.gyro_gap_noise**2 * dt**3 / 12.0
        rest = self._at_rest(t)
        self.on_availability(
            {
                "accel": not st.accel_gated,
                "mag": self._mag_available(t),
                "course": self._course_available(t),
                "rest": rest,
            }
        )
        if rest and dt > 0:
            # at rest the gyro measures its bias: omega_m = b + n
            dx = self.correct("rest", _H_REST, w - st.b, s.rest_gyro_noise**2, dt, None)
            self._apply(dx)
        return True

    def _on_accel(self, t: float, f: np.ndarray) -> None:
        st, s = self.st, self.s
        dt = self._interval(t, st.t_accel)
        st.t_accel = t
        st.rest.update_accel(t, f, dt, s)
        fx, fy, fz = f
        fn = math.sqrt(fx * fx + fy * fy + fz * fz)
        if fn < 1e-9:
            self.ctx.count("accel.zero")
            return
        if st.q is None:
            self._initialize(f)
            return
        if st.ba_active:
            f = f - st.ba  # the bias estimate removed at the source, as the gyro's (omega_hat)
        # every sample enters the low-pass: dropping the large ones would bias its mean (a body shaken
        # along a tilted axis loses more samples on one side than on the other); it runs while GPS fixes
        # arrive too, so that it is current when an outage begins (KITTI 2011_10_03_drive_0027: a low-pass
        # left from a turn minutes earlier pitched the attitude by 2 deg at the first missed fix)
        if st.accel_lp is None or s.accel_filter_time <= 0:
            st.accel_lp = f
        else:
            st.accel_lp = st.accel_lp + min(dt / s.accel_filter_time, 1.0) * (f - st.accel_lp)
        fixed = not math.isnan(st.gps.t_fix)
        if fixed:
            # after a valid fix: the speed along body x dead-reckoned from the along-track specific force with
            # gravity removed at the filter's own tilt, a_x = f_x - ba_x - g h_x. Over the fixes the GPS velocity
            # made that combination (not the tilt and the bias apart) agree with the measured acceleration, so
            # the speed holds through an outage on a straight road; as the body turns the tilt's error, fixed in
            # the navigation frame, and the bias's, fixed in the body, part, which the filter's covariance shows:
            # the speed's sigma grows by the along-track acceleration's sigma from it (along_track_variance),
            # added linearly (the error is correlated over the outage). Held at the last fix's speed, a car that
            # slows by 6 m/s into a 15 deg/s turn in an outage puts 1.6 m/s^2 of centripetal error (9 deg) into
            # the measured gravity (tests/estimators/test_gps_causes.py)
            h = qm.accel_prediction(st.q)
            ax = float(f[0]) - s.gravity * float(h[0])
            st.speed += ax * dt
            st.speed_sigma += math.sqrt(max(self.along_track_variance(along_track_row(h, s)), 0.0)) * dt
            # the centripetal and along-track accelerations through the specific force's low-pass
            a_lp = 1.0 if s.accel_filter_time <= 0 else min(dt / s.accel_filter_time, 1.0)
            st.along_lp += a_lp * (ax - st.along_lp)
            cv = centripetal_acceleration(st.omega_hat, st.speed)
            st.centripetal_lp = st.centripetal_lp + a_lp * (cv - st.centripetal_lp)
        if st.heading_initialized and st.gps.fresh(t, s):
            # with GPS the tilt is updated at each fix from the interval means (_gps_tilt), whose dynamic
            # acceleration the velocity difference gives exactly, not per sample
            st.f_sum = st.f_sum + f * dt
            st.f_time += dt
            st.accel_gated = False
            return
        # in a GPS outage the turn's centripetal acceleration (the gyro rate times the dead-reckoned speed) is
        # removed: perpendicular to gravity, it hardly changes the magnitude that the gate tests (4.5 m/s^2 adds
        # 1 m/s^2) and would lean the tilt into the turn; what its speed's error and the along-track
        # acceleration leave in the measured gravity is its noise (outage_noise_density). No GPS: nothing removed
        y = st.accel_lp - st.centripetal_lp if fixed else st.accel_lp
        lx, ly, lz = y.tolist()
        ln = math.sqrt(lx * lx + ly * ly + lz * lz)
        if abs(ln - s.gravity) > s.accel_gate or ln < 1e-9:
            # a sustained acceleration that the low-pass does not remove: no tilt update
            st.accel_gated = True
            self.ctx.count("accel.gated")
            return
        st.accel_gated = False
        y = y / ln
        h = qm.accel_prediction(st.q)
        c = float(h @ y)
        st.innovation_norm = math.acos(max(-1.0, min(1.0, c)))
        r = accel_noise_density(ln, s)
        if fixed:
            w = st.omega_hat
            r += outage_noise_density(math.hypot(float(w[1]), float(w[2])), st.speed_sigma, st.along_lp, s)
        # in an outage the dynamic acceleration is unknown, and a long turn's centripetal acceleration is fixed in
        # the body like a bias (KITTI 2011_10_03_drive_0042, 92 to 112 s): the bias is only considered here,
        # learnt from the per-fix gravity (_gps_tilt), whose dynamic acceleration the GPS velocity gives
        Ha = accel_bias_jacobian(y, ln) if st.ba_active else None
        dx = self.correct("accel", qm.accel_jacobian(st.q), y - h, r, dt, "tilt", Ha, consider=st.ba_active)
        self._apply(dx)

    def _initialize(self, f: np.ndarray) -> None:
        st = self.st
        st.q = qm.tilt_from_accel(f)
        d = qm.mag_heading_jacobian(st.q)[0, :3]  # NED down in body axes
        P = np.zeros((6, 6))
        # tilt known to a few degrees from one sample; heading unknown until the first magnetometer sample
        P[:3, :3] = np.eye(3) * (5 * _DEG) ** 2 + np.outer(d, d) * (math.pi**2 - (5 * _DEG) ** 2)
        P[3:, 3:] = np.eye(3) * self.s.gyro_bias_sigma0**2
        self.P = P

    def _on_mag(self, t: float, m: np.ndarray) -> None:
        st, s = self.st, self.s
        dt = self._interval(t, st.t_mag)
        st.t_mag = t
        if st.q is None:
            return
        v = qm.quat_matrix(st.q) @ m
        hor = math.hypot(v[0], v[1])
        norm = math.hypot(hor, v[2])
        if norm < 1e-9 or hor < 1e-3 * norm:
            self.ctx.count("mag.degenerate")
            return
        w = st.omega_hat
        rate = math.sqrt(float(w @ w))
        r = st.mag.update(norm, math.atan2(v[2], hor), dt, rate, s)
        st.mag_r = r
        nu = math.remainder(s.declination - math.atan2(v[1], v[0]), 2.0 * math.pi)
        st.mag_innovation = nu
        st.t_mag_used = t
        if not st.heading_initialized:
            # the innovation is exactly the rotation about NED down that aligns the field: apply it
            st.q = qm.rotate_about_down(st.q, nu)
            st.heading_initialized = True
            self.reset_heading_variance(r / dt)
            return
        dx = self.correct("mag", qm.mag_heading_jacobian(st.q), np.array([nu]), r, dt, "down")
        self._apply(dx)

    def _on_heading(self, t: float, h: np.ndarray) -> None:
        st, s = self.st, self.s
        heading, valid = float(h[0]), float(h[1])
        dt = self._interval(t, st.t_heading)
        st.t_heading = t
        if valid < 0.5 or st.q is None:
            return
        nu = math.remainder(heading - body_x_heading(st.q), 2.0 * math.pi)
        st.t_mag_used = t
        if not st.heading_initialized:
            st.q = qm.rotate_about_down(st.q, nu)
            st.heading_initialized = True
            self.reset_heading_variance(s.mag_noise**2 / dt)
            return
        dx = self.correct("mag", qm.mag_heading_jacobian(st.q), np.array([nu]), s.mag_noise**2, dt, "down")
        self._apply(dx)

    def _gps_tilt(self, a_nav: np.ndarray, f_mean: np.ndarray, T: float) -> None:
        """Tilt update from one GPS fix interval of T s: the mean specific force (gyro-stabilised, current body
        axes) minus the mean acceleration a_nav = delta v / T (NED, exact for any manoeuvre) is gravity."""
        st, s = self.st, self.s
        if not st.tilt_leveled:
            # The first gravity measured with the vehicle's acceleration removed sets the tilt. Until now it
            # came from one accelerometer sample (_initialize), which is gravity only on a body that does not
            # accelerate: KITTI 2011_10_03_drive_0042 starts in a 26 deg/s turn at 10 m/s, 4.4 m/s^2 of
            # centripetal acceleration, a roll error of 23 deg, and the first fix's innovation of 26 deg
            # (8 sigma of the measurement) went through a linear update: 4 deg of tilt stayed, and the
            # accelerometer-bias states took 0.14 m/s^2 on body x for it, held on a straight road.
            q, ln = level_to_gravity(st.q, f_mean, a_nav)
            if abs(ln - s.gravity) > s.accel_gate or ln < 1e-9:
                st.accel_gated = True
                self.ctx.count("accel.gated")
                return
            st.innovation_norm = math.acos(
                max(-1.0, min(1.0, float(qm.accel_prediction(st.q) @ qm.accel_prediction(q))))
            )
            st.q = q
            st.tilt_leveled = True
            # the tilt is now as good as this one measurement (its discrete variance), uncorrelated with the rest
            self.reset_tilt_variance(gps_tilt_noise_density(T, s) / T)
            return
        y = f_mean - qm.quat_matrix(st.q).T @ a_nav
        ln = math.sqrt(float(y @ y))
        if abs(ln - s.gravity) > s.accel_gate or ln < 1e-9:
            st.accel_gated = True
            self.ctx.count("accel.gated")
            return
        y = y / ln
        h = qm.accel_prediction(st.q)
        st.innovation_norm = math.acos(max(-1.0, min(1.0, float(h @ y))))
        Ha = accel_bias_jacobian(y, ln) if st.ba_active else None
        dx = self.correct("accel", qm.accel_jacobian(st.q), y - h, gps_tilt_noise_density(T, s), T, "tilt", Ha)
        self._apply(dx)

    def _on_gps(self, t: float, g: np.ndarray) -> None:
        st, s = self.st, self.s
        course, speed, vn, ve, vd, valid = g.tolist()
        st.gps.seen = True
        if not st.ba_active and s.accel_bias_sigma0 > 0:
            # a vehicle: its GPS velocity makes the accelerometer bias observable (accel_bias_sigma0)
            st.ba_active = True
            self.start_accel_bias()
        if valid < 0.5:
            return
        dt = self._interval(t, st.gps.t_fix)
        v_prev, t_prev, fresh = st.gps.velocity, st.gps.t_fix, st.gps.fresh(t, s)
        st.gps.update(t, speed, vn, ve, vd, s)
        # the speed along body x restarts from the fix: reversing (the velocity behind body x) is negative
        st.speed, st.speed_sigma = speed, s.gps_velocity_noise
        if st.q is not None and st.heading_initialized:
            psi = body_x_heading(st.q)
            if vn * math.cos(psi) + ve * math.sin(psi) < 0.0:
                st.speed = -speed
        if fresh and st.q is not None and st.f_time > 0.5 * (t - t_prev):
            self._gps_tilt(gps_acceleration(st.gps.velocity, v_prev, t - t_prev), st.f_sum / st.f_time, st.f_time)
        st.f_sum = np.zeros(3)
        st.f_time = 0.0
        if st.q is None or speed < s.gps_min_speed or speed <= 0 or not math.isfinite(course):
            return
        nu = math.remainder(course - course_prediction(st.q, st.omega_hat, speed, s), 2.0 * math.pi)
        var = course_variance(speed, s, dt)
        if st.heading_initialized and course_gated(nu, heading_sigma(self.P, st.q) ** 2, var, s):
            # a reversing vehicle: its course is not the heading of body x
            self.ctx.count("gps.course_rejected")
            self._warn_course_rejected()
            return
        st.gps.t_course_used = t
        st.gps.course_r = var * dt
        if not st.heading_initialized:
            st.q = qm.rotate_about_down(st.q, nu)
            st.heading_initialized = True
            self.reset_heading_variance(var)
            return
        dx = self.correct("course", qm.mag_heading_jacobian(st.q), np.array([nu]), var * dt, dt, "down")
        self._apply(dx)

    def _apply(self, dx: np.ndarray) -> None:
        """The nominal state corrected by dx (6,), or (9,) while the accelerometer bias is estimated."""
        st = self.st
        if len(dx) > 6:
            st.q, st.b = qm.apply_correction(st.q, st.b, dx[:6])
            st.ba = st.ba + dx[6:]
        else:
            st.q, st.b = qm.apply_correction(st.q, st.b, dx)

    def _warn_course_rejected(self) -> None:
        if not getattr(self, "_course_rejected_warned", False):
            self._course_rejected_warned = True
            self.ctx.warn(COURSE_REJECTED_WARNING.format(node=self.ctx.name))

    def reset_heading_variance(self, var: float) -> None:
        """Set the variance about NED down to var (rad^2), removing its correlations (first heading fix)."""
        self.P = reset_down_variance(self.P, self.st.q, var)

    def reset_tilt_variance(self, var: float) -> None:
        """Set the variance about each horizontal axis to var (rad^2), removing their correlations (the tilt
        set from the first GPS fix interval's gravity)."""
        self.P = reset_tilt_variance(self.P, self.st.q, var)

    def _interval(self, t: float, t_prev: float) -> float:
        """Sample period of a measurement (s): the time since its previous sample, or the gyro's."""
        dt = t - t_prev if not math.isnan(t_prev) else math.nan
        if not (dt > 0):
            dt = self.st.dt_gyro if self.st.dt_gyro > 0 else 0.01
        return min(dt, 1.0)

    def _mag_available(self, t: float) -> bool:
        return self.st.heading_initialized and (t - self.st.t_mag_used) <= self.s.mag_timeout

    def _course_available(self, t: float) -> bool:
        return self.st.heading_initialized and (t - self.st.gps.t_course_used) <= self.s.gps_timeout

    def _at_rest(self, t: float) -> bool:
        # A vehicle driving straight at a constant speed is as still to the gyro and accelerometer as one
        # that stands (KITTI 2011_09_29_drive_0071 at 3.7 m/s passed the rest test for seconds, and the
        # "bias" measured there took the car's yaw rate and collapsed the heading variance): with a GPS,
        # rest also needs a fresh fix that says the vehicle stands; during an outage it is never at rest.
        st = self.st
        if st.gps.seen and not st.gps.standing(t, self.s):
            return False
        return st.rest.at_rest(t, self.s)

    # ---- outputs --------------------------------------------------------------------------------
    def _emit(self, out: dict[str, list], has_mag: bool) -> None:
        st = self.st
        P = self.P
        out["t"].append(st.t_gyro)
        out["q"].append(st.q)
        out["bias"].append((st.b, P[3, 3], P[4, 4], P[5, 5]))
        out["status"].append(
            (
                float(self._at_rest(st.t_gyro)),
                float(st.accel_gated),
                st.mag.trust,
                float(has_mag and self._mag_available(st.t_gyro)),
                float(self._course_available(st.t_gyro)),
                st.innovation_norm,
                st.mag_innovation,
                heading_sigma(P, st.q),
            )
        )

    def _outputs(self, out: dict[str, list]) -> dict[str, Chunk]:
        if not out["t"]:
            return self._chunks(np.empty(0), np.empty((0, 4)), np.empty((0, 3)), np.empty((0, 3)), np.empty((0, 7)))
        return self._chunks(
            np.array(out["t"]),
            np.array(out["q"]),
            np.array([x[0] for x in out["bias"]]),
            np.array([x[1:] for x in out["bias"]]),
            np.array(out["status"]),
        )

    @staticmethod
    def _chunks(t: np.ndarray, q: np.ndarray, b: np.ndarray, var_b: np.ndarray, status: np.ndarray) -> dict[str, Chunk]:
        """The three output chunks of the rows t (n,), q (n, 4), b (n, 3), bias variances (n, 3), status (n, 7)."""
        if not len(t):
            return {"attitude": Chunk.empty(ATTITUDE), "bias": Chunk.empty(GYRO_BIAS), "status": Chunk.empty(STATUS)}
        q = np.where(q[:, :1] < 0, -q, q)
        eul = quat_to_euler(q)
        sig = np.sqrt(np.maximum(var_b, 0.0))
        return {
            "attitude": Chunk(ATTITUDE, t, np.column_stack([eul, q])),
            "bias": Chunk(GYRO_BIAS, t, np.column_stack([b, sig])),
            "status": Chunk(STATUS, t, np.ascontiguousarray(status)),
        }

    def state_metadata(self) -> dict[str, Any]:
        if self._core is not None:
            m = self._core.raw_state.mag
            return {
                "gyro_bias_rad_s": [float(x) for x in self._core.b],
                "accel_bias_m_s2": [float(x) for x in self._core.raw_state.ba],
                "mag_ref_norm_uT": m.ref_norm,
                "mag_ref_dip_rad": m.ref_dip,
            }
        st = self.st
        return {
            "gyro_bias_rad_s": [float(x) for x in st.b],
            "accel_bias_m_s2": [float(x) for x in st.ba],
            "mag_ref_norm_uT": st.mag.ref_norm,
            "mag_ref_dip_rad": st.mag.ref_dip,
        }
