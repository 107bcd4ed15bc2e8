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


def test_kept_entry_points_are_importlib_metadata_s_and_made_anew_when_a_distribution_changes(tmp_path, monkeypatch):
    from importlib import metadata

    from fusionkit import plugin_cache

    monkeypatch.setenv("FUSIONKIT_CACHE_DIR", str(tmp_path / "cache"))
    site = tmp_path / "site"
    site.mkdir()
    monkeypatch.syspath_prepend(str(site))

    def rows(eps):
        return sorted((e.name, e.value, e.group, e.dist.name, e.dist.version) for e in eps)

    made = plugin_cache.entry_points()  # no file yet: importlib.metadata's own
    assert len(list((tmp_path / "cache").glob("entry-points-*.json"))) == 1
    kept = plugin_cache.entry_points()
    assert all(isinstance(e, plugin_cache.KeptEntryPoint) for e in kept)
    assert rows(kept) == rows(made) == rows(metadata.entry_points(group="fusionkit"))
    assert {e.name: e.load() for e in kept} == {e.name: e.load() for e in made}
    # a distribution installed on sys.path: its entry points are found, not the kept list
    dist = site / "fk_probe-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: fk-probe\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text("[fusionkit]\nprobe = fusionkit.hookspec\n")
    again = plugin_cache.entry_points()
    assert ("probe", "fusionkit.hookspec", "fusionkit", "fk-probe", "1.0") in rows(again)
    assert rows(plugin_cache.entry_points()) == rows(again)


def test_a_run_with_kept_entry_points_imports_no_importlib_metadata(tmp_path):
    probe = (
        "import sys, json\n"
        "from fusionkit.plugins import Registry\n"
        "reg = Registry.load(lazy=True)\n"
        "print(json.dumps({'metadata': 'importlib.metadata' in sys.modules, 'n': len(reg.plugins) + len(reg.lazy)}))\n"
    )
    env = {**os.environ, "FUSIONKIT_CACHE_DIR": str(tmp_path)}

    def child():
        out = subprocess.run(
            [sys.executable, "-c", probe], capture_output=True, text=True, timeout=300, check=True, env=env
        )
        return json.loads(out.stdout.strip().splitlines()[-1])

    first, again = child(), child()
    assert first["metadata"] and not again["metadata"]
    assert first["n"] == again["n"] > 0
