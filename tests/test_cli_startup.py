"""The CLI's start-up stays light: heavy modules are imported by the command that uses them.

Checked on ``sys.modules`` in a fresh interpreter, not by timing (benchmarks/cli_startup.py times it).
"""

import json
import subprocess
import sys

import pytest

HEAVY = ("scipy", "matplotlib", "h5py", "pyulog", "dask", "mcap", "mcap_ros2", "fmpy", "zstandard")

_PROBE = """
import contextlib, io, json, sys
from fusionkit.cli import main
with contextlib.redirect_stdout(io.StringIO()):
    try:
        rc = main({argv!r})
    except SystemExit as e:  # argparse's --version exits
        rc = e.code
print(json.dumps({{"rc": rc, "modules": sorted({{m.split('.')[0] for m in sys.modules}})}}))
"""


def _loaded(argv):
    out = subprocess.run([sys.executable, "-c", _PROBE.format(argv=argv)], capture_output=True, text=True,
                         timeout=300, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("argv", [["--version"], ["plugins"], ["plugins", "bplpo"]])
def test_cli_start_imports_no_heavy_module(argv):
    res = _loaded(argv)
    assert res["rc"] == 0
    heavy = sorted(set(HEAVY) & set(res["modules"]))
    assert not heavy, f"`fusionkit {' '.join(argv)}` imported {heavy}; import them where they are used"


def test_version_imports_no_numpy():
    assert "numpy" not in _loaded(["--version"])["modules"]

