"""Small helpers shared by the calibrators: errors that name the node, and causal "latest sample" look-ups."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import FusionkitError
from ..node import Node
from ..records import Chunk


class CalibrationError(FusionkitError, ValueError):
    """A calibration that cannot be made or used (degenerate window, bad file, inconsistent params).

    A FusionkitError, so the command line prints its message (which names the node and says what to
    change) without a traceback."""


def who(node: Node) -> str:
    """``node 'mag_cal' (mag_ellipsoid)``: the prefix of every message a calibrator gives."""
    return f"node {node.ctx.name!r} ({node.name})"


@dataclass
class LatestHold:
    """The last record of a stream seen so far (carried across windows), for causal look-ups.

    ``t`` is -inf and ``values`` NaN until a record has been seen.
    """

    width: int
    t: float = -math.inf
    values: np.ndarray = field(default=None)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        if self.values is None:
            self.values = np.full(self.width, np.nan)

    def lookup(self, chunk: Chunk | None, t_query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """For each query time, the latest record at or before it: ``(values (n, width), t (n,))``.

        Uses the held record and this window's ``chunk``; then holds the chunk's last record. Rows with
        no earlier record get NaN values and t = -inf. Exact regardless of how streams were chunked.
        """
        tq = np.asarray(t_query, float)
        if (
            chunk is not None
            and chunk.t.shape == tq.shape
            and len(tq)
            and (chunk.t is tq or np.array_equal(chunk.t, tq))
            and (chunk.ordered or bool((tq[1:] > tq[:-1]).all()))
        ):
            # queried at the chunk's own strictly increasing times, as when both streams come from one IMU:
            # each query's latest record is its own row (the general path below gives the same rows)
            self.t = float(chunk.t[-1])
            self.values = chunk.values[-1].copy()
            return chunk.values, chunk.t
        if chunk is None or len(chunk) == 0:
            ts, vs = np.array([self.t]), self.values[None, :]
        else:
            ts = np.concatenate([[self.t], chunk.t])
            vs = np.vstack([self.values[None, :], chunk.values])
        idx = np.searchsorted(ts, tq, side="right") - 1
        idx = np.maximum(idx, 0)  # index 0 is the held record (t = -inf when none), never after a query
        if chunk is not None and len(chunk):
            self.t = float(chunk.t[-1])
            self.values = chunk.values[-1].copy()
        return vs[idx], ts[idx]


def resolve_path(node: Node, path: str | None) -> str | None:
    """``path`` resolved against the config's folder (the runtime normally did this already)."""
    if path is None or path == "":
        return None
    import os

    return path if os.path.isabs(path) else os.path.join(node.ctx.base_dir, path)
