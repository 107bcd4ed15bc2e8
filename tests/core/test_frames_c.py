"""frames.convert_attitude and frames.attitude_values: the C core's one pass per row (core/src/frames.c)
against the numpy and scipy code beside it, bit for bit (NaN rows, zero, tiny and huge norms, gimbal lock,
negative scalar parts, the BROAD fixtures' optical reference included)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import scipy

from fusionkit import frames, native
from fusionkit.math.rotations import euler_to_matrix, euler_to_quat
from fusionkit.sources import broad

pytestmark = pytest.mark.skipif(bool(native.unavailable_reason()), reason="the C core is not built")

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "broad"


def both(fn, *args):
    """``fn(*args)`` through the C core and through numpy (frames._native replaced by None)."""
    assert frames._native() is not None
    with np.errstate(all="ignore"):
        got = fn(*args)
        saved = frames._native
        frames._native = lambda: None
        try:
            want = fn(*args)
        finally:
            frames._native = saved
    return got, want


# The kernel follows scipy 1.17's compiled as_euler operation for operation; another scipy may round its
# last bit differently, which is no fault of the kernel: there the two must agree to 1e-15 (rad or unit
# quaternion components), with NaN in the same places.
SCIPY_CHECKED = "1.17."


def assert_bits(got, want):
    assert got.shape == want.shape
    if scipy.__version__.startswith(SCIPY_CHECKED):
        assert (got.view(np.int64) == want.view(np.int64)).all(), "not bit-equal"
    else:
        assert (np.isnan(got) == np.isnan(want)).all()
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-15, equal_nan=True)


def quaternions(seed, n=20000):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4)) * rng.choice([1e-3, 1.0, 1e3], size=(n, 1))
    k = 500
    lock = euler_to_quat(
        rng.uniform(-3, 3, k),
        np.pi / 2 * rng.choice([-1, 1], k) * (1 - rng.choice([0, 1e-9, 1e-8, 1e-7, 1e-6], k)),
        rng.uniform(-3, 3, k),
    )
    special = [
        [1, 0, 0, 0],
        [0, 1, 0, 0],
        [0, 0, 1, 0],
        [0, 0, 0, 1],
        [-1, 0, 0, 0],
        [0, 0, 0, 0],
        [np.nan, 0, 0, 1],
        [np.inf, 0, 0, 0],
        [1e-170, 0, 0, 1e-170],
        [1e200, 1e200, 0, 0],
        [-0.0, -0.0, 1, 0],
        [0.5, -0.5, 0.5, -0.5],
    ]
    q = np.vstack([q, lock, -lock, special])
    return q[rng.permutation(len(q))]


@pytest.mark.parametrize("seed", range(3))
def test_attitude_values_bit_for_bit(seed):
    q = quaternions(seed)
    assert_bits(*both(frames.attitude_values, q))
    assert_bits(*both(frames.attitude_values, np.asfortranarray(q[:5000])))  # any layout


@pytest.mark.parametrize("seed", range(3))
def test_convert_attitude_bit_for_bit(seed):
    q = quaternions(seed)
    # the fixed rotations of the sources (quaternions with zero components) and general ones
    general = euler_to_matrix(np.array([0.3, -2.0]), np.array([1.1, 0.2]), np.array([-0.7, 2.9]))
    frames_pairs = ((frames.ENU_TO_NED, broad.SENSOR_TO_FRD), (frames.ENU_TO_NED, frames.FLU_TO_FRD), tuple(general))
    for nav, body in frames_pairs:
        assert_bits(*both(frames.convert_attitude, q, nav, body))
        assert_bits(*both(frames.convert_attitude, q[::3], nav, body))  # a strided view


SHARED = Path(__file__).resolve().parents[3] / "shared" / "data" / "broad"


@pytest.mark.parametrize(
    "path",
    sorted(FIXTURES.glob("*_cut.*")) + sorted(SHARED.glob("0*.hdf5"))[:2],
    ids=lambda p: p.name,
)
def test_broad_reference_bit_for_bit(path):
    q = broad.load_broad(path)["opt_quat"]
    assert_bits(*both(broad.reference_values, q, broad.occluded_rows(q)))


def test_the_c_path_is_taken_and_short_arrays_stay_numpy(monkeypatch):
    """The dispatch the tests above rely on: 64 rows and more through the C core, fewer through numpy."""
    calls = []
    real = frames._native()
    monkeypatch.setattr(frames, "_native", lambda: calls.append(1) or real)
    q = quaternions(5, n=100)[:70]
    frames.attitude_values(q)
    frames.attitude_values(q[:10])
    assert calls == [1]
