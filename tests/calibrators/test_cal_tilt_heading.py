"""tilt_heading: levelling signs, Eq. 12's quadrant table, an independent rotation check at 20 deg roll."""

import numpy as np
import pytest

from fusionkit.calibrators.tilt_heading import (
    TiltHeading,
    horizontal_field,
    roll_pitch_from_specific_force,
    tilt_compensated_heading,
)
from fusionkit.math.rotations import euler_to_matrix, euler_to_quat, wrap_pi
from fusionkit.records import ACCEL, ATTITUDE, MAG

from ._cal_helpers import assert_same_outputs, chunk, make, run

G = 9.80665
B_NED = np.array([21.0, 0.0, 42.0])  # uT, magnetic north, dip about 63 deg


def at_rest(roll, pitch, heading):
    """Specific force and field in body FRD of a body at rest with these ZYX angles (rad)."""
    r = euler_to_matrix(roll, pitch, heading)
    f = np.einsum("...ji,j->...i", r, np.array([0.0, 0.0, -G]))  # f = -g_body = R^T [0, 0, -g]
    m = np.einsum("...ji,j->...i", r, B_NED)
    return f, m


def quadrant_table(mhx, mhy):
    """The paper's Eq. 12 (degrees), written out case by case as printed."""
    if mhx < 0:
        return 180.0 - np.degrees(np.arctan(mhy / mhx))
    if mhx > 0 and mhy < 0:
        return -np.degrees(np.arctan(mhy / mhx))
    if mhx > 0 and mhy > 0:
        return 360.0 - np.degrees(np.arctan(mhy / mhx))
    if mhx == 0 and mhy < 0:
        return 90.0
    if mhx == 0 and mhy > 0:
        return 270.0
    return 0.0  # mhx > 0, mhy == 0


def test_levelling_signs_at_rest():
    # several attitudes, including upside-down-ish roll and steep pitch
    for roll, pitch in [(0, 0), (0.3, 0), (-0.3, 0), (0, 0.4), (0, -0.4), (0.5, -0.7), (-2.5, 0.3), (1.4, 1.2)]:
        f, _ = at_rest(roll, pitch, 0.7)
        phi, theta = roll_pitch_from_specific_force(f)
        assert phi == pytest.approx(roll, abs=1e-12) and theta == pytest.approx(pitch, abs=1e-12)
    phi, theta = roll_pitch_from_specific_force(np.array([0.0, 0.0, -G]))
    assert phi == 0.0 and theta == 0.0
    # right wing down (positive roll): gravity has a +y body component, so f_y < 0
    f, _ = at_rest(0.2, 0.0, 0.0)
    assert f[1] < 0


def test_heading_equals_quadrant_table_on_a_grid():
    vals = np.concatenate([np.linspace(-50, 50, 41), [0.0]])
    for mhx in vals:
        for mhy in vals:
            if mhx == 0 and mhy == 0:
                continue
            # level, so M_h = M: feed the horizontal components directly
            psi = tilt_compensated_heading(np.array([mhx, mhy, 30.0]), 0.0, 0.0)
            assert np.degrees(psi) == pytest.approx(quadrant_table(mhx, mhy) % 360.0, abs=1e-9)
            assert 0.0 <= psi < 2 * np.pi


def test_recovers_heading_of_a_rotated_earth_field_at_20_deg_roll():
    heading = np.radians(np.arange(-180, 180, 7.5))
    for pitch in np.radians([-15.0, 0.0, 10.0]):
        n = len(heading)
        f, m = at_rest(np.full(n, np.radians(20.0)), np.full(n, pitch), heading)
        phi, theta = roll_pitch_from_specific_force(f)
        psi = tilt_compensated_heading(m, phi, theta)
        np.testing.assert_allclose(wrap_pi(psi - heading), 0.0, atol=1e-12)
        # the common slip M_y cos phi + M_z sin phi is far off at 20 deg roll
        mhx, _ = horizontal_field(m, phi, theta)
        slip = np.arctan2(-(m[:, 1] * np.cos(phi) + m[:, 2] * np.sin(phi)), mhx)
        assert np.max(np.abs(np.degrees(wrap_pi(slip - heading)))) > 75.0


def _stream(n=400, rate=50.0, roll=0.35, pitch=-0.2):
    t = np.arange(n) / rate
    heading = wrap_pi(0.6 * t - 2.0)
    f, m = at_rest(np.full(n, roll), np.full(n, pitch), heading)
    return t, heading, f, m


def test_node_heading_valid_and_source():
    t, heading, f, m = _stream()
    f[100:110] *= 1.3  # not gravity alone: heading computed but invalid
    node = make(TiltHeading, declination=np.radians(4.0))
    out = run(node, {"mag": chunk(MAG, t, m), "accel": chunk(ACCEL, t, f)}, 0.0, 8.0, 0.37)["heading"]
    np.testing.assert_allclose(wrap_pi(out.col("heading") - heading - np.radians(4.0)), 0.0, atol=1e-9)
    valid = out.col("valid")
    assert np.all(valid[100:110] == 0) and valid.sum() == len(t) - 10
    assert np.all(out.col("source") == 2)
    assert np.all(out.col("heading") > -np.pi) and np.all(out.col("heading") <= np.pi)
    assert node.ctx.counters["accel_not_gravity"] == 10


def test_node_uses_only_earlier_accel_and_flags_missing_tilt():
    t, _, f, m = _stream(n=50)
    # accelerometer starts later than the magnetometer: no tilt yet -> NaN, invalid
    out = run(make(TiltHeading), {"mag": chunk(MAG, t, m), "accel": chunk(ACCEL, t[10:] + 1e-4, f[10:])}, 0.0, 1.0)
    h = out["heading"]
    assert np.all(np.isnan(h.col("heading")[:11])) and np.all(h.col("valid")[:11] == 0)
    assert np.all(h.col("valid")[11:] == 1)


def test_tilt_from_attitude():
    t, heading, f, m = _stream()
    roll, pitch = np.full(len(t), 0.35), np.full(len(t), -0.2)
    q = euler_to_quat(roll, pitch, heading)
    att = np.column_stack([roll, pitch, heading, q])
    out = run(
        make(TiltHeading, tilt_from="attitude"),
        {"mag": chunk(MAG, t, m), "attitude": chunk(ATTITUDE, t, att)},
        0.0,
        8.0,
    )["heading"]
    np.testing.assert_allclose(wrap_pi(out.col("heading") - heading), 0.0, atol=1e-9)
    assert np.all(out.col("valid") == 1)


def test_node_does_not_depend_on_window_length():
    t, _, f, m = _stream()
    inputs = {"mag": chunk(MAG, t, m), "accel": chunk(ACCEL, t[::2], f[::2])}
    assert_same_outputs(run(make(TiltHeading), inputs, 0.0, 8.0), run(make(TiltHeading), inputs, 0.0, 8.0, 0.37))


def _plain(f, m, decl, gravity=G, tol=0.5):
    """The heading and the |f| test written as plainly as the module's docstring states them."""
    fx, fy, fz = f[:, 0], f[:, 1], f[:, 2]
    roll, pitch = np.arctan2(-fy, -fz), np.arctan2(fx, np.hypot(fy, fz))
    norm_ok = np.abs(np.linalg.norm(f, axis=1) - gravity) <= tol
    mx, my, mz = m[:, 0], m[:, 1], m[:, 2]
    sp, cp, st, ct = np.sin(roll), np.cos(roll), np.sin(pitch), np.cos(pitch)
    mhx, mhy = mx * ct + my * st * sp + mz * cp * st, my * cp - mz * sp
    return wrap_pi(np.mod(np.arctan2(-mhy, mhx), 2 * np.pi) + decl), norm_ok


@pytest.mark.parametrize("decl", [0.0, 0.3, -3.0])
def test_heading_bit_for_bit_the_plain_formula(decl):
    """The node's arithmetic (no np.mod, no row-wise norm) gives the plain formula's bits, -0, NaN and inf included."""
    rng = np.random.default_rng(11)
    for _ in range(40):
        n = int(rng.integers(1, 400))
        f = np.array([0.0, 0.0, -G]) + rng.normal(size=(n, 3)) * rng.choice([0.05, 3.0, 30.0], size=(n, 1))
        m = B_NED + rng.normal(size=(n, 3)) * rng.choice([0.3, 30.0], size=(n, 1))
        bad = rng.random(f.shape) < 0.02
        f[bad] = rng.choice([0.0, -0.0, np.nan, np.inf, -np.inf], size=int(bad.sum()))
        m[rng.random(m.shape) < 0.02] = -0.0
        t = np.arange(n) * 0.01
        node = make(TiltHeading, declination=decl)
        with np.errstate(invalid="ignore"):
            out = node.process({"mag": chunk(MAG, t, m), "accel": chunk(ACCEL, t, f)}, t[-1] + 1)["heading"].values
            want, norm_ok = _plain(f, m, decl)
        got = out[:, 0]
        computable = np.isfinite(want)
        assert np.array_equal(np.isnan(got), ~computable)
        assert (got[computable].view(np.int64) == want[computable].view(np.int64)).all()
        np.testing.assert_array_equal(out[:, 1], (computable & norm_ok).astype(float))
