"""Helpers for the calibrator tests: build nodes with defaults, run them in windows."""

from __future__ import annotations

import numpy as np

from fusionkit.node import NodeContext
from fusionkit.records import Chunk


def make(cls, name: str | None = None, **overrides):
    """An instance of ``cls`` with every param at its default except ``overrides`` (canonical units)."""
    params = {p.name: p.default for p in cls.params}
    unknown = set(overrides) - set(params)
    assert not unknown, f"unknown params {unknown}"
    params.update(overrides)
    return cls(params, NodeContext(name or cls.name))


def run(node, inputs: dict[str, Chunk], t0: float, t1: float, step: float | None = None) -> dict[str, Chunk]:
    """Drive ``node`` over [t0, t1) in windows of ``step`` (one window when None); concatenated outputs.

    Every output must be stamped inside its window (the runtime contract)."""
    edges = [t0, t1] if step is None else list(np.arange(t0, t1, step)) + [t1]
    out: dict[str, list[Chunk]] = {}
    for a, b in zip(edges[:-1], edges[1:]):
        window = {k: c.slice(*np.searchsorted(c.t, [a, b], side="left")) for k, c in inputs.items()}
        res = node.process(window, b)
        for k, c in res.items():
            assert len(c) == 0 or (c.t[0] >= a and c.t[-1] < b), f"{k} stamped outside [{a}, {b})"
            out.setdefault(k, []).append(c)
    for k, c in node.finish().items():
        out.setdefault(k, []).append(c)
    return {k: Chunk.concat(v) for k, v in out.items() if v}


def assert_same_outputs(a: dict[str, Chunk], b: dict[str, Chunk]) -> None:
    """Bit-for-bit equality of two runs' outputs (NaN equal to NaN)."""
    assert sorted(a) == sorted(b)
    for k in a:
        np.testing.assert_array_equal(a[k].t, b[k].t, err_msg=k)
        np.testing.assert_array_equal(a[k].values, b[k].values, err_msg=k)


def chunk(rtype, t, values) -> Chunk:
    return Chunk(rtype, np.asarray(t, float), np.asarray(values, float))
