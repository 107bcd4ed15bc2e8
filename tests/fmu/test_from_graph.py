"""`fusionkit export-fmu` from a YAML graph: the node's parameters and the fitted calibrations of a run."""

from pathlib import Path

import pytest

fmpy = pytest.importorskip("fmpy")
from fmpy.validation import validate_fmu  # noqa: E402

from fusionkit.cli import main  # noqa: E402
from fusionkit.log import read_metadata, read_streams  # noqa: E402

pytestmark = pytest.mark.slow  # end-to-end runs of several seconds each


CONFIG = Path(__file__).resolve().parents[2] / "configs" / "paper_test1.yaml"


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "run.mcap"
    assert (
        main(["run", str(CONFIG), "-o", str(out), "-q", "--set", "sim.duration=400", "--set", "bplpo.mode=sliding"])
        == 0
    )
    return out


def starts(fmu):
    md = fmpy.read_model_description(str(fmu))
    return {v.name: v.start for v in md.modelVariables if v.causality == "parameter"}


@pytest.mark.parametrize("fmi", ["2", "3"])
def test_export_takes_tuned_params_and_fitted_calibrations(short_run, tmp_path, fmi, capsys):
    fmu = tmp_path / "bplpo.fmu"
    assert (
        main(
            [
                "export-fmu",
                str(CONFIG),
                "--node",
                "bplpo",
                "--fmi",
                fmi,
                "-o",
                str(fmu),
                "--log",
                str(short_run),
                "--set",
                "bplpo.mode=sliding",
                "--set",
                "bplpo.horizon=2 s",
            ]
        )
        == 0
    )
    assert validate_fmu(str(fmu)) == []
    s = starts(fmu)
    fitted = read_metadata(short_run)["summary"]["fitted"]
    assert float(s["gyro_bias[3]"]) == pytest.approx(fitted["gyro_cal"]["bias_rad_s"][2], rel=1e-12)
    assert float(s["swing[1]"]) == pytest.approx(fitted["swing"]["coefficients_rad"]["a"], rel=1e-12)
    assert s["mode"] == "1" and float(s["horizon"]) == 2.0
    assert float(s["min_gps_speed"]) == 2.0
    # the default experiment covers the run: its duration plus the step that reports the last estimate
    att = read_streams(short_run, ["/bplpo/attitude"])["/bplpo/attitude"]
    exp = fmpy.read_model_description(str(fmu)).defaultExperiment
    assert float(exp.stopTime) == pytest.approx(att.t[-1] - att.t[0] + 0.02, abs=1e-9) and att.t[-1] - att.t[0] > 390


def test_a_run_too_short_for_the_swing_fit_is_refused(tmp_path, capsys):
    short = tmp_path / "short.mcap"
    assert main(["run", str(CONFIG), "-o", str(short), "-q", "--set", "sim.duration=120"]) == 0
    assert main(["export-fmu", str(CONFIG), "--node", "ekf", "-o", str(tmp_path / "x.fmu"), "--log", str(short)]) == 2
    assert "ended before its swing table was fitted" in capsys.readouterr().err


def test_export_without_the_fitted_values_says_what_to_do(tmp_path, capsys):
    assert main(["export-fmu", str(CONFIG), "--node", "bplpo", "-o", str(tmp_path / "x.fmu")]) == 2
    err = capsys.readouterr().err
    assert "node 'gyro_cal' (gyro_bias) fits its gyro bias during a run" in err and "--log RUN.mcap" in err
    assert main(["export-fmu", str(CONFIG), "--node", "swing", "-o", str(tmp_path / "x.fmu")]) == 2
    assert "only bplpo, ekf and mekf nodes export" in capsys.readouterr().err


def test_stop_time_option_sets_the_default_experiment(short_run, tmp_path, capsys):
    fmu = tmp_path / "ekf.fmu"
    assert (
        main(
            [
                "export-fmu",
                str(CONFIG),
                "--node",
                "ekf",
                "-o",
                str(fmu),
                "--log",
                str(short_run),
                "--stop-time",
                "30",
                "--step-size",
                "0.01",
            ]
        )
        == 0
    )
    exp = fmpy.read_model_description(str(fmu)).defaultExperiment
    assert float(exp.stopTime) == 30.0 and float(exp.stepSize) == 0.01
