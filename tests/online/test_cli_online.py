"""The command line's --realtime and --live options: what they take and the errors for what they do not."""

import yaml

from fusionkit.cli import main


def graph(tmp_path):
    g = {
        "name": "cli_rt",
        "nodes": {"sim": {"plugin": "sim_vehicle", "params": {"preset": "test1", "duration": "1 s", "seed": 3}}},
    }
    p = tmp_path / "g.yaml"
    p.write_text(yaml.safe_dump(g))
    return p


def test_realtime_window_is_read_with_its_unit(tmp_path, capsys):
    assert main(["run", str(graph(tmp_path)), "--no-log", "-q", "--realtime", "50ms"]) == 0
    out = capsys.readouterr().out
    assert "real time:" in out and "windows of 50 ms" in out


def test_realtime_window_without_a_unit_is_a_clear_error(tmp_path, capsys):
    assert main(["run", str(graph(tmp_path)), "--no-log", "-q", "--realtime", "20"]) == 2
    err = capsys.readouterr().err
    assert "--realtime '20'" in err and "20ms" in err and "Traceback" not in err


def test_live_address_must_have_a_port_number(tmp_path, capsys):
    assert main(["run", str(graph(tmp_path)), "--no-log", "-q", "--live", "127.0.0.1:http"]) == 2
    err = capsys.readouterr().err
    assert "--live '127.0.0.1:http'" in err and "HOST:PORT" in err


def test_live_on_an_ephemeral_port_says_where(tmp_path, capsys):
    assert main(["run", str(graph(tmp_path)), "--no-log", "-q", "--live", "127.0.0.1:0"]) == 0
    err = capsys.readouterr().err
    assert "serving every stage to Foxglove at ws://127.0.0.1:" in err and ":0 " not in err
