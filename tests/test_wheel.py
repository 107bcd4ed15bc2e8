"""A user who installs the wheel can run the reference experiment by name (no source tree, no configs/)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from .fresh_venv import fresh_venv

ROOT = Path(__file__).resolve().parents[1]


def sh(*args, cwd: Path, timeout: float = 600) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    res = subprocess.run(
        [str(a) for a in args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**env, "MPLBACKEND": "Agg"},
    )
    assert res.returncode == 0, f"{' '.join(map(str, args))} exited {res.returncode}:\n{res.stdout}\n{res.stderr}"
    return res


@pytest.mark.slow
def test_the_installed_wheel_runs_the_reference_experiment_by_name(tmp_path):
    dist = tmp_path / "dist"
    sh(sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", dist, ROOT, cwd=tmp_path)
    wheel = next(dist.glob("fusionkit-*.whl"))
    # a fresh environment outside the source tree that borrows the dependencies but no fusionkit
    env_dir = tmp_path / "venv"
    python = fresh_venv(env_dir)
    sh(sys.executable, "-m", "pip", "--python", python, "install", "-q", "--no-deps", wheel, cwd=tmp_path)
    user = tmp_path / "user"
    user.mkdir()
    where, purelib = sh(
        python,
        "-c",
        "import fusionkit, sysconfig; print(fusionkit.__file__); print(sysconfig.get_path('purelib'))",
        cwd=user,
    ).stdout.split()
    assert where.startswith(purelib), where  # the wheel's copy, not the source tree's
    fk = env_dir / "bin" / "fusionkit"

    listing = sh(fk, "configs", cwd=user).stdout
    assert "paper_test1" in listing and "paper_test2" in listing
    out = sh(fk, "run", "paper_test1", "-q", "-o", "run.mcap", "--set", "sim.duration=120 s", cwd=user).stdout
    assert re.search(r"graph paper_test1: ok, \d+ nodes, 120.0 s of data", out)
    assert (user / "run.mcap").stat().st_size > 0
    evaluated = sh(fk, "eval", "run.mcap", "--no-plots", cwd=user).stdout
    assert "| heading |" in evaluated

    sh(fk, "configs", "copy", "paper_test2", cwd=user)
    assert (user / "paper_test2.yaml").read_text() == (ROOT / "configs" / "paper_test2.yaml").read_text()
    assert (user / "fusionkit.schema.json").exists()  # what the copied config's modeline names
    sh(fk, "validate", "paper_test2.yaml", cwd=user)
    sh(fk, "configs", "copy", "examples", cwd=user)
    assert (user / "examples" / "plugin_distribution" / "pyproject.toml").exists()
