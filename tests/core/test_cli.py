"""The command line, end to end on the simulator and the sample third-party plugin."""

from pathlib import Path

import numpy as np

from fusionkit.cli import main
from fusionkit.log import read_streams

GRAPH = """\
name: cli
nodes:
  sim:
    plugin: sim_vehicle
    params: {preset: test1, duration: 20 s, seed: 3}
  comp:
    plugin: complementary
    inputs: {gyro: sim.gyro, accel: sim.accel}
"""


def test_validate_run_and_log_info(write, tmp_path, capsys, complementary_installed):
    cfg = write(GRAPH)
    assert main(["validate", str(cfg)]) == 0
    assert "ok (2 nodes: sim -> comp)" in capsys.readouterr().out
    out = tmp_path / "r.mcap"
    assert main(["run", str(cfg), "-o", str(out), "-q", "--set", "comp.tau_tilt=500 ms"]) == 0
    text = capsys.readouterr().out
    assert "graph cli: ok, 2 nodes" in text and str(out) in text
    att = read_streams(out)["/comp/attitude"]
    assert len(att) == 1000 and np.all(np.isfinite(att.values))
    assert main(["log", "info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "/comp/attitude" in text and "1000" in text and "50.00" in text


def test_errors_are_printed_without_traceback(write, capsys, complementary_installed):
    cfg = write(GRAPH.replace("duration: 20 s", "duration: 20 parsecs"))
    assert main(["validate", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("fusionkit: error: ") and "graph.yaml:5:" in err and "node 'sim'" in err
    assert "Traceback" not in err


def test_a_run_is_reproduced_from_its_log_alone(write, tmp_path, capsys, complementary_installed):
    cfg = write(GRAPH)
    first, second = tmp_path / "a.mcap", tmp_path / "b.mcap"
    assert main(["run", str(cfg), "-o", str(first), "-q", "--set", "comp.tau_tilt=0.7"]) == 0
    cfg.unlink()  # the config is gone: only the log remains
    assert main(["rerun", str(first), "-o", str(second), "-q"]) == 0
    a, b = read_streams(first), read_streams(second)
    assert set(a) == set(b)
    for topic in a:
        np.testing.assert_array_equal(a[topic].values, b[topic].values)


def test_relative_paths_resolve_against_the_config_folder_once(tmp_path, monkeypatch):
    fixture = Path(__file__).resolve().parents[1] / "fixtures" / "broad" / "02_undisturbed_slow_rotation_B_cut.hdf5"
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "trial.hdf5").symlink_to(fixture)
    (tmp_path / "configs").mkdir()
    (tmp_path / "configs" / "g.yaml").write_text("""\
nodes:
  imu: {plugin: broad, params: {path: ../data/trial.hdf5}}
  out: {plugin: csv_sink, inputs: {stream: imu.gyro}, params: {path: ../gyro.csv}}
""")
    monkeypatch.chdir(tmp_path)
    assert main(["run", "configs/g.yaml", "--no-log", "-q"]) == 0
    assert (tmp_path / "gyro.csv").read_text().startswith("t [s],wx [rad/s]")
