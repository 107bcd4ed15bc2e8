"""``backend: c`` of the ``ekf`` and ``bplpo`` plugins against ``backend: numpy`` (the Python reference).

The C backend runs the whole driver (paper Eq. 9 with both heading ports, initial "rest" and "given",
NaN skipping and counting, gaps, the three outputs) in the C core (core/src/observer.c). It
must equal the numpy backend within 1e-9 rad on recorded data: the simulator and a real recording
fixture, each run through the runtime from a YAML graph, and on synthetic streams that exercise every
input rule. Its results must not depend on the window length (the C state carries over).
"""

from __future__ import annotations

import itertools
import math
import warnings
from pathlib import Path

import numpy as np
import pytest

from fusionkit.node import default_params
from fusionkit.estimators.bplpo import BPLPOEstimator
from fusionkit.estimators.ekf import EKFEstimator
from fusionkit import native
from fusionkit.graph import parse_graph
from fusionkit.node import NodeContext
from fusionkit.plugins import Registry
from fusionkit.records import ACCEL, GYRO, GYRO_BIAS, HEADING, Chunk
from fusionkit.runtime import run_graph

TOL = 1e-9  # rad, attitude and angle innovations
GAIN_TOL = 1e-7  # 1/s, the gain entries (up to ~10 1/s)
FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"

pytestmark = pytest.mark.skipif(not native.available(), reason="the C core library is not built")

VARIANTS = [
    ("ekf", {}),
    ("ekf", {"model": "vector"}),
    ("bplpo", {}),
    ("bplpo", {"mode": "sliding"}),
    ("bplpo", {"mode": "sliding", "n_blocks": 4, "m_orders": 3, "horizon": 0.5, "model": "vector"}),
    ("bplpo", {"gain_refresh": "every_k", "refresh_k": 7}),
    ("bplpo", {"gain_refresh": "attitude_change", "model": "vector"}),
]
IDS = [f"{e}-{'-'.join(map(str, x.values())) or 'default'}" for e, x in VARIANTS]
CLASSES = {"ekf": EKFEstimator, "bplpo": BPLPOEstimator}


# ----------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------


def _collect(summary_taps: dict, node: str) -> dict[str, Chunk]:
    return {key[1]: Chunk.concat(chs) for key, chs in summary_taps.items() if key[0] == node and chs}


def _run_yaml(text: str, base_dir: Path, chunk: float | None = None):
    """Run a YAML graph; returns (summary, {(node, port): [chunks]})."""
    registry = Registry.load()
    graph = parse_graph(text, registry, filename=str(base_dir / "g.yaml"), base_dir=str(base_dir))
    taps: dict = {}

    def tap(topic: str, ch: Chunk) -> None:
        _, node, port = topic.split("/")[:3]
        taps.setdefault((node, port), []).append(ch)

    summary = run_graph(graph, registry, None, chunk_seconds=chunk, command=["test"], taps=[tap])
    assert summary.status == "ok", summary.error
    return summary, taps


def assert_same_outputs(a: dict[str, Chunk], b: dict[str, Chunk]) -> None:
    """Attitude (and quaternion), innovations, aid codes and gains of two runs agree."""
    assert set(a) == set(b) == {"attitude", "innovation", "gain"}
    for port, ch in a.items():
        np.testing.assert_array_equal(ch.t, b[port].t)
        np.testing.assert_array_equal(np.isnan(ch.values), np.isnan(b[port].values))
    assert len(a["attitude"]) > 0
    assert np.abs(a["attitude"].values - b["attitude"].values).max() < TOL
    inn_a, inn_b = a["innovation"].values, b["innovation"].values
    if np.isfinite(inn_a[:, :5]).any():
        assert np.nanmax(np.abs(inn_a[:, :5] - inn_b[:, :5])) < TOL
    np.testing.assert_array_equal(inn_a[:, 5], inn_b[:, 5])  # the aid used
    if np.isfinite(a["gain"].values).any():
        assert np.nanmax(np.abs(a["gain"].values - b["gain"].values)) < GAIN_TOL


def _estimator(name: str, backend: str, ctx: NodeContext | None = None, **params):
    cls = CLASSES[name]
    return cls(default_params(cls, backend=backend, **params), ctx or NodeContext(name))


def _windows(est, inputs: dict[str, Chunk], edges) -> dict[str, Chunk]:
    """Feed ``inputs`` to ``est`` in windows [edges[i], edges[i+1]) as the runtime does; concatenated outputs."""
    outs: dict[str, list] = {}
    for t0, t1 in itertools.pairwise(edges):
        win = {k: v.slice(int(np.searchsorted(v.t, t0)), int(np.searchsorted(v.t, t1))) for k, v in inputs.items()}
        for port, ch in est.process(win, t1).items():
            outs.setdefault(port, []).append(ch)
    return {k: Chunk.concat(v) for k, v in outs.items()}


def synthetic_streams(n: int = 3000, rate: float = 100.0, seed: int = 0, bad: bool = True) -> dict[str, Chunk]:
    """Every input port at its own rate, with the bad inputs the driver must count and skip.

    A tumbling motion with a rest start (for initial "rest"); GPS heading at 1 Hz that lapses from
    12 s to 18 s (the magnetometer takes over, paper Eq. 9) and carries invalid flags; magnetometer
    heading at 10 Hz; accelerometer at the gyro rate with a 2 s lapse; a gyro bias stream at 2 Hz.
    With ``bad``: NaN gyro, accel, heading and bias samples, a repeated gyro time and a gyro gap.
    """
    rng = np.random.default_rng(seed)
    t = np.arange(n) / rate
    move = np.clip(t - 2.0, 0.0, None)
    x = np.column_stack(
        [
            0.3 * np.sin(0.5 * move),
            0.25 * np.sin(0.3 * move + 0.2) * (move > 0),
            np.unwrap(2.8 * np.sin(0.15 * move) + 0.4),
        ]
    )
    xd = np.gradient(x, 1.0 / rate, axis=0)
    from fusionkit.models import ahrs

    gyro = np.array([ahrs.body_rate_from_euler_rates(a, b) for a, b in zip(x, xd)]) + 0.01 * rng.normal(size=(n, 3))
    accel = np.array([ahrs.specific_force_at_rest(a) for a in x]) + 0.05 * rng.normal(size=(n, 3))
    keep_accel = ~((t >= 20.0) & (t < 22.0))
    tg = t.copy()
    if bad:
        gyro[400] = np.nan
        gyro[401, 1] = np.inf
        accel[500] = np.nan
        tg[700] = tg[699]  # not after the previous one: dropped
        tg[900:] += 0.7  # a gap longer than max_dt = 0.5 s
    t_acc = tg[keep_accel]
    gps_idx = np.arange(0, n, int(rate))
    gps_idx = gps_idx[(t[gps_idx] < 12.0) | (t[gps_idx] >= 18.0)]
    gps_h = np.array([ahrs.wrap_angle(v) for v in x[gps_idx, 2] + 0.01 * rng.normal(size=len(gps_idx))])
    gps_valid = np.ones(len(gps_idx))
    mag_idx = np.arange(3, n, int(rate / 10))
    mag_h = np.array([ahrs.wrap_angle(v) for v in x[mag_idx, 2] + 0.05 + 0.03 * rng.normal(size=len(mag_idx))])
    mag_valid = np.ones(len(mag_idx))
    bias_idx = np.arange(0, n, int(rate / 2))
    bias = np.column_stack([np.full((len(bias_idx), 3), [0.002, -0.001, 0.0005]), np.full((len(bias_idx), 3), 1e-3)])
    if bad:
        gps_valid[3] = 0.0
        gps_h[4] = np.nan
        mag_valid[10:14] = 0.0
        mag_h[20] = np.nan
        mag_valid[21] = np.nan
        bias[5, 0] = np.nan
    return {
        "gyro": Chunk(GYRO, tg, gyro),
        "accel": Chunk(ACCEL, t_acc, accel[keep_accel]),
        "gps_heading": Chunk(HEADING, tg[gps_idx], np.column_stack([gps_h, gps_valid, np.ones(len(gps_idx))])),
        "mag_heading": Chunk(HEADING, tg[mag_idx], np.column_stack([mag_h, mag_valid, np.full(len(mag_idx), 2.0)])),
        "gyro_bias": Chunk(GYRO_BIAS, tg[bias_idx], bias),
    }


# ----------------------------------------------------------------------------------------------
# parity on recorded data, through the runtime from a YAML graph
# ----------------------------------------------------------------------------------------------

SIM_GRAPH = """
name: backends_sim
chunk: 1 s
nodes:
  sim:
    plugin: sim_vehicle
    params: {{preset: test1, seed: 3, duration: 75 s, imu_rate: 100 Hz, mag_rate: 10 Hz}}
  gyro_cal:
    plugin: gyro_bias
    inputs: {{gyro: sim.gyro, accel: sim.accel}}
    params: {{mode: given, window_start: 0 s, window_end: 50 s}}
  mag_heading:
    plugin: tilt_heading
    inputs: {{mag: sim.mag, accel: sim.accel}}
  course:
    plugin: gps_course
    inputs: {{gps: sim.gps}}
    params: {{min_speed: 2 m/s}}
  est_numpy:
    plugin: {est}
    inputs: &aided {{gyro: gyro_cal.gyro, accel: sim.accel, gps_heading: course.heading,
                    mag_heading: mag_heading.heading}}
    params: {{backend: numpy{extra}}}
  est_c:
    plugin: {est}
    inputs: *aided
    params: {{backend: c{extra}}}
"""


def _yaml_params(extra: dict) -> str:
    return "".join(f", {k}: {v}" for k, v in extra.items())


@pytest.mark.slow
@pytest.mark.parametrize("est,extra", VARIANTS, ids=IDS)
def test_sim_vehicle_graph_c_equals_numpy(est, extra, tmp_path):
    """The paper's simulated vehicle (rest alignment, then driving with GPS course and magnetometer)."""
    summary, taps = _run_yaml(SIM_GRAPH.format(est=est, extra=_yaml_params(extra)), tmp_path)
    a, b = _collect(taps, "est_numpy"), _collect(taps, "est_c")
    assert_same_outputs(a, b)
    assert summary.counters.get("est_numpy", {}) == summary.counters.get("est_c", {})
    assert summary.warnings.get("est_numpy", []) == summary.warnings.get("est_c", [])
    aid = a["innovation"].col("aid")
    assert (aid == 1).sum() > 10 and (aid == 2).sum() > 10  # both heading ports were used (Eq. 9)


BROAD_GRAPH = """
name: backends_broad
chunk: 0.5 s
nodes:
  imu:
    plugin: broad
    params: {{path: {path}}}
  mag_heading:
    plugin: tilt_heading
    inputs: {{mag: imu.mag, accel: imu.accel}}
    params: {{tilt_from: accel, declination: 0 deg}}
  est_numpy:
    plugin: {est}
    inputs: &aided {{gyro: imu.gyro, accel: imu.accel, mag_heading: mag_heading.heading}}
    params: {{backend: numpy, init_duration: 1 s{extra}}}
  est_c:
    plugin: {est}
    inputs: *aided
    params: {{backend: c, init_duration: 1 s{extra}}}
"""


@pytest.mark.parametrize("est,extra", [VARIANTS[0], VARIANTS[2], VARIANTS[3]], ids=[IDS[0], IDS[2], IDS[3]])
def test_broad_recording_c_equals_numpy(est, extra, tmp_path):
    """A real recording (BROAD trial 02 cut, 286 Hz: rest, then hand-held rotation)."""
    path = FIXTURES / "broad" / "02_undisturbed_slow_rotation_B_cut.hdf5"
    summary, taps = _run_yaml(BROAD_GRAPH.format(est=est, path=path, extra=_yaml_params(extra)), tmp_path)
    a, b = _collect(taps, "est_numpy"), _collect(taps, "est_c")
    assert_same_outputs(a, b)
    assert summary.counters.get("est_numpy", {}) == summary.counters.get("est_c", {})
    assert summary.warnings.get("est_numpy", []) == summary.warnings.get("est_c", [])
    assert np.ptp(a["attitude"].col("roll")) > 0.1  # the filter followed a real motion


# ----------------------------------------------------------------------------------------------
# every input rule, on synthetic streams
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("initial", ["rest", "given"])
@pytest.mark.parametrize("est,extra", VARIANTS, ids=IDS)
def test_input_rules_c_equals_numpy(est, extra, initial):
    """Both heading ports with GPS lapses, NaN and invalid samples, a repeated time, a gap, a bias stream."""
    inputs = synthetic_streams()
    edges = np.arange(0.0, 32.0, 1.0)
    ctx_n, ctx_c = NodeContext("est"), NodeContext("est")
    params = dict(extra, initial=initial, initial_attitude=[0.05, -0.02, 0.3])
    a = _windows(_estimator(est, "numpy", ctx_n, **params), inputs, edges)
    b = _windows(_estimator(est, "c", ctx_c, **params), inputs, edges)
    assert_same_outputs(a, b)
    assert ctx_n.counters == ctx_c.counters
    assert ctx_n.warnings == ctx_c.warnings
    for key in (
        "gyro.nan",
        "gyro.non_increasing",
        "gyro.gap",
        "accel.nan",
        "gps_heading.nan",
        "gps_heading.invalid",
        "mag_heading.nan",
        "mag_heading.invalid",
        "gyro_bias.nan",
    ):
        assert ctx_c.counters.get(key, 0) >= 1, key
    aid = b["innovation"].col("aid")
    assert (aid == 1).sum() >= 10 and (aid == 2).sum() >= 10


def test_rest_alignment_without_heading_warns_alike():
    inputs = synthetic_streams(bad=False)
    del inputs["gps_heading"], inputs["mag_heading"]
    ctx_n, ctx_c = NodeContext("est"), NodeContext("est")
    a = _windows(_estimator("bplpo", "numpy", ctx_n), inputs, [0.0, 10.0, 31.0])
    b = _windows(_estimator("bplpo", "c", ctx_c), inputs, [0.0, 10.0, 31.0])
    assert_same_outputs(a, b)
    assert ctx_n.warnings == ctx_c.warnings and any("heading starts at 0" in w for w in ctx_c.warnings)


def test_unsorted_chunk_takes_the_merge_order():
    """A chunk whose times go backwards is consumed in merge_order's order by both backends."""
    inputs = synthetic_streams(bad=False)
    g = inputs["gyro"]
    tg = g.t.copy()
    tg[1000], tg[1001] = tg[1001], tg[1000]
    inputs["gyro"] = Chunk(GYRO, tg, g.values)
    ctx_n, ctx_c = NodeContext("est"), NodeContext("est")
    a = _estimator("ekf", "numpy", ctx_n).process(inputs, 40.0)
    b = _estimator("ekf", "c", ctx_c).process(inputs, 40.0)
    assert_same_outputs(a, b)
    assert ctx_n.counters == ctx_c.counters


# ----------------------------------------------------------------------------------------------
# window-length independence of the C backend
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("est,extra", VARIANTS, ids=IDS)
def test_c_backend_does_not_depend_on_the_window_length(est, extra):
    inputs = synthetic_streams()
    whole = _estimator(est, "c", **extra).process(inputs, 40.0)
    for step in (0.013, 0.25, 1.0, 7.3):
        edges = np.append(np.arange(0.0, 40.0, step), 40.0)
        split = _windows(_estimator(est, "c", **extra), inputs, edges)
        for port in whole:
            np.testing.assert_array_equal(split[port].t, whole[port].t)
            np.testing.assert_array_equal(split[port].values, whole[port].values)


def test_c_backend_state_is_exposed_as_filter_state():
    inputs = synthetic_streams(bad=False)
    n, c = _estimator("bplpo", "numpy"), _estimator("bplpo", "c")
    n.process(inputs, 40.0)
    c.process(inputs, 40.0)
    assert np.abs(n.state.x - c.state.x).max() < TOL
    assert np.abs(n.state.sigma - c.state.sigma).max() < 1e-12
    assert n.state.gain_rows == c.state.gain_rows


# ----------------------------------------------------------------------------------------------
# backend selection
# ----------------------------------------------------------------------------------------------


def test_auto_is_c_when_available():
    assert _estimator("ekf", "auto").backend == "c"
    assert _estimator("bplpo", "numpy").backend == "numpy"


def test_auto_without_the_library_is_numpy_with_one_warning(monkeypatch, tmp_path):
    monkeypatch.setattr(native, "_lib", None)
    monkeypatch.setattr(native, "_load_error", None)
    monkeypatch.setenv("FUSIONKIT_CORE_LIB", str(tmp_path / native.library_filename()))  # not there
    monkeypatch.setattr(native.available, "_warned", False, raising=False)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ests = [_estimator("ekf", "auto"), _estimator("bplpo", "auto"), _estimator("bplpo", "auto")]
    assert [e.backend for e in ests] == ["numpy"] * 3
    msgs = [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]
    assert len(msgs) == 1 and "\n" not in msgs[0] and "is not built" in msgs[0]
    with pytest.raises(ValueError, match="backend 'c' requested, but the C core is unavailable"):
        _estimator("ekf", "c")


def test_params_beyond_the_c_limits():
    ctx = NodeContext("b")
    est = _estimator("bplpo", "auto", ctx, mode="sliding", n_blocks=12)
    assert est.backend == "numpy" and len(ctx.warnings) == 1 and "n_blocks" in ctx.warnings[0]
    with pytest.raises(ValueError, match="n_blocks must be in"):
        _estimator("bplpo", "c", mode="sliding", n_blocks=12)


# ----------------------------------------------------------------------------------------------
# the C gain solvers
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "N,M,T,e", [(1, 2, 0.01, 4), (1, 2, 0.0035, 3), (3, 2, 1.0, 4), (3, 2, 1.0, 3), (8, 4, 2.0, 2), (1, 1, 0.5, 1)]
)
def test_structured_c_gain_equals_the_dense_kkt(N, M, T, e):
    """fk_observer_gain (structured: N solves of 6 x 6) against fk_observer_gain_kkt (the dense KKT
    system) and lq's dense method: the same hybrid-function problem."""
    import ctypes

    from fusionkit.math import lq

    lib = native.library()
    dp = ctypes.POINTER(ctypes.c_double)
    rng = np.random.default_rng(N * 31 + M * 7 + e)
    F, H, B = rng.normal(size=(3, 3)), np.ascontiguousarray(rng.normal(size=(e, 3))), rng.normal(size=(3, 3))
    q = np.array([1.1e-3, 1.1e-3, 1.6e-1])
    W = B @ np.diag(q) @ B.T
    Rv = np.diag(rng.uniform(0.1, 1.0, e))
    S0 = np.diag([0.1, 0.2, 0.3])
    ws = ctypes.create_string_buffer(lib.fk_struct_size(2))
    res = {}
    for fn in ("fk_observer_gain", "fk_observer_gain_kkt"):
        L, Sig = np.zeros((3, e)), np.zeros((3, 3))
        assert (
            getattr(lib, fn)(
                ws,
                *(a.ctypes.data_as(dp) for a in (F, H)),
                e,
                *(a.ctypes.data_as(dp) for a in (W, Rv, S0)),
                T,
                N,
                M,
                L.ctypes.data_as(dp),
                Sig.ctypes.data_as(dp),
            )
            == 0
        )
        res[fn] = (L, Sig)
    ref = lq.observer_gain(F, H, B, np.diag(q), Rv, S0, T, N, M, method="dense")
    for L, Sig in res.values():
        np.testing.assert_allclose(Sig, ref.Sigma, rtol=1e-10, atol=1e-13)
        np.testing.assert_allclose(L, ref.L, rtol=1e-10, atol=1e-12)
    assert math.isfinite(res["fk_observer_gain"][0].sum())


@pytest.mark.parametrize("est,extra", VARIANTS[::2], ids=IDS[::2])
def test_c_backend_long_and_short_windows_alike(est, extra):
    """Windows longer than the driver's owned buffers (passed as they are) between short ones (copied)
    give the one-chunk result: the switch between the two paths loses nothing."""
    inputs = synthetic_streams(n=14000)
    whole = _estimator(est, "c", **extra).process(inputs, 200.0)
    edges = np.array([0.0, 0.01, 0.02, 55.0, 55.005, 56.0, 120.0, 120.01, 121.0, 200.0])
    split = _windows(_estimator(est, "c", **extra), inputs, edges)
    for port in whole:
        np.testing.assert_array_equal(split[port].t, whole[port].t)
        np.testing.assert_array_equal(split[port].values, whole[port].values)
