"""``backend: c`` of the quaternion estimators (``mekf``, ``bplpo`` with ``model: quaternion``) against
``backend: numpy`` (the Python reference, fusionkit/estimators/_quaternion_common.py).

The C core (core/src/quaternion.c, bound by fusionkit/native/quaternion.py) must give the same
outputs: attitude within 1e-9 rad, bias (and its 1-sigma) within 1e-12 rad/s, the status flags (rest,
accel_gated, mag_available, course_available) identical, mag_trust within 1e-9, the same rows at the same times, the same counters and
warnings. On the simulated experiment (tumbling through pitch +-90 deg, rest phases, a magnet), on
synthetic streams that exercise every input rule, on a simulated drive with GPS (with and without
magnetometer, with outages and invalid fixes), the mag_heading input and a field that changes, on the two
committed BROAD fixtures (9D and 6D), and
(slow) on every BROAD trial in ../shared/data. A run split into windows must equal an unbroken run, and
a state taken out of one filter and put into another must continue it exactly.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pytest

from fusionkit.estimators._quaternion_common import STATUS, default_params
from fusionkit.estimators.bplpo_node import Bplpo
from fusionkit.estimators.bplpo_quaternion import QuaternionBplpo
from fusionkit.estimators.mekf import Mekf
from fusionkit.native import quaternion as qcore
from fusionkit.math import lq
from fusionkit.math import rotations as rot
from fusionkit.models import quaternion as qm
from fusionkit.node import NodeContext
from fusionkit.records import ACCEL, GYRO, MAG, Chunk, merge_order

from .quaternion_sim import clean_field_params, simulate

ATT_TOL = 1e-9  # rad
BIAS_TOL = 1e-12  # rad/s
INNOV_TOL = 1e-8  # rad: innovation_norm is an acos near 0, which amplifies round-off (d acos / dc ~ 1/angle)
FLAGS = ("rest", "accel_gated", "mag_available", "course_available")
FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "broad"
SHARED_BROAD = Path(__file__).resolve().parents[3] / "shared" / "data" / "broad"

pytestmark = pytest.mark.skipif(
    not qcore.quaternion_available(), reason="no C compiler: the quaternion C core cannot be built"
)

VARIANTS = [
    (Mekf, {}),
    (QuaternionBplpo, {}),
    (QuaternionBplpo, {"gain_refresh_steps": 1}),
    (QuaternionBplpo, {"gain_refresh_steps": 3, "hybrid_order": 3, "hybrid_intervals": 2}),
    # the rate-proportional gyro noise (in Mekf.predict, and in the BPLPO value matrix at each refresh)
    (Mekf, {"gyro_scale_noise": 0.01}),
    (QuaternionBplpo, {"gyro_scale_noise": 0.01}),
]
IDS = [f"{c.name}-{'-'.join(f'{k}{v}' for k, v in x.items()) or 'default'}" for c, x in VARIANTS]


# ----------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------


def _node(cls, backend, params=None, ctx=None, **kw):
    p = dict(params) if params is not None else default_params(cls)
    p.update(kw, backend=backend)
    node = cls(p, ctx or NodeContext(cls.name))
    assert backend == "auto" or node.backend == backend
    return node


def _windows(node, inputs: dict[str, Chunk], edges) -> dict[str, Chunk]:
    """Feed the inputs in windows [edges[k], edges[k+1]); concatenated outputs."""
    outs: dict[str, list] = {}
    for a, b in zip(edges[:-1], edges[1:]):
        window = {k: c.slice_time(a, b) if hasattr(c, "slice_time") else _cut(c, a, b) for k, c in inputs.items()}
        for k, c in node.process(window, b).items():
            if len(c):
                outs.setdefault(k, []).append(c)
    return {k: Chunk.concat(v) for k, v in outs.items()}


def _cut(c: Chunk, a: float, b: float) -> Chunk:
    keep = (c.t >= a) & (c.t < b)
    return Chunk(c.rtype, c.t[keep], c.values[keep])


def assert_same_outputs(a: dict[str, Chunk], b: dict[str, Chunk]) -> None:
    assert set(a) == set(b) == {"attitude", "bias", "status"}
    for port in a:
        np.testing.assert_array_equal(a[port].t, b[port].t, err_msg=port)
    att_a, att_b = a["attitude"], b["attitude"]
    qa, qb = att_a.cols("qw", "qx", "qy", "qz"), att_b.cols("qw", "qx", "qy", "qz")
    # rotation angle between the two estimates, and the Euler angles (continuous away from +-90 deg pitch)
    dq = rot.quat_mul(qa, rot.quat_conj(qb))
    angle = 2 * np.arctan2(np.linalg.norm(dq[:, 1:], axis=1), np.abs(dq[:, 0]))
    assert angle.max() <= ATT_TOL, angle.max()
    assert np.abs(qa - qb).max() <= ATT_TOL
    bias = np.abs(a["bias"].values - b["bias"].values)
    assert bias.max() <= BIAS_TOL, bias.max(axis=0)
    sa, sb = a["status"], b["status"]
    for flag in FLAGS:
        np.testing.assert_array_equal(sa.col(flag), sb.col(flag), err_msg=flag)
    for name in ("mag_trust", "innovation_norm", "mag_innovation", "heading_sigma"):
        d = np.abs(sa.col(name) - sb.col(name))
        assert d.max() <= (INNOV_TOL if name == "innovation_norm" else ATT_TOL), (name, d.max())


def _sim_inputs(sim, with_mag=True) -> dict[str, Chunk]:
    inputs = {"gyro": Chunk(GYRO, sim.t, sim.gyro), "accel": Chunk(ACCEL, sim.t, sim.accel)}
    if with_mag:
        inputs["mag"] = Chunk(MAG, sim.t, sim.mag)
    return inputs


@pytest.fixture(scope="module")
def magnet_sim():
    return simulate(magnet_window=(14.0, 19.0))


# ----------------------------------------------------------------------------------------------
# the simulated experiment
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("with_mag", [True, False], ids=["9D", "6D"])
@pytest.mark.parametrize("cls,extra", VARIANTS, ids=IDS)
def test_simulated_experiment_c_equals_numpy(cls, extra, with_mag, magnet_sim):
    """Tumbling through pitch +-90 deg at 4 rad/s, two rest phases, a magnet near the sensor for 5 s."""
    params = clean_field_params(cls, **extra)
    inputs = _sim_inputs(magnet_sim, with_mag)
    edges = np.arange(0.0, 41.0, 0.5)
    ctx_n, ctx_c = NodeContext("q"), NodeContext("q")
    a = _windows(_node(cls, "numpy", params, ctx_n), inputs, edges)
    b = _windows(_node(cls, "c", params, ctx_c), inputs, edges)
    assert_same_outputs(a, b)
    assert ctx_n.counters == ctx_c.counters and ctx_n.warnings == ctx_c.warnings
    st = b["status"]
    # the run exercised what it is meant to: rest, motion, and (9D) the magnet's loss of trust
    assert st.col("rest").any() and not st.col("rest").all()
    if with_mag:
        magnet = (st.t >= 14.0) & (st.t < 19.0)
        before = (st.t >= 2.0) & (st.t < 14.0)
        assert st.col("mag_trust")[magnet].min() < 0.01 and st.col("mag_trust")[before].min() > 0.8
        assert st.col("mag_available").any()
    else:
        assert not st.col("mag_available").any()


def test_bplpo_node_with_model_quaternion_c_equals_numpy(magnet_sim):
    """The registered ``bplpo`` plugin with ``model: quaternion`` passes ``backend`` to the quaternion observer."""
    base = {p.name: p.default for p in Bplpo.params}
    base.update(clean_field_params(QuaternionBplpo), model="quaternion")
    base = {k: v for k, v in base.items() if k in {p.name for p in Bplpo.params}}
    inputs = _sim_inputs(magnet_sim)
    outs = {}
    for backend in ("numpy", "c"):
        node = Bplpo({**base, "backend": backend}, NodeContext("bplpo"))
        assert node.impl.backend == backend
        outs[backend] = node.process(inputs, 41.0)
    assert_same_outputs(outs["numpy"], outs["c"])


# ----------------------------------------------------------------------------------------------
# every input rule, on synthetic streams
# ----------------------------------------------------------------------------------------------


def synthetic_streams() -> dict[str, Chunk]:
    """The simulation with NaN samples, a repeated and a backwards gyro time, a zero accelerometer sample,
    a degenerate field, a tap and a sustained acceleration (gated), and the magnetometer at its own rate."""
    sim = simulate(duration=24.0, seed=5)
    t = sim.t.copy()
    gyr, acc = sim.gyro.copy(), sim.accel.copy()
    acc[300] = np.nan
    gyr[310] = np.nan
    acc[400] = 0.0
    acc[1200:1203] += np.array([0.0, 40.0, 0.0])
    sus = (t >= 15.0) & (t < 19.0)
    R = rot.quat_to_matrix(sim.q[sus])
    acc[sus] += np.einsum("nji,j->ni", R, np.array([3.0, 0.0, -3.0]))
    tg = t.copy()
    tg[500] = tg[499]  # a repeated gyro time
    tg[800] = tg[798]  # a gyro time before the previous one
    # magnetometer at 37 Hz, offset from the gyro clock, one NaN sample and one degenerate (vertical) field
    tm = np.arange(0.013, t[-1], 1 / 37.0)
    qm_ = rot.quat_normalize(np.array([np.interp(tm, t, sim.q[:, i]) for i in range(4)]).T)
    mag = np.einsum("nji,j->ni", rot.quat_to_matrix(qm_), np.array([18.0, 1.5, 46.0]))
    mag[100] = np.nan
    mag[200] = 0.0
    return {"gyro": Chunk(GYRO, tg, gyr), "accel": Chunk(ACCEL, t, acc), "mag": Chunk(MAG, tm, mag)}


@pytest.mark.parametrize("cls,extra", VARIANTS, ids=IDS)
def test_input_rules_c_equals_numpy(cls, extra):
    inputs = synthetic_streams()
    edges = np.append(np.arange(0.0, 24.0, 1.0), 25.0)
    params = clean_field_params(cls, **extra)
    ctx_n, ctx_c = NodeContext("q"), NodeContext("q")
    node_n, node_c = _node(cls, "numpy", params, ctx_n), _node(cls, "c", params, ctx_c)
    a = _windows(node_n, inputs, edges)
    b = _windows(node_c, inputs, edges)
    # a late window with a gyro sample older than the last one (within a window merge_order sorts)
    late = {"gyro": Chunk(GYRO, np.array([10.0]), np.zeros((1, 3)))}
    assert not any(len(c) for c in node_n.process(late, 26.0).values())
    assert not any(len(c) for c in node_c.process(late, 26.0).values())
    assert_same_outputs(a, b)
    assert ctx_n.counters == ctx_c.counters and ctx_n.warnings == ctx_c.warnings
    for key in ("gyro.nan", "accel.nan", "mag.nan", "gyro.out_of_order", "accel.zero", "accel.gated", "mag.degenerate"):
        assert ctx_c.counters.get(key, 0) >= 1, key


def test_unsorted_chunk_takes_the_merge_order():
    """A window whose gyro times go backwards is consumed in merge_order's order by both backends."""
    inputs = synthetic_streams()
    g = inputs["gyro"]
    tg = g.t.copy()
    tg[1000], tg[1001] = tg[1001], tg[1000]
    inputs["gyro"] = Chunk(GYRO, tg, g.values)
    chunks = {k: inputs[k] for k in ("gyro", "accel", "mag")}
    ports, _ = merge_order(chunks, ("gyro", "accel", "mag"))
    assert len(ports) == sum(len(c) for c in chunks.values())
    ctx_n, ctx_c = NodeContext("q"), NodeContext("q")
    a = _node(Mekf, "numpy", clean_field_params(Mekf), ctx_n).process(inputs, 30.0)
    b = _node(Mekf, "c", clean_field_params(Mekf), ctx_c).process(inputs, 30.0)
    assert_same_outputs(a, b)
    assert ctx_n.counters == ctx_c.counters


# ----------------------------------------------------------------------------------------------
# the GPS, heading-aid and disturbed-field paths, on a simulated drive
# ----------------------------------------------------------------------------------------------

DRIVE_END = 60.0  # s of the drive: the pull-away and the first turns


@pytest.fixture(scope="module")
def drive_inputs():
    """The simulated drive (vehicle_sim, 50 Hz IMU, 1 Hz GPS) cut to DRIVE_END, with a GPS outage (NaN rows
    from 20 to 26 s: longer than gps_timeout) and invalid fixes (valid 0 at 40 and 41 s), a magnetometer at
    25 Hz whose field changes to a new homogeneous one at 45 s (a disturbed field that the reference then
    learns), and a heading aid at 10 Hz with NaN and invalid records."""
    from fusionkit.records import GPS, HEADING
    from .vehicle_sim import simulate_drive

    d = simulate_drive(seed=2)
    keep, keep_gps = d.t < DRIVE_END, d.t_gps < DRIVE_END
    t, q = d.t[keep], d.q[keep]
    t_gps, gps = d.t_gps[keep_gps], d.gps[keep_gps].copy()
    gps[(t_gps >= 20.0) & (t_gps < 26.0)] = np.nan
    gps[np.isin(t_gps, (40.0, 41.0)), 5] = 0.0
    rng = np.random.default_rng(11)
    tm = t[::2] + 0.003
    field = np.where((tm >= 45.0)[:, None], np.array([14.0, 6.0, 52.0]), np.array([18.0, 1.5, 46.0]))
    mag = np.einsum("nji,nj->ni", rot.quat_to_matrix(q[::2]), field) + 0.3 * rng.standard_normal((tm.size, 3))
    th = t[::5] + 0.001
    heading = rot.quat_to_euler(q[::5])[:, 2] + 0.02 * rng.standard_normal(th.size)
    hv = np.column_stack([heading, np.ones(th.size), np.full(th.size, 2.0)])
    hv[30:40, 1] = 0.0  # invalid records: the aid says not to use them
    hv[60:65] = np.nan  # an outage
    return {
        "gyro": Chunk(GYRO, t, d.gyro[keep]),
        "accel": Chunk(ACCEL, t, d.accel[keep]),
        "gps": Chunk(GPS, t_gps, gps),
        "mag": Chunk(MAG, tm, mag),
        "mag_heading": Chunk(HEADING, th, hv),
    }


DRIVE_MODES = {
    "gps": ("gps",),
    "gps-mag": ("gps", "mag"),
    "gps-heading": ("gps", "mag_heading"),
    "heading": ("mag_heading",),
    "mag-disturbed": ("mag",),
}


@pytest.mark.parametrize("mode", list(DRIVE_MODES))
@pytest.mark.parametrize("cls,extra", VARIANTS[:3], ids=IDS[:3])
def test_drive_with_gps_and_heading_aids_c_equals_numpy(cls, extra, mode, drive_inputs):
    """GPS with and without magnetometer, the mag_heading input, and a field that changes (a disturbed field
    the reference then adopts): every new path, in 1 s windows."""
    ports = ("gyro", "accel") + DRIVE_MODES[mode]
    inputs = {k: drive_inputs[k] for k in ports}
    params = {**default_params(cls), "gyro_bias_sigma0": np.radians(3.0), **extra}
    edges = np.arange(0.0, DRIVE_END + 1.0, 1.0)
    ctx_n, ctx_c = NodeContext("q"), NodeContext("q")
    a = _windows(_node(cls, "numpy", params, ctx_n), inputs, edges)
    b = _windows(_node(cls, "c", params, ctx_c), inputs, edges)
    assert_same_outputs(a, b)
    assert ctx_n.counters == ctx_c.counters and ctx_n.warnings == ctx_c.warnings
    st = b["status"]
    # the run exercised what it is meant to
    assert not st.col("rest")[st.t > 2.0].any() or "gps" not in ports
    if "gps" in ports:
        course = st.col("course_available")
        assert course.any() and not course[(st.t > 22.0) & (st.t < 25.5)].any()  # lost in the outage
    else:
        assert not st.col("course_available").any()
    if "mag" in ports:
        trust = st.col("mag_trust")
        # the new field at 45 s is a disturbance until the reference learns it (trust 0.6 to 0.85 at the
        # default mag_disturbance_time of 3 s)
        assert trust[st.t < 40.0].max() > 0.99 and trust[(st.t > 46.0) & (st.t < 50.0)].max() < 0.9
    if "mag_heading" in ports or "mag" in ports:
        assert st.col("mag_available").any()
    else:
        assert not st.col("mag_available").any()


def test_gps_state_equals_numpy(drive_inputs):
    """The GPS bookkeeping of the C state (fix, velocity, interval integral, course noise) against numpy's."""
    inputs = {k: _cut(drive_inputs[k], 0.0, 33.5) for k in ("gyro", "accel", "gps", "mag")}
    params = default_params(Mekf)
    n, c = _node(Mekf, "numpy", params), _node(Mekf, "c", params)
    n.process(inputs, 33.5)
    c.process(inputs, 33.5)
    raw, st = c._core.raw_state, n.st
    assert raw.gps.t_fix == st.gps.t_fix and raw.gps.speed == st.gps.speed
    np.testing.assert_array_equal(np.array(raw.gps.velocity[:]), st.gps.velocity)
    assert raw.gps.t_course_used == st.gps.t_course_used and abs(raw.gps.course_r - st.gps.course_r) < 1e-15
    assert st.f_time > 0 and abs(raw.f_time - st.f_time) < 1e-12
    assert np.abs(np.array(raw.f_sum[:]) - st.f_sum).max() < 1e-9
    assert abs(raw.mag_r - st.mag_r) < 1e-12


@pytest.mark.parametrize("cls,extra", VARIANTS[:2], ids=IDS[:2])
def test_drive_with_every_port_does_not_depend_on_the_window_length_and_resumes(cls, extra, drive_inputs):
    """All five ports at once: a run split into odd windows equals an unbroken one, and a state taken
    mid-drive (between GPS fixes, with an interval integral under way) continues exactly."""
    params = {**default_params(cls), **extra}
    whole = _node(cls, "c", params).process(drive_inputs, DRIVE_END + 1.0)
    assert whole["status"].col("course_available").any() and whole["status"].col("mag_available").any()
    split = _windows(_node(cls, "c", params), drive_inputs, np.append(np.arange(0.0, DRIVE_END, 0.37), DRIVE_END + 1.0))
    for port in whole:
        np.testing.assert_array_equal(split[port].values, whole[port].values)
    first = {k: _cut(c, 0.0, 33.5) for k, c in drive_inputs.items()}
    second = {k: _cut(c, 33.5, DRIVE_END + 1.0) for k, c in drive_inputs.items()}
    node = _node(cls, "c", params)
    node.process(first, 33.5)
    assert node._core.raw_state.f_time > 0
    restored = _node(cls, "c", params)
    restored._core.set_state(node._core.get_state())
    ref, again = node.process(second, DRIVE_END + 1.0), restored.process(second, DRIVE_END + 1.0)
    for port in ref:
        np.testing.assert_array_equal(again[port].values, ref[port].values)


# ----------------------------------------------------------------------------------------------
# windows and state
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("cls,extra", VARIANTS[:3], ids=IDS[:3])
def test_c_backend_does_not_depend_on_the_window_length(cls, extra):
    inputs = synthetic_streams()
    params = clean_field_params(cls, **extra)
    whole = _node(cls, "c", params).process(inputs, 30.0)
    for step in (0.013, 0.25, 1.0, 7.3):
        split = _windows(_node(cls, "c", params), inputs, np.append(np.arange(0.0, 24.0, step), 30.0))
        for port in whole:
            np.testing.assert_array_equal(split[port].t, whole[port].t)
            np.testing.assert_array_equal(split[port].values, whole[port].values)


@pytest.mark.parametrize("cls,extra", VARIANTS[:3], ids=IDS[:3])
def test_state_round_trip(cls, extra, magnet_sim):
    """get_state / set_state: a filter restored into a fresh instance continues exactly; the C state equals
    the numpy state (q, b, covariance, detectors) at the cut."""
    params = clean_field_params(cls, **extra)
    inputs = _sim_inputs(magnet_sim)
    first = {k: _cut(c, 0.0, 21.0) for k, c in inputs.items()}
    second = {k: _cut(c, 21.0, 41.0) for k, c in inputs.items()}
    unbroken = _node(cls, "c", params)
    unbroken.process(first, 21.0)
    snapshot = unbroken._core.get_state()
    ref = unbroken.process(second, 41.0)
    restored = _node(cls, "c", params)
    restored._core.set_state(snapshot)
    again = restored.process(second, 41.0)
    for port in ref:
        np.testing.assert_array_equal(again[port].values, ref[port].values)
    with pytest.raises(ValueError, match="bytes"):
        restored._core.set_state(snapshot[:-8])
    # the C state at the cut against the numpy state at the cut
    numpy_node = _node(cls, "numpy", params)
    numpy_node.process(first, 21.0)
    c_node = _node(cls, "c", params)
    c_node.process(first, 21.0)
    st_n, raw = numpy_node.st, c_node._core.raw_state
    assert np.abs(np.array(raw.q[:]) - st_n.q).max() < ATT_TOL
    assert np.abs(np.array(raw.b[:]) - st_n.b).max() < BIAS_TOL
    assert np.abs(np.array(raw.P[:]).reshape(6, 6) - numpy_node.P).max() < 1e-12
    assert np.abs(np.array(raw.accel_lp[:]) - st_n.accel_lp).max() < 1e-9
    for name in ("cur_norm", "age", "new_time", "trust"):
        assert abs(getattr(raw.mag, name) - getattr(st_n.mag, name)) < 1e-9, name
    assert abs(raw.mag.cur_dip - st_n.mag.cur_dip) < 1e-12
    assert abs(raw.mag.ref_norm - st_n.mag.ref_norm) < 1e-9 and abs(raw.mag.ref_dip - st_n.mag.ref_dip) < 1e-12
    assert abs(raw.mag.earth_norm - st_n.mag.earth_norm) < 1e-9 and abs(raw.mag.earth_dip - st_n.mag.earth_dip) < 1e-12
    assert bool(raw.heading_initialized) == st_n.heading_initialized
    assert c_node.state_metadata().keys() == numpy_node.state_metadata().keys()
    if cls is QuaternionBplpo:
        assert c_node.refreshes == numpy_node.refreshes > 0


# ----------------------------------------------------------------------------------------------
# the gain alone, and backend selection
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("N,M,T", [(1, 2, 0.0035), (1, 2, 0.028), (2, 2, 0.05), (2, 3, 0.05), (3, 1, 0.2), (1, 4, 0.5)])
@pytest.mark.parametrize(
    "channels", [("accel",), ("accel", "mag"), ("accel", "mag", "rest"), ("rest",), ("accel", "mixed")]
)
def test_c_gain_equals_lq_observer_gain(N, M, T, channels):
    """fkq_observer_gain against lq.observer_gain (structured and dense KKT) for the quaternion model.

    A block-diagonal H^T Rv^-1 H at M = 2 takes the C core's closed form (pade2_closed_form), anything else its
    general Pade path (pade_generic): "mixed" is a random row touching the attitude and the bias block."""
    rng = np.random.default_rng(N * 100 + M * 10 + len(channels))
    params = default_params(QuaternionBplpo)
    params.update(hybrid_order=M, hybrid_intervals=N)
    q = rot.quat_normalize(rng.standard_normal(4))
    omega = rng.standard_normal(3) * 2.0
    rows = {
        "accel": (qm.accel_jacobian(q), 0.5),
        "mag": (qm.mag_heading_jacobian(q), 0.09),
        "rest": (np.hstack([np.zeros((3, 3)), np.eye(3)]), 9e-6),
        "mixed": (rng.standard_normal((1, 6)), 0.3),
    }
    H = np.vstack([rows[c][0] for c in channels])
    rv = np.concatenate([np.full(rows[c][0].shape[0], rows[c][1]) for c in channels])
    A = rng.standard_normal((6, 6))
    Sigma0 = A @ A.T * 1e-3 + np.eye(6) * 1e-4
    F, G = qm.error_dynamics(omega)
    # with the rate-proportional part: its density at this rate, written out here (not process_noise)
    params["gyro_scale_noise"] = 0.01
    qg = params["gyro_noise"] ** 2 + (0.01 * np.linalg.norm(omega)) ** 2
    Qw = np.diag([qg] * 3 + [params["gyro_bias_noise"] ** 2] * 3)
    L, Sigma = qcore.observer_gain(params, omega, H, rv, Sigma0, T)
    for method in ("structured", "dense"):
        ref = lq.observer_gain(F, H, G, Qw, np.diag(rv), Sigma0, T, N, M, method=method)
        np.testing.assert_allclose(Sigma, ref.Sigma, rtol=1e-10, atol=1e-14 * np.abs(ref.Sigma).max())
        np.testing.assert_allclose(L, ref.L, rtol=1e-9, atol=1e-12 * np.abs(ref.L).max())


def test_auto_is_c_when_available_and_c_refuses_bad_params():
    assert _node(Mekf, "auto").backend == "c"
    assert _node(QuaternionBplpo, "auto").backend == "c"
    assert _node(QuaternionBplpo, "numpy").backend == "numpy"
    with pytest.raises(ValueError, match="hybrid_order"):
        qcore.make_params("bplpo_quaternion", {**default_params(QuaternionBplpo), "hybrid_order": 9})


def test_output_layouts_are_the_records():
    """The C core writes the plugin's records directly: attitude, gyro_bias and the status record."""
    from fusionkit.records import ATTITUDE, GYRO_BIAS

    assert (qcore.ATTITUDE, qcore.BIAS, qcore.STATUS) == (
        len(ATTITUDE.fields),
        len(GYRO_BIAS.fields),
        len(STATUS.fields),
    )


def test_float_params_are_the_settings_and_the_params_struct():
    """One list of the float params: the settings' fields, the plugins' params and the C struct's doubles."""
    from fusionkit.estimators._quaternion_common import QuaternionSettings

    assert tuple(QuaternionSettings.__dataclass_fields__) == qcore.FLOAT_PARAMS
    assert set(qcore.FLOAT_PARAMS) <= {p.name for p in Mekf.params}
    doubles = [name for name, kind in qcore.FkqParams._fields_ if kind is qcore.ctypes.c_double]
    assert tuple(doubles) == qcore.FLOAT_PARAMS


# ----------------------------------------------------------------------------------------------
# real recordings: BROAD
# ----------------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=1)
def _load_broad(path: Path) -> dict:
    """A BROAD trial, read once for the several cuts and modes a test takes from it (the loaded arrays are
    only read: the cuts below copy them)."""
    from fusionkit.sources.broad import load_broad

    return load_broad(path)


def _broad_inputs(path: Path, t0: float | None = None, t1: float | None = None, with_mag: bool = True):
    from fusionkit.sources.broad import broad_sensor_to_frd

    d = _load_broad(path)
    t = np.arange(d["imu_gyr"].shape[0]) / float(d["sampling_rate"])
    keep = np.ones(t.shape, bool)
    if t0 is not None:
        keep &= (t >= t0) & (t < t1)
    inputs = {
        "gyro": Chunk(GYRO, t[keep], broad_sensor_to_frd(d["imu_gyr"][keep])),
        "accel": Chunk(ACCEL, t[keep], broad_sensor_to_frd(d["imu_acc"][keep])),
    }
    if with_mag:
        inputs["mag"] = Chunk(MAG, t[keep], broad_sensor_to_frd(d["imu_mag"][keep]))
    return inputs


def _parity_on(inputs, cls, extra, window=1.0):
    t_end = max(float(c.t[-1]) for c in inputs.values()) + window
    edges = np.append(np.arange(float(inputs["gyro"].t[0]), t_end, window), t_end)
    params = {**default_params(cls), **extra}
    ctx_n, ctx_c = NodeContext("q"), NodeContext("q")
    a = _windows(_node(cls, "numpy", params, ctx_n), inputs, edges)
    b = _windows(_node(cls, "c", params, ctx_c), inputs, edges)
    assert_same_outputs(a, b)
    assert ctx_n.counters == ctx_c.counters and ctx_n.warnings == ctx_c.warnings
    return b


@pytest.mark.parametrize("with_mag", [True, False], ids=["9D", "6D"])
@pytest.mark.parametrize("cls,extra", VARIANTS[:3], ids=IDS[:3])
@pytest.mark.parametrize(
    "fixture", ["01_undisturbed_slow_rotation_A_cut.mat", "02_undisturbed_slow_rotation_B_cut.hdf5"]
)
def test_broad_fixtures_c_equals_numpy(fixture, cls, extra, with_mag):
    """The two committed BROAD cuts (286 Hz; 01: 3 s at rest, 02: rest, then hand-held rotation), with and
    without the magnetometer."""
    b = _parity_on(_broad_inputs(FIXTURES / fixture, with_mag=with_mag), cls, extra)
    assert b["status"].col("rest").any()
    if fixture.startswith("02"):
        assert np.ptp(b["attitude"].col("roll")) > 0.1 and not b["status"].col("rest").all()


def _shared_trials() -> list[Path]:
    if not SHARED_BROAD.is_dir():
        return []
    return sorted(p for p in SHARED_BROAD.iterdir() if p.suffix in (".hdf5", ".mat"))


CUT = 20.0  # s per cut: the numpy reference runs at about 8,000 samples/s


@pytest.mark.slow
@pytest.mark.skipif(not _shared_trials(), reason=f"the BROAD trials are not in {SHARED_BROAD}")
@pytest.mark.parametrize("trial", [p.name for p in _shared_trials()] or ["none"])
def test_every_shared_broad_trial_c_equals_numpy(trial):
    """Every BROAD trial in ../shared/data, two cuts of 20 s each: the start (rest, then motion) and the
    middle (motion, and the disturbances of the disturbed trials), 9D and 6D, mekf and bplpo quaternion; the
    middle also with the rate-proportional gyro noise (gyro_scale_noise)."""
    path = SHARED_BROAD / trial
    n = _load_broad(path)["imu_gyr"].shape[0]
    duration = n / (2000.0 / 7.0)
    mid = 0.5 * duration - 0.5 * CUT
    k = {"gyro_scale_noise": 0.01}  # the rate-proportional gyro noise on, whatever the default
    for t0, modes, variants in (
        (0.0, (True, False), ((Mekf, {}), (QuaternionBplpo, {}))),
        (mid, (True,), ((Mekf, {}), (QuaternionBplpo, {}), (Mekf, k), (QuaternionBplpo, k))),
    ):
        for with_mag in modes:
            inputs = _broad_inputs(path, t0, t0 + CUT, with_mag)
            for cls, extra in variants:
                _parity_on(inputs, cls, extra)


@pytest.mark.slow
def test_attached_magnet_and_its_removal_c_equals_numpy():
    """sim_handheld with a magnet on the body for 130 s (tests/sim attached_long): the reference partly adopts
    the magnet's field while the body turns, and returns to the earth field when the magnet comes off."""
    from fusionkit.sources.sim_handheld import SimHandheld
    from tests.sim.handheld_scenarios import SCENARIOS

    params = {p.name: p.default for p in SimHandheld.params} | {"seed": 1, **SCENARIOS["attached_long"]}
    src = SimHandheld(params, NodeContext("imu"))
    inputs = {k: src.stream(k) for k in ("gyro", "accel", "mag")}
    edges = np.arange(0.0, src.duration + 1.0, 1.0)
    nodes = [_node(Mekf, b) for b in ("numpy", "c")]
    refs = []
    outs = [dict() for _ in nodes]
    for a, b in zip(edges[:-1], edges[1:]):
        window = {k: _cut(c, a, b) for k, c in inputs.items()}
        for node, out in zip(nodes, outs):
            for k, c in node.process(window, b).items():
                if len(c):
                    out.setdefault(k, []).append(c)
        refs.append((b, nodes[0].st.mag.ref_norm, nodes[0].st.mag.earth_norm))
    a, b = ({k: Chunk.concat(v) for k, v in out.items()} for out in outs)
    assert_same_outputs(a, b)
    # exercised: the reference left the earth field during the magnet and came back after it
    off = max(abs(r - e) / e for t, r, e in refs if 20.0 <= t < 150.0)
    back = max(abs(r - e) / e for t, r, e in refs if t >= 180.0)
    assert off > 0.05 and back < 0.02, (off, back)
    raw = nodes[1]._core.raw_state
    assert abs(raw.mag.earth_norm - nodes[0].st.mag.earth_norm) < 1e-9


# ----------------------------------------------------------------------------------------------
# mekf's accelerometer bias (accel_bias_sigma0 > 0, GPS mode)
# ----------------------------------------------------------------------------------------------


def _accel_bias_same(n, c):
    raw, st = c._core.raw_state, n.st
    assert bool(raw.ba_active) == st.ba_active
    if st.ba_active:
        assert np.abs(np.array(raw.ba[:]) - st.ba).max() <= 1e-12
        assert np.abs(np.array(raw.Pbb[:]).reshape(3, 3) - n.Pbb).max() <= 1e-12
        assert np.abs(np.array(raw.Pba[:]).reshape(6, 3) - n.Pba).max() <= 1e-12


@pytest.mark.parametrize("mode", ["gps", "gps-mag", "gps-heading", "heading"])
def test_drive_with_the_accel_bias_c_equals_numpy(mode, drive_inputs):
    """The 9-state update of every channel (accel per sample in the outage and per fix, course, mag,
    heading aid, rest) and the bias's predict, in 1 s windows; without GPS the bias is not estimated."""
    inputs = {k: drive_inputs[k] for k in ("gyro", "accel") + DRIVE_MODES[mode]}
    params = {**default_params(Mekf), "gyro_bias_sigma0": np.radians(3.0), "accel_bias_sigma0": 0.196}
    edges = np.arange(0.0, DRIVE_END + 1.0, 1.0)
    ctx_n, ctx_c = NodeContext("q"), NodeContext("q")
    n, c = _node(Mekf, "numpy", params, ctx_n), _node(Mekf, "c", params, ctx_c)
    assert_same_outputs(_windows(n, inputs, edges), _windows(c, inputs, edges))
    assert ctx_n.counters == ctx_c.counters
    _accel_bias_same(n, c)
    assert n.st.ba_active == ("gps" in inputs)


KITTI_CUT = Path(__file__).resolve().parents[1] / "fixtures" / "kitti" / "2011_10_03_drive_0027_cut"
KITTI_SHARED = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "kitti" / "2011_09_29_drive_0071_oxts"


@pytest.mark.parametrize("folder", [KITTI_CUT, KITTI_SHARED], ids=["fixture-cut", "shared-0071"])
def test_kitti_drive_with_the_accel_bias_c_equals_numpy(folder):
    """A real GPS drive (KITTI OXTS with the Table 1 errors, 1 Hz GPS; the configs/kitti.yaml filter)."""
    if not folder.is_dir():
        pytest.skip(f"{folder} is absent (../shared/data/kitti is not on this machine)")
    from fusionkit.sources.kitti import KittiOxtsSource

    src_p = default_params(KittiOxtsSource) | {"path": str(folder), "inject_errors": True, "gps_rate": 1.0, "seed": 2}
    src = KittiOxtsSource(src_p, NodeContext("car"))
    inputs = {k: src.stream(k) for k in ("gyro", "accel", "gps")}
    params = {**default_params(Mekf), "gyro_bias_sigma0": np.radians(3.0), "rest_gyro_threshold": np.radians(0.5)}
    params |= {"accel_noise": 0.5, "gps_course_noise": np.radians(3.0), "gps_min_speed": 0.5, "gps_lever_arm": -0.5}
    params |= {"accel_dynamic_time": 0.2, "accel_bias_sigma0": 0.196}
    end = float(inputs["gyro"].t[-1]) + 1.0
    edges = np.arange(float(inputs["gyro"].t[0]), end + 1.0, 1.0)
    n, c = _node(Mekf, "numpy", params), _node(Mekf, "c", params)
    assert_same_outputs(_windows(n, inputs, edges), _windows(c, inputs, edges))
    _accel_bias_same(n, c)
    assert n.st.ba_active and np.abs(n.st.ba).max() > 0.01


# ----------------------------------------------------------------------------------------------
# a refused gain refresh
# ----------------------------------------------------------------------------------------------


@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")  # the rest detector's |w|^2
def test_refused_gain_refresh_is_counted_and_warned_the_same_in_numpy_and_c(magnet_sim):
    """A gyro sample far beyond any sensor's range (|omega| dt = 5e153 rad, finite, so the attitude stays
    finite) at a scheduled refresh (every 8 samples, horizon 8 dt): the Hamiltonian's square overflows, the
    gain is not finite and the refresh is refused. Both backends count it as gain.singular, warn once with
    the text defined once (bplpo_quaternion.GAIN_SINGULAR_WARNING), keep the last gain and Sigma, and go on
    (the C core dropped it silently before, and a correction without a gain applied an unset dx)."""
    from fusionkit.estimators.bplpo_quaternion import GAIN_SINGULAR_WARNING

    params = clean_field_params(QuaternionBplpo)
    inputs = _sim_inputs(magnet_sim)
    t = magnet_sim.t
    # the gyro sample at which the numpy node's next scheduled refresh falls, after 10 s (in motion)
    probe = _node(QuaternionBplpo, "numpy", params)
    k = int(np.searchsorted(t, 10.0))
    probe.process({n: _cut(c, 0.0, t[k]) for n, c in inputs.items()}, float(t[k]))
    while probe.steps != params["gain_refresh_steps"] - 1:
        probe.process({n: _cut(c, t[k], t[k + 1]) for n, c in inputs.items()}, float(t[k + 1]))
        k += 1
    gyro = magnet_sim.gyro.copy()
    gyro[k] = [5e153 / (t[k] - t[k - 1]), 0.0, 0.0]
    bad = {**inputs, "gyro": Chunk(GYRO, t, gyro)}
    ctxs, outs, nodes = {}, {}, {}
    for backend in ("numpy", "c"):
        ctxs[backend] = NodeContext("q")
        nodes[backend] = _node(QuaternionBplpo, backend, params, ctxs[backend])
        outs[backend] = _windows(nodes[backend], bad, np.arange(0.0, 41.0, 0.5))
    ctx_n, ctx_c = ctxs["numpy"], ctxs["c"]
    assert ctx_n.counters.get("gain.singular", 0) >= 1
    assert ctx_n.counters == ctx_c.counters and ctx_n.warnings == ctx_c.warnings
    assert ctx_c.warnings.count(GAIN_SINGULAR_WARNING.format(node="q")) == 1
    assert nodes["c"].gain_singular == nodes["numpy"].gain_singular == ctx_c.counters["gain.singular"]
    for out in outs.values():
        for port in ("attitude", "bias", "status"):
            assert np.isfinite(out[port].values).all(), port
    # up to the bad sample the two runs are the unbroken ones; after it the filter goes on with the kept gain
    before = {p: _cut(c, 0.0, t[k]) for p, c in outs["c"].items()}
    assert_same_outputs({p: _cut(c, 0.0, t[k]) for p, c in outs["numpy"].items()}, before)
    assert nodes["c"].refreshes == nodes["numpy"].refreshes > 0
