"""The stage logger writes valid MCAP: read back by the mcap package's own readers, indexes and CRCs included."""

import numpy as np
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader

from fusionkit.mcaplog import StageLogger, read_log
from fusionkit.records import ATTITUDE, GYRO, Chunk


def test_logged_file_is_valid_mcap_and_round_trips(tmp_path):
    n = 5000
    rng = np.random.default_rng(0)
    att = Chunk(ATTITUDE, np.arange(n) / 100.0, rng.standard_normal((n, 7)))
    gyro = Chunk(GYRO, np.arange(0, n, 2) / 100.0, rng.standard_normal((n // 2, 3)) * 1e-300)
    gyro.values[5, 1] = np.nan
    gyro.values[7, 0] = np.inf
    path = tmp_path / "x.mcap"
    with StageLogger(path, {"graph": {"name": "x"}}, chunk_size=32 * 1024) as log:
        for i in range(0, n, 64):
            log.log("/a/attitude", att.slice(i, i + 64))
            log.log("/a/gyro", gyro.slice(i // 2, i // 2 + 32))
        log.close({"status": "ok"})
    contents = read_log(path)
    np.testing.assert_array_equal(contents.streams["/a/attitude"].values, att.values)
    expect = gyro.values.copy()
    expect[7, 0] = np.nan  # non-finite values are logged as null
    np.testing.assert_array_equal(contents.streams["/a/gyro"].values, expect)
    assert contents.metadata["fusionkit.summary"]["status"] == "ok"
    with open(path, "rb") as fh:
        records = list(StreamReader(fh, validate_crcs=True).records)
    assert len(records) > 100
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary.statistics.message_count == n + n // 2
        assert summary.statistics.chunk_count == len(summary.chunk_indexes) > 3
        assert sorted(c.topic for c in summary.channels.values()) == ["/a/attitude", "/a/gyro"]
        window = list(reader.iter_messages(topics=["/a/gyro"], starting_at=10_000_000_000, ending_before=11_000_000_000))
        assert len(window) == 50
        assert [m.name for m in reader.iter_metadata()] == ["fusionkit", "fusionkit.summary"]
