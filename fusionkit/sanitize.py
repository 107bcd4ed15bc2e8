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
under every policy; they are never filled in.
"""

from __future__ import annotations

import numpy as np

from .node import NodeContext
from .records import Chunk

POLICIES = ("drop", "hold", "fail")


class BadRecordError(ValueError):
    """A bad record met under the ``fail`` policy."""


def sanitize(chunk: Chunk, policy: str, ctx: NodeContext, stream: str, *, last_t: float = -np.inf,
             last_row: np.ndarray | None = None, gap_factor: float = 5.0) -> Chunk:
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
    prev = np.maximum.accumulate(np.concatenate([[last_t], np.where(bad_t, -np.inf, t)]))[:-1]
    non_inc = bad_t | (t <= prev)
    nan_rows = ~np.all(np.isfinite(v), axis=1) & ~non_inc
    if policy == "fail" and (non_inc.any() or nan_rows.any()):
        i = int(np.argmax(non_inc | nan_rows))
        what = (f"timestamp {float(t[i])!r} is not after the previous {float(prev[i])!r}" if non_inc[i]
                else f"non-finite value {v[i].tolist()}")
        raise BadRecordError(f"{ctx.name}: stream {stream!r}, row {i} (t={t[i]:.6f} s): {what}; "
                             "set the source's policy to 'drop' or 'hold' to accept such records")
    ctx.count(f"{stream}.non_increasing", int(non_inc.sum()))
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
        ctx.count(f"{stream}.nan_held", int((nan_rows & ~still_bad).sum()))
        ctx.count(f"{stream}.nan", int((still_bad & keep).sum()))
        keep &= ~still_bad
        v = held
    else:
        ctx.count(f"{stream}.nan", int(nan_rows.sum()))
        keep &= ~nan_rows
    out = Chunk(chunk.rtype, t[keep], v[keep])
    if len(out) > 2:
        dt = np.diff(np.concatenate([[last_t], out.t]) if np.isfinite(last_t) else out.t)
        med = float(np.median(dt))
        gaps = dt > gap_factor * med if med > 0 else np.zeros(dt.shape, bool)
        if gaps.any():
            ctx.count(f"{stream}.gaps", int(gaps.sum()))
            k = int(np.argmax(gaps))
            ctx.warn(f"stream {stream!r}: {int(gaps.sum())} gap(s), the first of {dt[k]:.3f} s "
                     f"(median interval {med:.4f} s)")
    return out
