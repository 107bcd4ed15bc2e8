"""The true motion: derivatives against finite differences, body rates against quaternion integration,
specific force against the body-frame derivation, and the presets against the paper's description."""

import math

import numpy as np
import pytest
from scipy.integrate import quad

from fusionkit.math.rotations import quat_conj, quat_mul, quat_to_matrix, quat_to_rotvec, rotvec_to_quat, wrap_pi
from fusionkit.sim import trajectory as tr

G = 9.80665
ROUTES = {name: tr.preset_route(name) for name in tr.PRESETS}


def test_smoothstep_values_derivatives_and_integral():
    tau = np.linspace(0.01, 0.99, 41)
    h = 1e-6
    integral, s, ds, dds = tr.smoothstep(tau)
    _, sp, dsp, _ = tr.smoothstep(tau + h)
    _, sm, dsm, _ = tr.smoothstep(tau - h)
    np.testing.assert_allclose(ds, (sp - sm) / (2 * h), atol=1e-8)
    np.testing.assert_allclose(dds, (dsp - dsm) / (2 * h), atol=1e-7)
    for x, i in zip(tau[::8], integral[::8]):
        assert i == pytest.approx(quad(lambda u: tr.smoothstep(u)[1], 0, x)[0], abs=1e-13)
    ends = tr.smoothstep(np.array([0.0, 1.0]))
    np.testing.assert_array_equal(ends[1], [0.0, 1.0])
    np.testing.assert_array_equal(ends[2], [0.0, 0.0])
    np.testing.assert_array_equal(ends[3], [0.0, 0.0])


@pytest.mark.parametrize("name", list(tr.PRESETS))
def test_derivatives_match_finite_differences(name):
    route = ROUTES[name]
    t = np.linspace(0.05, route.duration - 0.05, 4001)
    h = 1e-4
    m, mp, mm = (tr.evaluate(route, t + d) for d in (0.0, h, -h))

    def fd(a_p, a_m):
        return (a_p - a_m) / (2 * h)

    angles_p = np.column_stack([mp.roll, mp.pitch, mp.heading_unwrapped])
    angles_m = np.column_stack([mm.roll, mm.pitch, mm.heading_unwrapped])
    np.testing.assert_allclose(m.euler_rate, fd(angles_p, angles_m), atol=1e-7)
    np.testing.assert_allclose(m.speed_rate, fd(mp.speed, mm.speed), atol=1e-7)
    np.testing.assert_allclose(m.speed, fd(mp.distance, mm.distance), atol=1e-7)
    np.testing.assert_allclose(m.accel_ned, fd(mp.velocity_ned, mm.velocity_ned), atol=1e-6)
    # the body rate from the rotation matrices themselves: [w]x = R^T R'
    omega_x = np.einsum("nji,njk->nik", m.dcm, fd(mp.dcm, mm.dcm))
    w = np.column_stack([omega_x[:, 2, 1], omega_x[:, 0, 2], omega_x[:, 1, 0]])
    np.testing.assert_allclose(m.body_rate, w, atol=1e-7)


def _prefix_product(dq):
    """q_k = dq_0 * dq_1 * ... * dq_k (Hamilton), by a Hillis-Steele scan: log2(n) vectorised steps."""
    q = dq.copy()
    d = 1
    while d < len(q):
        q[d:] = quat_mul(q[:-d], q[d:])
        d *= 2
    return q


@pytest.mark.slow
@pytest.mark.parametrize("name", list(tr.PRESETS))
def test_integrating_body_rates_reproduces_the_attitude(name):
    route = ROUTES[name]
    rate = 250.0
    n = int(route.duration * rate)
    t = np.arange(n + 1) / rate
    mid = tr.evaluate(route, t[:-1] + 0.5 / rate)
    # q_(k+1) = q_k * exp(w(t_k + dt/2) dt): second order, error per step ~ dt^3 |w x w'|
    dq = rotvec_to_quat(mid.body_rate / rate)
    truth = tr.evaluate(route, t)
    q = quat_mul(truth.quat[0], _prefix_product(dq))
    err = np.linalg.norm(quat_to_rotvec(quat_mul(quat_conj(truth.quat[1:]), q)), axis=1)
    assert err.max() < 1e-6, f"attitude drift {err.max():.2e} rad"
    # and the integration is not trivially satisfied: the vehicle did turn a lot
    assert (
        abs(truth.heading_unwrapped[-1] - truth.heading_unwrapped[0]) + np.abs(truth.euler_rate[:, 2]).sum() / rate > 10
    )


@pytest.mark.parametrize("name", list(tr.PRESETS))
def test_specific_force_is_body_frame_acceleration_minus_gravity(name):
    route = ROUTES[name]
    m = tr.evaluate(route, np.arange(0.0, route.duration, 0.05))
    v_body = np.column_stack([m.speed, np.zeros_like(m.speed), np.zeros_like(m.speed)])
    # with v_body = [v, 0, 0]: a_body = v_body' + w x v_body (centripetal term), gravity in body R^T g
    gravity_body = np.einsum("nji,j->ni", m.dcm, [0.0, 0.0, G])
    expected = np.column_stack([m.speed_rate, 0 * m.speed, 0 * m.speed]) + np.cross(m.body_rate, v_body) - gravity_body
    np.testing.assert_allclose(m.specific_force, expected, atol=1e-10)
    # the velocity is along body x: no sideslip, no vertical velocity in the body
    np.testing.assert_allclose(np.einsum("nji,nj->ni", m.dcm, m.velocity_ned), v_body, atol=1e-10)


def test_specific_force_at_rest_level_is_minus_g_down():
    route = tr.preset_route("test1", grade_amplitude=0.0)
    m = tr.evaluate(route, np.linspace(0.0, 54.9, 100))
    np.testing.assert_allclose(m.specific_force, np.tile([0.0, 0.0, -G], (100, 1)), atol=1e-12)
    np.testing.assert_array_equal(m.body_rate, 0.0)
    # on a graded road at rest: still -g in magnitude, tilted by the pitch
    m = tr.evaluate(ROUTES["test1"], np.linspace(0.0, 54.9, 100))
    np.testing.assert_allclose(np.linalg.norm(m.specific_force, axis=1), G, rtol=1e-14)
    np.testing.assert_allclose(m.specific_force[:, 0], G * np.sin(m.pitch), atol=1e-12)


def test_steady_turn_has_the_centripetal_specific_force():
    # a long right turn at constant speed on a level road: at its middle psi'' = 0 and v' = 0
    route = tr.Route((tr.Segment(10, 10.0), tr.Segment(20, 10.0, math.pi)), grade_amplitude=0.0)
    m = tr.evaluate(route, np.array([20.0]))
    psi_dot = 1.875 * math.pi / 20  # S'(1/2) = 30/16
    assert m.euler_rate[0, 2] == pytest.approx(psi_dot, rel=1e-12)
    phi = m.roll[0]
    assert phi == pytest.approx(-math.radians(4.0) / G * 10.0 * psi_dot, rel=1e-12)  # leans outwards (left)
    # centripetal acceleration v psi' to the right in the horizontal plane; the body is rolled by phi
    a_c = 10.0 * psi_dot
    np.testing.assert_allclose(
        m.specific_force[0],
        [0.0, a_c * math.cos(phi) - G * math.sin(phi), -a_c * math.sin(phi) - G * math.cos(phi)],
        atol=1e-12,
    )


@pytest.mark.parametrize("name, duration, first_stop", [("test1", 580.0, 55.0), ("test2", 550.0, 40.0)])
def test_presets_have_the_papers_durations_and_stops(name, duration, first_stop):
    route = ROUTES[name]
    assert route.duration == duration
    t = np.arange(0.0, duration, 0.02)
    m = tr.evaluate(route, t)
    stops = tr.stationary_intervals(route)
    assert stops[0] == (0.0, first_stop)
    stopped = np.zeros(t.shape, bool)
    for a, b in stops:
        stopped |= (t >= a) & (t <= b)
    np.testing.assert_array_equal(m.speed[stopped], 0.0)
    np.testing.assert_array_equal(m.body_rate[stopped], 0.0)
    assert np.all(m.speed[~stopped] > 0)
    assert np.all(m.speed[(t > first_stop) & (t < first_stop + 1)] > 0)
    total = sum(b - a for a, b in stops)
    if name == "test2":
        assert 90.0 <= total <= 110.0


@pytest.mark.parametrize("name", list(tr.PRESETS))
def test_every_heading_is_visited_while_moving_and_the_motion_is_plausible(name):
    route = ROUTES[name]
    m = tr.evaluate(route, np.arange(0.0, route.duration, 0.02))
    moving = m.speed > 3.0
    bins = np.floor(np.mod(m.heading[moving], 2 * np.pi) / np.radians(15)).astype(int)
    assert set(bins) == set(range(24))
    turns = np.diff(np.sign(m.euler_rate[np.abs(m.euler_rate[:, 2]) > 0.05, 2]))
    assert np.any(turns != 0), "needs both left and right turns"
    assert np.abs(m.speed * m.euler_rate[:, 2]).max() < 4.0  # lateral acceleration, m/s^2
    assert np.abs(m.speed_rate).max() < 2.5  # longitudinal, m/s^2
    assert np.degrees(np.abs(m.roll).max()) < 3.0
    assert np.abs(m.pitch).max() <= route.grade_amplitude + 1e-15
    assert m.speed.max() < 20.0  # urban


def test_route_refuses_a_turn_on_the_spot_and_keeps_going_after_its_end():
    with pytest.raises(ValueError, match="heading change"):
        tr.Route((tr.Segment(5, 0.0), tr.Segment(5, 3.0, 1.0)))
    with pytest.raises(ValueError, match="duration"):
        tr.Route((tr.Segment(0, 1.0),))
    route = tr.Route((tr.Segment(10, 5.0, 0.0),), initial_heading=1.0, grade_amplitude=0.0)
    m = tr.evaluate(route, np.array([10.0, 12.0]))
    np.testing.assert_allclose(m.distance, [25.0, 35.0])
    np.testing.assert_allclose(m.speed, 5.0)
    np.testing.assert_allclose(m.heading, 1.0)
    with pytest.raises(ValueError, match="starts at t = 0"):
        tr.evaluate(route, np.array([-1.0]))


def test_heading_is_wrapped_and_quaternion_matches_the_matrix():
    m = tr.evaluate(ROUTES["test1"], np.arange(0.0, 580.0, 0.5))
    assert np.all((m.heading > -np.pi) & (m.heading <= np.pi))
    np.testing.assert_allclose(m.heading, wrap_pi(m.heading_unwrapped), atol=1e-12)
    np.testing.assert_allclose(quat_to_matrix(m.quat), m.dcm, atol=1e-12)


def test_moving_start_has_no_standstill_and_turns_early_like_kitti():
    route = ROUTES["moving_start"]
    assert tr.stationary_intervals(route) == []
    m = tr.evaluate(route, np.arange(0.0, route.duration, 0.02))
    assert m.speed[0] == 8.0 and m.speed.min() >= 4.0  # moving in the first sample, never stopping
    turn = np.degrees(m.heading_unwrapped[np.searchsorted(m.t, 20.0)] - m.heading_unwrapped[0])
    assert 90.0 <= turn <= 120.0  # the KITTI drives: 90 to 124 deg in 20 s
    # the distance integrates the speed from the initial speed (trapezoid on the 0.02 s grid)
    dist = np.concatenate([[0.0], np.cumsum(0.5 * (m.speed[1:] + m.speed[:-1]) * 0.02)])
    np.testing.assert_allclose(m.distance, dist, atol=1e-3)


def test_route_initial_speed_is_checked():
    with pytest.raises(ValueError, match="initial_speed"):
        tr.Route((tr.Segment(5, 3.0),), initial_speed=-1.0)
    # a turn in the first segment is allowed when the drive starts moving
    tr.Route((tr.Segment(5, 3.0, 1.0),), initial_speed=2.0)
