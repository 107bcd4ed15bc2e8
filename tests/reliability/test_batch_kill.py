"""Issue 15, batch: SIGKILL on the batch process does not leave its pool workers running.

Without the parent-death signal the workers' fate depends on timing: run alone they often ended with
the parent, but in a full test run on a loaded machine both outlived it (seen 2026-12-16)."""

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

pytestmark = [pytest.mark.slow, pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")]

PARENT = textwrap.dedent("""
    import os, sys, time
    from dataclasses import dataclass
    from pathlib import Path
    sys.path.insert(0, sys.argv[2])
    from sleeper import Sleep
    from fusionkit import batch
    cfg = Path(sys.argv[1]) / "g.yaml"
    cfg.write_text("name: fake\\nnodes: {}\\n")
    batch.run_batch(cfg, batch.plan_seeds("0..3", "sim.seed"), Path(sys.argv[1]) / "out", Sleep(), workers=2,
                    progress=False)
""")
SLEEPER = textwrap.dedent("""
    import os, time
    from dataclasses import dataclass
    from pathlib import Path

    @dataclass(frozen=True)
    class Sleep:
        def __call__(self, config, spec, run_dir):
            (Path(run_dir) / f"{spec.run_id}.pid").write_text(str(os.getpid()))
            time.sleep(120)
            return {}
""")


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie is dead for our purpose
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False


def test_sigkill_on_the_batch_parent_ends_its_workers(tmp_path):
    (tmp_path / "sleeper.py").write_text(SLEEPER)
    parent = subprocess.Popen([sys.executable, "-c", PARENT, str(tmp_path), str(tmp_path)])
    runs = tmp_path / "out" / "runs"
    deadline = time.monotonic() + 120
    pids = []
    while time.monotonic() < deadline and len(pids) < 2:
        pids = [int(p.read_text()) for p in runs.glob("*.pid")] if runs.exists() else []
        time.sleep(0.2)
    assert len(pids) == 2, "the workers did not start"
    parent.send_signal(signal.SIGKILL)
    parent.wait()
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and any(alive(p) for p in pids):
        time.sleep(0.2)
    left = [p for p in pids if alive(p)]
    for p in left:
        os.kill(p, signal.SIGKILL)
    assert not left, f"workers {left} outlived the killed batch process"
