"""The `mcap` replay source reads its log a chunk at a time: the same records as the whole log, whatever the
window, with chunks that overlap; a damaged chunk stops the run with an error naming it."""

import numpy as np
import pytest

from fusionkit.log import read_log
from fusionkit.records import Chunk
from fusionkit.sources.mcap_replay import McapSource

from ..core.test_log_walker import lagging_log
from .test_windowed import same

TOPICS = {"gyro": "/a/gyro", "reference": "/b/attitude"}


@pytest.mark.parametrize("window", [0.013, 1.0, 7.3, 1e9])
def test_replay_in_chunks_equals_the_whole_log(make_node, drain, tmp_path, window):
    path = lagging_log(tmp_path / "lag.mcap")
    whole = read_log(path)
    src = make_node(McapSource, path=str(path), topics=TOPICS)
    assert src._windowed
    got = drain(src, window)
    same({p: whole.streams[t] for p, t in TOPICS.items()}, {p: got[p] for p in TOPICS})
    assert all(len(got[p]) == 0 for p in got if p not in TOPICS)
    assert src.ctx.counters.get("gyro.non_increasing", 0) == 0


def test_the_chunks_are_read_as_the_windows_advance(make_node, tmp_path):
    path = lagging_log(tmp_path / "lag.mcap", n=6000)
    src = make_node(McapSource, path=str(path), topics=TOPICS)
    src.read(src.start_time() + 1.0)
    held = sum(len(c) for parts in src._buf.values() for c in parts)
    assert held < 1500  # 3 s of lag at 100 Hz on two ports and a chunk or two, not the 12,000 records


def test_a_log_of_one_chunk_is_read_whole(make_node, tmp_path):
    path = lagging_log(tmp_path / "one.mcap", n=200, chunk_size=1 << 24)
    src = make_node(McapSource, path=str(path), topics=TOPICS)
    assert not src._windowed and len(src.stream("gyro")) == 200


def test_a_damaged_chunk_stops_the_run_naming_it(tmp_path, capsys):
    from fusionkit.cli import main
    from fusionkit.log import ChunkWalker

    path = lagging_log(tmp_path / "lag.mcap", compression="")
    w = ChunkWalker(path, ["/a/gyro"])
    victim = w._refs[len(w._refs) // 2]
    w.close()
    data = bytearray(path.read_bytes())
    data[victim.offset + 300] ^= 0x04
    path.write_bytes(bytes(data))
    cfg = tmp_path / "replay.yaml"
    cfg.write_text(
        f"nodes:\n  log: {{plugin: mcap, params: {{path: {path}, topics: {{gyro: /a/gyro}}}}}}\n"
        "  sink: {plugin: csv_sink, inputs: {stream: log.gyro}, params: {path: out.csv}}\n"
    )
    code = main(["run", str(cfg), "-q", "--no-log"])
    err = capsys.readouterr().err
    assert code != 0 and "Traceback" not in err
    assert f"chunk {victim.number} at byte {victim.offset}" in err and "CRC does not match" in err and "lag.mcap" in err


def test_a_graph_replays_a_log_of_many_chunks_bit_for_bit(tmp_path):
    from fusionkit.graph import parse_graph
    from fusionkit.plugins import Registry
    from fusionkit.runtime import run_graph

    path = lagging_log(tmp_path / "lag.mcap")
    reg = Registry.load()
    g = parse_graph(
        f"nodes:\n  log: {{plugin: mcap, params: {{path: {path}, topics: {{gyro: /a/gyro, reference: /b/attitude}}}}}}\n",
        reg,
        filename="replay.yaml",
    )
    out = tmp_path / "again.mcap"
    run_graph(g, reg, out, chunk_seconds=0.7)
    a, b = read_log(path).streams, read_log(out).streams
    for topic_a, topic_b in (("/a/gyro", "/log/gyro"), ("/b/attitude", "/log/reference")):
        np.testing.assert_array_equal(a[topic_a].t, b[topic_b].t)
        assert a[topic_a].values.tobytes() == b[topic_b].values.tobytes()


def test_a_damaged_time_origin_in_the_metadata_is_not_trusted(make_node, tmp_path):
    """No CRC guards the metadata by default: an origin that the records contradict must not make the source
    wait for times it will never reach (found by the fuzz test: the run went on for 10^9 empty windows)."""
    path = lagging_log(tmp_path / "lag.mcap")
    data = path.read_bytes()
    assert data.count(b'"unix_ns": 946684800000000000') == 1
    path.write_bytes(data.replace(b'"unix_ns": 946684800000000000', b'"unix_ns": 146684800000000000'))
    whole = read_log(path)
    assert whole.origin_ns == 146684800000000000
    src = make_node(McapSource, path=str(path), topics=TOPICS)
    assert src._windowed and src.end_time() == np.inf  # not the log's end at the wrong origin
    got, t = {p: [] for p in TOPICS}, src.start_time()
    for _ in range(1000):
        if src.exhausted:
            break
        t += 1.0
        for port, chunk in src.read(t).items():
            if port in got:
                got[port].append(chunk)
    assert src.exhausted
    same({p: whole.streams[t] for p, t in TOPICS.items()}, {p: Chunk.concat(c) for p, c in got.items()})
