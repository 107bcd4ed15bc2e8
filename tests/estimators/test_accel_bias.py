"""mekf's accelerometer-bias estimate in GPS mode (accel_bias_sigma0 > 0): on the simulated drive without
standstill (tests/estimators/vehicle_sim.py, Table 1 errors incl. the 0.02 g turn-on bias, known), the
estimate converges to the injected bias, the filter's sigma matches the Monte-Carlo spread of its error, the
tilt improves, numpy and C agree, and bplpo refuses the parameter."""

import math

import numpy as np
import pytest

from fusionkit.estimators._quaternion_common import accel_bias_jacobian, default_params
from fusionkit.estimators.bplpo_quaternion import QuaternionBplpo
from fusionkit.estimators.mekf import Mekf
from fusionkit.math.rotations import quat_to_euler
from fusionkit.native.quaternion import quaternion_available
from fusionkit.node import NodeContext
from fusionkit.records import ACCEL, GPS, GYRO, Chunk
from fusionkit.units import STANDARD_GRAVITY

from .vehicle_sim import run_drive, simulate_drive

BACKEND = "c" if quaternion_available() else "numpy"
SIGMA0 = 0.02 * STANDARD_GRAVITY


def _params(backend=BACKEND, **kw):
    return (
        default_params(Mekf)
        | {"backend": backend, "gyro_bias_sigma0": math.radians(3.0), "gps_min_speed": 0.5, "accel_noise": 0.5}
        | {"accel_dynamic_time": 0.2, "accel_bias_sigma0": SIGMA0}
        | kw
    )


def _bias_and_sigma(node):
    if node._core is not None:
        raw = node._core.raw_state
        return np.array(raw.ba[:]), np.sqrt(np.diag(np.array(raw.Pbb[:]).reshape(3, 3)))
    return node.st.ba.copy(), np.sqrt(np.diag(node.Pbb))


def _tilt_sd(drive, out):
    e = quat_to_euler(drive.q)[np.searchsorted(drive.t, out["attitude"].t)]
    err = np.degrees(out["attitude"].values[:, :2] - e[:, :2])
    return err[out["attitude"].t > 60.0].std(axis=0)


def test_accel_bias_jacobian_by_finite_differences():
    # y = (f - ba_hat) / |f - ba_hat| with f = f_true + ba_hat + e (e: the bias error): f - ba_hat = f_true + e,
    # dy/de at e = 0
    f_true = np.array([0.4, -0.3, -9.7])

    def y(e):
        v = f_true + e
        return v / np.linalg.norm(v)

    J = np.column_stack([(y(h) - y(-h)) / 2e-6 for h in np.eye(3) * 1e-6])
    y0, n0 = y(np.zeros(3)), np.linalg.norm(f_true)
    np.testing.assert_allclose(accel_bias_jacobian(y0, n0), J, atol=1e-9)


def test_the_estimate_converges_to_the_injected_bias_and_the_tilt_improves():
    for seed in (1, 2, 3):
        d = simulate_drive(seed=seed)
        node, out = run_drive(Mekf, _params(), d)
        est, sig = _bias_and_sigma(node)
        # the horizontal axes (the tilt's): observable through the turns; body z (along gravity) is not
        # seen by a direction measurement and stays near its prior
        err = np.abs(est[:2] - d.accel_bias[:2])
        assert (err < 3.0 * sig[:2]).all(), (seed, est, d.accel_bias, sig)
        assert (sig[:2] < 0.5 * SIGMA0).all(), sig
        assert sig[2] > 0.8 * SIGMA0
        assert np.linalg.norm(est[:2] - d.accel_bias[:2]) < 0.5 * np.linalg.norm(d.accel_bias[:2])
        _, off = run_drive(Mekf, _params(accel_bias_sigma0=0.0), d)
        assert (_tilt_sd(d, out) < _tilt_sd(d, off)).all()


@pytest.mark.slow
def test_the_filter_sigma_matches_the_monte_carlo_spread():
    # normalised squared error of the horizontal bias axes at the end of the drive, over 12 drives (24
    # values): a consistent filter gives a mean of 1 (chi-square, 24 dof: 0.55 to 1.6 at 98 %). This one is
    # conservative (measured 0.24, a sigma about twice the spread): accel_noise 0.5 is a car's vibration and
    # unmodelled dynamic acceleration, of which the simulation has little. The test holds it from being
    # over-confident (> 1.6) and from a sigma more than 3x the spread (< 0.11)
    nees = []
    for seed in range(1, 13):
        d = simulate_drive(seed=seed)
        node, _ = run_drive(Mekf, _params(), d)
        est, sig = _bias_and_sigma(node)
        nees.extend(((est[:2] - d.accel_bias[:2]) / sig[:2]) ** 2)
    assert 0.11 < float(np.mean(nees)) < 1.6, np.mean(nees)


@pytest.mark.skipif(not quaternion_available(), reason="the C core is not built")
def test_numpy_and_c_agree_with_the_accel_bias():
    d = simulate_drive(seed=2)
    na, oa = run_drive(Mekf, _params("numpy"), d)
    nc, oc = run_drive(Mekf, _params("c"), d)
    assert np.abs(oa["attitude"].values[:, 3:] - oc["attitude"].values[:, 3:]).max() < 1e-9
    assert np.abs(oa["bias"].values - oc["bias"].values).max() < 1e-12
    np.testing.assert_array_equal(oa["status"].values[:, :5], oc["status"].values[:, :5])
    (ba_n, sn), (ba_c, sc) = _bias_and_sigma(na), _bias_and_sigma(nc)
    assert np.abs(ba_n - ba_c).max() < 1e-12 and np.abs(sn - sc).max() < 1e-12
    assert na.ctx.counters == nc.ctx.counters


def test_without_gps_the_accel_bias_is_not_estimated():
    d = simulate_drive(seed=1)
    node, out = run_drive(Mekf, _params(), d, gps=False)
    _, ref = run_drive(Mekf, _params(accel_bias_sigma0=0.0), d, gps=False)
    assert not node.st.ba_active if node._core is None else not node._core.raw_state.ba_active
    np.testing.assert_array_equal(out["attitude"].values, ref["attitude"].values)


@pytest.mark.parametrize("backend", ["numpy"] + (["c"] if quaternion_available() else []))
def test_bplpo_quaternion_refuses_an_accel_bias(backend):
    params = default_params(QuaternionBplpo) | {"backend": backend, "accel_bias_sigma0": 0.1}
    with pytest.raises(ValueError, match="accel_bias_sigma0"):
        QuaternionBplpo(params, NodeContext("bq"))


@pytest.mark.parametrize("backend", ["numpy"] + (["c"] if quaternion_available() else []))
def test_in_an_outage_the_bias_is_only_considered(backend):
    # without GPS velocity the dynamic acceleration is unknown (a long turn's centripetal acceleration is fixed
    # in the body like a bias): the per-sample tilt updates of an outage leave the bias estimate as it was
    d = simulate_drive(seed=1)
    d.gps[d.t_gps >= 40.0] = np.nan
    node = Mekf(_params(backend), NodeContext("m"))

    seen = {}
    for t0, t_end in ((0.0, 38.0), (38.0, 45.0), (45.0, 70.0)):
        a, b = np.searchsorted(d.t, [t0, t_end])
        c, e = np.searchsorted(d.t_gps, [t0, t_end])
        window = {
            "gyro": Chunk(GYRO, d.t[a:b], d.gyro[a:b]),
            "accel": Chunk(ACCEL, d.t[a:b], d.accel[a:b]),
            "gps": Chunk(GPS, d.t_gps[c:e], d.gps[c:e]),
        }
        node.process(window, t_end)
        seen[t_end] = _bias_and_sigma(node)[0]
    assert np.abs(seen[45.0] - seen[38.0]).max() > 1e-4  # the last fixes (38, 39 s) still taught it
    np.testing.assert_array_equal(seen[70.0], seen[45.0])
