"""Heading swing calibration against GPS course: the five-term table of paper Eq. 13 to 15.

Over the calibration window, fit by least squares

    delta_psi = wrap(psi_gps - psi_raw) = a + b sin psi_raw + c cos psi_raw + d sin 2 psi_raw + e cos 2 psi_raw

(rad), and apply psi_m = wrap(psi_raw + delta_psi(psi_raw)). PAPER ERROR 5: the paper's Eq. 16 prints
psi_m = a + b sin psi_raw + ..., which drops psi_raw (docs/bplpo-math.md, section 6).
The wrap of delta_psi to (-pi, pi] matters: near north or +-180 deg the unwrapped difference jumps by
2 pi and ruins the fit. The constant a absorbs the magnetic declination.

The window: ``window`` seconds (the paper's 5 s by default) from the first GPS record with a valid fix,
finite course and speed >= min_speed. Each such GPS record in the window is paired with the latest raw
heading at or before its time (causal), if that heading is valid and at most ``max_pair_age`` old.

Ill-conditioning: at 1 Hz GPS a 5 s window gives 5 equations for 5 unknowns, and a vehicle driving
straight sees one raw heading only, so the table is not determined. The fit is refused when the
condition number of the (column-normalised) design matrix exceeds ``max_condition``: the node warns
(naming the window, the figure, the threshold and what to change), logs the refusal in its diagnostics
record (fitted = 0) and goes on emitting the uncalibrated heading per ``before_fit``. Alternatively a
``ridge`` > 0 pulls the four harmonic coefficients b..e towards 0 (a is not penalised), which always
gives a solution: with headings seen in one direction only it degrades to the constant offset a. We
chose refusal by default because a table extrapolated from one heading can be worse than none; set
``window`` longer (for example 60 s with turns) in configs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from ..math.rotations import wrap_pi
from ..node import Calibrator, NodeContext, Param, Port
from ..records import HEADING, Chunk, diagnostics_type
from ._common import CalibrationError, LatestHold, resolve_path, who
from ._persist import load_calibration, save_calibration

COEFFICIENT_NAMES = ("a", "b", "c", "d", "e")
_SAVED_UNITS = {"coefficients": "rad"}


def swing_basis(psi_raw: np.ndarray) -> np.ndarray:
    """The design matrix [1, sin psi, cos psi, sin 2 psi, cos 2 psi], shape (n, 5), psi in rad."""
    p = np.asarray(psi_raw, float).reshape(-1)
    return np.column_stack([np.ones_like(p), np.sin(p), np.cos(p), np.sin(2 * p), np.cos(2 * p)])


def swing_correction(coefficients: np.ndarray, psi_raw: np.ndarray) -> np.ndarray:
    """delta_psi(psi_raw), rad."""
    return swing_basis(psi_raw) @ np.asarray(coefficients, float)


def apply_swing(coefficients: np.ndarray, psi_raw: np.ndarray) -> np.ndarray:
    """Calibrated heading psi_m = wrap(psi_raw + delta_psi(psi_raw)), rad, (-pi, pi] (not Eq. 16 as printed)."""
    psi_raw = np.asarray(psi_raw, float).reshape(-1)
    return np.asarray(wrap_pi(psi_raw + swing_correction(coefficients, psi_raw)), float).reshape(-1)


@dataclass(frozen=True)
class SwingFit:
    coefficients: np.ndarray  # (5,) a..e, rad
    condition: float  # condition number of the column-normalised design matrix
    n: int  # equations
    rms_before: float  # rad, RMS of wrap(psi_gps - psi_raw)
    rms_after: float  # rad, RMS of wrap(psi_gps - psi_m)


def design_condition(psi_raw: np.ndarray) -> float:
    """Condition number of the swing design matrix with unit-norm columns (inf when rank-deficient).

    Column scaling makes it 1 for headings spread evenly over the circle, independent of n."""
    a = swing_basis(psi_raw)
    if a.shape[0] < a.shape[1]:
        return math.inf
    norms = np.linalg.norm(a, axis=0)
    if np.any(norms == 0):
        return math.inf
    s = np.linalg.svd(a / norms, compute_uv=False)
    return float(s[0] / s[-1]) if s[-1] > 0 else math.inf


def fit_swing_table(psi_raw: np.ndarray, psi_gps: np.ndarray, ridge: float = 0.0) -> SwingFit:
    """Least-squares a..e (rad) of delta_psi = wrap(psi_gps - psi_raw), headings in rad.

    ``ridge`` >= 0 adds ridge * n * |[b, c, d, e]|^2 to the cost (a is free). Raises ValueError with
    fewer than 5 equations and no ridge."""
    psi_raw = np.asarray(psi_raw, float).reshape(-1)
    delta = np.asarray(wrap_pi(np.asarray(psi_gps, float).reshape(-1) - psi_raw), float).reshape(-1)
    a = swing_basis(psi_raw)
    n = a.shape[0]
    if n == 0 or (n < 5 and ridge <= 0):
        raise ValueError(f"{n} equations for 5 coefficients")
    if ridge > 0:
        reg = ridge * n * np.diag([0.0, 1.0, 1.0, 1.0, 1.0])
        coef = np.linalg.solve(a.T @ a + reg, a.T @ delta)
    else:
        coef = np.linalg.lstsq(a, delta, rcond=None)[0]
    after = np.asarray(wrap_pi(delta - a @ coef), float)
    return SwingFit(
        coef, design_condition(psi_raw), n, float(np.sqrt(np.mean(delta**2))), float(np.sqrt(np.mean(after**2)))
    )


SWING_TABLE = diagnostics_type(
    "swing_table",
    (*COEFFICIENT_NAMES, "fitted", "condition", "n", "rms_before", "rms_after", "window_start", "window_end"),
    doc="Heading swing table delta_psi = a + b sin psi + c cos psi + d sin 2psi + e cos 2psi: a..e (rad); "
    "fitted (1 fitted, 0 refused, 2 given or loaded); design condition number; equations; RMS of the "
    "GPS-minus-heading error before and after (rad); window (s).",
)


@dataclass
class _State:
    coefficients: np.ndarray | None = None
    origin: str = ""
    window_start: float = math.nan
    fit_time: float = math.nan  # headings at or after this time are calibrated
    closed: bool = False  # the window has been used (fitted or refused)
    raw: list[float] = field(default_factory=list)
    gps: list[float] = field(default_factory=list)
    fit: SwingFit | None = None
    report: np.ndarray | None = None  # diagnostics row not emitted yet
    report_t: float = math.nan


class HeadingSwing(Calibrator):
    """Raw magnetometer heading + GPS -> calibrated heading (HEADING, the input's source) and one
    ``table`` diagnostics record. Before the table exists the raw heading is passed on, valid per
    ``before_fit``. Counters: ``pairs``, ``pairs_rejected``, ``fit_refused``."""

    name = "heading_swing"
    summary = "five-term heading swing table fitted against GPS course (paper Eq. 13 to 15)"
    params = (
        Param("mode", "str", "fit", choices=("fit", "given"), doc="'fit' against GPS, or 'given' coefficients"),
        Param(
            "coefficients", "floats", [0.0, 0.0, 0.0, 0.0, 0.0], unit="rad", length=5, doc="mode 'given': a, b, c, d, e"
        ),
        Param(
            "window",
            "float",
            5.0,
            unit="s",
            minimum=0.0,
            doc="calibration window length from the first valid GPS course (the paper's 5 s)",
        ),
        Param("min_speed", "float", 2.0, unit="m/s", minimum=0.0, doc="GPS course is used at or above this speed"),
        Param(
            "max_pair_age",
            "float",
            0.5,
            unit="s",
            minimum=0.0,
            doc="the raw heading paired with a GPS record may be at most this old",
        ),
        Param(
            "max_condition",
            "float",
            20.0,
            minimum=1.0,
            doc="refuse a fit whose column-normalised design condition number is larger",
        ),
        Param("ridge", "float", 0.0, minimum=0.0, doc="ridge weight on b..e (0: plain least squares)"),
        Param(
            "before_fit",
            "str",
            "raw",
            choices=("raw", "invalid"),
            doc="before (or without) a table: pass the raw heading valid as it came, or flagged invalid",
        ),
        Param("save", "path", None, nullable=True, io="write", doc="write the coefficients here (JSON) once fitted"),
        Param("load", "path", None, nullable=True, io="read", doc="use the coefficients of this file (overrides mode)"),
    )
    inputs = (
        Port("heading", ("heading",), doc="raw magnetometer heading (tilt_heading)"),
        Port("gps", ("gps",), required=False, doc="GPS course and speed (mode 'fit')"),
    )
    outputs = (
        Port("heading", ("heading",), doc="calibrated heading psi_raw + delta_psi(psi_raw)"),
        Port("table", ("swing_table",), doc="the table, once"),
    )
    record_types = (SWING_TABLE,)

    def __init__(self, params: Mapping[str, Any], ctx: NodeContext) -> None:
        super().__init__(params, ctx)
        self.state = _State()
        self.hold = LatestHold(len(HEADING.fields))
        self.hold_t: float = -math.inf
        path = resolve_path(self, self.p["load"])
        if path is not None:
            coef = np.asarray(load_calibration(path, self.name, ctx.name, _SAVED_UNITS)["coefficients"], float)
            self._set_given(coef, "file", path)
        elif self.p["mode"] == "given":
            self._set_given(np.asarray(self.p["coefficients"], float), "param", "coefficients")

    def _set_given(self, coef: np.ndarray, origin: str, where: str) -> None:
        if coef.shape != (5,) or not np.all(np.isfinite(coef)):
            raise CalibrationError(
                f"{who(self)}: {where} must be 5 finite coefficients a..e (rad), got {coef.tolist()}"
            )
        s = self.state
        s.coefficients, s.origin, s.fit_time, s.closed = coef, origin, -math.inf, True
        s.report = np.concatenate([coef, [2.0, math.nan, 0, math.nan, math.nan, math.nan, math.nan]])

    def _close_window(self) -> None:
        s, p = self.state, self.p
        s.closed = True
        window = f"[{s.window_start:.3f}, {s.fit_time:.3f}) s"
        raw, gps = np.array(s.raw), np.array(s.gps)
        cond = design_condition(raw) if len(raw) else math.inf
        refuse = None
        if len(raw) < 5 and p["ridge"] <= 0:
            refuse = f"{len(raw)} GPS/heading pairs, at least 5 are needed"
        elif p["ridge"] <= 0 and not cond <= p["max_condition"]:
            refuse = f"design condition number {cond:.3g} exceeds max_condition={p['max_condition']:g}"
        elif len(raw) == 0:
            refuse = "no GPS/heading pairs"
        if refuse is None:
            s.fit = fit_swing_table(raw, gps, p["ridge"])
            s.coefficients, s.origin = s.fit.coefficients, "fit"
            f = s.fit
            s.report = np.concatenate(
                [f.coefficients, [1.0, f.condition, f.n, f.rms_before, f.rms_after, s.window_start, s.fit_time]]
            )
            path = resolve_path(self, p["save"])
            if path is not None:
                save_calibration(
                    path,
                    self.name,
                    self.ctx.name,
                    {"coefficients": (f.coefficients, "rad")},
                    info={
                        "condition": f.condition,
                        "n": f.n,
                        "rms_before_rad": f.rms_before,
                        "rms_after_rad": f.rms_after,
                        "window_s": [s.window_start, s.fit_time],
                        "model": "psi_m = psi_raw + a + b sin psi_raw + c cos psi_raw + "
                        "d sin 2 psi_raw + e cos 2 psi_raw",
                    },
                )
        else:
            self.ctx.count("fit_refused")
            spread = math.degrees(float(np.ptp(np.unwrap(raw)))) if len(raw) else 0.0
            self.ctx.warn(
                f"{who(self)}: swing table not fitted over the window {window}: {refuse} (raw headings "
                f"span {spread:.1f} deg). Set 'window' longer so the GPS sees the vehicle in several "
                f"headings (turns), or set 'ridge' > 0, or use mode 'given' / 'load'; the heading "
                f"goes on uncalibrated (before_fit={p['before_fit']!r})",
                s.fit_time,
            )
            s.report = np.concatenate(
                [np.full(5, math.nan), [0.0, cond, len(raw), math.nan, math.nan, s.window_start, s.fit_time]]
            )
        s.report_t = s.fit_time
        s.raw, s.gps = [], []

    def process(self, inputs: Mapping[str, Chunk], t_end: float) -> dict[str, Chunk]:
        s, p = self.state, self.p
        head = inputs.get("heading") or Chunk.empty(HEADING)
        gps = inputs.get("gps")
        if "gps" not in inputs and not s.closed:
            raise CalibrationError(
                f"{who(self)}: mode 'fit' needs the 'gps' input connected; connect it, or use "
                "mode 'given' with coefficients, or 'load' a saved table"
            )
        if not s.closed and gps is not None and len(gps):
            # the latest raw heading at or before each GPS time, including this window's headings
            vals, t_head = self.hold.lookup(head, gps.t)
            course, speed, fix = gps.col("course"), gps.col("speed"), gps.col("valid")
            usable = (fix == 1.0) & (speed >= p["min_speed"]) & np.isfinite(course)
            for k in np.flatnonzero(usable):
                tg = float(gps.t[k])
                if math.isnan(s.window_start):
                    s.window_start, s.fit_time = tg, tg + p["window"]
                if tg >= s.fit_time:
                    break
                raw_ok = vals[k, 1] == 1.0 and np.isfinite(vals[k, 0]) and tg - t_head[k] <= p["max_pair_age"]
                if raw_ok:
                    s.raw.append(float(vals[k, 0]))
                    s.gps.append(float(course[k]))
                self.ctx.count("pairs" if raw_ok else "pairs_rejected")
        else:
            self.hold.lookup(head, np.empty(0))
        # every GPS record before fit_time has arrived once t_end passes it
        if not s.closed and t_end > s.fit_time:
            self._close_window()
        out: dict[str, Chunk] = {}
        if s.report is not None:
            t_rep = s.report_t if math.isfinite(s.report_t) else (float(head.t[0]) if len(head) else math.nan)
            if math.isfinite(t_rep):
                out["table"] = Chunk(SWING_TABLE, np.array([t_rep]), s.report[None, :])
                s.report = None
        if len(head):
            psi = head.col("heading")
            valid = head.col("valid").copy()
            calibrated = psi.copy()
            if s.coefficients is not None:
                use = head.t >= s.fit_time
                calibrated[use] = apply_swing(s.coefficients, psi[use])
            else:
                use = np.zeros(len(head), bool)
            if p["before_fit"] == "invalid":
                valid[~use] = 0.0
            out["heading"] = Chunk(HEADING, head.t.copy(), np.column_stack([calibrated, valid, head.col("source")]))
        return out

    def finish(self) -> dict[str, Chunk]:
        if not self.state.closed:
            self.ctx.warn(
                f"{who(self)}: the run ended before the swing calibration window closed"
                + (
                    ""
                    if math.isfinite(self.state.window_start)
                    else f" (no GPS record with a valid fix and speed >= {self.p['min_speed']:g} m/s)"
                )
                + "; the heading was not calibrated"
            )
        return {}

    def state_metadata(self) -> dict[str, Any]:
        s = self.state
        md: dict[str, Any] = {"calibrated": s.coefficients is not None, "origin": s.origin}
        if s.coefficients is not None:
            md["coefficients_rad"] = dict(zip(COEFFICIENT_NAMES, map(float, s.coefficients)))
        if s.fit is not None:
            md.update(
                condition=s.fit.condition,
                n=s.fit.n,
                rms_before_rad=s.fit.rms_before,
                rms_after_rad=s.fit.rms_after,
                window_s=[s.window_start, s.fit_time],
            )
        return md
