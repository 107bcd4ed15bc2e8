"""Issue 15, plugins and configs: each bad input ends in an error that names the file, line and node."""

from importlib import metadata
from importlib.metadata import EntryPoint

import pytest

from fusionkit.cli import main
from fusionkit.errors import ConfigError
from fusionkit.graph import load_graph, parse_graph
from fusionkit.plugins import Registry

from ..core.conftest import ROOT

SIM = """\
name: g
nodes:
  sim:
    plugin: sim_vehicle
    params: {preset: test1, duration: 5 s, PARAMS}
  ekf:
    plugin: ekf
    inputs: {gyro: sim.gyro, accel: sim.accel}
"""


def _ep(name, value, dist):
    class _Dist:
        pass

    d = _Dist()
    d.name, d.version = dist, "6.6.6"
    return EntryPoint(name, value, "fusionkit")._for(d)


def _builtin(name):
    return next(ep for ep in metadata.entry_points(group="fusionkit") if ep.name == name)


@pytest.fixture
def impostor(tmp_path, monkeypatch):
    (tmp_path / "impostor_ekf.py").write_text(
        "from fusionkit import hookimpl\nfrom fusionkit.node import Estimator, Port\n"
        "class Ekf(Estimator):\n    name = 'ekf'\n    summary = 'not the real one'\n"
        "    inputs = (Port('gyro', 'gyro'),)\n    outputs = (Port('attitude', 'attitude'),)\n"
        "@hookimpl\ndef fusionkit_estimators():\n    return [Ekf]\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    # "aaa-" sorts before "fusionkit": discovery order alone would let it register first
    return _ep("impostor", "impostor_ekf", "aaa-impostor")


def test_a_third_party_plugin_cannot_take_a_builtin_name(impostor):
    reg = Registry.load(entry_points=[impostor, _builtin("builtin-estimators")])
    assert reg.get("ekf").distribution == "fusionkit"
    text = "\n".join(map(str, reg.errors))
    assert "'aaa-impostor'" in text and "'fusionkit'" in text and "clashes with the built-in estimator" in text
    graph = load_graph(
        ROOT / "configs" / "paper_test1.yaml",
        Registry.load(entry_points=[impostor, *metadata.entry_points(group="fusionkit")]),
    )
    assert graph.nodes["ekf"].plugin.distribution == "fusionkit"


def test_the_builtin_also_wins_when_registered_second(impostor):
    import impostor_ekf

    from fusionkit import estimators

    reg = Registry()
    reg.register(impostor_ekf, distribution="aaa-impostor", version="6.6.6", entry_point="impostor")
    reg.register(estimators, distribution="fusionkit", version="0.1.0", entry_point="builtin-estimators")
    assert reg.get("ekf").distribution == "fusionkit"
    assert "'aaa-impostor'" in str(reg.errors[0]) and "built-in" in str(reg.errors[0])


def test_an_alias_bomb_is_refused_with_file_and_line(write, registry, capsys):
    levels = ["a0: &a0 [x, x, x, x, x, x, x, x, x]"]
    levels += [f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 9)}]" for i in range(1, 9)]
    cfg = write("\n".join(levels) + "\nnodes: {sim: {plugin: sim_vehicle, params: {preset: *a8}}}\n")
    with pytest.raises(ConfigError, match=r"graph.yaml:\d+:\d+: the YAML expands to more than 20,000 values"):
        load_graph(cfg, registry)
    assert main(["validate", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert "alias bomb" in err and "Traceback" not in err and "MemoryError" not in err


def test_non_utf8_yaml_names_the_file_and_line(write, registry, tmp_path, capsys):
    p = tmp_path / "latin1.yaml"
    p.write_bytes("name: g\n# caf\xe9\nnodes: {}\n".encode("latin-1"))
    with pytest.raises(ConfigError, match=r"latin1.yaml:2:6: the file is not UTF-8 text \(byte 0xe9\)"):
        load_graph(p, registry)
    assert main(["validate", str(p)]) == 2 and "Traceback" not in capsys.readouterr().err


@pytest.mark.parametrize(
    "params, words",
    [
        ("gyro_noise_density: .inf", r"params.gyro_noise_density: inf is infinite; a finite number"),
        ("gyro_range: 1e400 rad/s", r"params.gyro_range: '1e400 rad/s' is infinite"),
        ("gps_outages: [300, 200]", r"params.gps_outages: group 1 \[300, 200\] s: the start must be before the end"),
        ("gps_outages: [10, 20, 30]", r"params.gps_outages: a flat list of groups of 2 numbers"),
        ("mag_disturbances: [50, 40, 3]", r"params.mag_disturbances: group 1 \[50, 40\] s"),
    ],
)
def test_values_without_physical_meaning_are_refused(registry, params, words):
    with pytest.raises(ConfigError, match=r"<config>:5:\d+: node 'sim', " + words):
        parse_graph(SIM.replace("PARAMS", params), registry)


def test_duration_beyond_the_preset_fails_validate(write, registry, capsys):
    cfg = write(SIM.replace("duration: 5 s, PARAMS", "duration: 1e9 s"))
    assert main(["validate", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert "graph.yaml:5:" in err and "params.duration: 1e+09 s must be in (0, 580] s" in err


CSV_GRAPH = """\
nodes:
  imu:
    plugin: csv
    params:
      path: imu.csv
      columns: {t: time, gyro: [gx, gy, gz], accel: [ax, ay, az]}
      EXTRA
  ekf: {plugin: ekf, inputs: {gyro: imu.gyro, accel: imu.accel}}
"""


@pytest.mark.parametrize(
    "extra, words",
    [
        ("units: {gyro: deg/sec}", r"params.units: units.gyro: unknown unit 'deg/sec'"),
        ("units: {gyros: deg/s}", r"params.units: unknown key\(s\) \['gyros'\]"),
        ("body_frame: FLD", r"params.body_frame: body frame 'FLD'.*left-handed"),
        ("body_frame: XYZ", r"params.body_frame: body frame 'XYZ': give three letters"),
        ("body_matrix: [1, 0, 0, 0, 1, 0, 0, 0, 2]", r"params.body_matrix: .*not orthonormal"),
        ("delimiter: ';;'", r"params.delimiter: ';;': one character"),
        ("{}", None),
    ],
)
def test_validate_checks_csv_settings_without_reading_data(write, registry, tmp_path, extra, words, capsys):
    (tmp_path / "imu.csv").write_text("time,gx,gy,gz,ax,ay,az\n0,0,0,0,0,0,-9.8\n")
    text = CSV_GRAPH.replace("EXTRA", extra) if extra != "{}" else CSV_GRAPH.replace("      EXTRA\n", "")
    cfg = write(text)
    code = main(["validate", str(cfg)])
    err = capsys.readouterr().err
    if words is None:
        assert code == 0, err
        return
    assert code == 2 and "graph.yaml:7:" in err and "node 'imu'" in err, err
    assert __import__("re").search(words, err), err


def test_validate_checks_column_counts_and_missing_files(write, registry, capsys):
    cfg = write(CSV_GRAPH.replace("gyro: [gx, gy, gz]", "gyro: [gx, gy]").replace("      EXTRA\n", ""))
    assert main(["validate", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert "params.path: '" in err and "imu.csv' does not exist" in err and "graph.yaml:5:" in err
    assert "columns.gyro must be a list of 3 column names" in err  # both problems in one pass
    (cfg.parent / "imu.csv").write_text("time,gx,gy,gz,ax,ay,az\n0,0,0,0,0,0,-9.8\n")
    assert main(["validate", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert "columns.gyro must be a list of 3 column names, got ['gx', 'gy']" in err and "does not exist" not in err


def test_a_failure_before_the_first_window_does_not_read_t_nan(write, registry, tmp_path, capsys):
    (tmp_path / "imu.csv").write_text("time,gx,gy,gz,ax,ay,az\n0,0,0,0,0,0,-9.8\n0.1,0,0,0\n")
    cfg = write(CSV_GRAPH.replace("EXTRA", "policy: fail"))
    assert main(["run", str(cfg), "--no-log", "-q"]) == 1
    err = capsys.readouterr().err
    assert "nan" not in err and "line 3 has 4 cells, the header 7" in err and "imu.csv" in err


PLUGIN_FAILS = """\
nodes:
  src: {plugin: spin, params: {duration: 3 s}}
  boom: {plugin: scale, inputs: {gyro: src.gyro}, params: {fail_after: 1 s}}
"""


def test_traceback_shows_the_plugins_file_and_line(write, tmp_path, capsys, monkeypatch):
    from ..core import fakeplugins

    real = Registry.load

    def load(*a, **k):
        reg = real(*a, **k)
        reg.register(fakeplugins, distribution="tests", version="0", entry_point="fakeplugins")
        return reg

    monkeypatch.setattr(Registry, "load", load)
    cfg = write(PLUGIN_FAILS)
    assert main(["run", str(cfg), "--no-log", "-q"]) == 1
    err = capsys.readouterr().err
    assert "node 'boom' failed at t = 1.000 s: RuntimeError: deliberate failure" in err
    assert "Traceback" not in err and "--traceback" in err
    for argv in (
        ["--traceback", "run", str(cfg), "--no-log", "-q"],
        ["run", str(cfg), "--no-log", "-q", "--traceback"],
    ):
        assert main(argv) == 1
        err = capsys.readouterr().err
        assert "Traceback (most recent call last)" in err and 'fakeplugins.py", line' in err
        assert 'raise RuntimeError("deliberate failure")' in err
