"""The bad-record policy every source applies at its edge.

Real recordings have NaN samples, gaps, duplicated and backward timestamps. Nothing is dropped silently:
a source calls :func:`sanitize` on each stream with its configured policy, and every record it removes
or repairs is counted in the node's counters (and so in the run summary and the log's metadata).

Policies:
- ``drop``: remove NaN rows, and rows whose timestamp is not after the previous one.
- ``hold``: replace a NaN value by the last finite value of that column (rows before the first finite
  value are dropped); non-increasing timestamps are still dropped, since no value can repair them.
- ``fail``: raise :class:`BadRecordError` at the first bad record, naming the stream, time and row.
Gaps (an interval longer than ``gap_factor`` times the median interval) are counted and warned about
under every policy; they are never filled in. Rows dropped for non-increasing time get one warning line
with the size of the largest backward jump.

Plausibility limits (:data:`PLAUSIBLE`): a finite value beyond what any sensor of that record type can
report (a gyro at 1e300 rad/s) is a bad record like NaN: counted as ``<stream>.implausible``, warned
about, and dropped, held or failed on by the policy. The limits are deliberately far beyond real sensors'
full-scale ranges, so they only catch corrupt data, never a fast but real motion.
"""

from __future__ import annotations

import math

import numpy as np

from .node import NodeContext
from .records import Chunk

POLICIES = ("drop", "hold", "fail")

PLAUSIBLE: dict[str, tuple[tuple[int, ...], float, str]] = {
    # record type: (value columns checked, largest plausible |value|, unit); see docs/reliability.md
    "gyro": ((0, 1, 2), 200.0, "rad/s"),  # 11,500 deg/s: about three times a 4,000 deg/s MEMS full scale
    "accel": ((0, 1, 2), 5000.0, "m/s^2"),  # about 510 g: above the 200 g of high-g MEMS accelerometers
    "mag": ((0, 1, 2), 10000.0, "uT"),  # 100 gauss; the Earth's field is 25..65 uT
    "gps": ((1, 2, 3, 4), 1000.0, "m/s"),  # speed and NED velocity: above any vehicle an AHRS rides in
}


class BadRecordError(ValueError):
    """A bad record met under the ``fail`` policy."""


def sanitize(
    chunk: Chunk,
    policy: str,
    ctx: NodeContext,
    stream: str,
    *,
    last_t: float = -np.inf,
    last_row: np.ndarray | None = None,
    gap_factor: float = 5.0,
) -> Chunk:
    """Apply ``policy`` to ``chunk`` (the records after ``last_t``/``last_row`` of the same stream).

    Counters (per stream): ``<stream>.nan``, ``<stream>.nan_held``, ``<stream>.non_increasing``,
    ``<stream>.gaps``.
    """
    if policy not in POLICIES:
        raise ValueError(f"policy {policy!r} is not one of {', '.join(POLICIES)}")
    t, v = chunk.t, chunk.values
    if len(t) == 0:
        return chunk
    bad_t = ~np.isfinite(t)
    prev = None  # the running maximum of the earlier times: needed only where a row is out of order
    if not bad_t.any() and t[0] > last_t and bool((t[1:] > t[:-1]).all()):
        non_inc = np.zeros(len(t), bool)  # the usual case, tested in one pass: nothing out of order
    else:
        prev = running_previous(t, last_t)
        non_inc = bad_t | (t <= prev)
    if prev is None and _clean(chunk.rtype.name, v):
        # the usual case: in time order, every value finite and plausible, so nothing to count or drop
        return _count_gaps(chunk, ctx, stream, last_t, gap_factor)
    implausible = implausible_rows(chunk.rtype.name, v) & ~non_inc
    finite = np.isfinite(v)
    # all() over the whole array first: a row-wise reduction over 3 columns is 50 times slower
    nan_rows = (implausible if finite.all() else ~np.all(finite, axis=1) | implausible) & ~non_inc
    if policy == "fail" and (non_inc.any() or nan_rows.any()):
        i = int(np.argmax(non_inc | nan_rows))
        what = (
            f"timestamp {float(t[i])!r} is not after the previous {float(prev[i])!r}"
            if non_inc[i]
            else f"implausible value {v[i].tolist()} ({plausible_text(chunk.rtype.name)})"
            if implausible[i]
            else f"non-finite value {v[i].tolist()}"
        )
        raise BadRecordError(
            f"{ctx.name}: stream {stream!r}, row {i} (t={t[i]:.6f} s): {what}; "
            "set the source's policy to 'drop' or 'hold' to accept such records"
        )
    ctx.count(f"{stream}.non_increasing", int(non_inc.sum()))
    if non_inc.any():
        ctx.warn(describe_non_increasing(stream, t, prev, non_inc))
    if implausible.any():
        i = int(np.argmax(implausible))
        ctx.count(f"{stream}.implausible", int(implausible.sum()))
        ctx.warn(
            f"stream {stream!r}: {int(implausible.sum())} record(s) beyond the plausibility limit "
            f"({plausible_text(chunk.rtype.name)}), the first at row {i} (t = {t[i]:.3f} s): "
            f"{v[i].tolist()}; treated as bad records (policy {policy!r})"
        )
        v = v.copy()
        v[implausible] = np.nan
    keep = ~non_inc
    if policy == "hold" and nan_rows.any():
        held = v.copy()
        start = last_row if last_row is not None else np.full(v.shape[1], np.nan)
        for j in range(v.shape[1]):
            col = np.concatenate([[start[j]], held[:, j]])
            ok = np.isfinite(col)
            idx = np.maximum.accumulate(np.where(ok, np.arange(col.size), 0))
            held[:, j] = col[idx][1:]
        still_bad = ~np.all(np.isfinite(held), axis=1)
        ctx.count(f"{stream}.nan_held", int((nan_rows & ~implausible & ~still_bad).sum()))
        ctx.count(f"{stream}.nan", int((still_bad & keep & ~implausible).sum()))
        keep &= ~still_bad
        v = held
    else:
        ctx.count(f"{stream}.nan", int((nan_rows & ~implausible).sum()))
        keep &= ~nan_rows
    n_kept = int(np.count_nonzero(keep))
    if n_kept == 0:
        ctx.warn(
            f"stream {stream!r}: all {len(t)} records are bad (NaN, implausible or out of time order); "
            "the stream is empty"
        )
    if n_kept < len(t):
        out = Chunk(chunk.rtype, t[keep], v[keep])
    else:  # every row kept, the usual case: no copy, and the same objects (streams of one clock keep sharing
        # their time array, which lets the source cut one time slice per window for all of them)
        out = chunk if v is chunk.values else Chunk(chunk.rtype, t, v)
    return _count_gaps(out, ctx, stream, last_t, gap_factor)


def _count_gaps(out: Chunk, ctx: NodeContext, stream: str, last_t: float, gap_factor: float) -> Chunk:
    if len(out) > 2:
        dt = np.diff(np.concatenate([[last_t], out.t]) if np.isfinite(last_t) else out.t)
        med = median(dt)
        gaps = dt > gap_factor * med if med > 0 else np.zeros(dt.shape, bool)
        if gaps.any():
            ctx.count(f"{stream}.gaps", int(gaps.sum()))
            k = int(np.argmax(gaps))
            ctx.warn(
                f"stream {stream!r}: {int(gaps.sum())} gap(s), the first of {dt[k]:.3f} s (median interval {med:.4f} s)"
            )
    return out


def median(x: np.ndarray) -> float:
    """``float(np.median(x))`` of a non-empty 1-D array, bit for bit, without the NaN check through
    ``np.ma`` that makes np.median import numpy.ma (10 to 25 ms of a run's start) on its first call."""
    n = x.shape[0]
    k = n // 2
    part = np.partition(x, [k - 1, k, -1] if n % 2 == 0 else [k, -1])  # as np.median partitions: NaN last
    if np.isnan(part[n - 1]):
        return math.nan
    # np.median's mean of the middle one or two: a sum from +0 (so -0 comes out +0), divided by the count
    return float(0.0 + part[k]) if n % 2 else float((0.0 + part[k - 1] + part[k]) / 2.0)


def _clean(rtype: str, values: np.ndarray) -> bool:
    """Whether every value is finite and (where :data:`PLAUSIBLE` checks every column) plausible, in two
    passes without a temporary: a NaN makes both comparisons false, an inf the limit's."""
    if values.size == 0:
        return True
    spec = PLAUSIBLE.get(rtype)
    if spec is None:
        return bool(np.isfinite(values).all())
    cols, limit, _ = spec
    if cols != tuple(range(values.shape[1])):
        return False  # some columns unchecked (a GPS's valid flag, course): the full test
    return bool(values.min() >= -limit) and bool(values.max() <= limit)


def implausible_rows(rtype: str, values: np.ndarray) -> np.ndarray:
    """Rows of ``values`` (of record type ``rtype``) with a finite value beyond :data:`PLAUSIBLE`'s limit."""
    if rtype not in PLAUSIBLE or values.size == 0:
        return np.zeros(len(values), bool)
    cols, limit, _ = PLAUSIBLE[rtype]
    a = np.abs(values if cols == tuple(range(values.shape[1])) else values[:, list(cols)])
    # NaN compares False; inf is not a finite value beyond the limit (the NaN/inf rule counts it)
    beyond = (a > limit) & (a != np.inf)
    return np.any(beyond, axis=1) if beyond.any() else np.zeros(len(values), bool)


def running_previous(t: np.ndarray, last_t: float = -np.inf) -> np.ndarray:
    """For each row, the largest finite time before it (``last_t`` before the first): what it must exceed."""
    return np.maximum.accumulate(np.concatenate([[last_t], np.where(np.isfinite(t), t, -np.inf)]))[:-1]


def plausible_text(rtype: str) -> str:
    _, limit, unit = PLAUSIBLE[rtype]
    return f"|value| <= {limit:g} {unit} for {rtype}"


def describe_non_increasing(stream: str, t: np.ndarray, prev: np.ndarray, bad: np.ndarray) -> str:
    """One warning line for the rows dropped because their time is not after the previous one."""
    with np.errstate(invalid="ignore"):
        back = np.where(bad & np.isfinite(t), prev - t, 0.0)
    i = int(np.argmax(back))
    n = int(bad.sum())
    if back[i] > 0:
        return (
            f"stream {stream!r}: {n} row(s) dropped whose time is not after an earlier one; the largest "
            f"backward jump is {back[i]:.3f} s at row {i} (t = {t[i]:.3f} s after {prev[i]:.3f} s)"
        )
    return (
        f"stream {stream!r}: {n} row(s) dropped with a repeated or non-finite time (first at row {int(np.argmax(bad))})"
    )
