"""The Euler pair (``ekf``, ``bplpo``) over whole numpy arrays: the plugins' params, their C driver, and
the same run through the numpy plugin, for scripts, the FMU exporter and the tests.

This module sits on the estimators' side of the one-way imports: it imports the estimator plugins and
the native binding (:mod:`fusionkit.native.euler`); the FMU exporter imports it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from .. import native
from ..native import euler as native_euler
from ._euler_common import SIGMA_MAX, default_params
from ..models import ahrs

ESTIMATORS = native_euler.ESTIMATORS


def estimator_class(estimator: str):
    """The plugin class of ``estimator`` ("ekf" or "bplpo")."""
    if estimator == "ekf":
        from .ekf import EKFEstimator

        return EKFEstimator
    if estimator == "bplpo":
        from .bplpo import BPLPOEstimator

        return BPLPOEstimator
    raise ValueError(f"estimator must be one of {', '.join(ESTIMATORS)}, got {estimator!r}")


def full_params(estimator: str, params: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The estimator plugin's params at their defaults, updated with ``params`` (unknown names refused)."""
    return default_params(estimator_class(estimator), **dict(params or {}))


def core_driver(estimator: str, params: Mapping[str, Any] | None = None) -> native_euler.CoreDriver:
    """The C driver of ``estimator`` with the plugin's params (defaults filled in)."""
    return native_euler.CoreDriver(
        estimator, full_params(estimator, params), cos_min=ahrs.COS_PITCH_MIN, sigma_max=SIGMA_MAX
    )


def core_filter(estimator: str, params: Mapping[str, Any] | None = None) -> native_euler.CoreFilter:
    """The C filter step of ``estimator`` with the plugin's params (defaults filled in)."""
    return native_euler.CoreFilter(
        estimator, full_params(estimator, params), cos_min=ahrs.COS_PITCH_MIN, sigma_max=SIGMA_MAX
    )


@dataclass
class CoreResult:
    """Output rows of a run, as the estimator plugin emits them (one per emitted gyro sample).

    t (k,) s; attitude (k, 7) roll, pitch, heading (rad) and quaternion; nu (k, 4) innovations, NaN where
    absent; norm (k,); aid (k,) 0 none, 1 GPS, 2 magnetometer; gain (k, 12) row-major 3 x 4, NaN-padded.
    """

    t: np.ndarray
    attitude: np.ndarray
    nu: np.ndarray
    norm: np.ndarray
    aid: np.ndarray
    gain: np.ndarray

    @property
    def euler(self) -> np.ndarray:
        return self.attitude[:, :3]


def _times(dt_or_t: Any, n: int) -> np.ndarray:
    a = np.asarray(dt_or_t, float)
    if a.ndim == 0:
        if not (math.isfinite(float(a)) and a > 0):
            raise ValueError(f"a scalar dt must be a finite step > 0 s, got {float(a)!r}")
        return np.arange(n) * float(a)
    if a.shape != (n,):
        raise ValueError(f"dt_or_t must be a scalar step (s) or n = {n} sample times (s), got shape {a.shape}")
    return a


def _result(out: Mapping[str, Any]) -> CoreResult:
    inn = out["innovation"]
    return CoreResult(
        t=out["t"], attitude=out["attitude"], nu=inn[:, :4], norm=inn[:, 4], aid=inn[:, 5], gain=out["gain"]
    )


def python_run(
    estimator: str,
    params: Mapping[str, Any],
    t: np.ndarray,
    gyro: np.ndarray,
    accel: np.ndarray,
    heading: Any,
    heading_valid: Any,
    bias: Any,
    aid: str,
) -> CoreResult:
    """The run of :func:`run` through the numpy estimator plugin on record chunks (the reference)."""
    from ..node import NodeContext
    from ..records import ACCEL, GYRO, GYRO_BIAS, HEADING, Chunk

    est = estimator_class(estimator)(full_params(estimator, {**params, "backend": "numpy"}), NodeContext(estimator))
    inputs = {"gyro": Chunk(GYRO, t, gyro), "accel": Chunk(ACCEL, t, accel)}
    if heading is not None:
        hv = np.broadcast_to(np.asarray(heading_valid, float), t.shape)
        src = np.full(t.shape, 1.0 if aid == "gps" else 2.0)
        inputs["gps_heading" if aid == "gps" else "mag_heading"] = Chunk(
            HEADING, t, np.column_stack([heading, hv, src])
        )
    if bias is not None:
        b = np.broadcast_to(np.asarray(bias, float), (len(t), 3))
        inputs["gyro_bias"] = Chunk(GYRO_BIAS, t, np.column_stack([b, np.zeros_like(b)]))
    out = est.process(inputs, float(t[-1]) + 1.0 if len(t) else 0.0)
    if not out:
        e = np.empty((0,))
        return CoreResult(e, np.empty((0, 7)), np.empty((0, 4)), e, e, np.empty((0, 12)))
    inn = out["innovation"].values
    return CoreResult(
        t=out["attitude"].t,
        attitude=out["attitude"].values,
        nu=inn[:, :4],
        norm=inn[:, 4],
        aid=inn[:, 5],
        gain=out["gain"].values,
    )


def run(
    estimator: str,
    gyro: Any,
    accel: Any,
    heading: Any,
    heading_valid: Any,
    dt_or_t: Any,
    params: Mapping[str, Any] | None = None,
    *,
    bias: Any = None,
    aid: str = "gps",
) -> CoreResult:
    """Run an estimator over whole arrays with the loop in C (the plugin's driver, ``fk_drive``).

    gyro (n, 3) measured rate, rad/s; accel (n, 3) specific force, m/s^2, at the same times; heading (n,)
    rad and heading_valid (n,) (1 valid, 0 not) a heading aid at the same times, or both None;
    dt_or_t: a scalar step (s) or the (n,) sample times (s); params: the plugin's params (initial =
    "given" is implied unless given); bias: (3,) or (n, 3) gyro bias, rad/s; aid: which port the heading
    feeds, "gps" or "mag" (its code appears in ``aid``). Returns the plugin's output rows
    (:class:`CoreResult`). Without the C library, warns once and runs the numpy estimator instead.
    """
    params = dict(params or {})
    params.setdefault("initial", "given")
    gyro = np.asarray(gyro, float)
    t = _times(dt_or_t, gyro.shape[0] if gyro.ndim == 2 else -1)
    if estimator not in ESTIMATORS:
        raise ValueError(f"estimator must be one of {', '.join(ESTIMATORS)}, got {estimator!r}")
    if not native.available():
        return python_run(estimator, params, t, gyro, np.asarray(accel, float), heading, heading_valid, bias, aid)
    return _result(core_driver(estimator, params).run_arrays(t, gyro, accel, heading, heading_valid, bias, aid))


def run_arrays(
    driver: native_euler.CoreDriver,
    t: Any,
    gyro: Any,
    accel: Any,
    heading: Any = None,
    heading_valid: Any = None,
    bias: Any = None,
    aid: str = "gps",
) -> CoreResult:
    """Continue ``driver`` (:func:`core_driver`) over arrays, as :func:`run` (a run split in two equals one)."""
    return _result(driver.run_arrays(t, gyro, accel, heading, heading_valid, bias, aid))


def run_ekf(
    gyro: Any,
    accel: Any,
    heading: Any,
    heading_valid: Any,
    dt_or_t: Any,
    params: Mapping[str, Any] | None = None,
    **kwargs: Any,
) -> CoreResult:
    """:func:`run` with the ``ekf`` estimator."""
    return run("ekf", gyro, accel, heading, heading_valid, dt_or_t, params, **kwargs)


def run_bplpo(
    gyro: Any,
    accel: Any,
    heading: Any,
    heading_valid: Any,
    dt_or_t: Any,
    params: Mapping[str, Any] | None = None,
    **kwargs: Any,
) -> CoreResult:
    """:func:`run` with the ``bplpo`` estimator (``mode`` "recursive" or "sliding" in params)."""
    return run("bplpo", gyro, accel, heading, heading_valid, dt_or_t, params, **kwargs)


__all__ = [
    "CoreResult",
    "ESTIMATORS",
    "core_driver",
    "core_filter",
    "estimator_class",
    "full_params",
    "python_run",
    "run",
    "run_arrays",
    "run_bplpo",
    "run_ekf",
]
