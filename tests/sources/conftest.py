"""Shared helpers of the source tests: building a node from its schema's defaults, and finding data."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fusionkit.node import NodeContext
from fusionkit.records import Chunk

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"
SHARED_DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"


def build(cls, **params):
    """``cls(params, ctx)`` with every parameter not given taken from the class's schema defaults."""
    full = {p.name: p.default for p in cls.params if not p.required}
    full.update(params)
    missing = [p.name for p in cls.params if p.name not in full]
    assert not missing, f"test forgot required params {missing}"
    ctx = NodeContext(cls.name)
    return cls(full, ctx)


def read_all(source, window: float) -> dict[str, Chunk]:
    """Drain ``source`` in windows of ``window`` s; the concatenated stream of each port."""
    parts: dict[str, list[Chunk]] = {}
    t = source.start_time()
    end = source.end_time()
    while not source.exhausted:
        t += window
        for port, chunk in source.read(t).items():
            parts.setdefault(port, []).append(chunk)
        assert t < end + 10 * window + 1.0, "source never became exhausted"
    return {p: Chunk.concat(c) for p, c in parts.items()}


def assert_window_independent(make, windows=(0.013, 0.5, 7.0)):
    """The streams read in windows of each length are identical (times and values, NaN included)."""
    results = [read_all(make(), w) for w in windows]
    first = results[0]
    for other in results[1:]:
        assert set(other) == set(first)
        for port in first:
            np.testing.assert_array_equal(other[port].t, first[port].t, err_msg=port)
            np.testing.assert_array_equal(other[port].values, first[port].values, err_msg=port)
    return first


@pytest.fixture
def make_node():
    return build


@pytest.fixture
def fixtures_dir() -> Path:
    return FIXTURES


@pytest.fixture
def shared_data() -> Path:
    """The shared recordings folder ../shared/data, or a skip saying where it was looked for."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"shared data folder {SHARED_DATA.resolve()} is absent (real BROAD/KITTI/PX4 recordings)")
    return SHARED_DATA


@pytest.fixture
def window_check():
    return assert_window_independent


@pytest.fixture
def drain():
    return read_all
