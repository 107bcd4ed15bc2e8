"""Plugin discovery: entry points, broken plugins that never hide the others, disabling, the listing."""

from importlib.metadata import EntryPoint

from fusionkit.cli import main
from fusionkit.plugins import Registry


def test_builtins_and_third_party_found_through_entry_points(complementary_installed):
    reg = Registry.load()
    comp = reg.get("complementary")
    assert comp.distribution == "fusionkit-complementary" and comp.entry_point == "complementary"
    assert reg.get("mcap").distribution == "fusionkit" and reg.get("mcap").entry_point == "builtin-sources"


def test_disabled_by_plugin_or_entry_point_name(complementary_installed, monkeypatch):
    assert "complementary" not in Registry.load(disabled=["complementary"]).plugins
    assert "mcap" not in Registry.load(disabled=["builtin-sources"]).plugins
    monkeypatch.setenv("FUSIONKIT_DISABLE_PLUGINS", "complementary, csv_sink")
    reg = Registry.load()
    assert "complementary" not in reg.plugins and "csv_sink" not in reg.plugins
    assert "disabled" in reg.unknown_message("complementary")


class _Dist:
    name, version = "broken-dist", "9.9"


def _ep(name, value):
    ep = EntryPoint(name, value, "fusionkit")
    return ep._for(_Dist()) if hasattr(ep, "_for") else ep


def test_broken_plugins_are_named_and_hide_nothing(tmp_path, monkeypatch):
    (tmp_path / "bad_import.py").write_text("import does_not_exist\n")
    (tmp_path / "bad_signature.py").write_text(
        "from fusionkit import hookimpl\n@hookimpl\ndef fusionkit_sources(unexpected):\n    return []\n"
    )
    (tmp_path / "duplicate.py").write_text(
        "from fusionkit import hookimpl\nfrom fusionkit.sources.mcap_replay import McapSource\n"
        "class Again(McapSource):\n    pass\n@hookimpl\ndef fusionkit_sources():\n    return [Again]\n"
    )
    (tmp_path / "not_a_node.py").write_text(
        "from fusionkit import hookimpl\n@hookimpl\ndef fusionkit_estimators():\n    return [dict]\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    good = [
        ep
        for ep in __import__("importlib.metadata").metadata.entry_points(group="fusionkit")
        if ep.name == "builtin-sources"
    ]
    eps = good + [_ep(n, n) for n in ("bad_import", "bad_signature", "duplicate", "not_a_node")]
    reg = Registry.load(entry_points=eps)
    text = "\n".join(map(str, reg.errors))
    assert len(reg.errors) == 4, text
    assert "'bad_import'" in text and "broken-dist" in text and "ModuleNotFoundError" in text
    assert "'bad_signature'" in text and "bad hook implementation" in text
    assert "'duplicate'" in text and "plugin name 'mcap' clashes with the built-in source" in text
    assert "'not_a_node'" in text and "not a subclass of fusionkit.node.Estimator" in text
    assert "mcap" in reg.plugins  # the good one survives


def test_plugins_command_lists_and_describes(capsys, complementary_installed):
    assert main(["plugins"]) == 0
    out = capsys.readouterr().out
    assert "complementary" in out and "estimator" in out and "fusionkit-complementary 0.1.0" in out
    assert main(["plugins", "complementary"]) == 0
    out = capsys.readouterr().out
    assert "tau_tilt: float, unit s, default 2.0, [0.001, inf)" in out
    assert "heading (heading, optional)" in out and "attitude (attitude)" in out
    assert main(["plugins", "complimentary"]) == 2
    assert "did you mean 'complementary'" in capsys.readouterr().err


def test_one_plugin_manager_blocks_disabled_entry_points_and_drops_misspelt_hooks(tmp_path, monkeypatch):
    (tmp_path / "misspelt.py").write_text(
        "from fusionkit import hookimpl\n@hookimpl\ndef fusionkit_estimator():\n    return []\n"
    )
    (tmp_path / "raising.py").write_text(
        "from fusionkit import hookimpl\n@hookimpl\ndef fusionkit_sinks():\n    raise RuntimeError('boom')\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    builtin = [
        ep
        for ep in __import__("importlib.metadata").metadata.entry_points(group="fusionkit")
        if ep.name in ("builtin-sources", "builtin-sinks")
    ]
    reg = Registry.load(
        disabled=["builtin-sinks"], entry_points=builtin + [_ep("misspelt", "misspelt"), _ep("raising", "raising")]
    )
    assert reg.pm.is_blocked("builtin-sinks") and "csv_sink" not in reg.plugins
    names = {reg.pm.get_name(p) for p in reg.pm.get_plugins()}
    assert "builtin-sources" in names and "misspelt" not in names  # refused, and removed from the manager
    text = "\n".join(map(str, reg.errors))
    assert "'misspelt'" in text and "fusionkit_estimator" in text
    assert "'raising'" in text and "RuntimeError: boom" in text
    assert "mcap" in reg.plugins  # the sources are called on their own, unaffected by the others


def test_lazy_lists_are_the_hooks_classes():
    """Each built-in package's LAZY_PLUGINS is what its hook returns, in order, each class of that kind."""
    import fusionkit.calibrators
    import fusionkit.estimators
    import fusionkit.sinks
    import fusionkit.sources

    for pkg, hook in (
        (fusionkit.sources, "fusionkit_sources"),
        (fusionkit.calibrators, "fusionkit_calibrators"),
        (fusionkit.estimators, "fusionkit_estimators"),
        (fusionkit.sinks, "fusionkit_sinks"),
    ):
        kind, entries = pkg.LAZY_PLUGINS
        classes = getattr(pkg, hook)()
        assert [c.name for c in classes] == list(entries), pkg.__name__
        assert all(c.kind == kind for c in classes), pkg.__name__
        assert hook == f"fusionkit_{kind}s"


def test_a_lazy_registry_imports_a_plugin_when_asked_and_still_knows_the_others(complementary_installed):
    full, lazy = Registry.load(), Registry.load(lazy=True)
    assert "broad" not in lazy.plugins and "broad" in lazy.lazy
    assert "complementary" in lazy.plugins  # third-party entry points load as always
    broad = lazy.get("broad")
    assert broad == full.get("broad") and "broad" in lazy.plugins and "broad" not in lazy.lazy
    assert lazy.record_types["movement"] is full.record_types["movement"]  # its record types come with it
    msg = lazy.unknown_message("brod")
    assert "did you mean 'broad'" in msg and "mekf" in msg and "sim_handheld" in msg
    assert "disabled" in Registry.load(disabled=["mekf"], lazy=True).unknown_message("mekf")
    lazy.load_all()
    assert set(lazy.plugins) == set(full.plugins) and not lazy.lazy and not lazy.errors


def test_a_lazy_registry_still_refuses_a_third_party_plugin_with_a_builtin_name(tmp_path, monkeypatch):
    (tmp_path / "impostor.py").write_text(
        "from fusionkit import hookimpl\nfrom fusionkit.sources.mcap_replay import McapSource\n"
        "class Again(McapSource):\n    pass\n@hookimpl\ndef fusionkit_sources():\n    return [Again]\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    good = [
        ep
        for ep in __import__("importlib.metadata").metadata.entry_points(group="fusionkit")
        if ep.name == "builtin-sources"
    ]
    reg = Registry.load(entry_points=good + [_ep("impostor", "impostor")], lazy=True)
    assert "plugin name 'mcap' clashes with the built-in source" in "\n".join(map(str, reg.errors))
    assert reg.get("mcap").distribution == "fusionkit" and reg.get("mcap").cls.__name__ == "McapSource"


def test_run_imports_only_the_plugins_its_graph_names(tmp_path):
    """`fusionkit run` of csv -> mekf imports neither the other sources, nor a calibrator, nor bplpo/ekf."""
    import subprocess
    import sys

    (tmp_path / "imu.csv").write_text(
        "time,gx,gy,gz,ax,ay,az,mx,my,mz\n" + "".join(f"{k * 0.01},0,0,0,0,0,-9.81,20,0,40\n" for k in range(50))
    )
    (tmp_path / "g.yaml").write_text(
        "nodes:\n  imu:\n    plugin: csv\n    params: {path: imu.csv, columns: {t: time, gyro: [gx, gy, gz], "
        "accel: [ax, ay, az], mag: [mx, my, mz]}}\n  mekf: {plugin: mekf, inputs: {gyro: imu.gyro, "
        "accel: imu.accel, mag: imu.mag}}\n"
    )
    code = (
        "import sys\nfrom fusionkit.cli import main\n"
        f"assert main(['run', {str(tmp_path / 'g.yaml')!r}, '--no-log', '-q']) == 0\n"
        "print(' '.join(sorted(m for m in sys.modules if m.startswith('fusionkit.'))))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    mods = set(out.split("\n")[-2].split())
    assert {"fusionkit.sources.csv_source", "fusionkit.estimators.mekf"} <= mods, mods
    for absent in (
        "fusionkit.sources.sim_handheld",
        "fusionkit.sources.ros2_bag",
        "fusionkit.sources.mcap_replay",
        "fusionkit.calibrators.gyro_bias",
        "fusionkit.estimators.bplpo_node",
        "fusionkit.estimators.ekf",
        "fusionkit.sinks.csv_sink",
        "fusionkit.log",
    ):
        assert absent not in mods, absent
