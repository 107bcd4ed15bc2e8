"""The CLI's start-up stays light: heavy modules are imported by the command that uses them.

Checked on ``sys.modules`` in a fresh interpreter, not by timing (benchmarks/cli_startup.py times it).
"""

import json
import os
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
    out = subprocess.run(
        [sys.executable, "-c", _PROBE.format(argv=argv)], capture_output=True, text=True, timeout=300, check=True
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("argv", [["--version"], ["plugins"], ["plugins", "bplpo"]])
def test_cli_start_imports_no_heavy_module(argv):
    res = _loaded(argv)
    assert res["rc"] == 0
    heavy = sorted(set(HEAVY) & set(res["modules"]))
    assert not heavy, f"`fusionkit {' '.join(argv)}` imported {heavy}; import them where they are used"


def test_version_imports_no_numpy():
    assert "numpy" not in _loaded(["--version"])["modules"]


_LISTING = """
import contextlib, io, json, sys
from fusionkit.cli import main
buf = io.StringIO()
with contextlib.redirect_stdout(buf):
    rc = main(["plugins"])
print(json.dumps({"rc": rc, "out": buf.getvalue(), "modules": sorted(sys.modules)}))
"""


def _plugins_child(env):
    out = subprocess.run(
        [sys.executable, "-c", _LISTING], capture_output=True, text=True, timeout=300, check=True, env=env
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_plugins_listing_kept_between_runs_imports_no_plugin(tmp_path):
    env = {**os.environ, "FUSIONKIT_CACHE_DIR": str(tmp_path)}
    made = _plugins_child({**env, "FUSIONKIT_NO_PLUGIN_CACHE": "1"})
    assert not list(tmp_path.iterdir()) and "numpy" in made["modules"]
    first, again = _plugins_child(env), _plugins_child(env)
    assert made["rc"] == first["rc"] == again["rc"] == 0
    assert first["out"] == again["out"] == made["out"] and "bplpo" in made["out"]
    assert len(list(tmp_path.glob("plugins-*.json"))) == 1
    loaded = set(again["modules"])
    assert not loaded & {"numpy", "pluggy", "importlib.metadata"} and "fusionkit.cli" in loaded
    assert not any(m.startswith(("fusionkit.estimators", "fusionkit.sources")) for m in loaded)


def test_an_edited_plugin_file_or_a_broken_listing_is_made_anew(tmp_path, monkeypatch):
    from fusionkit import plugin_cache

    plugin = tmp_path / "pkg"
    plugin.mkdir()
    (plugin / "mod.py").write_text("x = 1\n")
    monkeypatch.setenv("FUSIONKIT_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(plugin_cache, "_package_roots", lambda value: [str(plugin)])
    plugin_cache.save((), "the listing\n")
    assert plugin_cache.load(()) == "the listing\n"
    assert plugin_cache.load(("ekf",)) is None  # other plugins disabled: another listing
    st = (plugin / "mod.py").stat()
    os.utime(plugin / "mod.py", ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000))
    assert plugin_cache.load(()) is None  # edited: made anew
    (plugin / "new.py").write_text("")
    assert plugin_cache.load(()) is None
