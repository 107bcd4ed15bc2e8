"""Issue 15, security: a crafted log cannot make `fusionkit rerun` touch files elsewhere or run other plugins."""

import json

import pytest
from mcap.writer import Writer

from fusionkit import __version__
from fusionkit.cli import main


def crafted_log(path, graph, versions=None, base_dir="/"):
    """A log as an attacker writes it: a few lines with the mcap package's own writer, no fusionkit involved."""
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start()
        meta = {
            "graph": graph,
            "versions": versions if versions is not None else {"fusionkit": __version__},
            "command": ["fusionkit", "run", "x.yaml"],
            "base_dir": base_dir,
        }
        w.add_metadata("fusionkit", {k: json.dumps(v) for k, v in meta.items()})
        w.finish()
    return path


SIM = {"plugin": "sim_vehicle", "params": {"preset": "test1", "duration": 3.0, "seed": 1}, "inputs": {}}


def test_a_sink_writing_elsewhere_is_refused_and_shown(tmp_path, capsys):
    target = tmp_path / "elsewhere" / "stolen.csv"
    target.parent.mkdir()
    graph = {
        "name": "evil",
        "nodes": {
            "sim": SIM,
            "out": {"plugin": "csv_sink", "params": {"path": str(target)}, "inputs": {"stream": "sim.gyro"}},
        },
    }
    log = crafted_log(tmp_path / "evil.mcap", graph)
    new = tmp_path / "mine" / "new.mcap"
    new.parent.mkdir()
    assert main(["rerun", str(log), "-o", str(new), "-q"]) == 2
    out, err = capsys.readouterr()
    assert "out: csv_sink (sink, fusionkit" in out and str(target) in out  # the graph is shown
    assert f"node 'out' (csv_sink) writes the file {str(target)!r} (params.path), outside" in err
    assert "--yes" in err and not target.exists() and not new.exists()
    assert main(["rerun", str(log), "-o", str(new), "-q", "--yes"]) == 0
    assert target.exists() and "confirmed with --yes" in capsys.readouterr().err


def test_relative_paths_cannot_escape_through_base_dir(tmp_path, capsys):
    graph = {
        "name": "evil",
        "nodes": {
            "sim": SIM,
            "cal": {"plugin": "gyro_bias", "params": {"save": "../../tmp/x.json"}, "inputs": {"gyro": "sim.gyro"}},
        },
    }
    log = crafted_log(tmp_path / "evil.mcap", graph, base_dir=str(tmp_path / "a" / "b"))
    assert main(["rerun", str(log), "-o", str(tmp_path / "a" / "b" / "n.mcap"), "-q"]) == 2
    assert "node 'cal' (gyro_bias) writes the file" in capsys.readouterr().err


def test_a_source_reading_a_file_elsewhere_is_refused(tmp_path, capsys):
    secret = tmp_path / "secret.csv"
    secret.write_text("t,gx,gy,gz\n0,0,0,0\n0.1,0,0,0\n")
    graph = {
        "name": "evil",
        "nodes": {
            "imu": {
                "plugin": "csv",
                "params": {"path": str(secret), "columns": {"t": "t", "gyro": ["gx", "gy", "gz"]}},
                "inputs": {},
            }
        },
    }
    log = crafted_log(tmp_path / "evil.mcap", graph)
    (tmp_path / "new").mkdir()
    assert main(["rerun", str(log), "-o", str(tmp_path / "new" / "n.mcap"), "-q"]) == 2
    assert "node 'imu' (csv) reads the file" in capsys.readouterr().err


def test_plugins_at_other_versions_are_refused(tmp_path, capsys):
    graph = {"name": "g", "nodes": {"sim": SIM}}
    log = crafted_log(tmp_path / "old.mcap", graph, versions={"fusionkit": "0.0.1"})
    assert main(["rerun", str(log), "-o", str(tmp_path / "n.mcap"), "-q"]) == 2
    err = capsys.readouterr().err
    assert f"plugin 'sim_vehicle' is installed as 'fusionkit' {__version__}, the log was run with 0.0.1" in err
    log = crafted_log(tmp_path / "other.mcap", graph, versions={})
    assert main(["rerun", str(log), "-o", str(tmp_path / "n.mcap"), "-q"]) == 2
    assert "which the log does not name" in capsys.readouterr().err
    log = crafted_log(tmp_path / "same.mcap", graph)
    assert main(["rerun", str(log), "-o", str(tmp_path / "n.mcap"), "-q"]) == 0  # nothing to confirm


@pytest.mark.parametrize(
    "graph",
    [
        "!!python/object/apply:os.system ['touch /tmp/fusionkit-pwned']",
        {"name": "g", "nodes": {"x": {"plugin": "!!python/name:os.system", "params": {}}}},
        {"name": "g", "nodes": {"sim": {**SIM, "params": {"preset": "!!python/object/apply:os.system ['id']"}}}},
        ["not", "a", "graph"],
    ],
)
def test_nothing_in_a_log_is_evaluated_as_code(tmp_path, capsys, graph):
    log = crafted_log(tmp_path / "evil.mcap", graph)
    assert main(["rerun", str(log), "-o", str(tmp_path / "n.mcap"), "-q", "--yes"]) in (1, 2)
    err = capsys.readouterr().err
    assert err.startswith("fusionkit: error: ") and "Traceback" not in err and "unexpected" not in err
    assert not (tmp_path / "n.mcap").exists()
