"""The runtime: chunk-size independence, bad records, failures, the MCAP log and its replay."""

import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from fusionkit.errors import NodeRunError, FusionkitError
from fusionkit.graph import parse_graph
from fusionkit.log import read_log, read_metadata, read_streams
from fusionkit.runtime import run_graph

GRAPH = """\
name: spin
nodes:
  src:
    plugin: spin
    params: {duration: 6 s, nan_every: 0}
  scaled:
    plugin: scale
    inputs: {gyro: src.gyro}
  est:
    plugin: complementary
    inputs: {gyro: scaled.gyro, accel: src.accel, heading: src.heading}
"""


def run(registry, text, tmp_path, chunk=None, log=True, overrides=()):
    g = parse_graph(text, registry, filename=str(tmp_path / "g.yaml"), base_dir=str(tmp_path), overrides=overrides)
    out = tmp_path / f"run-{chunk}.mcap" if log else None
    return run_graph(g, registry, out, chunk_seconds=chunk, command=["test"]), out


def test_results_do_not_depend_on_chunk_size(registry, tmp_path):
    results = []
    for chunk in (10.0, 0.37, 0.05):
        summary, out = run(registry, GRAPH, tmp_path, chunk)
        results.append(read_streams(out)["/est/attitude"])
    for other in results[1:]:
        np.testing.assert_array_equal(other.t, results[0].t)
        np.testing.assert_array_equal(other.values, results[0].values)
    assert len(results[0]) == 600


def test_every_port_logged_with_metadata(registry, tmp_path):
    summary, out = run(registry, GRAPH, tmp_path)
    contents = read_log(out)
    assert set(contents.streams) == {
        "/src/gyro",
        "/src/accel",
        "/src/mag",
        "/src/heading",
        "/src/reference",
        "/scaled/gyro",
        "/est/attitude",
    }
    assert not contents.truncated
    meta = read_metadata(out)
    assert meta["graph"]["nodes"]["est"]["plugin"] == "complementary"
    assert meta["command"] == ["test"]
    assert meta["versions"]["fusionkit"] and "fusionkit-complementary" in meta["versions"]
    assert meta["summary"]["status"] == "ok"
    assert summary.samples["/src/mag"] == len(contents.streams["/src/mag"]) == 222
    # the complementary filter tracks the spin it is given
    est = contents.streams["/est/attitude"]
    ref = contents.streams["/src/reference"]
    err = np.angle(np.exp(1j * (est.col("heading") - ref.col("heading"))))
    assert np.max(np.abs(err[100:])) < np.radians(3)


def test_bad_records_counted_by_policy(registry, tmp_path):
    summary, _ = run(registry, GRAPH, tmp_path, log=False, overrides=["src.nan_every=50", "src.backward_at=3.01"])
    c = summary.counters["src"]
    assert c["gyro.nan"] == 12 and c["gyro.non_increasing"] == 1
    assert summary.samples["/src/gyro"] == 600 - 12 - 1
    with pytest.raises(FusionkitError) as info:
        run(registry, GRAPH, tmp_path, log=False, overrides=["src.policy=fail", "src.backward_at=3.01"])
    assert "stream 'gyro', row 301" in str(info.value) and "not after the previous" in str(info.value)


def test_node_failure_names_node_and_time_and_keeps_log(registry, tmp_path):
    with pytest.raises(NodeRunError) as info:
        run(registry, GRAPH, tmp_path, chunk=0.5, overrides=["scaled.fail_after=2.2"])
    assert info.value.node == "scaled" and "t = 2.000 s" in str(info.value)
    # a failed run's log keeps the .partial name, so it never takes the place of a good log
    assert not (tmp_path / "run-0.5.mcap").exists()
    out = tmp_path / "run-0.5.partial.mcap"
    contents = read_log(out)
    assert not contents.truncated
    assert contents.streams["/est/attitude"].t[-1] == pytest.approx(1.99)
    assert read_metadata(out)["summary"]["status"] == "failed"


def test_records_in_the_past_are_refused(registry, tmp_path):
    with pytest.raises(NodeRunError) as info:
        run(registry, GRAPH, tmp_path, log=False, overrides=["scaled.emit_late=true"])
    assert "node 'scaled'" in str(info.value) and "stamped in the past" in str(info.value)


def test_replay_reproduces_a_logged_channel_bit_for_bit(registry, tmp_path):
    _, out = run(registry, GRAPH, tmp_path)
    replay = textwrap.dedent(f"""\
        nodes:
          log: {{plugin: mcap, params: {{path: {out}, topics: {{gyro: /scaled/gyro, accel: /src/accel,
                 heading: /src/heading}}}}}}
          est: {{plugin: complementary, inputs: {{gyro: log.gyro, accel: log.accel, heading: log.heading}}}}
        """)
    g = parse_graph(replay, registry, filename="replay.yaml")
    out2 = tmp_path / "replay.mcap"
    run_graph(g, registry, out2, chunk_seconds=0.3)
    a = read_streams(out)
    b = read_streams(out2)
    for topic_a, topic_b in (("/scaled/gyro", "/log/gyro"), ("/est/attitude", "/est/attitude")):
        np.testing.assert_array_equal(a[topic_a].t, b[topic_b].t)
        np.testing.assert_array_equal(a[topic_a].values, b[topic_b].values)


KILLED = """\
import sys, time
from fusionkit.plugins import Registry
from fusionkit.graph import parse_graph
from fusionkit.runtime import run_graph
sys.path.insert(0, {tests!r})
from core import fakeplugins
reg = Registry.load()
reg.register(fakeplugins, "tests", "0", "fakeplugins")
g = parse_graph('''nodes:
  src: {{plugin: spin, params: {{duration: 3000 s, rate: 200 Hz}}}}
''', reg)
print("started", flush=True)
run_graph(g, reg, {out!r}, chunk_seconds=1.0)
"""


@pytest.mark.slow
def test_log_of_a_killed_run_is_readable(tmp_path):
    out = tmp_path / "killed.mcap"
    partial = tmp_path / "killed.partial.mcap"
    tests = os.path.dirname(os.path.dirname(__file__))
    proc = subprocess.Popen(
        [sys.executable, "-c", KILLED.format(tests=tests, out=str(out))], stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )
    try:
        deadline = time.time() + 60
        # wait until several chunks have reached the disk (about 1.2 MB each, uncompressed with their message
        # indexes: a file of 700 kB could still be in the middle of writing the first)
        while time.time() < deadline and (not partial.exists() or partial.stat().st_size < 3_000_000):
            assert proc.poll() is None, proc.stderr.read().decode()
            time.sleep(0.1)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    # a killed run leaves its log, readable, under the name that says it is partial
    assert not out.exists()
    contents = read_log(partial)
    assert contents.truncated and contents.status == "unfinished"
    assert contents.metadata["fusionkit"]["graph"]["nodes"]["src"]["plugin"] == "spin"
    gyro = contents.streams["/src/gyro"]
    assert len(gyro) > 1000
    # what was read is exactly the beginning of the stream: contiguous 200 Hz timestamps from 0
    np.testing.assert_allclose(gyro.t, np.arange(len(gyro)) / 200.0, atol=1e-9)


FINAL = """\
name: final
nodes:
  src:
    plugin: spin
    params: {duration: 2 s}
  mean1:
    plugin: finalmean
    inputs: {gyro: src.gyro}
  mean2:
    plugin: finalmean
    inputs: {gyro: mean1.gyro}
  scaled:
    plugin: scale
    inputs: {gyro: mean2.gyro}
    params: {factor: 2}
"""


def test_finish_records_flow_downstream_counted_logged_and_tapped(registry, tmp_path, monkeypatch):
    """What a node returns from finish() reaches the nodes downstream (which process it before their own
    finish), and is counted, logged and tapped like any window's records."""
    from fusionkit import runtime as rt

    made = {}
    real = rt.instantiate

    def spy(graph, *args):
        nodes, ctxs = real(graph, *args)
        made.update(nodes)
        return nodes, ctxs

    monkeypatch.setattr(rt, "instantiate", spy)
    tapped: dict[str, list] = {}
    g = parse_graph(FINAL, registry, filename=str(tmp_path / "g.yaml"), base_dir=str(tmp_path))
    out = tmp_path / "final.mcap"
    summary = run_graph(
        g,
        registry,
        out,
        chunk_seconds=0.5,
        command=["test"],
        taps=[lambda topic, ch: tapped.setdefault(topic, []).append(ch)],
    )
    assert summary.samples["/src/gyro"] == 200
    logged = read_streams(out)
    mean = logged["/src/gyro"].values.mean(axis=0)
    for topic, factor in (("/mean1/gyro", 1.0), ("/mean2/gyro", 1.0), ("/scaled/gyro", 2.0)):
        assert summary.samples[topic] == 1, topic
        assert len(tapped[topic]) == 1 and len(tapped[topic][0]) == 1, topic
        np.testing.assert_allclose(logged[topic].values[0], factor * mean, rtol=1e-12)
        assert logged[topic].t[0] == logged["/src/gyro"].t[-1]
    # mean2 took mean1's final record in a process call before its own finish
    assert made["mean2"].calls[-2:] == ["process", "finish"]
    assert made["mean1"].calls[-2:] == ["process", "finish"] and made["mean1"].calls.count("process") == 4


def test_output_check_refuses_records_out_of_order_or_outside_the_window():
    """The per-port check: a chunk out of order is refused; one whose maker vouches for its order
    (``ordered``) is still held to the window's bounds and to the stream's earlier records."""
    from fusionkit.records import GYRO, Chunk
    from fusionkit.runtime import _check_outputs

    v = np.zeros((3, 3))
    declared = {"gyro": "gyro"}
    for n in (3, 40):  # both the short-window and the numpy path
        t = np.linspace(1.0, 1.5, n)
        bad = t.copy()
        bad[1] = bad[0]
        vals = np.zeros((n, 3))
        with pytest.raises(FusionkitError, match="strictly increasing"):
            _check_outputs("n", declared, {"gyro": Chunk(GYRO, bad, vals)}, 0.0, 2.0, {})
        last: dict = {}
        _check_outputs("n", declared, {"gyro": Chunk(GYRO, t, vals)}, 0.0, 2.0, last)
        with pytest.raises(FusionkitError, match="after 1.5"):  # continuity with the earlier records
            _check_outputs("n", declared, {"gyro": Chunk(GYRO, t, vals, ordered=True)}, 0.0, 2.0, last)
        with pytest.raises(FusionkitError, match="inside the window"):
            _check_outputs("n", declared, {"gyro": Chunk(GYRO, t, vals, ordered=True)}, 1.2, 2.0, {})
        with pytest.raises(FusionkitError, match="inside the window"):
            _check_outputs("n", declared, {"gyro": Chunk(GYRO, t + 1.0, vals, ordered=True)}, 0.0, 2.0, {})
    with pytest.raises(FusionkitError, match="does not declare"):
        _check_outputs("n", declared, {"mag": Chunk(GYRO, np.array([1.0]), v[:1])}, 0.0, 2.0, {})


@pytest.mark.parametrize("chunk", [0.05, 1.0])  # windows of 5 records (the short path) and of 100
def test_a_source_without_an_order_guarantee_is_checked(registry, tmp_path, chunk):
    """``Chunk.ordered`` lets the runtime skip the order test only for chunks whose maker enforced the order;
    a source that builds its chunks with the constructor (no such guarantee) and hands out two records out
    of order is stopped with an error naming the node and the port."""
    with pytest.raises(NodeRunError) as info:
        run(registry, GRAPH, tmp_path, chunk=chunk, log=False, overrides=["src.swap_accel_at=2.0"])
    msg = str(info.value)
    assert "node 'src', port 'accel'" in msg and "strictly increasing" in msg
