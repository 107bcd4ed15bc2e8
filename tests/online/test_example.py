"""examples/online runs as its README says (shortened): the paper's online graph on two pseudo-terminals."""

import subprocess
import sys
from pathlib import Path

import pytest

from fusionkit.mcaplog import read_metadata, read_streams

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_rehearse_runs_the_online_config_on_ptys(tmp_path):
    out = tmp_path / "online.mcap"
    r = subprocess.run(
        [
            sys.executable,
            str(ROOT / "examples" / "online" / "rehearse.py"),
            "--seconds",
            "10",
            "-o",
            str(out),
            "--live",
            "127.0.0.1:0",
        ],
        capture_output=True,
        text=True,
        timeout=90,
        cwd=tmp_path,
    )
    assert r.returncode == 0, r.stderr
    assert "graph online: ok" in r.stdout
    logs = read_streams(out)
    assert len(logs["/imu/gyro"]) > 200 and len(logs["/gps/gps"]) >= 5
    assert len(logs["/bplpo/attitude"]) > 100 and len(logs["/ekf/attitude"]) > 100
    assert read_metadata(out)["summary"]["realtime"]["window_s"] == 0.02
