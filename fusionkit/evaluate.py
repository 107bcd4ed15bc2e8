"""Judging attitude estimators against a reference: alignment, error statistics, BROAD metrics, tables.

Definitions used throughout (stated once, here, and repeated in every table):

- **Error = estimate minus reference.** Roll and heading errors are wrapped to (-180, 180] deg (so an
  estimate of 179 deg against a reference of -179 deg is an error of -2 deg); pitch lies in
  [-90, 90] deg and needs no wrap.
- **Time alignment.** The reference is interpolated onto the estimate's timestamps through its
  quaternion (slerp of the sign-aligned neighbours, then converted to ZYX Euler angles), never through
  its heading angle, so nothing is interpolated across the +-180 deg wrap. A reference row with a NaN,
  and an interval between reference samples longer than ``gap_factor`` times the reference's median
  interval, are *masked*: estimate samples that fall there are left out, not interpolated across.
  Estimate rows with a NaN are left out too.
- **Statistics per angle**, in degrees: MV (mean value of the error), SD (standard deviation of the
  error about MV, population form ``ddof=0``, so that ``RMSE**2 == MV**2 + SD**2`` exactly), RMSE and
  the maximum absolute error, over the samples of a time window. This is the layout of the BPLPO
  paper's Tables 3 and 4 (MV and SD), extended by RMSE and max.
- **Windows** are given in seconds relative to the first sample of the reference stream
  (``"60:"`` skips the first 60 s, e.g. the alignment period; ``"A:B"`` is ``A <= t - t0 < B``).
- **Rotation-distance errors** (BROAD's metrics, Laidig et al., Data 6(7):72, 2021), exactly as the
  dataset defines them: total, heading and inclination angle of ``q_est * inv(q_ref)``, see
  :func:`broad_angles` and :func:`broad_metrics`. They are computed for every estimator on every source
  with a reference: over the samples the movement channel marks as moving when the log has one (BROAD),
  over every aligned sample of the window otherwise. Unlike Euler-angle errors they stay meaningful
  near pitch +-90 deg.
- **Gimbal lock.** Within :data:`GIMBAL_LOCK_MARGIN_DEG` of pitch +-90 deg roll and heading are
  ill-defined (a 1 deg rotation error can move them by 1 / cos(pitch) deg or more, and a reference at
  pitch 90 may read roll 180 / heading -150 for the attitude an estimator reports as roll 0 /
  heading 30). Euler rows of a window whose reference comes that close are marked, with the share of
  samples concerned; judge those by the rotation-distance errors.

The pure functions here take numpy arrays and :class:`~fusionkit.records.Chunk` objects; reading a log
is :func:`evaluate_run`. Writing files and the ``fusionkit eval`` command live in
:mod:`fusionkit.report`, which imports this module (never the other way round).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from .errors import FusionkitError
from .math.rotations import quat_conj, quat_mul, quat_normalize, quat_to_euler, wrap_pi
from .records import Chunk

ANGLES = ("roll", "pitch", "heading")
QUAT_COLUMNS = ("qw", "qx", "qy", "qz")
ERROR_DEFINITION = (
    "error = estimate - reference, deg; roll and heading errors wrapped to (-180, 180]; SD about the mean (ddof=0)"
)


class EvaluationError(FusionkitError, ValueError):
    """A run that cannot be evaluated as asked (no reference, a bad window); the CLI prints it plainly."""


GIMBAL_LOCK_MARGIN_DEG = 5.0
"""A reference pitch within this of +-90 deg marks a window's Euler rows: there roll and heading errors are
amplified by at least 1 / cos(85 deg) = 11.5 and mean little."""

DEFAULT_GAP_FACTOR = 3.0
"""A reference interval longer than this many median intervals is a gap: nothing is interpolated across it."""


# ---------------------------------------------------------------------------------------------- windows


@dataclass(frozen=True)
class Window:
    """A time window ``start <= t - t0 < stop``, s, relative to the reference's first sample ``t0``."""

    start: float = 0.0
    stop: float = math.inf

    def __post_init__(self) -> None:
        if not (self.stop > self.start):
            raise EvaluationError(f"window {self.label}: its end must be after its start")

    @property
    def label(self) -> str:
        """The window as written on the command line, e.g. "60:" or "0:55"."""

        def fmt(x: float) -> str:
            return "" if math.isinf(x) else f"{x:g}"

        return f"{fmt(self.start) if self.start != 0.0 else '0'}:{fmt(self.stop)}"

    def contains(self, t_rel: np.ndarray) -> np.ndarray:
        """Boolean mask of the relative times inside the window."""
        t_rel = np.asarray(t_rel, float)
        return (t_rel >= self.start) & (t_rel < self.stop)


WHOLE_RUN = Window()


def parse_window(text: str | Window) -> Window:
    """A :class:`Window` from "A:B", "A:" or ":B" (seconds after the reference's first sample)."""
    if isinstance(text, Window):
        return text
    parts = str(text).strip().split(":")
    if len(parts) != 2:
        raise EvaluationError(
            f"window {text!r}: write START:STOP in seconds, e.g. '60:' or '0:55' (either may be empty)"
        )
    try:
        start = float(parts[0]) if parts[0].strip() else 0.0
        stop = float(parts[1]) if parts[1].strip() else math.inf
    except ValueError:
        raise EvaluationError(
            f"window {text!r}: START and STOP must be numbers of seconds, e.g. '60:' or '0:55'"
        ) from None
    return Window(start, stop)


def parse_windows(windows: str | Window | Iterable[str | Window] | None) -> tuple[Window, ...]:
    """Windows from None (the whole run), one spec, or several (each "A:B" or a :class:`Window`)."""
    if windows is None:
        return (WHOLE_RUN,)
    if isinstance(windows, (str, Window)):
        windows = [windows]
    out = tuple(parse_window(w) for w in windows)
    return out or (WHOLE_RUN,)


# ------------------------------------------------------------------------------------------- statistics


@dataclass(frozen=True)
class AngleStats:
    """Statistics of one angle's error over ``n`` samples, deg (NaN when ``n == 0``)."""

    mv_deg: float
    sd_deg: float
    rmse_deg: float
    max_abs_deg: float
    n: int

    def to_dict(self) -> dict[str, float]:
        return {
            "mv_deg": self.mv_deg,
            "sd_deg": self.sd_deg,
            "rmse_deg": self.rmse_deg,
            "max_abs_deg": self.max_abs_deg,
            "n": self.n,
        }


def angle_stats(error_rad: np.ndarray) -> AngleStats:
    """MV, SD (ddof=0), RMSE and max |error| of an error series in rad, returned in deg; NaNs are ignored."""
    e = np.degrees(np.asarray(error_rad, float).reshape(-1))
    e = e[np.isfinite(e)]
    if e.size == 0:
        nan = float("nan")
        return AngleStats(nan, nan, nan, nan, 0)
    mv = float(np.mean(e))
    return AngleStats(mv, float(np.std(e)), float(np.sqrt(np.mean(e * e))), float(np.max(np.abs(e))), int(e.size))


def attitude_errors(estimate_euler: np.ndarray, reference_euler: np.ndarray) -> np.ndarray:
    """Estimate minus reference of (roll, pitch, heading), rad, shape (n, 3); roll and heading wrapped to (-pi, pi]."""
    est = np.asarray(estimate_euler, float).reshape(-1, 3)
    ref = np.asarray(reference_euler, float).reshape(-1, 3)
    err = est - ref
    # roll and heading live on the circle; pitch is confined to [-pi/2, pi/2], a plain difference
    err[:, 0] = wrap_pi(err[:, 0])
    err[:, 2] = wrap_pi(err[:, 2])
    return err


# -------------------------------------------------------------------------------------------- alignment


def median_interval(t: np.ndarray) -> float:
    """The median interval between consecutive timestamps, s (NaN with fewer than two)."""
    t = np.asarray(t, float)
    return float(np.median(np.diff(t))) if t.size >= 2 else float("nan")


def slerp(q0: np.ndarray, q1: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Spherical interpolation from q0 (u=0) to q1 (u=1), shapes (n, 4), (n, 4), (n,); unit results.

    q1 is first sign-aligned with q0 (q and -q are one rotation), so the shorter arc is taken; nearly
    equal quaternions fall back to normalised linear interpolation, which is exact to rounding there.
    """
    q0 = quat_normalize(np.asarray(q0, float))
    q1 = quat_normalize(np.asarray(q1, float))
    u = np.asarray(u, float)[:, None]
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_theta = np.sin(theta)
    small = sin_theta < 1e-9
    safe = np.where(small, 1.0, sin_theta)
    w0 = np.where(small, 1.0 - u, np.sin((1.0 - u) * theta) / safe)
    w1 = np.where(small, u, np.sin(u * theta) / safe)
    return quat_normalize(w0 * q0 + w1 * q1)


@dataclass(frozen=True)
class AlignedReference:
    """The reference at the query times: quaternions (n, 4) and where they are valid (n,); invalid rows are NaN."""

    q: np.ndarray
    valid: np.ndarray


def align_reference(
    t_ref: np.ndarray, q_ref: np.ndarray, t_query: np.ndarray, gap_factor: float = DEFAULT_GAP_FACTOR
) -> AlignedReference:
    """Interpolate reference quaternions onto ``t_query`` by slerp, masking NaN rows, gaps and the outside.

    A query time equal to a reference timestamp (within a millionth of the median interval) takes that
    row as it is. Otherwise it lies between two reference rows, and is valid only if both rows are finite
    and their interval is at most ``gap_factor`` times the median reference interval; query times before
    the first or after the last reference sample are invalid. Nothing is extrapolated.
    """
    t_ref = np.asarray(t_ref, float).reshape(-1)
    q_ref = np.asarray(q_ref, float).reshape(-1, 4)
    t_query = np.asarray(t_query, float).reshape(-1)
    n = t_query.size
    out = np.full((n, 4), np.nan)
    valid = np.zeros(n, bool)
    if t_ref.size == 0 or n == 0:
        return AlignedReference(out, valid)
    finite_row = np.all(np.isfinite(q_ref), axis=1) & np.isfinite(t_ref)
    dt_med = median_interval(t_ref)
    tol = 1e-6 * dt_med if np.isfinite(dt_med) and dt_med > 0 else 0.0

    # i: the last reference row at or before each query time
    i = np.searchsorted(t_ref, t_query, side="right") - 1
    inside = (i >= 0) & np.isfinite(t_query)
    ic = np.clip(i, 0, t_ref.size - 1)
    exact_lo = inside & (np.abs(t_query - t_ref[ic]) <= tol)
    inext = np.clip(i + 1, 0, t_ref.size - 1)
    exact_hi = (i + 1 < t_ref.size) & (np.abs(t_ref[inext] - t_query) <= tol) & ~exact_lo
    exact = exact_lo | exact_hi
    row = np.where(exact_lo, ic, inext)
    ok_exact = exact & finite_row[row]
    out[ok_exact] = quat_normalize(q_ref[row[ok_exact]])
    valid[ok_exact] = True

    between = inside & ~exact & (i + 1 < t_ref.size)
    if np.any(between):
        lo, hi = ic[between], inext[between]
        span = t_ref[hi] - t_ref[lo]
        ok = finite_row[lo] & finite_row[hi] & (span <= gap_factor * dt_med) & (span > 0)
        idx = np.flatnonzero(between)[ok]
        lo, hi, span = lo[ok], hi[ok], span[ok]
        u = (t_query[idx] - t_ref[lo]) / span
        out[idx] = slerp(q_ref[lo], q_ref[hi], u)
        valid[idx] = True
    return AlignedReference(out, valid)


def align_previous(t_src: np.ndarray, values: np.ndarray, t_query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The most recent source value at or before each query time (zero-order hold); ``(values, valid)``.

    Used for flags such as BROAD's movement mask. Query times before the first source sample are invalid
    (their value is NaN).
    """
    t_src = np.asarray(t_src, float).reshape(-1)
    v = np.asarray(values, float)
    t_query = np.asarray(t_query, float).reshape(-1)
    i = np.searchsorted(t_src, t_query, side="right") - 1
    valid = i >= 0
    out = np.full((t_query.size,) + v.shape[1:], np.nan)
    out[valid] = v[i[valid]]
    return out, valid


# ------------------------------------------------------------------------------------------------ BROAD


@dataclass(frozen=True)
class BroadAngles:
    """The BROAD error angles per sample, rad, each shape (n,)."""

    total: np.ndarray
    heading: np.ndarray
    inclination: np.ndarray


def broad_angles(q_est: np.ndarray, q_ref: np.ndarray) -> BroadAngles:
    """BROAD's error angles of estimated against reference orientations, rad.

    Exactly as the BROAD dataset defines them: ``q_err = q_est * inv(q_ref)``, total error
    ``2 acos|w|``, heading error ``2 atan(|z / w|)``, inclination error ``2 acos(sqrt(w^2 + z^2))``,
    with (w, x, y, z) the components of the normalised ``q_err``.

    In fusionkit both quaternions are the body (FRD) frame relative to NED, while BROAD's are the
    sensor frame relative to ENU. The angles are the same either way: with the conversions
    ``q' = C q S`` (C: ENU to NED, S: sensor to FRD, the same for estimate and reference),
    ``q_est' inv(q_ref') = C q_err inv(C)``: S cancels, and conjugation by C rotates the error's axis
    by C, which maps the vertical axis to itself up to sign (Up -> Down), so |w|, |z| and
    ``w^2 + z^2`` are unchanged.

    The heading error is computed as ``2 atan2(|z|, |w|)``, equal to BROAD's ``2 atan(|z/w|)`` except
    at w = z = 0 (a half turn about a horizontal axis), where BROAD's division gives NaN and this gives 0.
    """
    q_err = quat_normalize(quat_mul(quat_normalize(q_est), quat_conj(quat_normalize(q_ref))))
    w, z = q_err[..., 0], q_err[..., 3]
    total = 2.0 * np.arccos(np.clip(np.abs(w), 0.0, 1.0))
    # arctan2(|z|, |w|) is atan(|z/w|) without the division by zero at w = 0
    heading = 2.0 * np.arctan2(np.abs(z), np.abs(w))
    inclination = 2.0 * np.arccos(np.clip(np.sqrt(w * w + z * z), 0.0, 1.0))
    return BroadAngles(total, heading, inclination)


@dataclass(frozen=True)
class BroadMetrics:
    """BROAD's RMSE of the total, heading and inclination errors over the movement samples, deg."""

    total_rmse_deg: float
    heading_rmse_deg: float
    inclination_rmse_deg: float
    n: int

    def to_dict(self) -> dict[str, float]:
        return {
            "total_rmse_deg": self.total_rmse_deg,
            "heading_rmse_deg": self.heading_rmse_deg,
            "inclination_rmse_deg": self.inclination_rmse_deg,
            "n": self.n,
        }


def _rmse_deg(x_rad: np.ndarray) -> float:
    return float(np.degrees(np.sqrt(np.mean(x_rad * x_rad)))) if x_rad.size else float("nan")


def broad_metrics(q_est: np.ndarray, q_ref: np.ndarray, moving: np.ndarray | None = None) -> BroadMetrics:
    """RMSE (deg) of :func:`broad_angles` over the samples where ``moving`` is true; NaN rows are ignored.

    ``moving`` None means every sample counts. As in BROAD, a row with a NaN in either quaternion
    (e.g. occluded markers) is left out.
    """
    q_est = np.asarray(q_est, float).reshape(-1, 4)
    q_ref = np.asarray(q_ref, float).reshape(-1, 4)
    keep = np.all(np.isfinite(q_est), axis=1) & np.all(np.isfinite(q_ref), axis=1)
    if moving is not None:
        m = np.asarray(moving, float).reshape(-1)
        keep &= np.isfinite(m) & (m > 0.5)
    if not np.any(keep):
        nan = float("nan")
        return BroadMetrics(nan, nan, nan, 0)
    a = broad_angles(q_est[keep], q_ref[keep])
    return BroadMetrics(_rmse_deg(a.total), _rmse_deg(a.heading), _rmse_deg(a.inclination), int(keep.sum()))


# ------------------------------------------------------------------------------ estimator vs reference


@dataclass(frozen=True)
class AttitudeComparison:
    """One estimator's attitude against the reference, at the estimate's timestamps.

    t: (n,) s; estimate, reference: (n, 3) roll, pitch, heading, rad; error: (n, 3) rad (estimate minus
    reference, wrapped); q_est, q_ref: (n, 4); valid: (n,) where both are usable; moving: (n,) movement
    flag held from the movement channel, or None when the log has none.
    """

    name: str
    topic: str
    t: np.ndarray
    estimate: np.ndarray
    reference: np.ndarray
    error: np.ndarray
    q_est: np.ndarray
    q_ref: np.ndarray
    valid: np.ndarray
    moving: np.ndarray | None = None


def compare_attitude(
    estimate: Chunk,
    reference: Chunk,
    name: str = "",
    topic: str = "",
    movement: Chunk | None = None,
    gap_factor: float = DEFAULT_GAP_FACTOR,
) -> AttitudeComparison:
    """Align the reference (and the movement flag) onto the estimate's timestamps and form the errors.

    The estimate's own roll, pitch and heading fields are judged (they are what an estimator reports);
    the reference's angles are taken from its interpolated quaternion.
    """
    for chunk, role in ((estimate, "estimate"), (reference, "reference")):
        if chunk.rtype.name != "attitude":
            raise EvaluationError(f"{role} {topic or name!r} has record type {chunk.rtype.name!r}, expected 'attitude'")
    t = estimate.t
    est_euler = estimate.cols(*ANGLES)
    q_est = estimate.cols(*QUAT_COLUMNS)
    aligned = align_reference(reference.t, reference.cols(*QUAT_COLUMNS), t, gap_factor)
    ref_euler = np.full((t.size, 3), np.nan)
    if np.any(aligned.valid):
        ref_euler[aligned.valid] = quat_to_euler(aligned.q[aligned.valid])
    valid = aligned.valid & np.all(np.isfinite(est_euler), axis=1)
    err = attitude_errors(est_euler, ref_euler)
    err[~valid] = np.nan
    moving = None
    if movement is not None:
        held, ok = align_previous(movement.t, movement.col("moving"), t)
        moving = np.where(ok, held > 0.5, False)
    return AttitudeComparison(name, topic, t, est_euler, ref_euler, err, q_est, aligned.q, valid, moving)


@dataclass(frozen=True)
class EstimatorStats:
    """One estimator's error statistics over one window (deg).

    broad: the rotation-distance errors (BROAD's definitions; over the movement samples when the log has
    a movement channel, else over every aligned sample). gimbal_lock: the share (0 to 1) of the window's
    aligned samples whose reference pitch is within :data:`GIMBAL_LOCK_MARGIN_DEG` of +-90 deg.
    """

    estimator: str
    topic: str
    window: Window
    roll: AngleStats
    pitch: AngleStats
    heading: AngleStats
    broad: BroadMetrics | None = None
    gimbal_lock: float = 0.0

    @property
    def near_gimbal_lock(self) -> bool:
        """True when any reference sample of the window is within the gimbal-lock margin."""
        return self.gimbal_lock > 0.0

    def angle(self, name: str) -> AngleStats:
        return {"roll": self.roll, "pitch": self.pitch, "heading": self.heading}[name]

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"estimator": self.estimator, "topic": self.topic, "window": self.window.label}
        for a in ANGLES:
            d[a] = self.angle(a).to_dict()
        d["broad"] = None if self.broad is None else self.broad.to_dict()
        d["gimbal_lock_fraction"] = self.gimbal_lock
        return d


def window_stats(cmp: AttitudeComparison, window: Window = WHOLE_RUN, t0: float = 0.0) -> EstimatorStats:
    """The statistics of a comparison over the samples with ``window.start <= t - t0 < window.stop``."""
    in_win = window.contains(cmp.t - t0)
    sel = cmp.valid & in_win
    per = [angle_stats(cmp.error[sel, k]) for k in range(3)]
    if cmp.moving is not None:
        broad = broad_metrics(cmp.q_est[in_win], cmp.q_ref[in_win], cmp.moving[in_win])
    else:
        broad = broad_metrics(cmp.q_est[sel], cmp.q_ref[sel])
    return EstimatorStats(
        cmp.name, cmp.topic, window, per[0], per[1], per[2], broad, gimbal_lock_fraction(cmp.reference[sel, 1])
    )


def gimbal_lock_fraction(pitch_rad: np.ndarray, margin_deg: float = GIMBAL_LOCK_MARGIN_DEG) -> float:
    """The share of pitch samples (rad) within ``margin_deg`` of +-90 deg; 0 for no samples."""
    pitch_rad = np.asarray(pitch_rad, float)
    if not pitch_rad.size:
        return 0.0
    return float(np.mean(np.abs(pitch_rad) > math.radians(90.0 - margin_deg)))


# --------------------------------------------------------------------------------------- finding roles


def topic_parts(topic: str) -> tuple[str, str]:
    """("node", "port") of a topic "/node/port" (a port may itself contain '/')."""
    parts = topic.strip("/").split("/", 1)
    return (parts[0], parts[1]) if len(parts) == 2 else (parts[0], "")


@dataclass(frozen=True)
class StreamRoles:
    """Which channels of a log play which part: the reference, the estimators (name -> topic), movement."""

    reference: str
    estimators: dict[str, str]
    movement: str | None = None


def source_nodes(graph: Mapping[str, Any] | None) -> set[str]:
    """Names of the graph's source nodes: those with no inputs."""
    if not graph:
        return set()
    return {name for name, node in (graph.get("nodes") or {}).items() if not (node or {}).get("inputs")}


def find_roles(
    streams: Mapping[str, Chunk], graph: Mapping[str, Any] | None = None, reference_topic: str | None = None
) -> StreamRoles:
    """Find the reference (port "reference"), the estimator attitudes and the movement channel of a log.

    Estimators are the "attitude" channels of nodes that are not sources (per the graph as run; without
    a graph, every attitude channel that is not a reference). An estimator is named after its node, or
    "node/port" when a node gives more than one attitude channel.
    """
    attitude = {tp: c for tp, c in streams.items() if c.rtype.name == "attitude"}
    if reference_topic is None:
        refs = sorted(tp for tp in attitude if topic_parts(tp)[1] == "reference")
        if not refs:
            raise EvaluationError(
                f"no reference: the log has no attitude channel on a port named 'reference' "
                f"(attitude channels: {', '.join(sorted(attitude)) or 'none'})"
            )
        if len(refs) > 1:
            raise EvaluationError(f"several reference channels ({', '.join(refs)}); choose one with reference_topic")
        reference_topic = refs[0]
    elif reference_topic not in attitude:
        raise EvaluationError(f"reference {reference_topic!r} is not an attitude channel of the log")
    sources = source_nodes(graph)
    candidates = sorted(
        tp
        for tp in attitude
        if tp != reference_topic and topic_parts(tp)[1] != "reference" and topic_parts(tp)[0] not in sources
    )
    per_node: dict[str, int] = {}
    for tp in candidates:
        per_node[topic_parts(tp)[0]] = per_node.get(topic_parts(tp)[0], 0) + 1
    estimators = {}
    for tp in candidates:
        node, port = topic_parts(tp)
        estimators[node if per_node[node] == 1 else f"{node}/{port}"] = tp
    ref_node = topic_parts(reference_topic)[0]
    moves = sorted(tp for tp, c in streams.items() if topic_parts(tp)[1] == "movement" and "moving" in c.rtype.columns)
    # prefer the movement flag of the source that also gives the reference
    moves.sort(key=lambda tp: topic_parts(tp)[0] != ref_node)
    return StreamRoles(reference_topic, estimators, moves[0] if moves else None)


# ------------------------------------------------------------------------------------------ evaluation


@dataclass
class EvalResult:
    """The evaluation of one run: statistics per window and estimator, and the aligned series behind them.

    t0: the reference's first timestamp, s (windows are relative to it); stats: one
    :class:`EstimatorStats` per (window, estimator); comparisons: the aligned series per estimator (for
    plots); streams: the log's channels (for the trajectory plot); files: what was written; notes:
    things the reader should know (a skipped plot, an empty window).
    """

    run_path: str | None
    reference_topic: str
    movement_topic: str | None
    t0: float
    windows: tuple[Window, ...]
    stats: list[EstimatorStats]
    comparisons: dict[str, AttitudeComparison] = field(default_factory=dict, repr=False)
    streams: Mapping[str, Chunk] | None = field(default=None, repr=False)
    files: list[Path] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def for_window(self, window: Window) -> list[EstimatorStats]:
        return [s for s in self.stats if s.window == window]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary (no per-sample arrays)."""
        return {
            "run": self.run_path,
            "error_definition": ERROR_DEFINITION,
            "reference": self.reference_topic,
            "movement": self.movement_topic,
            "t0": self.t0,
            "windows": [w.label for w in self.windows],
            "estimators": {name: c.topic for name, c in self.comparisons.items()},
            "stats": [s.to_dict() for s in self.stats],
            "notes": list(self.notes),
        }

    def metrics(self) -> dict[str, Any]:
        """Nested metrics {window: {estimator: {angle: AngleStats dict, "broad": ... }}} for batch runs."""
        out: dict[str, Any] = {}
        for s in self.stats:
            d: dict[str, Any] = {a: s.angle(a).to_dict() for a in ANGLES}
            if s.broad is not None:
                d["broad"] = s.broad.to_dict()
            d["gimbal_lock_fraction"] = s.gimbal_lock
            out.setdefault(s.window.label, {})[s.estimator] = d
        return out


def evaluate_streams(
    streams: Mapping[str, Chunk],
    graph: Mapping[str, Any] | None = None,
    windows: str | Window | Iterable[str | Window] | None = None,
    gap_factor: float = DEFAULT_GAP_FACTOR,
    reference_topic: str | None = None,
    run_path: str | None = None,
) -> EvalResult:
    """Evaluate every estimator of a set of streams (topic -> Chunk) against the reference."""
    wins = parse_windows(windows)
    roles = find_roles(streams, graph, reference_topic)
    ref = streams[roles.reference]
    finite_t = ref.t[np.isfinite(ref.t)]
    t0 = float(finite_t[0]) if finite_t.size else 0.0
    movement = streams[roles.movement] if roles.movement else None
    notes: list[str] = []
    if not roles.estimators:
        notes.append("no estimator attitude channel in the log")
    comparisons = {
        name: compare_attitude(streams[tp], ref, name, tp, movement, gap_factor)
        for name, tp in roles.estimators.items()
    }
    stats = []
    for w in wins:
        for name, cmp in comparisons.items():
            s = window_stats(cmp, w, t0)
            if s.roll.n == 0:
                notes.append(f"window {w.label}: {name} has no sample aligned with the reference")
            stats.append(s)
    return EvalResult(run_path, roles.reference, roles.movement, t0, wins, stats, comparisons, streams, notes=notes)


def evaluate_run(
    run_path: str | Path,
    windows: str | Window | Iterable[str | Window] | None = None,
    gap_factor: float | None = None,
    reference_topic: str | None = None,
) -> EvalResult:
    """Read an MCAP run log (``fusionkit.log``) and evaluate it with :func:`evaluate_streams`.

    Settings not given here are taken from the graph's optional ``evaluate:`` section as logged
    (``windows``: a spec or list of specs, ``reference``: a topic, ``gap_factor``: a number), else the
    defaults (whole run, the one "reference" port, :data:`DEFAULT_GAP_FACTOR`).
    """
    from .log import META_RUN, read_log, run_status  # imported here: the log reader is only needed for a file

    notes = []
    # one pass over the file for streams and metadata
    contents = read_log(str(run_path))
    streams, graph = contents.streams, (contents.metadata.get(META_RUN) or {}).get("graph")
    if contents.status != "ok":
        notes.append(f"{run_status(contents)}; evaluated what the log holds")
    elif contents.truncated:
        notes.append("the log was cut short (the run did not end); evaluated up to its last complete record")
    if not graph:  # a log without the graph is still evaluable, with fewer hints
        notes.append("the log has no graph metadata; every non-reference attitude channel counts as an estimator")
    settings = (graph or {}).get("evaluate") or {}
    if not isinstance(settings, Mapping):
        notes.append(f"the graph's evaluate section is not a mapping ({settings!r}); ignored")
        settings = {}
    if windows is None and settings.get("windows"):
        windows = settings["windows"]
        notes.append(f"windows from the graph's evaluate section: {windows}")
    gap = float(settings.get("gap_factor", DEFAULT_GAP_FACTOR)) if gap_factor is None else gap_factor
    ref = reference_topic or settings.get("reference")
    result = evaluate_streams(streams, graph, windows, gap, ref, run_path=str(run_path))
    result.notes[:0] = notes
    return result


# ---------------------------------------------------------------------------------------------- tables


def _fmt(x: float, digits: int = 2) -> str:
    if x is None or not np.isfinite(x):
        return "nan"
    # adding 0.0 after rounding turns -0.0 into 0.0, so a tiny negative error does not print as "-0.00"
    return f"{round(float(x), digits) + 0.0:.{digits}f}"


GIMBAL_MARK = "(gimbal lock)"


def _angle_label(a: str, stats: Sequence[EstimatorStats]) -> str:
    """The angle's row label, marked for roll and heading when the reference came near gimbal lock."""
    if a != "pitch" and any(s.near_gimbal_lock for s in stats):
        return f"{a} {GIMBAL_MARK}"
    return a


def gimbal_lock_note(stats: Sequence[EstimatorStats]) -> str:
    """A sentence for the reader when the window's reference came near pitch +-90 deg; "" otherwise."""
    share = max((s.gimbal_lock for s in stats), default=0.0)
    if share <= 0.0:
        return ""
    return (
        f"{GIMBAL_MARK}: the reference pitch is within {GIMBAL_LOCK_MARGIN_DEG:g} deg of +-90 deg on "
        f"{100.0 * share:.1f} % of this window's samples, where roll and heading are ill-defined: their "
        "Euler errors there mean little; judge by the rotation-distance errors."
    )


def table3_markdown(stats: Sequence[EstimatorStats], digits: int = 2) -> str:
    """The paper's Table 3/4 layout: rows roll, pitch, heading; an MV and SD column pair per estimator (deg).

    Roll and heading rows are marked when the reference came near gimbal lock (:func:`gimbal_lock_note`)."""
    names = [s.estimator for s in stats]
    head = "| angle | " + " | ".join(f"{n} MV (deg) | {n} SD (deg)" for n in names) + " |"
    sep = "|---|" + "---:|---:|" * len(names)
    rows = [head, sep]
    for a in ANGLES:
        cells = []
        for s in stats:
            st = s.angle(a)
            cells += [_fmt(st.mv_deg, digits), _fmt(st.sd_deg, digits)]
        rows.append(f"| {_angle_label(a, stats)} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def detail_markdown(stats: Sequence[EstimatorStats], digits: int = 2) -> str:
    """One row per estimator and angle: MV, SD, RMSE, max |error| (deg) and the sample count."""
    rows = [
        "| estimator | angle | MV (deg) | SD (deg) | RMSE (deg) | max abs (deg) | n |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for s in stats:
        for a in ANGLES:
            st = s.angle(a)
            rows.append(
                f"| {s.estimator} | {_angle_label(a, [s])} | {_fmt(st.mv_deg, digits)} | {_fmt(st.sd_deg, digits)} | "
                f"{_fmt(st.rmse_deg, digits)} | {_fmt(st.max_abs_deg, digits)} | {st.n} |"
            )
    return "\n".join(rows)


def broad_markdown(stats: Sequence[EstimatorStats], digits: int = 2) -> str:
    """RMSE of the rotation-distance errors (BROAD's total, heading, inclination) per estimator (deg)."""
    with_broad = [s for s in stats if s.broad is not None]
    if not with_broad:
        return ""
    rows = [
        "| estimator | total RMSE (deg) | heading RMSE (deg) | inclination RMSE (deg) | n |",
        "|---|---:|---:|---:|---:|",
    ]
    for s in with_broad:
        b = s.broad
        rows.append(
            f"| {s.estimator} | {_fmt(b.total_rmse_deg, digits)} | {_fmt(b.heading_rmse_deg, digits)} | "
            f"{_fmt(b.inclination_rmse_deg, digits)} | {b.n} |"
        )
    return "\n".join(rows)


def result_markdown(result: EvalResult) -> str:
    """The whole evaluation as Markdown: per window, Table 3 layout, details and rotation-distance errors."""
    parts = [
        f"# Attitude errors{f' of {result.run_path}' if result.run_path else ''}",
        "",
        f"Reference: `{result.reference_topic}`. {ERROR_DEFINITION}. Windows in s after the reference's "
        f"first sample (t0 = {result.t0:.3f} s).",
    ]
    for w in result.windows:
        stats = result.for_window(w)
        parts += ["", f"## Window {w.label} s", "", table3_markdown(stats), "", detail_markdown(stats)]
        note = gimbal_lock_note(stats)
        if note:
            parts += ["", note]
        b = broad_markdown(stats)
        if b:
            over = (
                f"the samples the movement channel `{result.movement_topic}` marks as moving"
                if result.movement_topic
                else "every aligned sample of the window"
            )
            parts += ["", f"Rotation-distance errors (BROAD's definitions, over {over}):", "", b]
    if result.notes:
        parts += ["", "Notes:", ""] + [f"- {n}" for n in result.notes]
    return "\n".join(parts) + "\n"


def stats_rows(stats: Iterable[EstimatorStats]) -> list[dict[str, Any]]:
    """Long-format rows (one per window, estimator and angle; BROAD metrics as angles total/inclination)."""
    rows = []
    for s in stats:
        for a in ANGLES:
            st = s.angle(a)
            rows.append(
                {
                    "window": s.window.label,
                    "estimator": s.estimator,
                    "metric": "error",
                    "angle": a,
                    "mv_deg": st.mv_deg,
                    "sd_deg": st.sd_deg,
                    "rmse_deg": st.rmse_deg,
                    "max_abs_deg": st.max_abs_deg,
                    "n": st.n,
                    "gimbal_lock_fraction": s.gimbal_lock,
                }
            )
        if s.broad is not None:
            for a, v in (
                ("total", s.broad.total_rmse_deg),
                ("heading", s.broad.heading_rmse_deg),
                ("inclination", s.broad.inclination_rmse_deg),
            ):
                rows.append(
                    {
                        "window": s.window.label,
                        "estimator": s.estimator,
                        "metric": "broad",
                        "angle": a,
                        "mv_deg": None,
                        "sd_deg": None,
                        "rmse_deg": v,
                        "max_abs_deg": None,
                        "n": s.broad.n,
                        "gimbal_lock_fraction": None,
                    }
                )
    return rows


STATS_COLUMNS = (
    "window",
    "estimator",
    "metric",
    "angle",
    "mv_deg",
    "sd_deg",
    "rmse_deg",
    "max_abs_deg",
    "n",
    "gimbal_lock_fraction",
)
