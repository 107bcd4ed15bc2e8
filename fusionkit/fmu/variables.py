"""The one description of the FMU's variables.

Every variable of the exported FMUs is listed here once: its name, causality, variability, type, value
reference, start value, unit, description, and ``c_ref``, the C lvalue that stores it inside the
model data (``d`` is a ``fk_model_data *``, see ``fmu/src/model.h``). :mod:`fusionkit.fmu.model_description`
renders the FMI 2.0 and FMI 3.0 model descriptions *and* the C header with the value-reference enum and
the access tables from this list, so the XML and the C code cannot drift apart.

Names follow the estimator plugins' params (``q[1]`` is the first entry of the ``q`` param; arrays use
the FMI "structured" naming convention, 1-based). Enumerated params are Integer variables:
``estimator`` 0 ekf, 1 bplpo; ``model`` 0 angles, 1 vector; ``mode`` 0 recursive, 1 sliding;
``gain_refresh`` 0 step, 1 every_k, 2 attitude_change. Value references are stable: they depend on the
position in this list only, never on the estimator or the params.

Input convention (what an importer's input file means; fmu/src/model.c): the inputs set at communication
point ``t`` are the sensor samples stamped ``t``, so an input file that lists each sample at its own time
stamp (fmpy's and fmusim's input files) reproduces the Python node's run on those samples. The inputs set
before ``exitInitializationMode`` are the samples of the start time (the driver initialises there, with
``initial_attitude``); ``doStep(t, h)`` takes the inputs set at ``t`` as the node's port samples stamped
``t`` (the driver's step from the previous samples to ``t``, with the rate sampled at ``t``, as the node
integrates), except at the start time, whose samples went in already. The outputs read at ``t + h`` are the
estimate at ``t``, and ``estimate_time`` says so: the Python node's row of time ``T`` is the FMU's output
whose ``estimate_time`` is ``T``, one communication step after ``T``. So stopping at ``t_last + h`` reports
the estimate of the last sample. A ``doStep`` with ``h > max_dt`` returns a warning: the next samples'
interval is clipped to ``max_dt`` (the node's gap rule; the quaternion family's node has none, so its FMUs
warn and integrate the whole step). The step runs the core's driver ``fk_drive``, the
one the estimator node's ``backend: c`` runs, so the heading-aid selection (paper Eq. 9), ``aid_timeout``,
``max_dt`` and the bias handling are the node's. What the FMU adds lies before the ports, as calibrators do
in a pipeline: ``gps_heading`` is the GPS course, valid when ``gps_valid`` and ``gps_speed >=
min_gps_speed``; ``mag_heading`` is the external ``heading_aid`` when ``heading_aid_valid``, else the
calibrated magnetometer heading (when ``use_magnetometer`` and the field is finite and has a horizontal
part); ``gyro_bias`` is the calibration's. ``gyro`` and ``accel`` must be finite; ``gps_course``,
``gps_speed`` and ``heading_aid`` may be NaN while their valid flag is false (a step with the flag true and
a NaN value is refused), and a NaN ``mag`` means no magnetometer sample. (In an fmpy input file write a
finite placeholder between fixes instead: fmpy interpolates Real inputs linearly, and 0 * NaN from the row
before would turn the fix itself into NaN, which the step then refuses by name.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

TYPES = ("Real", "Integer", "Boolean")
CAUSALITIES = ("parameter", "input", "output", "independent")
VARIABILITIES = ("fixed", "tunable", "continuous", "discrete")

MODEL_CODES = {"angles": 0, "vector": 1}
MODE_CODES = {"recursive": 0, "sliding": 1}
REFRESH_CODES = {"step": 0, "every_k": 1, "attitude_change": 2}
ESTIMATOR_CODES = {"ekf": 0, "bplpo": 1}

CALIBRATION_KEYS = ("gyro_bias", "hard_iron", "soft_iron", "swing", "min_gps_speed", "use_magnetometer")
CALIBRATION_DEFAULTS: dict[str, Any] = {
    "gyro_bias": [0.0, 0.0, 0.0],
    "hard_iron": [0.0, 0.0, 0.0],
    "soft_iron": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
    "swing": [0.0, 0.0, 0.0, 0.0, 0.0],
    "min_gps_speed": 2.0,
    "use_magnetometer": True,
}
"""Calibration applied inside the FMU (identity by default). ``swing`` = (a, b, c, d, e), rad."""


@dataclass(frozen=True)
class Variable:
    """One scalar FMU variable."""

    name: str
    vr: int
    type: str
    causality: str
    variability: str
    c_ref: str
    start: float | int | bool | None
    unit: str = ""
    description: str = ""
    nan_ok: bool = False
    """an input that may be NaN (an aid while its valid flag is false)"""

    def __post_init__(self) -> None:
        if self.type not in TYPES or self.causality not in CAUSALITIES or self.variability not in VARIABILITIES:
            raise ValueError(
                f"variable {self.name!r}: bad type/causality/variability "
                f"({self.type}, {self.causality}, {self.variability})"
            )

    @property
    def kind(self) -> str:
        """The C access kind: FK_FIXED, FK_TUNABLE, FK_INPUT, FK_OUTPUT or FK_INDEPENDENT."""
        if self.causality == "input" and self.nan_ok:
            return "FK_AID_INPUT"
        if self.causality == "parameter":
            return "FK_FIXED" if self.variability == "fixed" else "FK_TUNABLE"
        return {"input": "FK_INPUT", "output": "FK_OUTPUT", "independent": "FK_INDEPENDENT"}[self.causality]


UNITS: dict[str, dict[str, float]] = {
    # name: SI base-unit exponents (and factor), for <UnitDefinitions>
    "s": {"s": 1},
    "rad": {"rad": 1},
    "rad/s": {"rad": 1, "s": -1},
    "rad2": {"rad": 2},
    "rad2/s2": {"rad": 2, "s": -2},
    "m/s": {"m": 1, "s": -1},
    "m/s2": {"m": 1, "s": -2},
    "uT": {"kg": 1, "s": -2, "A": -1, "factor": 1e-6},
}


# every input's description ends with this, so that the convention travels with the FMU
INPUT_CONVENTION = (
    "the sample stamped at the communication point t where it is set (before exitInitializationMode: the "
    "start time); doStep(t, h) takes it, and the outputs read at t + h are the estimate at t"
)


def _vec(name: str, n: int, values: Any) -> list[float]:
    arr = np.asarray(values, dtype=float).reshape(-1)
    if arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be {n} finite numbers, got {values!r}")
    return [float(v) for v in arr]


def full_calibration(calibration: Mapping[str, Any] | None) -> dict[str, Any]:
    """The calibration with defaults filled in and shapes checked (unknown keys refused)."""
    cal = dict(CALIBRATION_DEFAULTS)
    given = dict(calibration or {})
    unknown = set(given) - set(CALIBRATION_KEYS)
    if unknown:
        raise ValueError(f"unknown calibration keys {sorted(unknown)}; known: {', '.join(CALIBRATION_KEYS)}")
    cal.update(given)
    out: dict[str, Any] = {
        "gyro_bias": _vec("calibration gyro_bias (rad/s)", 3, cal["gyro_bias"]),
        "hard_iron": _vec("calibration hard_iron (uT)", 3, cal["hard_iron"]),
        "soft_iron": _vec("calibration soft_iron (3 x 3)", 9, cal["soft_iron"]),
        "swing": _vec("calibration swing (a, b, c, d, e; rad)", 5, cal["swing"]),
    }
    speed = float(cal["min_gps_speed"])
    if not (math.isfinite(speed) and speed >= 0.0):
        raise ValueError(f"calibration min_gps_speed must be >= 0 m/s, got {cal['min_gps_speed']!r}")
    out["min_gps_speed"] = speed
    out["use_magnetometer"] = bool(cal["use_magnetometer"])
    return out


class _Variables:
    """The variables of one FMU in the order they are added: that order is their value reference."""

    def __init__(self) -> None:
        self.out: list[Variable] = []

    def add(self, name, type_, causality, variability, c_ref, start, unit="", description="", nan_ok=False):
        self.out.append(
            Variable(name, len(self.out), type_, causality, variability, c_ref, start, unit, description, nan_ok)
        )

    def add_vec(self, name, n, c_base, starts, causality, variability, unit, description, type_="Real", nan_ok=False):
        for i in range(n):
            self.add(
                f"{name}[{i + 1}]",
                type_,
                causality,
                variability,
                f"{c_base}[{i}]",
                starts[i] if starts else None,
                unit,
                f"{description} ({i + 1} of {n})",
                nan_ok,
            )

    def attitude_outputs(self, c_refs: tuple[str, ...], qw_doc: str) -> None:
        """roll, pitch, heading (rad) and the quaternion qw..qz, read from the seven C expressions ``c_refs``."""
        names = ("roll", "pitch", "heading", "qw", "qx", "qy", "qz")
        units = ("rad", "rad", "rad", "", "", "", "")
        docs = (
            "ZYX roll",
            "ZYX pitch",
            "ZYX heading, (-pi, pi]",
            qw_doc,
            "quaternion x",
            "quaternion y",
            "quaternion z",
        )
        for name, c_ref, unit, doc in zip(names, c_refs, units, docs, strict=True):
            self.add(name, "Real", "output", "discrete", c_ref, None, unit, doc)


def variables(
    estimator: str, params: Mapping[str, Any], calibration: Mapping[str, Any] | None = None
) -> tuple[Variable, ...]:
    """The FMU's variables, with start values from the estimator's full params and the calibration.

    ``params``: the estimator plugin's params with every key present (see
    :func:`fusionkit.estimators.euler_arrays.full_params`).
    """
    if estimator not in ESTIMATOR_CODES:
        raise ValueError(f"estimator must be one of {', '.join(ESTIMATOR_CODES)}, got {estimator!r}")
    p = params
    cal = full_calibration(calibration)
    bplpo = estimator == "bplpo"
    r = list(p["r_angles"]) + [1.0] if p["model"] == "angles" else list(p["r_vector"])
    vs = _Variables()
    out, add, add_vec = vs.out, vs.add, vs.add_vec

    add("time", "Real", "independent", "continuous", "d->time", None, "s", "simulation time")
    # the estimator (structural: fixed)
    add(
        "estimator", "Integer", "parameter", "fixed", "d->p.estimator", ESTIMATOR_CODES[estimator], "", "0 ekf, 1 bplpo"
    )
    add(
        "model",
        "Integer",
        "parameter",
        "fixed",
        "d->p.model",
        MODEL_CODES[p["model"]],
        "",
        "measurement model: 0 angles (roll, pitch, heading), 1 vector (specific force, heading)",
    )
    add_vec(
        "q",
        3,
        "d->p.q",
        _vec("q", 3, p["q"]),
        "parameter",
        "tunable",
        "rad2/s2",
        "gyro noise intensity per body axis (process noise)",
    )
    add_vec(
        "r",
        4,
        "d->p.r",
        _vec("r", 4, r),
        "parameter",
        "tunable",
        "",
        "measurement noise of each row: angles rad^2 (r[4] unused), vector (m/s^2)^2 x3 and rad^2",
    )
    add(
        "gravity",
        "Real",
        "parameter",
        "fixed",
        "d->p.gravity",
        float(p["gravity"]),
        "m/s2",
        "gravity magnitude of the vector model",
    )
    add_vec(
        "sigma0",
        3,
        "d->p.sigma0",
        _vec("sigma0", 3, p["sigma0"]),
        "parameter",
        "fixed",
        "rad2",
        "initial error covariance diagonal (bplpo sliding: covariance at the start of every horizon)",
    )
    add_vec(
        "initial_attitude",
        3,
        "d->x0",
        _vec("initial_attitude", 3, p["initial_attitude"]),
        "parameter",
        "fixed",
        "rad",
        "roll, pitch, heading at the start",
    )
    add(
        "max_dt",
        "Real",
        "parameter",
        "tunable",
        "d->max_dt",
        float(p["max_dt"]),
        "s",
        "longest filter step; a longer communication step returns a warning, and the filter integrates the "
        "next samples over max_dt only",
    )
    add(
        "aid_timeout",
        "Real",
        "parameter",
        "tunable",
        "d->aid_timeout",
        float(p["aid_timeout"]),
        "s",
        "GPS heading counts as the selected aid for this long after its last valid fix (paper Eq. 9)",
    )
    add(
        "mode",
        "Integer",
        "parameter",
        "fixed",
        "d->p.mode",
        MODE_CODES[p["mode"]] if bplpo else 0,
        "",
        "bplpo: 0 recursive, 1 sliding",
    )
    add(
        "n_blocks",
        "Integer",
        "parameter",
        "fixed",
        "d->p.n_blocks",
        int(p["n_blocks"]) if bplpo else 3,
        "",
        "bplpo sliding: block-pulse count N (1 to 8)",
    )
    add(
        "m_orders",
        "Integer",
        "parameter",
        "fixed",
        "d->p.m_orders",
        int(p["m_orders"]) if bplpo else 2,
        "",
        "bplpo sliding: Legendre orders M (1 to 4)",
    )
    add(
        "horizon",
        "Real",
        "parameter",
        "fixed",
        "d->p.horizon",
        float(p["horizon"]) if bplpo else 1.0,
        "s",
        "bplpo sliding: dual horizon",
    )
    add(
        "gain_refresh",
        "Integer",
        "parameter",
        "fixed",
        "d->p.gain_refresh",
        REFRESH_CODES[p["gain_refresh"]] if bplpo else 0,
        "",
        "bplpo: 0 every step, 1 every refresh_k steps, 2 on attitude change",
    )
    add(
        "refresh_k",
        "Integer",
        "parameter",
        "tunable",
        "d->p.refresh_k",
        int(p["refresh_k"]) if bplpo else 10,
        "",
        "bplpo: steps between gain refreshes (gain_refresh = 1)",
    )
    add(
        "refresh_threshold",
        "Real",
        "parameter",
        "tunable",
        "d->p.refresh_threshold",
        float(p["refresh_threshold"]) if bplpo else float(np.deg2rad(1.0)),
        "rad",
        "bplpo: attitude change that triggers a refresh (gain_refresh = 2)",
    )
    # calibrations applied inside the FMU
    add_vec(
        "gyro_bias",
        3,
        "d->cal.gyro_bias",
        cal["gyro_bias"],
        "parameter",
        "tunable",
        "rad/s",
        "gyro bias, true rate = measured - bias",
    )
    add_vec(
        "hard_iron", 3, "d->cal.hard_iron", cal["hard_iron"], "parameter", "tunable", "uT", "magnetometer hard iron"
    )
    for i in range(3):
        for j in range(3):
            add(
                f"soft_iron[{i + 1},{j + 1}]",
                "Real",
                "parameter",
                "tunable",
                f"d->cal.soft_iron[{3 * i + j}]",
                cal["soft_iron"][3 * i + j],
                "",
                "magnetometer soft iron matrix: m = soft_iron (m_raw - hard_iron)",
            )
    add_vec(
        "swing",
        5,
        "d->cal.swing",
        cal["swing"],
        "parameter",
        "tunable",
        "rad",
        "heading swing table a, b, c, d, e: psi = psi_raw + a + b sin + c cos + d sin 2 + e cos 2",
    )
    add(
        "min_gps_speed",
        "Real",
        "parameter",
        "tunable",
        "d->cal.min_gps_speed",
        cal["min_gps_speed"],
        "m/s",
        "GPS course is a heading at or above this ground speed",
    )
    add(
        "use_magnetometer",
        "Boolean",
        "parameter",
        "tunable",
        "d->use_magnetometer",
        cal["use_magnetometer"],
        "",
        "use the magnetometer heading when no GPS or external heading is selected",
    )
    # inputs: the convention (module docstring) in each description, so that it travels with the FMU
    at_t = INPUT_CONVENTION
    add_vec(
        "gyro", 3, "d->u.gyro", [0.0] * 3, "input", "continuous", "rad/s", f"measured body rate, FRD, finite: {at_t}"
    )
    add_vec(
        "accel",
        3,
        "d->u.accel",
        [0.0, 0.0, -float(p["gravity"])],
        "input",
        "continuous",
        "m/s2",
        f"specific force, FRD (about [0, 0, -g] at rest, level), finite: {at_t}",
    )
    add_vec(
        "mag",
        3,
        "d->u.mag",
        [0.0] * 3,
        "input",
        "continuous",
        "uT",
        f"magnetic field, FRD (zero or NaN: no magnetometer sample): {at_t}",
        nan_ok=True,
    )
    add(
        "heading_aid",
        "Real",
        "input",
        "continuous",
        "d->u.heading_aid",
        0.0,
        "rad",
        f"external heading aid (a calibrated heading from outside), used when heading_aid_valid; NaN allowed "
        f"while heading_aid_valid is false: {at_t}",
        nan_ok=True,
    )
    add(
        "heading_aid_valid",
        "Boolean",
        "input",
        "discrete",
        "d->u.heading_aid_valid",
        False,
        "",
        "true when heading_aid holds a new sample stamped at this communication point t",
    )
    add(
        "gps_course",
        "Real",
        "input",
        "continuous",
        "d->u.gps_course",
        0.0,
        "rad",
        f"GPS course over ground; NaN allowed while gps_valid is false: {at_t}",
        nan_ok=True,
    )
    add(
        "gps_speed",
        "Real",
        "input",
        "continuous",
        "d->u.gps_speed",
        0.0,
        "m/s",
        f"GPS ground speed; NaN allowed while gps_valid is false: {at_t}",
        nan_ok=True,
    )
    add(
        "gps_valid",
        "Boolean",
        "input",
        "discrete",
        "d->u.gps_valid",
        False,
        "",
        "true when gps_course and gps_speed hold a new valid fix stamped at this communication point t",
    )
    # outputs
    vs.attitude_outputs(
        ("d->y.roll", "d->y.pitch", "d->y.heading", "d->y.q[0]", "d->y.q[1]", "d->y.q[2]", "d->y.q[3]"),
        "quaternion scalar part (body to NED)",
    )
    add(
        "estimate_time",
        "Real",
        "output",
        "discrete",
        "d->y.estimate_time",
        None,
        "s",
        "time stamp of the samples the outputs belong to: the communication point whose inputs the last step "
        "took (one step behind the time after doStep)",
    )
    add(
        "aid",
        "Integer",
        "output",
        "discrete",
        "d->y.aid",
        None,
        "",
        "heading aid used at the last step: 0 none, 1 GPS, 2 magnetometer (or external heading)",
    )
    add(
        "innovation_norm",
        "Real",
        "output",
        "discrete",
        "d->y.innovation_norm",
        None,
        "",
        "Euclidean norm of the last innovation (heading wrapped; 0 before the first step)",
    )
    return tuple(out)


QUATERNION_ESTIMATORS = {"mekf": 0, "bplpo_quaternion": 1}
"""The quaternion family's estimators (the C core's fkq_estimator codes)."""
QUATERNION_CALIBRATION_KEYS = ("gyro_bias", "hard_iron", "soft_iron", "use_magnetometer", "use_mag_heading")
"""What a quaternion FMU applies or knows beside the node's params: the gyro bias and the hard and soft iron of
the calibrators in front of the node, and which of its optional magnetic ports are connected."""

QUATERNION_MAX_DT = 0.5
"""s, the quaternion FMUs' ``max_dt`` start value (the Euler node's default ``max_dt``): the node has no such
param, so it only decides when a communication step warns (an importer may set it)."""

_STATUS_DOCS = {
    "rest": "1 at rest (the gyro then measures its bias)",
    "accel_gated": "1: the last accelerometer sample (or GPS interval) was not used for the tilt",
    "mag_trust": "mag_noise^2 over the heading noise density of the last magnetometer sample: 1 for a clean field, "
    "towards 0 for a disturbed one (0 without magnetometer)",
    "mag_available": "1 while magnetometer or mag_heading samples are used (0 in 6D mode: heading from the gyro)",
    "course_available": "1 while GPS course fixes are used as heading aid",
    "innovation_norm": "angle between measured and predicted gravity direction at the last tilt update",
    "mag_innovation": "last magnetometer heading innovation",
    "heading_sigma": "1-sigma heading uncertainty about NED down",
}
_STATUS_UNITS = {"innovation_norm": "rad", "mag_innovation": "rad", "heading_sigma": "rad"}


def quaternion_full_params(estimator: str, params: Mapping[str, Any]) -> dict[str, Any]:
    """The plugin's params with every key present (defaults filled in, unknown keys refused)."""
    from ..estimators.bplpo_quaternion import QuaternionBplpo
    from ..estimators.mekf import Mekf

    if estimator not in QUATERNION_ESTIMATORS:
        raise ValueError(f"estimator must be one of {', '.join(QUATERNION_ESTIMATORS)}, got {estimator!r}")
    cls = Mekf if estimator == "mekf" else QuaternionBplpo
    known = {p.name: p.default for p in cls.params}
    unknown = set(params) - set(known) - {"model"}
    if unknown:
        raise ValueError(f"{estimator}: unknown params {sorted(unknown)}")
    return known | {k: v for k, v in params.items() if k in known}


def quaternion_variables(
    estimator: str, params: Mapping[str, Any], calibration: Mapping[str, Any] | None = None
) -> tuple[Variable, ...]:
    """The variables of a quaternion-family FMU (mekf, bplpo with model quaternion). Same input convention
    as the Euler pair (module docstring): the inputs are the node's ports, each sample stamped at the
    communication point where it is set: gyro, accel, mag (with ``mag_valid``), the gps record (course,
    speed, NED velocity, with ``gps_valid``) and the mag_heading record (with its valid flag; NaN: no
    record); the outputs are its attitude, bias and status records. The params are fixed (the core
    derives its workspace from them at initialisation).

    ``max_dt`` (tunable, :data:`QUATERNION_MAX_DT`): a ``doStep`` longer than it returns a warning and logs
    why; unlike the Euler pair's, the step is not clipped (the node has no gap rule, and the FMU gives the
    node's output), so the samples after a gap are integrated over the whole step.

    The GPS and heading inputs are ``discrete``: a record holds until the next, and an importer does not
    interpolate it (fmpy's input file holds discrete values from their row on, so NaN between fixes is
    harmless there; a continuous NaN would leak into the fix itself through the interpolation weights).
    """
    from ..estimators.bplpo_quaternion import QuaternionBplpo
    from ..estimators.mekf import Mekf
    from ..native.quaternion import FLOAT_PARAMS

    p = quaternion_full_params(estimator, params)
    given = dict(calibration or {})
    unknown = set(given) - set(QUATERNION_CALIBRATION_KEYS)
    if unknown:
        raise ValueError(f"unknown calibration keys {sorted(unknown)}; known: {', '.join(QUATERNION_CALIBRATION_KEYS)}")
    use_mag_heading = bool(given.pop("use_mag_heading", False))
    cal = full_calibration(given)
    vs = _Variables()
    out, add, add_vec = vs.out, vs.add, vs.add_vec

    add("time", "Real", "independent", "continuous", "d->time", None, "s", "simulation time")
    add(
        "estimator",
        "Integer",
        "parameter",
        "fixed",
        "d->qp.estimator",
        QUATERNION_ESTIMATORS[estimator],
        "",
        "0 mekf, 1 bplpo (model quaternion)",
    )
    docs = {q.name: (q.unit, q.doc) for q in (Mekf.params + QuaternionBplpo.params)}
    for name in FLOAT_PARAMS:
        unit, doc = docs[name]
        add(name, "Real", "parameter", "fixed", f"d->qp.{name}", float(p[name]), "", f"{doc} ({unit})" if unit else doc)
    bplpo = estimator == "bplpo_quaternion"
    for name, default in (("gain_refresh_steps", 1), ("hybrid_order", 2), ("hybrid_intervals", 1)):
        add(
            name,
            "Integer",
            "parameter",
            "fixed",
            f"d->qp.{name}",
            int(p[name]) if bplpo else default,
            "",
            ("bplpo: " + docs[name][1]) if name in docs else "bplpo only",
        )
    add_vec(
        "gyro_bias",
        3,
        "d->cal.gyro_bias",
        cal["gyro_bias"],
        "parameter",
        "tunable",
        "rad/s",
        "gyro bias removed before the filter (a gyro_bias calibrator's), true rate = measured - bias",
    )
    add_vec(
        "hard_iron", 3, "d->cal.hard_iron", cal["hard_iron"], "parameter", "tunable", "uT", "magnetometer hard iron"
    )
    for i in range(3):
        for j in range(3):
            add(
                f"soft_iron[{i + 1},{j + 1}]",
                "Real",
                "parameter",
                "tunable",
                f"d->cal.soft_iron[{3 * i + j}]",
                cal["soft_iron"][3 * i + j],
                "",
                "magnetometer soft iron matrix: m = soft_iron (m_raw - hard_iron)",
            )
    add(
        "use_magnetometer",
        "Boolean",
        "parameter",
        "fixed",
        "d->use_magnetometer",
        cal["use_magnetometer"],
        "",
        "the node's mag port is connected (false, and use_mag_heading false: 6D mode)",
    )
    add(
        "use_mag_heading",
        "Boolean",
        "parameter",
        "fixed",
        "d->use_mag_heading",
        use_mag_heading,
        "",
        "the node's mag_heading port is connected (the mag_heading inputs are read)",
    )
    add(
        "max_dt",
        "Real",
        "parameter",
        "tunable",
        "d->max_dt",
        QUATERNION_MAX_DT,
        "s",
        "longest expected communication step; a longer one returns a warning, and the filter integrates the "
        "next samples over the whole step, as the node does (it has no gap rule)",
    )
    at_t = INPUT_CONVENTION
    add_vec(
        "gyro", 3, "d->u.gyro", [0.0] * 3, "input", "continuous", "rad/s", f"measured body rate, FRD, finite: {at_t}"
    )
    add_vec(
        "accel",
        3,
        "d->u.accel",
        [0.0, 0.0, -float(p["gravity"])],
        "input",
        "continuous",
        "m/s2",
        f"specific force, FRD; NaN: no accelerometer sample: {at_t}",
        nan_ok=True,
    )
    add_vec(
        "mag",
        3,
        "d->u.mag",
        [0.0] * 3,
        "input",
        "continuous",
        "uT",
        f"magnetic field, FRD, used when mag_valid; NaN allowed while mag_valid is false: {at_t}",
        nan_ok=True,
    )
    add(
        "mag_valid",
        "Boolean",
        "input",
        "discrete",
        "d->u.mag_valid",
        False,
        "",
        "true when mag holds a new sample stamped at this communication point t",
    )
    fix = (
        "of a valid GPS fix when gps_valid is true, NaN allowed while it is false (discrete: hold it or NaN "
        f"between fixes): {at_t}"
    )
    for k, (name, unit, doc) in enumerate(
        (
            ("gps_course", "rad", "course over ground, from north clockwise (NaN: none, as at a standstill)"),
            ("gps_speed", "m/s", "horizontal ground speed"),
            ("gps_vn", "m/s", "velocity north"),
            ("gps_ve", "m/s", "velocity east"),
            ("gps_vd", "m/s", "velocity down (NaN: unknown, as from NMEA; its acceleration is taken as 0)"),
        )
    ):
        add(name, "Real", "input", "discrete", f"d->u.gps[{k}]", 0.0, unit, f"{doc} {fix}", nan_ok=True)
    add(
        "gps_valid",
        "Boolean",
        "input",
        "discrete",
        "d->u.gps_valid",
        False,
        "",
        "true when gps_course, gps_speed and gps_vn, gps_ve, gps_vd hold a valid fix stamped at this communication "
        "point t (doStep(t, h) takes it; the node ignores invalid fixes, so false at t is no fix at t)",
    )
    add(
        "mag_heading",
        "Real",
        "input",
        "discrete",
        "d->u.mag_heading",
        math.nan,
        "rad",
        "heading of body x from north, clockwise, computed outside (the records of the node's mag_heading port, e.g. "
        "a tilt_heading or heading_swing node's); finite: a heading record, NaN: no record (write NaN between "
        f"records): {at_t}",
        nan_ok=True,
    )
    add(
        "mag_heading_valid",
        "Boolean",
        "input",
        "discrete",
        "d->u.mag_heading_valid",
        False,
        "",
        "the valid flag of the mag_heading record at t: true, the heading is used (with noise density mag_noise); "
        "false, it is not, but its time stamp still counts as the heading's last sample, as in the node",
    )
    vs.attitude_outputs(tuple(f"d->y.att[{i}]" for i in range(7)), "quaternion scalar part (body to NED, qw >= 0)")
    for i in range(3):
        add(
            f"bias[{i + 1}]",
            "Real",
            "output",
            "discrete",
            f"d->y.bias[{i}]",
            None,
            "rad/s",
            f"gyro bias estimate ({i + 1} of 3)",
        )
    for i in range(3):
        add(
            f"bias_sigma[{i + 1}]",
            "Real",
            "output",
            "discrete",
            f"d->y.bias[{3 + i}]",
            None,
            "rad/s",
            f"gyro bias 1-sigma ({i + 1} of 3)",
        )
    # the status record's columns, in its order (the C core's fkq_row writes them so): the plugin's one record type
    (status,) = Mekf.record_types
    for k, name in enumerate(status.columns):
        add(
            name,
            "Real",
            "output",
            "discrete",
            f"d->y.status[{k}]",
            None,
            _STATUS_UNITS.get(name, ""),
            _STATUS_DOCS[name],
        )
    add(
        "estimate_time",
        "Real",
        "output",
        "discrete",
        "d->y.estimate_time",
        None,
        "s",
        "time stamp of the samples the outputs belong to: the communication point whose inputs the last step "
        "took (one step behind the time after doStep)",
    )
    return tuple(out)


def by_name(vs: tuple[Variable, ...]) -> dict[str, Variable]:
    return {v.name: v for v in vs}


__all__ = ["CALIBRATION_DEFAULTS", "UNITS", "Variable", "by_name", "full_calibration", "variables"]
