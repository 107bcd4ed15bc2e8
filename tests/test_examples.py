"""Every example in examples/ runs, as a user would run it (a subprocess with a time bound)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
TIMEOUT = 300  # s: a bound against a hang, not a timing test


def run(*args: str, env: dict[str, str] | None = None, cwd: Path | None = None) -> str:
    res = subprocess.run(
        [*args],
        capture_output=True,
        text=True,
        timeout=TIMEOUT,
        cwd=cwd,
        env={**os.environ, "MPLBACKEND": "Agg", **(env or {})},
    )
    assert res.returncode == 0, f"{' '.join(args)} exited {res.returncode}:\n{res.stdout}\n{res.stderr}"
    return res.stdout


def test_every_example_is_listed_in_the_readme_and_tested():
    readme = (EXAMPLES / "README.md").read_text()
    examples = sorted(
        p.name for p in EXAMPLES.iterdir() if p.name != "README.md" and not p.name.startswith((".", "__"))
    )
    tested = {
        "run_from_python.py",
        "plugin_distribution",
        "broad_vs_vqf.py",
        "fmu_cosimulation.py",
        "mag_calibration.py",
        "ros2_bag",
        "online",
    }  # online/rehearse.py runs in tests/online (it needs their pseudo-terminal harness)
    assert set(examples) == tested
    for name in examples:
        assert f"`{name}" in readme, f"examples/README.md has no line for {name}"


@pytest.mark.slow
def test_run_from_python(tmp_path):
    out = run(sys.executable, str(EXAMPLES / "run_from_python.py"), "--out", str(tmp_path))
    assert "graph paper_test1: ok" in out
    assert "bplpo: " in out and "heading error after 55 s: RMS" in out
    assert "| heading |" in out and (tmp_path / "paper_test1.mcap").exists()


@pytest.mark.slow
def test_plugin_distribution_is_installed_and_listed(tmp_path):
    # install the example as a user would, with pip, into a folder of its own put on the path (not the
    # test environment's site-packages: nothing outlives the test)
    src = tmp_path / "src"
    shutil.copytree(EXAMPLES / "plugin_distribution", src)
    target = tmp_path / "site"
    run(
        sys.executable,
        "-m",
        "pip",
        "install",
        "-q",
        "--no-deps",
        "--no-build-isolation",
        "--target",
        str(target),
        str(src),
    )
    env = {"PYTHONPATH": os.pathsep.join([str(target), os.environ.get("PYTHONPATH", "")])}
    listing = run(sys.executable, "-m", "fusionkit", "plugins", env=env)
    row = next(line for line in listing.splitlines() if line.startswith("gyro_integrator "))
    assert "estimator" in row and "fusionkit-gyro-integrator 0.1.0" in row
    out = run(sys.executable, "-m", "fusionkit", "run", str(src / "graph.yaml"), "--no-log", "-q", env=env)
    assert "graph gyro_integrator: ok" in out and "dead_reckoning gyro_integrator" in out
    # without the distribution the plugin is not there, and the graph says so
    res = subprocess.run(
        [sys.executable, "-m", "fusionkit", "validate", str(src / "graph.yaml")],
        capture_output=True,
        text=True,
        timeout=TIMEOUT,
    )
    assert res.returncode == 2 and "unknown plugin 'gyro_integrator'" in res.stderr


@pytest.mark.slow
def test_broad_vs_vqf_on_the_fixtures(tmp_path):
    pytest.importorskip("vqf", reason="the peers plugin's vqf package is not installed")
    out = run(sys.executable, str(EXAMPLES / "broad_vs_vqf.py"), "--out", str(tmp_path))
    assert "2 runs, 2 ok, 0 failed" in out
    assert "| mekf |" in out and "| vqf |" in out and "Rotation-distance errors" in out


@pytest.mark.slow
@pytest.mark.parametrize("fmi", ["2", "3"])
def test_fmu_cosimulation(fmi):
    pytest.importorskip("fmpy", reason="fmpy (the fmu extra) is not installed")
    out = run(sys.executable, str(EXAMPLES / "fmu_cosimulation.py"), "--fmi", fmi, "--duration", "40")
    assert f"FMI {fmi}, 2000 steps" in out
    rms = float(out.split("heading error RMS ")[1].split(" deg")[0])
    assert rms < 2.0  # GPS-aided heading of a car: a broken FMU or a wrong sign gives tens of degrees


@pytest.mark.slow
def test_mag_calibration():
    out = run(sys.executable, str(EXAMPLES / "mag_calibration.py"))
    assert "saved to" in out
    raw, cal = out.split("|m| = ")[1].split(" uT raw, ")
    raw_sd, cal_sd = float(raw.split("+- ")[1]), float(cal.split("+- ")[1].split(" uT")[0])
    assert cal_sd < 1.2 * raw_sd  # out of sample the calibrated field is no less constant than the raw one


def test_ros2_bag(tmp_path):
    bag = tmp_path / "drive.mcap"
    run(sys.executable, str(EXAMPLES / "ros2_bag" / "make_bag.py"), str(bag))
    cli = [sys.executable, "-m", "fusionkit"]
    out = run(
        *cli,
        "run",
        str(EXAMPLES / "ros2_bag" / "graph.yaml"),
        "-q",
        "-o",
        str(tmp_path / "run.mcap"),
        "--set",
        f"bag.path={bag}",
    )
    assert "ekf" in out
    out = run(*cli, "log", "export", str(tmp_path / "run.mcap"), "--ros2", "-o", str(tmp_path / "att.mcap"))
    assert "/ekf/attitude (2950 geometry_msgs/QuaternionStamped)" in out
