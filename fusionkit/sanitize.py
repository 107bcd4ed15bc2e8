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

# an interval over this many times the stream's median interval is a gap (counted, warned about)
GAP_FACTOR = 5.0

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
    gap_factor: float = GAP_FACTOR,
    later_t: float = np.inf,
    ahead_out: list[np.ndarray] | None = None,
    gap_memo: dict | None = None,
) -> Chunk:
    """Apply ``policy`` to ``chunk`` (the records after ``last_t``/``last_row`` of the same stream).

    Counters (per stream): ``<stream>.nan``, ``<stream>.nan_held``, ``<stream>.non_increasing``,
    ``<stream>.time_ahead`` (:func:`ahead_rows`, with ``later_t`` the first time of the stream's next
    block), ``<stream>.gaps``. ``ahead_out``: a list that gets the mask of the rows dropped as ahead, if any
    (a reader in blocks leaves them out of the last time the next block must follow). ``gap_memo``: a dict
    shared by the streams of one block, so that streams sharing one time array judge its gaps once.
    """
    if policy not in POLICIES:
        raise ValueError(f"policy {policy!r} is not one of {', '.join(POLICIES)}")
    t, v = chunk.t, chunk.values
    if len(t) == 0:
        return chunk
    bad_t = ~np.isfinite(t)
    prev = None  # the running maximum of the earlier times: needed only where a row is out of order
    ahead = None
    if not bad_t.any() and t[0] > last_t and t[-1] < later_t and bool((t[1:] > t[:-1]).all()):
        non_inc = np.zeros(len(t), bool)  # the usual case, tested in one pass: nothing out of order
    else:
        ahead = drop_ahead(t, last_t, later_t, gap_factor, policy, ctx, stream, ahead_out)
        prev = running_previous(t if ahead is None else np.where(ahead, -np.inf, t), last_t)
        non_inc = bad_t | (t <= prev)
        if ahead is not None:
            non_inc &= ~ahead  # counted apart; removed below with the non-increasing rows
    if prev is None and _clean(chunk.rtype.name, v):
        # the usual case: in time order, every value finite and plausible, so nothing to count or drop
        return _count_gaps(chunk, ctx, stream, last_t, gap_factor, gap_memo)
    out_of_order = non_inc if ahead is None else non_inc | ahead  # the rows no value can make good
    implausible = implausible_rows(chunk.rtype.name, v) & ~out_of_order
    finite = np.isfinite(v)
    # all() over the whole array first: a row-wise reduction over 3 columns is 50 times slower
    nan_rows = (implausible if finite.all() else ~np.all(finite, axis=1) | implausible) & ~out_of_order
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
    keep = ~out_of_order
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
    return _count_gaps(out, ctx, stream, last_t, gap_factor, gap_memo)


def _count_gaps(
    out: Chunk, ctx: NodeContext, stream: str, last_t: float, gap_factor: float, memo: dict | None = None
) -> Chunk:
    if len(out) > 2:
        t = out.t
        kept = memo.get(id(t)) if memo is not None else None
        if kept is not None and kept[0] is t and kept[1] == last_t and kept[2] == gap_factor:
            dt, med, gaps = kept[3:]  # another stream of the same clock: the same time array
        else:
            dt = np.diff(np.concatenate([[last_t], t]) if np.isfinite(last_t) else t)
            med = median(dt)
            gaps = dt > gap_factor * med if med > 0 else np.zeros(dt.shape, bool)
            if memo is not None:
                memo[id(t)] = (t, last_t, gap_factor, dt, med, gaps)  # t kept: its id is not reused meanwhile
        if gaps.any():
            ctx.count(f"{stream}.gaps", int(gaps.sum()))
            k = int(np.argmax(gaps))
            row = k if np.isfinite(last_t) else k + 1  # the record after the gap
            before = float(out.t[row - 1]) if row else float(last_t)
            ctx.warn(
                f"stream {stream!r}: {int(gaps.sum())} gap(s), the first of {dt[k]:.3f} s, from the record at "
                f"t = {before:.6f} s to the one at t = {float(out.t[row]):.6f} s (median interval {med:.4f} s)"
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


def drop_ahead(
    t: np.ndarray,
    last_t: float,
    later_t: float,
    gap_factor: float,
    policy: str,
    ctx: NodeContext,
    stream: str,
    ahead_out: list[np.ndarray] | None,
) -> np.ndarray | None:
    """The mask of the rows of ``t`` stamped far ahead (:func:`ahead_rows`), or None: counted as
    ``<stream>.time_ahead`` and warned about on ``ctx``, appended to ``ahead_out``; under policy 'fail' an
    error instead."""
    found = ahead_rows(t, last_t, later_t, gap_factor)
    if found is None:
        return None
    ahead, text = found
    if policy == "fail":
        raise BadRecordError(
            f"{ctx.name}: stream {stream!r}, {text}; set the source's policy to 'drop' or 'hold' to drop such records"
        )
    if ahead_out is not None:
        ahead_out.append(ahead)
    ctx.count(f"{stream}.time_ahead", int(ahead.sum()))
    ctx.warn(
        f"stream {stream!r}: {int(ahead.sum())} record(s) stamped far ahead of the recording around them, dropped "
        f"(a damaged timestamp); the first at {text}"
    )
    return ahead


def ahead_rows(
    t: np.ndarray, last_t: float = -np.inf, later_t: float = np.inf, gap_factor: float = GAP_FACTOR
) -> tuple[np.ndarray, str] | None:
    """Rows stamped far ahead of the records around them (a damaged timestamp), and a sentence naming the first.

    Such a run of rows is entered by a forward jump and left by a backward jump, both longer than the gap
    limit (``gap_factor`` times the median interval, as gaps are judged), and every row of it lies more than
    the limit after the record that follows it. ``last_t``: the stream's last earlier time; ``later_t``: the
    first time of its next block (a run at the end of this one ends there). The non-increasing rule alone
    would keep the run and drop every record after it (up to the run's time: a whole recording, for one
    stamp at 1e12 s); these rows are the ones out of place. None when there are none (the usual case).
    """
    idx = np.flatnonzero(np.isfinite(t))
    if len(idx) < 2:
        return None
    tf = t[idx]
    head = math.isfinite(last_t)
    ext = np.concatenate([[last_t], tf] if head else [tf]) if head else tf
    if math.isfinite(later_t):
        ext = np.concatenate([ext, [later_t]])
    d = np.diff(ext)
    med = median(d)
    if not med > 0:
        return None
    limit = gap_factor * med
    back = np.flatnonzero(d < -limit)  # ext[k + 1] is far before ext[k]
    if not len(back):
        return None
    fwd = np.flatnonzero(d > limit)
    off = 1 if head else 0  # ext index of t[idx[0]]
    mask = np.zeros(len(t), bool)
    first = None
    events = sorted([(int(k), 1) for k in fwd] + [(int(k), -1) for k in back])
    open_runs: list[int] = []
    for k, kind in events:
        if kind > 0:
            open_runs.append(k + 1)  # the run's first ext index
            continue
        if not open_runs:
            continue
        a = open_runs.pop()
        run = ext[a : k + 1]
        if a < off or not (run.min() > ext[k + 1] + limit):
            continue
        rows = idx[a - off : k + 1 - off]
        mask[rows] = True
        if first is None or rows[0] < first[0]:
            first = (int(rows[0]), float(ext[a]), float(ext[a - 1]), float(ext[k + 1]), len(rows))
    if first is None:
        return None
    i, ti, before, after, n = first
    text = (
        f"row {i}{'' if n == 1 else f' (the first of {n} in a row)'}: timestamp {ti!r} s, {ti - before:.6g} s after "
        f"the record before it (t = {before:.6g} s) and more than the gap limit ({gap_factor:g} x the median "
        f"interval {med:.4g} s = {limit:.4g} s) after the record that follows {'it' if n == 1 else 'them'} "
        f"(t = {after:.6g} s)"
    )
    return mask, text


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
