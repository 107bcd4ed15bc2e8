"""Magnetometer hard- and soft-iron calibration by a least-squares ellipsoid fit.

Model: a measurement ``m`` (uT, body FRD) of a field of constant magnitude lies on an ellipsoid. The
calibration is ``m_cal = W (m - h)`` with ``h`` the hard iron (uT) and ``W`` the symmetric positive
definite soft-iron correction (unitless), so that ``|m_cal| = B`` on the fitted ellipsoid. The fit is
the general quadric (10 parameters, algebraic least squares by SVD on normalised data), its centre
gives ``h``, and ``W = B sqrtm(Q)`` (the symmetric square root) for the ellipsoid (m-h)^T Q (m-h) = 1;
optionally refined by Gauss-Newton on the geometric residual ``|W (m - h)| - B``.

``B`` is the ``field_strength`` param when given, else the geometric mean of the fitted semi-axes (the
radius of the sphere of equal volume): unlike the mean norm of the samples, it does not depend on
which directions happened to be sampled. A symmetric ``W`` removes soft iron up to the rotation it
cannot observe (any rotation of m_cal is an equally good sphere): choose the symmetric root, which
adds no rotation.

Coverage figure: sqrt(lambda_min / lambda_max) of the covariance of the window's samples, 1 for a
sphere evenly covered, about 0 when the samples lie in a plane (a level ground vehicle turning only
in yaw traces a circle: hard and soft iron along the vertical are then unobservable). It decides the
refusal, since it needs no fit. After a fit, ``sphere_fraction`` tells how much of the sphere the
calibrated directions visit: the fraction of the 12 cells around the vertices of an icosahedron (equal
areas) holding at least one sample (1 for a full tumble, about 0.5 for a level yaw-only circle).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from ..node import Calibrator, NodeContext, Param, Port
from ..records import MAG, Chunk, diagnostics_type
from ._common import CalibrationError, resolve_path, who
from ._persist import load_calibration, save_calibration

_SAVED_UNITS = {"hard_iron": "uT", "soft_iron": "", "field_strength": "uT"}


class EllipsoidFitError(CalibrationError):
    """A window that does not determine an ellipsoid; carries the figures for the caller's message."""

    def __init__(self, message: str, n: int, coverage: float) -> None:
        super().__init__(message)
        self.n, self.coverage = n, coverage


@dataclass(frozen=True)
class EllipsoidFit:
    """A fitted magnetometer calibration: m_cal = soft_iron @ (m - hard_iron)."""

    hard_iron: np.ndarray  # (3,) uT
    soft_iron: np.ndarray  # (3, 3) symmetric positive definite, unitless
    field_strength: float  # uT, |m_cal| on the ellipsoid
    residual_rms: float  # uT, RMS of |m_cal| - B over the window
    residual_rel: float  # residual_rms / B
    coverage: float  # sqrt(lambda_min / lambda_max) of the sample covariance, in [0, 1]
    n: int  # samples used
    sphere_fraction: float = float("nan")  # fraction of 12 equal-area direction cells visited


def direction_coverage(m: np.ndarray) -> float:
    """sqrt(smallest / largest eigenvalue) of the covariance of samples ``m`` (n, 3); 0 with < 4 samples."""
    m = np.asarray(m, float)
    if m.shape[0] < 4:
        return 0.0
    lam = np.linalg.eigvalsh(np.cov(m.T))
    return float(math.sqrt(max(lam[0], 0.0) / lam[-1])) if lam[-1] > 0 else 0.0


def _icosahedron_vertices() -> np.ndarray:
    g = (1.0 + math.sqrt(5.0)) / 2.0
    v = np.array([[0, s1, s2 * g] for s1 in (-1, 1) for s2 in (-1, 1)], float)
    v = np.vstack([v, v[:, [1, 2, 0]], v[:, [2, 0, 1]]])
    return v / np.linalg.norm(v, axis=1, keepdims=True)


_CELLS = _icosahedron_vertices()


def sphere_fraction(directions: np.ndarray) -> float:
    """Fraction of the 12 icosahedron-vertex cells (nearest vertex) visited by ``directions`` (n, 3)."""
    d = np.asarray(directions, float).reshape(-1, 3)
    d = d[np.all(np.isfinite(d), axis=1)]
    if d.shape[0] == 0:
        return 0.0
    return float(np.unique(np.argmax(d @ _CELLS.T, axis=1)).size / len(_CELLS))


def apply_calibration(m: np.ndarray, hard_iron: np.ndarray, soft_iron: np.ndarray) -> np.ndarray:
    """m_cal = soft_iron (m - hard_iron), for samples (n, 3) in uT."""
    return (np.asarray(m, float) - np.asarray(hard_iron, float)) @ np.asarray(soft_iron, float).T


def _sym_sqrt(a: np.ndarray) -> np.ndarray:
    lam, v = np.linalg.eigh(a)
    return (v * np.sqrt(lam)) @ v.T


def fit_quadric_ellipsoid(m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centre h (uT) and shape Q (1/uT^2) of the ellipsoid (m - h)^T Q (m - h) = 1 through samples (n, 3).

    Algebraic fit of A x^2 + B y^2 + C z^2 + 2D yz + 2E xz + 2F xy + 2G x + 2H y + 2I z + J = 0 with
    the coefficient vector of unit norm (the smallest right singular vector), on data centred and
    scaled to unit RMS radius for conditioning. Exact on noise-free data. Raises EllipsoidFitError when
    the quadric is not an ellipsoid.
    """
    m = np.asarray(m, float)
    c0 = m.mean(axis=0)
    s = float(np.sqrt(np.mean(np.sum((m - c0) ** 2, axis=1))))
    if not s > 0:
        raise EllipsoidFitError("all samples are equal", m.shape[0], 0.0)
    x, y, z = ((m - c0) / s).T
    design = np.column_stack(
        [x * x, y * y, z * z, 2 * y * z, 2 * x * z, 2 * x * y, 2 * x, 2 * y, 2 * z, np.ones_like(x)]
    )
    v = np.linalg.svd(design, full_matrices=False)[2][-1]
    a_mat = np.array([[v[0], v[5], v[4]], [v[5], v[1], v[3]], [v[4], v[3], v[2]]])
    g = v[6:9]
    try:
        centre = -np.linalg.solve(a_mat, g)
    except np.linalg.LinAlgError:
        raise EllipsoidFitError("the fitted quadric has no centre", m.shape[0], direction_coverage(m)) from None
    k = centre @ a_mat @ centre - v[9]
    q = a_mat / k if k != 0 else a_mat * np.nan
    lam = np.linalg.eigvalsh(q) if np.all(np.isfinite(q)) else np.array([np.nan])
    if not np.all(lam > 0):
        raise EllipsoidFitError(
            f"the fitted quadric is not an ellipsoid (eigenvalues {np.round(lam, 6).tolist()})",
            m.shape[0],
            direction_coverage(m),
        )
    return c0 + s * centre, q / s**2


def _refine(m: np.ndarray, h: np.ndarray, w: np.ndarray, b: float) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Newton on r_i = |W (m_i - h)| - B over h (3) and the 6 entries of symmetric W."""
    from scipy.optimize import least_squares

    iu = np.triu_indices(3)

    def unpack(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ww = np.zeros((3, 3))
        ww[iu] = p[3:]
        return p[:3], ww + np.triu(ww, 1).T

    def resid(p: np.ndarray) -> np.ndarray:
        hh, ww = unpack(p)
        return np.linalg.norm((m - hh) @ ww.T, axis=1) - b

    p0 = np.concatenate([h, w[iu]])
    sol = least_squares(resid, p0, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    return unpack(sol.x) if sol.success and np.sum(resid(sol.x) ** 2) <= np.sum(resid(p0) ** 2) else (h, w)


def fit_ellipsoid(
    m: np.ndarray,
    field_strength: float | None = None,
    refine: bool = True,
    min_samples: int = 10,
    min_coverage: float = 0.0,
) -> EllipsoidFit:
    """Hard and soft iron from samples ``m`` (n, 3), uT; see the module docstring.

    ``field_strength`` (uT): the magnitude the calibrated field is scaled to; None: the geometric mean
    of the fitted semi-axes. Raises EllipsoidFitError (with ``n`` and ``coverage``) for fewer than
    ``min_samples`` finite samples, coverage below ``min_coverage``, or a quadric that is no ellipsoid.
    """
    m = np.asarray(m, float).reshape(-1, 3)
    m = m[np.all(np.isfinite(m), axis=1)]
    n = m.shape[0]
    need = max(int(min_samples), 10)
    if n < need:
        raise EllipsoidFitError(f"{n} finite samples, at least {need} are needed", n, direction_coverage(m))
    cov = direction_coverage(m)
    if cov < min_coverage:
        raise EllipsoidFitError(f"direction coverage {cov:.3g} is below min_coverage={min_coverage:g}", n, cov)
    h, q = fit_quadric_ellipsoid(m)
    b = float(field_strength) if field_strength is not None else float(np.linalg.det(q) ** (-1.0 / 6.0))
    w = b * _sym_sqrt(q)
    if refine:
        h, w = _refine(m, h, w, b)
        lam = np.linalg.eigvalsh(w)
        if not np.all(lam > 0):
            raise EllipsoidFitError("the refined soft-iron matrix is not positive definite", n, cov)
    cal = apply_calibration(m, h, w)
    r = np.linalg.norm(cal, axis=1) - b
    rms = float(np.sqrt(np.mean(r * r)))
    return EllipsoidFit(h, w, b, rms, rms / b, cov, n, sphere_fraction(cal))


MAG_CALIBRATION = diagnostics_type(
    "mag_calibration",
    (
        "hx",
        "hy",
        "hz",
        "w11",
        "w12",
        "w13",
        "w21",
        "w22",
        "w23",
        "w31",
        "w32",
        "w33",
        "field_strength",
        "residual_rms",
        "residual_rel",
        "coverage",
        "sphere_fraction",
        "n",
        "fit_start",
        "fit_end",
    ),
    doc="Magnetometer calibration m_cal = W (m - h): hard iron h (uT), soft iron W (row-major, unitless), "
    "field strength (uT), residual RMS of |m_cal| - B (uT) and relative, coverage (unitless), samples "
    "used, fit window (s); sphere_fraction of 12 direction cells visited; NaN where not fitted (mode 'given' or loaded).",
)


@dataclass
class _State:
    fit: EllipsoidFit | None = None
    samples: list[np.ndarray] | None = None
    reported: bool = False
    origin: str = ""


class MagEllipsoid(Calibrator):
    """Hard/soft-iron calibration. Outputs ``mag`` (calibrated, only once the calibration exists: in mode
    'fit', from fit_end on; samples before fit_end are not emitted) and ``calibration`` (one record)."""

    name = "mag_ellipsoid"
    summary = "magnetometer hard- and soft-iron calibration by an ellipsoid fit"
    params = (
        Param(
            "mode",
            "str",
            "fit",
            choices=("fit", "given"),
            doc="'fit': fit over [fit_start, fit_end); 'given': use hard_iron and soft_iron",
        ),
        Param("fit_start", "float", 0.0, unit="s", doc="start of the fit window"),
        Param("fit_end", "float", 60.0, unit="s", doc="end of the fit window; calibrated output starts here"),
        Param(
            "field_strength",
            "float",
            None,
            unit="uT",
            minimum=0.0,
            nullable=True,
            doc="magnitude of the calibrated field; default: geometric mean of the fitted semi-axes",
        ),
        Param(
            "min_coverage",
            "float",
            0.2,
            minimum=0.0,
            maximum=1.0,
            doc="refuse a window whose direction coverage sqrt(lambda_min/lambda_max) is lower",
        ),
        Param("min_samples", "int", 50, minimum=10, doc="refuse a window with fewer finite samples"),
        Param("refine", "bool", True, doc="refine the algebraic fit on the geometric residual"),
        Param("hard_iron", "floats", [0.0, 0.0, 0.0], unit="uT", length=3, doc="mode 'given': h"),
        Param(
            "soft_iron",
            "floats",
            [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            length=9,
            doc="mode 'given': W, row-major",
        ),
        Param("save", "path", None, nullable=True, io="write", doc="write the calibration here (JSON) once made"),
        Param("load", "path", None, nullable=True, io="read", doc="use the calibration of this file (overrides mode)"),
    )
    inputs = (Port("mag", ("mag",), doc="raw magnetometer"),)
    outputs = (
        Port("mag", ("mag",), doc="calibrated magnetometer, m_cal = W (m - h)"),
        Port("calibration", ("mag_calibration",), doc="the calibration and its quality, once"),
    )
    record_types = (MAG_CALIBRATION,)

    def __init__(self, params: Mapping[str, Any], ctx: NodeContext) -> None:
        super().__init__(params, ctx)
        p = self.p
        self.state = _State()
        path = resolve_path(self, p["load"])
        if path is not None:
            v = load_calibration(path, self.name, ctx.name, _SAVED_UNITS)
            self.state.fit = self._given(v["hard_iron"], v["soft_iron"], v["field_strength"], "file")
        elif p["mode"] == "given":
            self.state.fit = self._given(p["hard_iron"], p["soft_iron"], p["field_strength"], "param")
        else:
            if not p["fit_end"] > p["fit_start"]:
                raise CalibrationError(
                    f"{who(self)}: fit_end={p['fit_end']:g} s must be after fit_start={p['fit_start']:g} s"
                )
            self.state.samples = []

    def _given(self, hard: Any, soft: Any, field: Any, origin: str) -> EllipsoidFit:
        h = np.asarray(hard, float).reshape(-1)
        w: np.ndarray = np.asarray(soft, float).reshape(-1)
        if h.shape != (3,) or w.shape != (9,) or not (np.all(np.isfinite(h)) and np.all(np.isfinite(w))):
            raise CalibrationError(
                f"{who(self)}: hard_iron must be 3 finite numbers (uT) and soft_iron 9 "
                f"(row-major 3x3), got {list(h)} and {list(w)}"
            )
        w = w.reshape(3, 3)
        if abs(np.linalg.det(w)) < 1e-12:
            raise CalibrationError(f"{who(self)}: soft_iron {w.tolist()} is singular; it must be invertible")
        self.state.origin = origin
        b = math.nan if field is None else float(field)
        return EllipsoidFit(h, w, b, math.nan, math.nan, math.nan, 0)

    def _fit(self) -> None:
        p, s = self.p, self.state
        m = np.vstack(s.samples) if s.samples else np.empty((0, 3))
        window = f"[{p['fit_start']:g}, {p['fit_end']:g}) s"
        try:
            s.fit = fit_ellipsoid(m, p["field_strength"], p["refine"], p["min_samples"], p["min_coverage"])
        except EllipsoidFitError as exc:
            raise CalibrationError(
                f"{who(self)}: cannot calibrate from the fit window {window}: {exc} ({exc.n} samples, direction "
                f"coverage {exc.coverage:.3g}, min_coverage={p['min_coverage']:g}, min_samples={p['min_samples']}). "
                "A 3-D calibration needs the sensor turned through many directions (roll and pitch, not only "
                "yaw): choose a window with more rotation, load a saved calibration with 'load', or use mode "
                "'given' with identity soft iron and rely on heading_swing for the heading error"
            ) from None
        s.samples, s.origin = None, "fit"
        self.ctx.count("fit_samples", s.fit.n)
        if s.fit.residual_rel > 0.05:
            self.ctx.warn(
                f"ellipsoid fit over {window}: residual RMS {s.fit.residual_rms:.3g} uT is "
                f"{100 * s.fit.residual_rel:.1f} % of the field; check for disturbances in the window"
            )
        path = resolve_path(self, p["save"])
        if path is not None:
            f = s.fit
            save_calibration(
                path,
                self.name,
                self.ctx.name,
                {
                    "hard_iron": (f.hard_iron, "uT"),
                    "soft_iron": (f.soft_iron.reshape(-1), ""),
                    "field_strength": (f.field_strength, "uT"),
                },
                info={
                    "residual_rms_uT": f.residual_rms,
                    "residual_rel": f.residual_rel,
                    "coverage": f.coverage,
                    "sphere_fraction": f.sphere_fraction,
                    "n": f.n,
                    "fit_start_s": p["fit_start"],
                    "fit_end_s": p["fit_end"],
                    "soft_iron_layout": "row-major, m_cal = W (m - h)",
                },
            )

    def _report(self, t: float) -> Chunk:
        f = self.state.fit
        assert f is not None
        self.state.reported = True
        fitted = self.state.origin == "fit"
        row = np.concatenate(
            [
                f.hard_iron,
                f.soft_iron.reshape(-1),
                [
                    f.field_strength,
                    f.residual_rms,
                    f.residual_rel,
                    f.coverage,
                    f.sphere_fraction,
                    f.n,
                    self.p["fit_start"] if fitted else math.nan,
                    self.p["fit_end"] if fitted else math.nan,
                ],
            ]
        )
        return Chunk(MAG_CALIBRATION, np.array([t]), row[None, :])

    def process(self, inputs: Mapping[str, Chunk], t_end: float) -> dict[str, Chunk]:
        p, s = self.p, self.state
        mag = inputs.get("mag") or Chunk.empty(MAG)
        out: dict[str, Chunk] = {}
        if s.fit is None:
            keep = (mag.t >= p["fit_start"]) & (mag.t < p["fit_end"])
            if keep.any():
                assert s.samples is not None
                s.samples.append(mag.values[keep])
            # every sample before fit_end has arrived once t_end passes it; stamp the report at fit_end,
            # which lies in this window because the previous one ended at or before it
            if t_end > p["fit_end"]:
                self._fit()
                out["calibration"] = self._report(p["fit_end"])
        elif not s.reported and len(mag):
            out["calibration"] = self._report(float(mag.t[0]))
        if s.fit is not None and len(mag):
            use = mag.t >= p["fit_end"] if s.origin == "fit" else np.ones(len(mag), bool)
            if use.any():
                out["mag"] = Chunk(
                    MAG, mag.t[use], apply_calibration(mag.values[use], s.fit.hard_iron, s.fit.soft_iron)
                )
        return out

    def finish(self) -> dict[str, Chunk]:
        if self.state.fit is None:
            self.ctx.warn(
                f"the run ended before fit_end={self.p['fit_end']:g} s: no magnetometer calibration "
                "was made and no calibrated magnetometer was output"
            )
        return {}

    def state_metadata(self) -> dict[str, Any]:
        f = self.state.fit
        if f is None:
            return {"calibrated": False}
        fin = lambda x: float(x) if math.isfinite(x) else None  # noqa: E731
        return {
            "calibrated": True,
            "origin": self.state.origin,
            "hard_iron_uT": f.hard_iron.tolist(),
            "soft_iron": f.soft_iron.tolist(),
            "field_strength_uT": fin(f.field_strength),
            "residual_rms_uT": fin(f.residual_rms),
            "residual_rel": fin(f.residual_rel),
            "coverage": fin(f.coverage),
            "sphere_fraction": fin(f.sphere_fraction),
            "n": f.n,
        }
