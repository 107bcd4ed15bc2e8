"""Fuzzing run logs through the command line (``fusionkit.cli.main``, so the tests do not depend on how the
log reader is written): truncated, bit-flipped and foreign files, and logs with crafted metadata.

Every outcome is exit 0, 1 or 2 with no traceback and no "unexpected" error, an error naming the file;
and a crafted graph never reads or writes a file outside the new log's folder unless --yes was given.
"""

import json

import pytest
from hypothesis import given, strategies as st
from mcap.writer import Writer

from fusionkit import __version__
from fusionkit.cli import main

GRAPH = """\
name: fuzzlog
nodes:
  sim: {plugin: sim_vehicle, params: {preset: test1, duration: 3 s, seed: 2}}
  ekf: {plugin: ekf, inputs: {gyro: sim.gyro, accel: sim.accel}}
"""


@pytest.fixture(scope="module")
def good_log(tmp_path_factory):
    folder = tmp_path_factory.mktemp("good")
    (folder / "g.yaml").write_text(GRAPH)
    log = folder / "good.mcap"
    assert main(["run", str(folder / "g.yaml"), "-o", str(log), "-q"]) == 0
    return log.read_bytes()


COMMANDS = [["log", "info"], ["eval", "--no-plots", "--out", "{dir}/ev"], ["rerun", "-o", "{dir}/new/n.mcap", "-q"]]


def call(command, log, folder, capsys):
    argv = [a.replace("{dir}", str(folder)) for a in command]
    argv = argv[:2] + [str(log)] + argv[2:] if argv[0] == "log" else [argv[0], str(log)] + argv[1:]
    (folder / "new").mkdir(exist_ok=True)
    code = main(argv)
    out, err = capsys.readouterr()
    assert code in (0, 1, 2), (argv, code, err)
    assert "Traceback" not in err and "unexpected" not in err, (argv, err)
    if code:
        assert err.startswith("fusionkit: error: ") and (log.name in err or "node '" in err), (argv, err)
    return code, out, err


@given(data=st.data(), command=st.sampled_from(COMMANDS))
def test_damaged_logs(tmp_path_factory, capsys, good_log, data, command):
    blob = bytearray(good_log)
    how = data.draw(st.sampled_from(["truncate", "flip", "foreign", "splice"]))
    if how == "truncate":
        blob = blob[: data.draw(st.integers(0, len(blob) - 1))]
    elif how == "flip":
        for _ in range(data.draw(st.integers(1, 8))):
            i = data.draw(st.integers(0, len(blob) - 1))
            blob[i] ^= 1 << data.draw(st.integers(0, 7))
    elif how == "foreign":
        blob = bytearray(
            data.draw(st.sampled_from([b"", b"\x89MCAP0\r\n", GRAPH.encode(), b"PK\x03\x04" + bytes(64)]))
            + data.draw(st.binary(max_size=200))
        )
    else:
        i = data.draw(st.integers(0, len(blob) - 1))
        blob = blob[:i] + bytearray(data.draw(st.binary(min_size=1, max_size=64))) + blob[i:]
    folder = tmp_path_factory.mktemp("d")
    log = folder / "run.mcap"
    log.write_bytes(bytes(blob))
    call(command, log, folder, capsys)


def test_a_metadata_string_that_is_not_utf8_is_named_as_damage(tmp_path, capsys, good_log):
    """Found by the fuzzer: two bytes of a cut UTF-8 sequence spliced into the log's format string (metadata
    records carry no CRC of their own) escaped as a bare UnicodeDecodeError."""
    i = good_log.index(b"fusionkit stage log") + 5
    log = tmp_path / "run.mcap"
    log.write_bytes(good_log[:i] + b"\xe0\xa0" + good_log[i:])
    for command in COMMANDS:
        code, _, err = call(command, log, tmp_path, capsys)
        assert code and "a metadata record (opcode 0x0c) at byte" in err and "not UTF-8 text" in err, (command, err)


def crafted(path, meta):
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start()
        w.add_metadata("fusionkit", {k: v if isinstance(v, str) else json.dumps(v) for k, v in meta.items()})
        w.finish()


json_values = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(), st.floats(allow_nan=False), st.text(max_size=10)),
    lambda kids: st.one_of(st.lists(kids, max_size=3), st.dictionaries(st.text(max_size=5), kids, max_size=3)),
    max_leaves=6,
)


@st.composite
def crafted_graphs(draw):
    """A graph a log's author might write: real plugins, file paths inside and outside, odd values."""
    where = st.sampled_from(
        [
            "{new}/x.csv",
            "{new}/sub/../y.json",
            "{out}/x.csv",
            "../outside/z.csv",
            "/proc/self/x",
            "{out}/../outside/w.json",
        ]
    )
    nodes = {"sim": {"plugin": "sim_vehicle", "params": {"preset": "test1", "duration": 2.0}, "inputs": {}}}
    for k in range(draw(st.integers(0, 3))):
        kind = draw(st.sampled_from(["sink", "cal", "src", "junk"]))
        if kind == "sink":
            nodes[f"n{k}"] = {"plugin": "csv_sink", "params": {"path": draw(where)}, "inputs": {"stream": "sim.gyro"}}
        elif kind == "cal":
            key = draw(st.sampled_from(["save", "load"]))
            nodes[f"n{k}"] = {
                "plugin": "gyro_bias",
                "params": {key: draw(where), "mode": "given"},
                "inputs": {"gyro": "sim.gyro", "accel": "sim.accel"},
            }
        elif kind == "src":
            nodes[f"n{k}"] = {
                "plugin": "csv",
                "params": {"path": draw(where), "columns": {"t": "t", "gyro": ["a", "b", "c"]}},
            }
        else:
            nodes[f"n{k}"] = draw(json_values)
    graph = {"name": draw(st.text(max_size=8)), "nodes": nodes}
    if draw(st.booleans()):
        graph[draw(st.text(max_size=6))] = draw(json_values)
    versions = draw(st.sampled_from([{"fusionkit": __version__}, {"fusionkit": "0.0.0"}, {}, "nonsense"]))
    base_dir = draw(st.sampled_from(["{new}", "{out}", "/", 7, None]))
    return graph, versions, base_dir


@given(case=crafted_graphs(), yes=st.booleans())
def test_crafted_metadata_cannot_escape_the_new_logs_folder(tmp_path_factory, capsys, case, yes):
    graph, versions, base_dir = case
    root = tmp_path_factory.mktemp("m")
    new, out = root / "new", root / "out"
    out.mkdir()
    (root / "outside").mkdir()
    text = json.dumps(graph).replace("{new}", str(new)).replace("{out}", str(out))
    meta = {
        "graph": text,
        "versions": versions,
        "command": ["fusionkit", "run"],
        "base_dir": base_dir.replace("{new}", str(new)).replace("{out}", str(out))
        if isinstance(base_dir, str)
        else base_dir,
    }
    log = out / "crafted.mcap"
    crafted(log, meta)
    new.mkdir()
    argv = ["rerun", str(log), "-o", str(new / "n.mcap"), "-q"] + (["--yes"] if yes else [])
    code = main(argv)
    _, err = capsys.readouterr()
    assert code in (0, 1, 2) and "Traceback" not in err and "unexpected" not in err, err
    if not yes:
        touched = [p for p in (root / "outside").rglob("*")] + [p for p in out.rglob("*") if p != log]
        assert not touched, (touched, err)


@pytest.fixture(scope="module")
def chunked_log(tmp_path_factory):
    """A log of many small chunks whose spans overlap (the replay source reads it chunk by chunk)."""
    from ..core.test_log_walker import lagging_log

    return lagging_log(tmp_path_factory.mktemp("chunked") / "lag.mcap", n=1500, chunk_size=4096).read_bytes()


REPLAY = """\
nodes:
  log: {{plugin: mcap, params: {{path: {log}, topics: {{gyro: /a/gyro, reference: /b/attitude}}}}}}
  sink: {{plugin: csv_sink, inputs: {{stream: log.gyro}}, params: {{path: {out}}}}}
"""


@given(data=st.data())
def test_damaged_logs_replayed_chunk_by_chunk(tmp_path_factory, capsys, chunked_log, data):
    blob = bytearray(chunked_log)
    how = data.draw(st.sampled_from(["truncate", "flip", "splice"]))
    if how == "truncate":
        blob = blob[: data.draw(st.integers(0, len(blob) - 1))]
    elif how == "flip":
        for _ in range(data.draw(st.integers(1, 8))):
            i = data.draw(st.integers(0, len(blob) - 1))
            blob[i] ^= 1 << data.draw(st.integers(0, 7))
    else:
        i = data.draw(st.integers(0, len(blob) - 1))
        blob = blob[:i] + bytearray(data.draw(st.binary(min_size=1, max_size=64))) + blob[i:]
    folder = tmp_path_factory.mktemp("r")
    log = folder / "run.mcap"
    log.write_bytes(bytes(blob))
    cfg = folder / "replay.yaml"
    cfg.write_text(REPLAY.format(log=log, out=folder / "out.csv"))
    code = main(["run", str(cfg), "--no-log", "-q"])
    _, err = capsys.readouterr()
    assert code in (0, 1, 2), (how, code, err)
    assert "Traceback" not in err and "unexpected" not in err, (how, err)
    if code:
        assert err.startswith("fusionkit: error: ") and (log.name in err or "node '" in err), (how, err)
