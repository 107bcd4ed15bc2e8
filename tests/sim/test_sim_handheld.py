"""The sim_handheld source and its motion: exact kinematics with taps and vibration, every attitude, and
the field of each magnetic disturbance kind (turns with the body; depends on the position)."""

import math

import numpy as np
import pytest

from fusionkit.math.rotations import quat_conj, quat_mul, quat_to_rotvec
from fusionkit.node import NodeContext
from fusionkit.sim import disturbances as ds
from fusionkit.sim import handheld as hh
from fusionkit.sources.sim_handheld import SimHandheld

G = 9.80665
CLEAN = dict(
    gyro_noise_density=0.0,
    gyro_turn_on_bias=0.0,
    gyro_bias_instability=0.0,
    accel_noise_density=0.0,
    accel_turn_on_bias=0.0,
    mag_noise=0.0,
)
TAPS = [30.0, 30.0, 2.0, 31.5, 40.0, 3.0, 60.0, 25.0, 1.0]
VIB = [25.0, 5.0, 0.5, 40.0, 3.0, 0.3]


def make(**overrides) -> SimHandheld:
    params = {p.name: p.default for p in SimHandheld.params}
    assert not set(overrides) - set(params), set(overrides) - set(params)
    params.update(overrides)
    return SimHandheld(params, NodeContext("imu"))


def streams(src):
    return src.read(math.inf)


@pytest.fixture(scope="module")
def perturbed():
    src = make(seed=2, taps=TAPS, vibration=VIB, vibration_interval=[100.0, 110.0], **CLEAN)
    return src


def test_every_attitude_is_visited():
    m = hh.evaluate(hh.preset_moves("all_attitudes"), np.arange(0.0, 211.0, 0.01))
    pitch, roll, heading = np.degrees(m.euler[:, 1]), np.degrees(m.euler[:, 0]), np.degrees(m.euler[:, 2])
    assert pitch.max() > 87.9 and pitch.min() < -89.99  # both gimbal-lock regions
    assert np.abs(roll[np.abs(pitch) < 45]).max() > 179  # upside down
    assert set(np.floor((heading[np.abs(pitch) < 45] + 180) / 15).astype(int)) >= set(range(24))
    np.testing.assert_allclose(m.position[-1], 0.0, atol=1e-12)  # back where it started
    assert m.position[:, 0].max() == pytest.approx(2.0)


def test_kinematics_with_taps_and_vibration_match_finite_differences(perturbed):
    moves, pert = perturbed.moves, perturbed.perturbation
    # around the taps, inside the vibration and in plain motion
    t = np.concatenate([np.linspace(29.9, 32.0, 800), np.linspace(100.2, 101.0, 800), np.linspace(10.5, 12.0, 50)])
    h = 1e-5
    m, mp, mm = (hh.evaluate(moves, t + d, pert) for d in (0.0, h, -h))
    # body rate from the attitudes: q(t + h) = q(t - h) exp(w 2h) to second order
    w_fd = quat_to_rotvec(quat_mul(quat_conj(mm.quat), mp.quat)) / (2 * h)
    np.testing.assert_allclose(m.body_rate, w_fd, atol=2e-5 * max(1.0, np.abs(m.body_rate).max()))
    np.testing.assert_allclose(m.velocity, (mp.position - mm.position) / (2 * h), atol=1e-7)
    np.testing.assert_allclose(m.accel, (mp.velocity - mm.velocity) / (2 * h), atol=2e-4)
    f = np.einsum("nji,nj->ni", m.dcm, m.accel - [0.0, 0.0, G])
    np.testing.assert_allclose(m.specific_force, f, atol=1e-12)
    # the taps are as strong as asked: peak acceleration at the tap time (the base motion is smooth there)
    at = hh.evaluate(moves, np.array([30.0, 31.5]), pert)
    base = hh.evaluate(moves, np.array([30.0, 31.5]))
    np.testing.assert_allclose(np.linalg.norm(at.accel - base.accel, axis=1), [30.0, 40.0], rtol=1e-9)


def test_sensors_without_errors_read_the_truth(perturbed):
    s = streams(perturbed)
    truth = perturbed.truth
    np.testing.assert_allclose(s["gyro"].values, truth.body_rate, atol=1e-15)
    np.testing.assert_allclose(s["accel"].values, truth.specific_force, atol=1e-13)
    np.testing.assert_allclose(s["reference"].cols("qw", "qx", "qy", "qz"), truth.quat, atol=0)
    # the undisturbed field: the Earth's, rotated into the body; its magnitude never changes
    np.testing.assert_allclose(np.linalg.norm(s["mag"].values, axis=1), 49.8, rtol=1e-12)


def test_attached_magnet_field_turns_with_the_body():
    moment, offset = np.array([0.02, 0.01, -0.01]), np.array([0.05, 0.0, 0.0])
    src = make(
        attached_moment=moment.tolist(),
        attached_offset=offset.tolist(),
        attached_interval=[20.0, 60.0],
        attached_soft_iron=[0.1, 0, 0, 0, 0.05, 0, 0, 0, -0.05],
        **CLEAN,
    )
    s = streams(src)
    t, mag = s["mag"].t, s["mag"].values
    earth = np.einsum("nji,j->ni", src.truth.dcm, src.field_ned)
    on = (t >= 20.0) & (t < 60.0)
    extra = mag - earth
    # outside the interval nothing; inside, hard iron: the dipole field at -offset (the independent
    # on-axis formula for the x component: mu0/(4 pi) 2 m_x / r^3), plus the soft-iron change of the Earth field
    np.testing.assert_allclose(extra[~on], 0.0, atol=1e-12)
    b = extra[on] - earth[on] * np.array([0.1, 0.05, -0.05])
    np.testing.assert_allclose(b, np.broadcast_to(ds.dipole_field(moment, -offset), b.shape), atol=1e-12)
    assert b[0, 0] == pytest.approx(0.1 * 2 * 0.02 / 0.05**3)
    # constant in the body frame, so in NED it turns with the body: over the tour it points everywhere
    b_ned = np.einsum("nij,nj->ni", src.truth.dcm[on], b)
    u = b_ned / np.linalg.norm(b_ned, axis=1, keepdims=True)
    assert (u @ u[0]).min() < -0.5  # at some time it points more than 120 deg away from where it began
    assert src.state_metadata()["attached_interval_s"] == [20.0, 60.0]


def test_stationary_magnets_field_depends_on_position_only():
    magnets = [1.0, 0.3, 0.0, 0.0, 0.0, 3.0, 1.5, -0.25, 0.1, 2.0, 0.0, 0.0]
    src = make(magnets=magnets, **CLEAN)
    s = streams(src)
    tr = src.truth
    rows = np.array(magnets).reshape(-1, 6)
    extra_ned = np.einsum("nij,nj->ni", tr.dcm, s["mag"].values) - src.field_ned
    # independent: each dipole by the textbook formula at the true position
    expected = np.zeros_like(extra_ned)
    for row in rows:
        r = tr.position - row[:3]
        d = np.linalg.norm(r, axis=1, keepdims=True)
        rh = r / d
        expected += 0.1 * (3 * rh * np.sum(rh * row[3:], axis=1, keepdims=True) - row[3:]) / d**3
    np.testing.assert_allclose(extra_ned, expected, atol=1e-9)
    # the same place gives the same NED field whatever the attitude: through the tour (10 to 73 s) the
    # body turns through every attitude at the origin, and the field it feels there stays put
    tour = (s["mag"].t > 10.0) & (s["mag"].t < 73.0)
    np.testing.assert_allclose(extra_ned[tour], np.broadcast_to(extra_ned[tour][0], extra_ned[tour].shape), atol=1e-9)
    start = s["mag"].t < 10.0
    mid = (s["mag"].t > 73.0) & (s["mag"].t < 93.0)  # the walk past the magnets
    walk = np.linalg.norm(extra_ned[mid], axis=1)
    assert walk.max() > 10.0 > 20 * np.linalg.norm(extra_ned[start], axis=1).max()
    assert walk.max() - walk.min() > 10.0  # it varies in space, along the walk


def test_seeded_and_disturbances_leave_the_sensor_noise_alone():
    a, b = streams(make(seed=5)), streams(make(seed=5))
    np.testing.assert_array_equal(a["gyro"].values, b["gyro"].values)
    c = streams(make(seed=5, taps=TAPS))
    quiet = c["gyro"].t < 29.0
    np.testing.assert_array_equal(a["gyro"].values[quiet], c["gyro"].values[quiet])
    # a tap knocks the attitude, so the field turns with it for a few tap widths; elsewhere the same noise
    far = np.min(np.abs(c["mag"].t[:, None] - np.array(TAPS[::3])[None, :]), axis=1) > 0.2
    np.testing.assert_array_equal(a["mag"].values[far], c["mag"].values[far])
    assert not np.array_equal(streams(make(seed=6))["gyro"].values, a["gyro"].values)


def test_bad_parameters_say_what_is_wrong():
    with pytest.raises(ValueError, match="vibration_interval"):
        make(vibration=VIB)
    with pytest.raises(ValueError, match="groups of 6"):
        make(magnets=[1.0, 2.0])
    with pytest.raises(ValueError, match="start < end"):
        make(attached_interval=[5.0, 1.0])
    with pytest.raises(ValueError, match="duration"):
        make(duration=1000.0)
