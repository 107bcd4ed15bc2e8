"""The GPS paths of the quaternion filters beyond the KITTI causes: the course innovation gate (a reversing
car) and fixes without a vertical velocity or a course (NMEA RMC / VTG), both estimators, both backends,
numpy and C alike."""

import math
from datetime import UTC, datetime, timedelta

import numpy as np
import pytest

from fusionkit.estimators._quaternion_common import (
    COURSE_REJECTED_WARNING,
    QuaternionSettings,
    course_gated,
    default_params,
    gps_acceleration,
    gps_usable,
)
from fusionkit.estimators.bplpo_quaternion import QuaternionBplpo
from fusionkit.estimators.mekf import Mekf
from fusionkit.math.rotations import quat_to_euler
from fusionkit.native.quaternion import quaternion_available
from fusionkit.node import NodeContext
from fusionkit.records import ACCEL, GPS, GYRO, Chunk
from fusionkit.sources.nmea import KNOT, NmeaSource
from fusionkit.units import STANDARD_GRAVITY

from .vehicle_sim import simulate_drive

G = STANDARD_GRAVITY
RATE = 10.0
BACKENDS = ["numpy"] + (["c"] if quaternion_available() else [])


def _run(cls, backend, t, gyro, accel, t_gps, gps, **kw):
    params = default_params(cls) | {"gyro_bias_sigma0": math.radians(1.0), "backend": backend} | kw
    ctx = NodeContext(cls.name)
    node = cls(params, ctx)
    outs = []
    for t_end in np.arange(1.0, t[-1] + 2.0, 1.0):
        a, b = np.searchsorted(t, [t_end - 1.0, t_end])
        c, d = np.searchsorted(t_gps, [t_end - 1.0, t_end])
        inputs = {"gyro": Chunk(GYRO, t[a:b], gyro[a:b]), "accel": Chunk(ACCEL, t[a:b], accel[a:b])}
        inputs["gps"] = Chunk(GPS, t_gps[c:d], gps[c:d])
        outs.append(node.process(inputs, float(t_end)))
    return ctx, {k: Chunk.concat([o[k] for o in outs if len(o[k])]) for k in outs[0]}


# ---- pure functions --------------------------------------------------------------------------------------


def test_gps_acceleration_takes_an_unknown_vertical_velocity_as_no_vertical_acceleration():
    v0, v1 = np.array([1.0, 2.0, 0.5]), np.array([3.0, -2.0, 1.5])
    np.testing.assert_allclose(gps_acceleration(v1, v0, 2.0), [1.0, -2.0, 0.5])
    for a, b in ((v1, v0 * [1, 1, np.nan]), (v1 * [1, 1, np.nan], v0)):
        np.testing.assert_allclose(gps_acceleration(a, b, 2.0), [1.0, -2.0, 0.0])


@pytest.mark.parametrize("backend", BACKENDS)
def test_an_unknown_vertical_velocity_hardly_changes_the_tilt(backend):
    # the simulated drive climbs and descends (road grade +-2 deg, so vd up to 0.4 m/s, changing over
    # seconds): the same fixes without vd give nearly the same roll and pitch (gps_acceleration's argument)
    d = simulate_drive(seed=3)
    kw = {"gyro_bias_sigma0": math.radians(3.0), "gps_min_speed": 0.5}
    no_vd = d.gps.copy()
    no_vd[:, 4] = np.nan
    assert np.ptp(d.gps[:, 4]) > 0.3
    _, full = _run(Mekf, backend, d.t, d.gyro, d.accel, d.t_gps, d.gps, **kw)
    _, part = _run(Mekf, backend, d.t, d.gyro, d.accel, d.t_gps, no_vd, **kw)
    diff = np.degrees(np.abs(full["attitude"].values[:, :2] - part["attitude"].values[:, :2]))
    assert 0.0 < diff.max() < 0.2, diff.max()


def test_gps_usable_needs_speed_horizontal_velocity_and_valid():
    assert gps_usable([math.nan, 0.0, 0.0, 0.0, math.nan, 1.0])  # a standing NMEA fix
    assert gps_usable([0.3, 5.0, 4.0, 3.0, math.nan, 1.0])
    for k in (1, 2, 3, 5):
        row = [0.3, 5.0, 4.0, 3.0, 0.0, 1.0]
        row[k] = math.nan
        assert not gps_usable(row)


def test_course_gate_is_a_chi_square_test_on_the_innovation():
    s = QuaternionSettings.from_params(default_params(Mekf))
    assert s.gps_course_gate == 25.0
    var_h, var_c = math.radians(2.0) ** 2, math.radians(3.0) ** 2
    sigma = math.sqrt(var_h + var_c)
    assert course_gated(math.pi, var_h, var_c, s)  # a reversing car: 180 deg off
    assert course_gated(-math.pi + 4.99 * sigma, var_h, var_c, s)  # within the gate of the reversed heading
    assert not course_gated(math.pi - 5.01 * sigma, var_h, var_c, s)  # fits neither: used
    assert not course_gated(4.99 * sigma, var_h, var_c, s)  # a consistent fix
    # a confident filter wrong by 20 deg: the fix fits neither heading, and is used (no lock-out)
    assert not course_gated(math.radians(20.0), math.radians(0.5) ** 2, var_c, s)
    # a heading as uncertain as the reversal itself: nothing is rejected
    assert not course_gated(math.pi, 0.5, var_c, s)


# ---- a car that reverses ---------------------------------------------------------------------------------


def _reversing_drive():
    """Level, facing north all along: forward at 5 m/s, stop, 20 s in reverse at 2 m/s (course south), forward
    again. The accelerometer holds the true along-track acceleration, the gyro a constant bias."""
    t = np.arange(int(80 * RATE)) / RATE
    knots = np.array([[0, 5], [20, 5], [25, 0], [28, -2], [48, -2], [52, 5], [80, 5]], float)
    v = np.interp(t, knots[:, 0], knots[:, 1])
    a = np.gradient(v, t)
    rng = np.random.default_rng(4)
    bias = np.radians([0.2, -0.1, 0.3])
    gyro = bias + math.radians(0.05) * math.sqrt(RATE) * rng.standard_normal((len(t), 3))
    accel = np.column_stack([a, np.zeros_like(t), np.full_like(t, -G)]) + 0.01 * rng.standard_normal((len(t), 3))
    t_gps = np.arange(0.0, 80.0, 1.0)
    vg = np.interp(t_gps, knots[:, 0], knots[:, 1]) + 0.05 * rng.standard_normal(len(t_gps))
    course = np.where(vg >= 0, 0.0, math.pi)
    gps = np.column_stack([course, np.abs(vg), vg, np.zeros_like(vg), np.zeros_like(vg), np.ones_like(vg)])
    return t, gyro, accel, t_gps, gps


@pytest.mark.parametrize("cls", [Mekf, QuaternionBplpo])
@pytest.mark.parametrize("backend", BACKENDS)
def test_a_reversing_car_s_course_is_rejected_by_the_gate(cls, backend):
    drive = _reversing_drive()
    kw = {"gps_min_speed": 0.5, "gps_course_noise": math.radians(3.0)}
    ctx, out = _run(cls, backend, *drive, **kw)
    heading = np.degrees(out["attitude"].col("heading"))
    assert np.abs(heading).max() < 2.0, np.abs(heading).max()
    n = ctx.counters.get("gps.course_rejected", 0)
    assert 18 <= n <= 26, n  # the reverse leg's fixes at >= 0.5 m/s (27 to 49 s)
    assert ctx.warnings == [COURSE_REJECTED_WARNING.format(node=cls.name)]
    # without the gate the reverse leg's course turns the car round
    ctx_off, off = _run(cls, backend, *drive, **kw, gps_course_gate=1e12)
    assert np.abs(np.degrees(off["attitude"].col("heading"))).max() > 45.0
    assert "gps.course_rejected" not in ctx_off.counters


@pytest.mark.parametrize("cls", [Mekf, QuaternionBplpo])
@pytest.mark.parametrize("backend", BACKENDS)
def test_a_confident_wrong_heading_is_not_locked_out_by_the_gate(cls, backend):
    # a 15 deg yaw step the gyro did not see (as KITTI's interpolated packet gaps give) in a filter whose
    # heading sigma is below a degree: every later course fix is far beyond 5 sigma of the heading, none is
    # a reversal, and the course pulls the heading back
    t, gyro, accel, t_gps, gps = _reversing_drive()
    fwd = t_gps < 18.0
    gyro = gyro.copy()
    gyro[int(10.0 * RATE), 2] += math.radians(15.0) * RATE
    kw = {"gps_min_speed": 0.5, "gps_course_noise": math.radians(1.0), "gyro_noise": 0.001}
    ctx, out = _run(cls, backend, t[t < 18.0], gyro[t < 18.0], accel[t < 18.0], t_gps[fwd], gps[fwd], **kw)
    heading = np.degrees(out["attitude"].col("heading"))
    at = out["attitude"].t
    assert abs(heading[np.searchsorted(at, 10.2)]) > 10.0  # the step happened
    assert np.degrees(out["status"].col("heading_sigma")[np.searchsorted(at, 9.9)]) < 1.5  # 15 deg: > 8 sigma
    # pulled back within seconds (locked out it would stay 15 deg off); the gyro bias took part of the step
    # for bias, which the following fixes work off
    assert np.abs(heading[at > 14.0]).max() < 5.0
    assert "gps.course_rejected" not in ctx.counters


@pytest.mark.skipif(not quaternion_available(), reason="the C core is not built")
@pytest.mark.parametrize("cls", [Mekf, QuaternionBplpo])
def test_the_gate_and_the_nmea_fixes_agree_in_numpy_and_c(cls):
    drive = list(_reversing_drive())
    gps = drive[4].copy()
    gps[::2, 4] = np.nan  # every other fix without vd, as from NMEA
    gps[(drive[3] > 24.5) & (drive[3] < 25.5), 0] = np.nan  # the standing fix: no course
    drive[4] = gps
    kw = {"gps_min_speed": 0.5, "gps_course_noise": math.radians(3.0)}
    (cn, on), (cc, oc) = (_run(cls, b, *drive, **kw) for b in ("numpy", "c"))
    assert cn.counters == cc.counters and cn.counters.get("gps.course_rejected", 0) > 0
    qn, qc = on["attitude"].values[:, 3:], oc["attitude"].values[:, 3:]
    assert np.abs(qn - qc).max() < 1e-9
    assert np.abs(on["bias"].values[:, :3] - oc["bias"].values[:, :3]).max() < 1e-12
    np.testing.assert_array_equal(on["status"].values[:, :5], oc["status"].values[:, :5])


# ---- NMEA fixes aid the filters --------------------------------------------------------------------------


def _sentence(body: str) -> str:
    x = 0
    for ch in body:
        x ^= ord(ch)
    return f"${body}*{x:02X}"


def _nmea_log(path, t_gps, course, speed):
    """RMC and GGA sentences at the fix times (course rad, speed m/s): no vertical velocity in NMEA."""
    t0 = datetime(2026, 12, 16, 12, 0, 0, tzinfo=UTC)
    lines = []
    for t, c, v in zip(t_gps, course, speed):
        ts = (t0 + timedelta(seconds=float(t))).strftime("%H%M%S.%f")[:9]
        lines.append(_sentence(f"GPGGA,{ts},4900.000,N,00824.000,E,1,08,0.9,115.0,M,47.0,M,,"))
        cog = f"{math.degrees(c) % 360.0:.2f}" if v > 0.3 else ""  # a receiver gives no course at a crawl
        lines.append(_sentence(f"GPRMC,{ts},A,4900.000,N,00824.000,E,{v / KNOT:.3f},{cog},161226,,,A"))
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("cls", [Mekf, QuaternionBplpo])
@pytest.mark.parametrize("backend", BACKENDS)
def test_an_nmea_log_through_the_nmea_source_gps_aids_the_filter(cls, backend, tmp_path):
    d = simulate_drive(seed=2)
    _nmea_log(tmp_path / "drive.nmea", d.t_gps, d.gps[:, 0], d.gps[:, 1])
    src = NmeaSource(default_params(NmeaSource) | {"path": str(tmp_path / "drive.nmea")}, NodeContext("gps"))
    gps = src.read(math.inf)["gps"]
    assert len(gps) == len(d.t_gps) and np.isnan(gps.col("vd")).all()
    np.testing.assert_allclose(gps.t, d.t_gps, atol=1e-3)
    kw = {"gyro_bias_sigma0": math.radians(3.0), "gps_min_speed": 0.5}
    ctx, out = _run(cls, backend, d.t, d.gyro, d.accel, gps.t, gps.values, **kw)
    assert out["status"].col("course_available")[len(out["status"]) // 10 :].min() == 1.0
    # the heading of a drive without magnetometer comes from the course alone: within 3 deg after 60 s
    true_heading = quat_to_euler(d.q)[np.searchsorted(d.t, out["attitude"].t), 2]
    err = np.degrees(np.remainder(out["attitude"].col("heading") - true_heading + math.pi, 2 * math.pi) - math.pi)
    late = out["attitude"].t >= 60.0
    assert np.sqrt(np.mean(err[late] ** 2)) < 3.0
