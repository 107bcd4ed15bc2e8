"""heading_swing: the table fit (exact, noisy, wrapped), the paper's coefficient sets, the node."""

import json

import numpy as np
import pytest

from fusionkit.calibrators._common import CalibrationError
from fusionkit.calibrators.heading_swing import (
    HeadingSwing,
    apply_swing,
    design_condition,
    fit_swing_table,
    swing_basis,
    swing_correction,
)
from fusionkit.math.rotations import wrap_2pi, wrap_pi
from fusionkit.records import GPS, HEADING

from ._cal_helpers import assert_same_outputs, chunk, make, run

PAPER_TEST_1 = np.array([0.1385, -0.0275, 0.3608, 0.3573, -0.1172])  # rad, doc section 6
PAPER_TEST_2 = np.array([0.0219, 0.0950, -0.0479, 0.0220, -0.0238])
COEF = np.array([0.05, 0.08, -0.12, 0.03, 0.06])


def test_basis_and_correction():
    psi = np.array([0.0, np.pi / 2, 1.0])
    np.testing.assert_allclose(swing_basis(psi)[2], [1, np.sin(1), np.cos(1), np.sin(2), np.cos(2)])
    np.testing.assert_allclose(swing_correction(COEF, [np.pi / 2]), [0.05 + 0.08 - 0.06])
    # psi_m = psi_raw + delta (not Eq. 16 as printed, which would give delta alone)
    np.testing.assert_allclose(apply_swing(COEF, [0.0]), [0.0 + 0.05 - 0.12 + 0.06])


def test_fit_recovers_coefficients_noise_free_and_noisy():
    psi_raw = wrap_pi(np.random.default_rng(1).uniform(-np.pi, np.pi, 200))
    psi_gps = wrap_2pi(psi_raw + swing_correction(COEF, psi_raw))  # GPS course is in [0, 2 pi)
    fit = fit_swing_table(psi_raw, psi_gps)
    np.testing.assert_allclose(fit.coefficients, COEF, atol=1e-13)
    assert fit.rms_after < 1e-13 and fit.n == 200 and fit.condition < 2.0
    sigma = np.radians(2.0)
    noisy = psi_gps + sigma * np.random.default_rng(2).standard_normal(200)
    fit = fit_swing_table(psi_raw, noisy)
    # least-squares std of each coefficient about sigma * sqrt(2 / n) (sqrt(1 / n) for a)
    np.testing.assert_allclose(fit.coefficients, COEF, atol=4 * sigma * np.sqrt(2 / 200))
    assert fit.rms_after == pytest.approx(sigma, rel=0.15)


def test_wrap_of_delta_matters_near_180_deg():
    # headings around south, where psi_raw in (-pi, pi] and the GPS course in [0, 2 pi) differ by 2 pi
    psi_raw = wrap_pi(np.pi + np.linspace(-0.6, 0.6, 40))
    coef = np.array([0.1, 0.02, 0.03, -0.02, 0.01])
    psi_gps = wrap_2pi(psi_raw + swing_correction(coef, psi_raw))
    fit = fit_swing_table(psi_raw, psi_gps)
    np.testing.assert_allclose(apply_swing(fit.coefficients, psi_raw), wrap_pi(psi_gps), atol=1e-10)
    # the naive fit of the unwrapped difference is badly wrong there
    naive = np.linalg.lstsq(swing_basis(psi_raw), psi_gps - psi_raw, rcond=None)[0]
    err = wrap_pi(apply_swing(naive, psi_raw) - psi_gps)
    assert np.degrees(np.sqrt(np.mean(err**2))) > 20.0


@pytest.mark.parametrize("coef", [PAPER_TEST_1, PAPER_TEST_2], ids=["paper_test_1", "paper_test_2"])
def test_paper_coefficient_sets_round_trip(coef):
    psi_raw = wrap_pi(np.linspace(0, 2 * np.pi, 73, endpoint=False))
    psi_gps = wrap_2pi(psi_raw + swing_correction(coef, psi_raw))
    fit = fit_swing_table(psi_raw, psi_gps)
    np.testing.assert_allclose(fit.coefficients, coef, atol=1e-12)
    assert fit.rms_before > 0.01 and fit.rms_after < 1e-12


def test_condition_figure():
    assert design_condition(np.linspace(0, 2 * np.pi, 5, endpoint=False)) == pytest.approx(1.0, abs=1e-9)
    assert design_condition(np.full(5, 0.3)) == np.inf or design_condition(np.full(5, 0.3)) > 1e12
    assert design_condition(np.linspace(0, 0.5, 5)) > 100


def test_ridge_fit_with_one_heading_is_the_constant_offset():
    psi_raw = np.full(10, 0.4)
    fit = fit_swing_table(psi_raw, psi_raw + 0.2, ridge=1e3)
    assert apply_swing(fit.coefficients, [0.4])[0] == pytest.approx(0.6, abs=1e-3)


def drive(t_end=60.0, yaw_rate=0.3, speed_start=3.0, coef=COEF, head_rate=10.0):
    """Raw heading at 10 Hz and GPS at 1 Hz of a vehicle driving circles; true heading = raw + delta(raw)."""
    th = np.arange(0, int(t_end * head_rate)) / head_rate
    raw = wrap_pi(yaw_rate * th - 2.5)
    heading = np.column_stack([raw, np.ones_like(raw), np.full_like(raw, 2.0)])
    tg = np.arange(0.05, t_end, 1.0)
    raw_g = wrap_pi(yaw_rate * (np.floor(tg * head_rate) / head_rate) - 2.5)  # latest raw heading at or before
    course = wrap_2pi(raw_g + swing_correction(coef, raw_g))
    speed = np.where(tg >= speed_start, 8.0, 0.5)
    gps = np.column_stack([course, speed, speed * np.cos(course), speed * np.sin(course), 0 * tg, np.ones_like(tg)])
    return {"heading": chunk(HEADING, th, heading), "gps": chunk(GPS, tg, gps)}


def test_node_fits_then_calibrates():
    inputs = drive()
    node = make(HeadingSwing, window=20.0)
    out = run(node, inputs, 0.0, 60.0, 0.37)
    t0 = 3.05  # first GPS at or above min_speed
    np.testing.assert_allclose(node.state.coefficients, COEF, atol=1e-9)
    assert node.state.window_start == pytest.approx(t0) and node.state.fit_time == pytest.approx(t0 + 20.0)
    h, raw = out["heading"], inputs["heading"].col("heading")
    after = h.t >= t0 + 20.0
    np.testing.assert_array_equal(h.col("heading")[~after], raw[~after])  # raw before the table
    assert np.all(h.col("valid") == 1)
    np.testing.assert_allclose(
        wrap_pi(h.col("heading")[after] - (raw[after] + swing_correction(COEF, raw[after]))), 0.0, atol=1e-9
    )
    table = out["table"]
    assert len(table) == 1 and table.t[0] == pytest.approx(t0 + 20.0) and table.col("fitted")[0] == 1
    np.testing.assert_allclose(table.values[0, :5], node.state.coefficients)
    md = node.state_metadata()
    assert md["coefficients_rad"]["a"] == pytest.approx(COEF[0], abs=1e-9) and md["n"] == 20


def test_node_does_not_depend_on_window_length():
    inputs = drive()
    assert_same_outputs(
        run(make(HeadingSwing, window=20.0), inputs, 0.0, 60.0),
        run(make(HeadingSwing, window=20.0), inputs, 0.0, 60.0, 0.37),
    )


def test_ill_conditioned_window_is_refused_and_heading_stays_raw():
    inputs = drive(yaw_rate=0.01)  # nearly straight for the paper's 5 s window
    node = make(HeadingSwing, name="swing", window=5.0, before_fit="invalid")
    out = run(node, inputs, 0.0, 30.0, 1.0)
    assert node.state.coefficients is None and node.ctx.counters["fit_refused"] == 1
    msg = node.ctx.warnings[0]
    for part in ("node 'swing' (heading_swing)", "condition number", "max_condition=20", "'window' longer", "ridge"):
        assert part in msg, part
    h = out["heading"]
    np.testing.assert_array_equal(h.col("heading"), inputs["heading"].col("heading")[: len(h)])
    assert np.all(h.col("valid") == 0)
    assert out["table"].col("fitted")[0] == 0 and out["table"].col("condition")[0] > 20


def test_ridge_option_fits_where_plain_fit_is_refused():
    inputs = drive(yaw_rate=0.01, coef=np.array([0.2, 0, 0, 0, 0]))
    node = make(HeadingSwing, window=5.0, ridge=1e2)
    run(node, inputs, 0.0, 30.0)
    assert node.state.coefficients is not None
    raw = np.array([-2.5 + 0.05])
    assert apply_swing(node.state.coefficients, raw)[0] == pytest.approx(raw[0] + 0.2, abs=1e-3)


def test_given_mode_and_save_load(tmp_path):
    inputs = drive()
    path = tmp_path / "swing.json"
    a = make(HeadingSwing, window=20.0, save=str(path))
    run(a, inputs, 0.0, 60.0)
    doc = json.loads(path.read_text())
    assert doc["calibrator"] == "heading_swing" and doc["values"]["coefficients"]["unit"] == "rad"
    b = make(HeadingSwing, load=str(path))
    out_b = run(b, inputs, 0.0, 60.0)
    np.testing.assert_array_equal(b.state.coefficients, a.state.coefficients)
    raw = inputs["heading"].col("heading")
    np.testing.assert_allclose(out_b["heading"].col("heading"), apply_swing(a.state.coefficients, raw))
    assert out_b["table"].col("fitted")[0] == 2
    g = make(HeadingSwing, mode="given", coefficients=PAPER_TEST_2.tolist())
    out_g = run(g, {"heading": inputs["heading"]}, 0.0, 60.0)
    np.testing.assert_allclose(out_g["heading"].col("heading"), apply_swing(PAPER_TEST_2, raw))


def test_load_of_another_kind_is_refused(tmp_path):
    from fusionkit.calibrators._persist import save_calibration

    path = tmp_path / "gyro.json"
    save_calibration(str(path), "gyro_bias", "gb", {"bias": ([0, 0, 0], "rad/s")})
    with pytest.raises(CalibrationError, match=r"'gyro_bias' calibration.*not a 'heading_swing'"):
        make(HeadingSwing, load=str(path))


def test_fit_mode_needs_gps():
    inputs = drive()
    with pytest.raises(CalibrationError, match=r"node 'swing' \(heading_swing\): mode 'fit' needs the 'gps' input"):
        make(HeadingSwing, name="swing").process({"heading": inputs["heading"]}, 1.0)
