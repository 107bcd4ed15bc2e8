"""Issue 15, batch: resume is keyed on the input's contents, not only on its name."""

import os
from dataclasses import dataclass
from pathlib import Path

from fusionkit import batch


@dataclass(frozen=True)
class SizeRun:
    """Picklable: counts its calls per member and returns the size of the file the override names."""

    def __call__(self, config, spec, run_dir):
        with open(Path(run_dir) / f"{spec.run_id}.calls", "a") as fh:
            fh.write(f"{os.getpid()}\n")
        return {"bytes": Path(spec.overrides[0].split("=", 1)[1]).stat().st_size}


def calls(out, run_id):
    p = out / "runs" / f"{run_id}.calls"
    return len(p.read_text().splitlines()) if p.exists() else 0


def test_a_changed_recording_is_run_again_on_resume(tmp_path):
    cfg = tmp_path / "graph.yaml"
    cfg.write_text("name: fake\nnodes: {}\n")
    data = tmp_path / "data"
    data.mkdir()
    for name in ("a", "b"):
        (data / f"{name}.csv").write_text("t\n0\n")
    out = tmp_path / "out"
    specs = batch.plan_inputs(str(data / "*.csv"), "imu.path")
    r = batch.run_batch(cfg, specs, out, SizeRun(), workers=1, progress=False)
    assert len(r.ok) == 2 and r.resumed == 0
    r = batch.run_batch(cfg, specs, out, SizeRun(), workers=1, progress=False)
    assert r.resumed == 2 and calls(out, "a") == 1
    (data / "a.csv").write_text("t\n0\n1\n")  # same name, new contents
    r = batch.run_batch(cfg, specs, out, SizeRun(), workers=1, progress=False)
    assert r.resumed == 1 and calls(out, "a") == 2 and calls(out, "b") == 1
    assert {x["run_id"]: x["metrics"]["bytes"] for x in r.records}["a"] == 6
