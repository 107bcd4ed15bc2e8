import subprocess
import sys
from pathlib import Path

import pytest

from fusionkit.plugins import Registry

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def complementary_installed():
    """The sample third-party distribution, installed with pip as a user would (once per machine)."""
    try:
        import fusionkit_complementary  # noqa: F401
    except ImportError:
        subprocess.run(
            [
                sys.executable,
                "-m",
                "pip",
                "install",
                "-q",
                "--no-deps",
                str(ROOT / "plugins" / "fusionkit-complementary"),
            ],
            check=True,
        )
    return True


@pytest.fixture
def registry(complementary_installed):
    from . import fakeplugins

    reg = Registry.load()
    reg.register(fakeplugins, distribution="tests", version="0", entry_point="fakeplugins")
    assert not reg.errors, reg.errors
    return reg


@pytest.fixture
def write(tmp_path):
    def _write(text, name="graph.yaml"):
        p = tmp_path / name
        p.write_text(text)
        return p

    return _write
