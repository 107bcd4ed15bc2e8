"""tilt_heading's two backends held together: the numpy reference and the C core's fk_tilt_heading.

On the committed BROAD fixtures and the simulated experiment, in several window lengths, with NaN, inf and
missing-tilt rows, queries out of time order, ties, a sparse accelerometer held across windows and tilt
from an attitude input: headings equal bit for bit where numpy's sin, cos, atan2 and hypot are the C
library's (checked below; numpy may use its own SIMD versions on other CPUs), within 1e-12 rad in any
case; valid flags, source and counters identical.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
from pathlib import Path

import numpy as np
import pytest

from fusionkit import native
from fusionkit.calibrators.tilt_heading import TiltHeading, roll_pitch_from_specific_force
from fusionkit.math.rotations import euler_to_quat
from fusionkit.node import NodeContext
from fusionkit.plugins import Registry
from fusionkit.records import ACCEL, ATTITUDE, MAG, Chunk

from ._cal_helpers import chunk, make, run

pytestmark = pytest.mark.skipif(not native.available(), reason="the C core is not built")

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "broad"
TOL = 1e-12
G = 9.80665


@functools.cache
def numpy_is_libm() -> bool:
    """Whether numpy's float64 sin, cos, arctan2 and hypot give the C library's bits here (then the two
    backends must agree bit for bit)."""
    libm = ctypes.CDLL(ctypes.util.find_library("m"))
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.uniform(-7, 7, 2000), rng.normal(size=2000) * 1e3])
    y = rng.normal(size=x.size) * rng.choice([1e-3, 1.0, 1e3], size=x.size)
    for name, np_f, args in (
        ("sin", np.sin, (x,)),
        ("cos", np.cos, (x,)),
        ("atan2", np.arctan2, (y, x)),
        ("hypot", np.hypot, (y, x)),
    ):
        f = getattr(libm, name)
        f.restype = ctypes.c_double
        f.argtypes = [ctypes.c_double] * len(args)
        want = np.array([f(*(float(a[i]) for a in args)) for i in range(x.size)])
        if not np.array_equal(np_f(*args), want):
            return False
    return True


def both(inputs, step=None, t0=0.0, t1=None, **params):
    """The node's outputs and counters with backend numpy and with backend c."""
    t1 = t1 if t1 is not None else max(float(np.nanmax(c.t)) for c in inputs.values() if len(c)) + 1.0
    out = {}
    for backend in ("numpy", "c"):
        node = make(TiltHeading, backend=backend, **params)
        assert node.backend == backend
        with np.errstate(invalid="ignore"):
            res = run(node, inputs, t0, t1, step)
        out[backend] = (res.get("heading"), dict(node.ctx.counters), node.hold)
    return out


def assert_same(out):
    (a, ca, ha), (b, cb, hb) = out["numpy"], out["c"]
    assert ca == cb
    assert ha.t == hb.t and np.array_equal(ha.values, hb.values, equal_nan=True)
    if a is None:
        assert b is None
        return
    np.testing.assert_array_equal(a.t, b.t)
    np.testing.assert_array_equal(a.values[:, 1:], b.values[:, 1:])
    ha_, hb_ = a.values[:, 0], b.values[:, 0]
    assert np.array_equal(np.isnan(ha_), np.isnan(hb_))
    ok = ~np.isnan(ha_)
    assert np.max(np.abs(ha_[ok] - hb_[ok]), initial=0.0) <= TOL
    if numpy_is_libm():
        assert (ha_.view(np.int64) == hb_.view(np.int64)).all(), "not bit-equal"


def _source(name, params):
    cls = Registry.load().get(name).cls
    return cls({p.name: p.default for p in cls.params} | params, NodeContext(name)).read(np.inf)


@pytest.mark.parametrize("path", sorted(FIXTURES.glob("*_cut.*")), ids=lambda p: p.name)
@pytest.mark.parametrize("step", [None, 1.0, 0.37])
def test_broad_fixtures(path, step):
    s = _source("broad", {"path": str(path)})
    out = both({"mag": s["mag"], "accel": s["accel"]}, step, t0=float(s["mag"].t[0]), declination=0.07)
    assert_same(out)
    assert len(out["c"][0]) == len(s["mag"])


@pytest.mark.parametrize("step", [None, 0.5])
def test_simulated_experiment(step):
    s = _source("sim_vehicle", {"preset": "test1", "duration": 65.0, "seed": 5})
    assert_same(both({"mag": s["mag"], "accel": s["accel"]}, step, declination=-0.2))
    # the accelerometer at every third sample: the hold carries across windows
    acc = s["accel"]
    sparse = Chunk(ACCEL, acc.t[::3] + 1e-4, acc.values[::3])
    assert_same(both({"mag": s["mag"], "accel": sparse}, step, max_age=0.05))


def _messy(seed, n=3000):
    """Field and specific force of a tumbling body with NaN, inf, zero and -0 entries."""
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.choice([0.0, 0.004, 0.01, 0.7], size=n, p=[0.05, 0.8, 0.14, 0.01]))  # ties and gaps
    f = np.array([0.0, 0.0, -G]) + rng.normal(size=(n, 3)) * rng.choice([0.05, 3.0, 30.0], size=(n, 1))
    m = np.array([21.0, 0.0, 42.0]) + rng.normal(size=(n, 3)) * rng.choice([0.3, 30.0], size=(n, 1))
    for a in (f, m):
        bad = rng.random(a.shape) < 0.02
        a[bad] = rng.choice([0.0, -0.0, np.nan, np.inf, -np.inf], size=int(bad.sum()))
    f[rng.random(n) < 0.01] = 0.0  # no gravity at all: pitch atan2(0, 0)
    return t, f, m


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("step", [None, 0.25, 3.0])
def test_nan_inf_ties_gaps_and_missing_tilt(seed, step):
    t, f, m = _messy(seed)
    rng = np.random.default_rng(100 + seed)
    keep = np.sort(rng.choice(len(t), len(t) // 2, replace=False))
    ta = t[keep] + rng.choice([0.0, 1e-3], size=keep.size)  # some ties with the magnetometer, some later
    ta = np.maximum.accumulate(ta)
    inputs = {"mag": chunk(MAG, t, m), "accel": chunk(ACCEL, ta[5:], f[keep][5:])}  # starts late: no tilt
    out = both(inputs, step, declination=[0.0, 0.3, -3.0, np.pi][seed], max_age=0.02)
    assert_same(out)
    counters = out["c"][1]
    assert counters["no_tilt"] > 0 and counters["accel_not_gravity"] > 0 and counters["invalid"] > 0


def test_same_times_as_the_accelerometer():
    t, f, m = _messy(7)
    t = np.cumsum(np.full(len(t), 0.0035))  # one IMU: the hold's own-rows path
    assert_same(both({"mag": chunk(MAG, t, m), "accel": chunk(ACCEL, t, f)}, 1.0))


def test_magnetometer_out_of_time_order():
    t, f, m = _messy(8)
    rng = np.random.default_rng(8)
    tm = t + rng.normal(size=t.size) * 0.05  # queries that step back
    tm[rng.random(t.size) < 0.01] = np.nan
    node_inputs = {"mag": Chunk(MAG, tm, m), "accel": chunk(ACCEL, t, f)}
    out = {}
    for backend in ("numpy", "c"):
        node = make(TiltHeading, backend=backend)
        with np.errstate(invalid="ignore"):
            res = node.process(node_inputs, 1e9)["heading"]
        out[backend] = (res, dict(node.ctx.counters), node.hold)
    assert_same(out)


def test_accelerometer_out_of_time_order_gives_the_reference():
    """An accelerometer chunk not in time order: the C kernel refuses it and the node uses the numpy path."""
    t, f, m = _messy(9, n=200)
    ta = t.copy()
    ta[50], ta[51] = ta[51] + 0.5, ta[50]
    assert_same(both({"mag": chunk(MAG, t, m), "accel": chunk(ACCEL, ta, f)}))


def test_tilt_from_attitude_and_empty_windows():
    t, f, m = _messy(10)
    roll, pitch = roll_pitch_from_specific_force(np.nan_to_num(f, posinf=1.0, neginf=-1.0))
    heading = np.linspace(-3, 3, len(t))
    att = np.column_stack([roll, pitch, heading, euler_to_quat(roll, pitch, heading)])
    att[::17, :2] = np.nan
    ta = np.maximum.accumulate(t + 0.002)
    inputs = {"mag": chunk(MAG, t, m), "attitude": chunk(ATTITUDE, ta[::2], att[::2])}
    assert_same(both(inputs, 0.05, tilt_from="attitude", max_age=0.01))


def test_accel_roll_pitch_is_the_c_core_s():
    """The node's levelling and the C core's accel_roll_pitch (ekf's measurement, the FMUs' heading aid):
    hypot in both, the same bits."""
    lib = native.library()
    t, f, _ = _messy(11, n=2000)
    roll, pitch = roll_pitch_from_specific_force(f)
    r, p = ctypes.c_double(), ctypes.c_double()
    got = np.empty((len(f), 2))
    for k, row in enumerate(f):
        lib.fk_accel_roll_pitch((ctypes.c_double * 3)(*row), ctypes.byref(r), ctypes.byref(p))
        got[k] = r.value, p.value
    np.testing.assert_array_equal(got, np.column_stack([roll, pitch]))


def test_backend_c_unavailable_is_a_clear_error(monkeypatch):
    monkeypatch.setattr(native, "unavailable_reason", lambda: "the C core library x is not built")
    from fusionkit.calibrators._common import CalibrationError

    with pytest.raises(CalibrationError, match="backend 'c'.*not built.*backend 'numpy'"):
        make(TiltHeading, backend="c")
