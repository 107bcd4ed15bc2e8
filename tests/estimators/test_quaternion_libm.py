"""The quaternion C core's inline replacements of libm (core/src/quaternion.c: fk_atan2, fk_asin, fk_acos,
fk_cos_dip, fk_remainder_2pi, sincos_small) against independent values: mpmath at 40 digits and Python's
math (libm).

They replace libm calls on the per-sample path (the field's dip and heading, the output row's Euler angles,
the innovation angle), so they must agree with the functions the numpy reference calls to a few units in
the last place, everywhere their callers can take them, and fall back to libm outside.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from fusionkit.native import quaternion as qcore

mpmath = pytest.importorskip("mpmath")
mpmath.mp.dps = 40

pytestmark = pytest.mark.skipif(
    not qcore.quaternion_available(), reason="no C compiler: the quaternion C core cannot be built"
)


def ulps(got: float, want) -> float:
    """|got - want| in units of the last place of want (want an mpmath number or a float)."""
    w = float(want)
    return float(abs(mpmath.mpf(got) - mpmath.mpf(want)) / np.spacing(abs(w) if w != 0.0 else 5e-324))


def test_atan2_within_two_and_a_half_ulps_everywhere():
    rng = np.random.default_rng(1)
    # every octant and sign, the reduction's boundaries (ratio tan(pi/8), 1), tiny and huge magnitudes
    pts = list(rng.standard_normal((3000, 2)))
    pts += [(math.sin(a), math.cos(a)) for a in rng.uniform(-math.pi, math.pi, 2000)]
    t8 = math.tan(math.pi / 8)
    for r in (t8, np.nextafter(t8, 0), np.nextafter(t8, 1), 1.0, np.nextafter(1.0, 0), 1e-300, 1e-17):
        for sy in (1, -1):
            for sx in (1, -1):
                pts += [(sy * r, sx * 1.0), (sy * 1.0, sx * r), (sy * r * 1e200, sx * 1e200)]
    worst = 0.0
    for y, x in pts:
        got = qcore.libm("atan2", y, x)
        worst = max(worst, ulps(got, mpmath.atan2(mpmath.mpf(y), mpmath.mpf(x))))
        assert abs(got - math.atan2(y, x)) <= 4 * np.spacing(abs(math.atan2(y, x))), (y, x)
    assert worst <= 2.5, worst  # the pi/4 reduction costs up to 2 ulps near ratio tan(pi/8); libm: 0.5


def test_atan2_special_values_are_libms():
    for y, x in [
        (0.0, 0.0),
        (-0.0, 0.0),
        (0.0, -0.0),
        (-0.0, -0.0),
        (0.0, -1.0),
        (-0.0, -1.0),
        (0.0, 2.0),
        (-0.0, 2.0),
        (1.0, 0.0),
        (-1.0, -0.0),
        (math.inf, 1.0),
        (1.0, -math.inf),
        (math.inf, math.inf),
    ]:
        got, want = qcore.libm("atan2", y, x), math.atan2(y, x)
        assert got == want and math.copysign(1, got) == math.copysign(1, want), (y, x, got, want)
    assert math.isnan(qcore.libm("atan2", math.nan, 1.0)) and math.isnan(qcore.libm("atan2", 1.0, math.nan))


@pytest.mark.parametrize("name", ["asin", "acos"])
def test_asin_acos_within_a_few_ulps_and_exact_at_the_ends(name):
    rng = np.random.default_rng(2)
    xs = list(rng.uniform(-1, 1, 3000)) + [1 - 10.0**-k for k in range(1, 17)] + [-1 + 10.0**-k for k in range(1, 17)]
    xs += [np.nextafter(1.0, 0), np.nextafter(-1.0, 0), 0.0, 1e-300, 0.5, -0.5]
    ref = mpmath.asin if name == "asin" else mpmath.acos
    worst = max(ulps(qcore.libm(name, x), ref(mpmath.mpf(x))) for x in xs)
    assert worst <= 3.0, worst
    assert qcore.libm(name, 1.0) == getattr(math, name)(1.0) and qcore.libm(name, -1.0) == getattr(math, name)(-1.0)


def test_cos_of_a_dip_angle_to_round_off_and_libm_beyond():
    xs = np.concatenate([np.linspace(-math.pi / 2, math.pi / 2, 4001), [math.pi / 2, -math.pi / 2, 1e-9, 0.0]])
    err = max(abs(mpmath.mpf(qcore.libm("cos_dip", x)) - mpmath.cos(mpmath.mpf(x))) for x in xs)
    assert err <= 2.5e-16, err
    for x in (2.0, -3.0, 100.0):  # outside the series' range: libm's value
        assert qcore.libm("cos_dip", x) == math.cos(x)


def test_remainder_2pi_is_libms_bit_for_bit():
    pi, two_pi = math.pi, 2 * math.pi
    edges = [pi, -pi, two_pi, -two_pi, 3 * pi, -3 * pi, 0.0, -0.0, 1e-300]
    xs = list(np.random.default_rng(3).uniform(-4 * pi, 4 * pi, 5000)) + edges
    xs += [np.nextafter(e, s) for e in edges for s in (-math.inf, math.inf)]
    for x in xs:
        got, want = qcore.libm("remainder_2pi", x), math.remainder(x, two_pi)
        assert got == want and math.copysign(1, got) == math.copysign(1, want), (x, got, want)
    assert qcore.libm("remainder_2pi", 1e6) == math.remainder(1e6, two_pi)


@pytest.mark.parametrize("name,ref", [("sin_half_step", "sin"), ("cos_half_step", "cos")])
def test_sine_and_cosine_of_a_half_step_within_an_ulp(name, ref):
    """rot_step_init's series for |h| <= 0.05 rad (a gyro step of up to 0.1 rad) in place of libm's sincos."""
    rng = np.random.default_rng(4)
    hs = np.concatenate([rng.uniform(-0.05, 0.05, 4000), [0.05, -0.05, 5e-5, 1e-9, 0.0, 0.0312]])
    worst = max(ulps(qcore.libm(name, h), getattr(mpmath, ref)(mpmath.mpf(h))) for h in hs if h != 0.0)
    assert worst <= 1.0, worst
    assert math.isnan(qcore.libm(name, 0.051))  # beyond the series' range: never taken there


def test_inverse_square_root_of_a_squared_norm_within_an_ulp():
    """quat_unit's and the output row's 1 / sqrt(n) of a quaternion's squared norm: 1 - e/2 + 3 e^2/8 for
    n = 1 + e, |e| < 1e-6 (every normalisation of the per-sample path), libm's square root beyond."""
    rng = np.random.default_rng(5)
    ns = np.concatenate([1.0 + rng.uniform(-1e-6, 1e-6, 3000), 1.0 + 10.0 ** -rng.uniform(6, 16, 500)])
    ns = np.concatenate([ns, 1.0 - 10.0 ** -rng.uniform(6, 16, 500), [1.0, 1 + 0.999e-6, 1 - 0.999e-6, 0.5, 2.0, 1e-3]])
    worst = max(ulps(qcore.libm("inv_sqrt", n), 1 / mpmath.sqrt(mpmath.mpf(n))) for n in ns)
    assert worst <= 1.0, worst
    assert qcore.libm("inv_sqrt", 1.0) == 1.0
