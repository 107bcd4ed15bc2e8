"""sanitize's shortcut for a clean block (in order, every value finite and plausible) against the full test."""

import numpy as np
import pytest

from fusionkit import sanitize as sz
from fusionkit.node import NodeContext
from fusionkit.records import ACCEL, GPS, GYRO, HEADING, MAG, Chunk


@pytest.mark.parametrize("rtype", [GYRO, ACCEL, MAG, GPS, HEADING], ids=lambda r: r.name)
def test_clean_is_finite_and_plausible(rtype):
    rng = np.random.default_rng(5)
    limit = sz.PLAUSIBLE.get(rtype.name, (None, 1e300, ""))[1]
    specials = [np.nan, np.inf, -np.inf, limit, -limit, np.nextafter(limit, np.inf), -np.nextafter(limit, np.inf), -0.0]
    k = len(rtype.fields)
    for _ in range(300):
        v = rng.normal(scale=limit / 4 if limit < 1e300 else 1.0, size=(int(rng.integers(1, 6)), k))
        if rng.random() < 0.7:
            v[rng.integers(len(v)), rng.integers(k)] = specials[rng.integers(len(specials))]
        full = bool(np.isfinite(v).all()) and not sz.implausible_rows(rtype.name, v).any()
        if sz._clean(rtype.name, v):
            assert full, v
        elif rtype.name != "gps":  # gps (some columns unchecked) always takes the full test
            assert not full, v


@pytest.mark.parametrize("policy", sz.POLICIES)
def test_a_clean_block_comes_back_as_it_was_with_its_gaps_counted(policy):
    t = np.concatenate([np.arange(100) * 0.01, 5.0 + np.arange(50) * 0.01])
    v = np.random.default_rng(1).normal(size=(150, 3))
    ch = Chunk(GYRO, t, v)
    ctx = NodeContext("s")
    out = sz.sanitize(ch, policy, ctx, "gyro")
    assert out is ch
    assert ctx.counters == {"gyro.gaps": 1, "warnings": 1}
    assert "1 gap(s), the first of 4.010 s" in ctx.warnings[0]


def test_median_is_numpys():
    rng = np.random.default_rng(2)
    for n in list(range(1, 12)) + [1000, 1001]:
        for _ in range(20):
            x = rng.choice([0.01, 0.02, 0.0035, 5.0, -0.0, 0.0], size=n) if rng.random() < 0.5 else rng.normal(size=n)
            if rng.random() < 0.2:
                x[rng.integers(n)] = np.nan
            want = float(np.median(x))
            got = sz.median(x)
            assert (np.isnan(want) and np.isnan(got)) or np.float64(got).view(np.int64) == np.float64(want).view(
                np.int64
            )
