"""The peer wrappers: frames (a device at rest in known attitudes), window independence, 6D mode, and the
plugin's entry-point hook. The wrapped libraries are the real ones (vqf, imufusion, ahrs)."""

import numpy as np
import pytest

from fusionkit.math import rotations as rot  # noqa: E402
from fusionkit.node import NodeContext  # noqa: E402
from fusionkit.records import ACCEL, GYRO, MAG, Chunk  # noqa: E402
from fusionkit_peers.estimators import (  # noqa: E402
    Q_ENU_TO_NED,
    Q_NWU_TO_NED,
    ImufusionEstimator,
    MadgwickEstimator,
    VqfEstimator,
    initial_attitude_ned,
)
from fusionkit.units import STANDARD_GRAVITY

M_NED = np.array([18.0, 0.0, 46.0])  # uT, declination 0: magnetic north is north
CLASSES = [VqfEstimator, ImufusionEstimator, MadgwickEstimator]
ATTITUDES = [(0.0, 0.0, 0.0), (0.4, -0.3, 2.0), (-2.5, 0.7, -1.0), (1.0, 1.2, 0.5)]


def at_rest(q_true, n=3000, rate=100.0, seed=0):
    rng = np.random.default_rng(seed)
    R = rot.quat_to_matrix(q_true)
    t = np.arange(n) / rate
    f = R.T @ np.array([0.0, 0.0, -STANDARD_GRAVITY]) + 0.01 * rng.standard_normal((n, 3))
    m = R.T @ M_NED + 0.1 * rng.standard_normal((n, 3))
    g = 1e-4 * rng.standard_normal((n, 3))
    return t, g, f, m


def drive(cls, t, g, f, m, window=None):
    node = cls({"sample_period": None}, NodeContext(cls.name))
    window = window or (t[-1] + 1.0)
    outs = []
    edges = np.arange(t[0] + window, t[-1] + window + 1e-9, window)
    start = 0
    for t_end in edges:
        stop = int(np.searchsorted(t, t_end))
        sl = slice(start, stop)
        inp = {"gyro": Chunk(GYRO, t[sl], g[sl]), "accel": Chunk(ACCEL, t[sl], f[sl])}
        if m is not None:
            inp["mag"] = Chunk(MAG, t[sl], m[sl])
        outs.append(node.process(inp, float(t_end))["attitude"])
        start = stop
    return Chunk.concat([o for o in outs if len(o)] or outs[:1])


@pytest.mark.parametrize("cls", CLASSES)
@pytest.mark.parametrize("euler", ATTITUDES)
def test_device_at_rest_in_a_known_attitude(cls, euler):
    q_true = rot.euler_to_quat(*euler)
    att = drive(cls, *at_rest(q_true))
    q = att.cols("qw", "qx", "qy", "qz")[-1]
    err = np.degrees(rot.quat_angle(rot.quat_mul(q, rot.quat_conj(q_true))))
    assert err < 0.5, (cls.name, euler, err)
    np.testing.assert_allclose(att.cols("roll", "pitch", "heading")[-1], rot.quat_to_euler(q), atol=1e-12)


@pytest.mark.parametrize("cls", CLASSES)
def test_6d_mode_gets_the_tilt(cls):
    q_true = rot.euler_to_quat(0.4, -0.3, 2.0)
    t, g, f, _ = at_rest(q_true)
    q = drive(cls, t, g, f, None).cols("qw", "qx", "qy", "qz")[-1]
    e = rot.quat_mul(q, rot.quat_conj(q_true))  # heading free: compare the tilt only
    incl = 2 * np.arccos(np.clip(np.sqrt(e[0] ** 2 + e[3] ** 2), 0, 1))
    assert np.degrees(incl) < 0.5


@pytest.mark.parametrize("cls", CLASSES)
def test_window_length_does_not_change_results(cls):
    rng = np.random.default_rng(3)
    n = 800
    t = np.arange(n) / 100.0
    w = 0.8 * np.sin(np.outer(t, [0.7, 1.1, 0.4]) + rng.uniform(0, 6, 3))
    q = [rot.euler_to_quat(0.2, 0.1, 0.3)]
    for k in range(1, n):
        q.append(rot.quat_mul(q[-1], rot.rotvec_to_quat(w[k] * 0.01)))
    q = np.array(q)
    R = rot.quat_to_matrix(q)
    f = np.einsum("nji,j->ni", R, np.array([0.0, 0.0, -STANDARD_GRAVITY]))
    m = np.einsum("nji,j->ni", R, M_NED)
    a = drive(cls, t, w, f, m, window=0.37)
    b = drive(cls, t, w, f, m, window=1.9)
    np.testing.assert_array_equal(a.t, b.t)
    np.testing.assert_allclose(a.values, b.values, atol=1e-12)


def test_frame_turns_are_what_they_claim():
    v = np.array([1.0, 2.0, 3.0])
    np.testing.assert_allclose(rot.quat_rotate(Q_ENU_TO_NED, v), [2.0, 1.0, -3.0], atol=1e-15)
    np.testing.assert_allclose(rot.quat_rotate(Q_NWU_TO_NED, v), [1.0, -2.0, -3.0], atol=1e-15)
    q_true = rot.euler_to_quat(0.3, -1.0, 2.5)
    R = rot.quat_to_matrix(q_true)
    q = initial_attitude_ned(R.T @ np.array([0, 0, -STANDARD_GRAVITY]), R.T @ M_NED)
    assert rot.quat_angle(rot.quat_mul(q, rot.quat_conj(q_true))) < 1e-12


def test_plugin_hook_lists_the_three():
    from fusionkit_peers.plugin import fusionkit_estimators

    classes = fusionkit_estimators()
    assert [c.name for c in classes] == ["vqf", "imufusion", "madgwick"]
    for c in classes:
        assert [p.name for p in c.inputs] == ["gyro", "accel", "mag"] and not c.inputs[2].required
        assert [p.name for p in c.outputs] == ["attitude"]
