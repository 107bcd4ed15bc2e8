"""mag_ellipsoid: the fit recovers known hard and soft iron; degenerate windows are refused; the node."""

import json

import numpy as np
import pytest

from fusionkit.calibrators._common import CalibrationError
from fusionkit.calibrators.mag_ellipsoid import (
    EllipsoidFitError,
    MagEllipsoid,
    apply_calibration,
    direction_coverage,
    fit_ellipsoid,
    sphere_fraction,
)
from fusionkit.math.rotations import euler_to_matrix
from fusionkit.records import MAG

from ._cal_helpers import assert_same_outputs, chunk, make, run

B = 48.0  # uT
HARD = np.array([12.0, -30.0, 7.5])  # uT
SOFT_DISTORTION = np.array(
    [
        [1.15, 0.08, -0.04],  # symmetric: m = S m_true + h
        [0.08, 0.92, 0.06],
        [-0.04, 0.06, 1.03],
    ]
)


def sphere_directions(n, seed=0):
    u = np.random.default_rng(seed).normal(size=(n, 3))
    return u / np.linalg.norm(u, axis=1, keepdims=True)


def distorted(n, seed=0, s=SOFT_DISTORTION):
    return (B * sphere_directions(n, seed)) @ s.T + HARD


def test_noise_free_fit_is_exact():
    fit = fit_ellipsoid(distorted(300), field_strength=B)
    np.testing.assert_allclose(fit.hard_iron, HARD, atol=1e-9)
    np.testing.assert_allclose(fit.soft_iron, np.linalg.inv(SOFT_DISTORTION), atol=1e-11)
    assert fit.residual_rms < 1e-9 and fit.residual_rel < 1e-10
    fit0 = fit_ellipsoid(distorted(300), field_strength=B, refine=False)  # the algebraic fit alone
    np.testing.assert_allclose(fit0.hard_iron, HARD, atol=1e-9)
    np.testing.assert_allclose(fit0.soft_iron, np.linalg.inv(SOFT_DISTORTION), atol=1e-11)


def test_general_soft_iron_is_recovered_up_to_rotation():
    rot = euler_to_matrix(0.3, -0.2, 1.1)
    s = rot @ SOFT_DISTORTION  # not symmetric: a rotation the fit cannot observe
    m = distorted(300, s=s)
    fit = fit_ellipsoid(m, field_strength=B)
    np.testing.assert_allclose(fit.hard_iron, HARD, atol=1e-9)
    np.testing.assert_allclose(
        np.linalg.norm(apply_calibration(m, fit.hard_iron, fit.soft_iron), axis=1), B, rtol=1e-12
    )
    w = fit.soft_iron
    np.testing.assert_allclose(w.T @ w, np.linalg.inv(s @ s.T), atol=1e-12)
    np.testing.assert_allclose(w, w.T, atol=1e-14)


def test_default_field_strength_is_geometric_mean_of_semi_axes():
    fit = fit_ellipsoid(distorted(300))
    assert fit.field_strength == pytest.approx(B * np.linalg.det(SOFT_DISTORTION) ** (1 / 3), rel=1e-12)


def test_noisy_fit_within_a_few_sigma():
    sigma, n = 0.3, 3000
    rng = np.random.default_rng(5)
    m = distorted(n, seed=1) + sigma * rng.standard_normal((n, 3))
    fit = fit_ellipsoid(m, field_strength=B)
    # the centre of a sphere fit has per-axis std about sigma * sqrt(3 / n)
    np.testing.assert_allclose(fit.hard_iron, HARD, atol=4 * sigma * np.sqrt(3 / n) * 1.2)
    np.testing.assert_allclose(fit.soft_iron @ SOFT_DISTORTION, np.eye(3), atol=4 * sigma / B * np.sqrt(5 / n) * 1.5)
    assert fit.residual_rms == pytest.approx(sigma, rel=0.1)
    assert fit.residual_rel == pytest.approx(fit.residual_rms / B)
    assert fit.coverage > 0.7


def yaw_only(n=400, roll=0.0, pitch=0.0):
    """A level ground vehicle turning in yaw: the field traces a circle (a plane)."""
    b_ned = np.array([20.0, 0.0, 43.0])
    psi = np.linspace(0, 4 * np.pi, n)
    r = euler_to_matrix(np.full(n, roll), np.full(n, pitch), psi)
    return np.einsum("nji,j->ni", r, b_ned) @ SOFT_DISTORTION.T + HARD


def test_coverage_figure():
    assert direction_coverage(sphere_directions(5000)) == pytest.approx(1.0, abs=0.05)
    assert direction_coverage(yaw_only()) < 1e-6
    with pytest.raises(EllipsoidFitError, match="coverage") as info:
        fit_ellipsoid(yaw_only(), min_coverage=0.2)
    assert info.value.coverage < 1e-6
    # the cells: a full sphere visits all 12, a horizontal circle (the level yaw case) half of them, one
    # direction a single cell
    assert sphere_fraction(sphere_directions(2000)) == 1.0
    psi = np.linspace(0, 2 * np.pi, 360)
    circle = sphere_fraction(np.column_stack([np.cos(psi), np.sin(psi), 0 * psi]))
    assert 0.3 <= circle <= 0.7
    assert sphere_fraction(np.tile([0.0, 0.0, 1.0], (10, 1))) == 1 / 12
    assert fit_ellipsoid(distorted(300), field_strength=B).sphere_fraction == 1.0


def test_degenerate_window_refused_with_a_useful_message():
    m = yaw_only(n=500)
    t = np.arange(500) * 0.1
    node = make(MagEllipsoid, name="magcal", fit_start=0.0, fit_end=30.0)
    with pytest.raises(CalibrationError) as info:
        run(node, {"mag": chunk(MAG, t, m)}, 0.0, 50.0)
    msg = str(info.value)
    for part in (
        "node 'magcal' (mag_ellipsoid)",
        "[0, 30) s",
        "coverage",
        "min_coverage=0.2",
        "'load'",
        "heading_swing",
        "more rotation",
    ):
        assert part in msg, part


def test_too_few_samples_refused():
    node = make(MagEllipsoid, name="magcal", fit_end=1.0)
    with pytest.raises(CalibrationError, match=r"5 finite samples, at least 50"):
        run(node, {"mag": chunk(MAG, np.arange(5) * 0.1, distorted(5))}, 0.0, 2.0)


def tumbling(n=3000, rate=50.0, seed=2):
    """A handheld device tumbling slowly, 60 s at 50 Hz, calibrated window the first 30 s."""
    t = np.arange(n) / rate
    r = euler_to_matrix(0.9 * np.sin(0.31 * t), 1.2 * np.sin(0.17 * t + 0.5), 0.8 * t)
    b_ned = np.array([20.0, 0.0, 43.0])
    m = np.einsum("nji,j->ni", r, b_ned) @ SOFT_DISTORTION.T + HARD
    return t, m + 0.1 * np.random.default_rng(seed).standard_normal(m.shape)


def test_node_outputs_only_after_fit_end_and_reports_once():
    t, m = tumbling()
    node = make(MagEllipsoid, fit_start=0.0, fit_end=30.0, field_strength=np.hypot(20.0, 43.0))
    out = run(node, {"mag": chunk(MAG, t, m)}, 0.0, 60.0, 0.37)
    assert out["mag"].t[0] == t[t >= 30.0][0] and len(out["mag"]) == np.sum(t >= 30.0)
    assert len(out["calibration"]) == 1 and out["calibration"].t[0] == 30.0
    fit = node.state.fit
    np.testing.assert_allclose(out["mag"].values, apply_calibration(m[t >= 30.0], fit.hard_iron, fit.soft_iron))
    np.testing.assert_allclose(fit.hard_iron, HARD, atol=0.05)
    np.testing.assert_allclose(np.linalg.norm(out["mag"].values, axis=1), np.hypot(20.0, 43.0), atol=0.5)
    rec = out["calibration"]
    assert rec.col("coverage")[0] == pytest.approx(fit.coverage) and rec.col("n")[0] == np.sum(t < 30.0)
    md = node.state_metadata()
    assert md["calibrated"] and md["hard_iron_uT"] == pytest.approx(fit.hard_iron.tolist())


def test_node_does_not_depend_on_window_length():
    t, m = tumbling()
    inputs = {"mag": chunk(MAG, t, m)}
    assert_same_outputs(
        run(make(MagEllipsoid, fit_end=30.0), inputs, 0.0, 60.0),
        run(make(MagEllipsoid, fit_end=30.0), inputs, 0.0, 60.0, 0.37),
    )


def test_given_mode_applies_params_from_the_start():
    t, m = tumbling(n=100)
    w = np.linalg.inv(SOFT_DISTORTION)
    node = make(MagEllipsoid, mode="given", hard_iron=HARD.tolist(), soft_iron=w.reshape(-1).tolist())
    out = run(node, {"mag": chunk(MAG, t, m)}, 0.0, 2.0, 0.5)
    np.testing.assert_allclose(out["mag"].values, (m - HARD) @ w.T)
    assert len(out["mag"]) == 100 and len(out["calibration"]) == 1 and out["calibration"].t[0] == t[0]


def test_save_load_round_trip(tmp_path):
    t, m = tumbling()
    path = tmp_path / "mag.json"
    a = make(MagEllipsoid, fit_end=30.0, save=str(path))
    out_a = run(a, {"mag": chunk(MAG, t, m)}, 0.0, 60.0)
    doc = json.loads(path.read_text())
    assert doc["calibrator"] == "mag_ellipsoid" and doc["values"]["hard_iron"]["unit"] == "uT"
    b = make(MagEllipsoid, fit_end=30.0, load=str(path))
    out_b = run(b, {"mag": chunk(MAG, t, m)}, 0.0, 60.0)
    assert len(out_b["mag"]) == len(t)  # a loaded calibration applies from the first sample
    np.testing.assert_array_equal(out_b["mag"].values[t >= 30.0], out_a["mag"].values)


def test_load_of_another_kind_is_refused(tmp_path):
    from fusionkit.calibrators._persist import save_calibration

    path = tmp_path / "swing.json"
    save_calibration(str(path), "heading_swing", "swing", {"coefficients": ([0, 0, 0, 0, 0], "rad")})
    with pytest.raises(CalibrationError, match=r"holds a 'heading_swing' calibration .*not a 'mag_ellipsoid'"):
        make(MagEllipsoid, load=str(path))


def test_singular_given_soft_iron_refused():
    with pytest.raises(CalibrationError, match="singular"):
        make(MagEllipsoid, mode="given", soft_iron=[1, 0, 0, 0, 1, 0, 0, 0, 0])
