"""The CLI's streams: results on stdout, diagnostics on stderr at the level -q / -v choose; help for users."""

from __future__ import annotations

import pytest

from fusionkit import cli
from fusionkit.errors import PluginError
from fusionkit.plugins import Registry


@pytest.fixture
def broken_registry(monkeypatch):
    real = Registry.load

    def load(*a, **kw):
        reg = real(*a, **kw)
        reg.errors.append(PluginError("entry point 'x' of distribution 'y': broken on purpose"))
        return reg

    monkeypatch.setattr(Registry, "load", load)  # the class the CLI loads (imported where it is used)


@pytest.mark.parametrize(
    "argv,shown",
    [
        (["validate", "paper_test1"], True),
        (["-q", "validate", "paper_test1"], False),
        (["validate", "-q", "paper_test1"], False),
        (["-v", "validate", "paper_test1"], True),
    ],
)
def test_diagnostics_on_stderr_results_on_stdout(broken_registry, capsys, argv, shown):
    assert cli.main(argv) == 0
    out, err = capsys.readouterr()
    assert "paper_test1: ok (" in out and "broken on purpose" not in out
    assert ("fusionkit: warning: entry point 'x'" in err) is shown


def test_verbose_adds_info(tmp_path, capsys):
    assert cli.main(["schema", "-o", str(tmp_path / "s.json")]) == 0
    assert "wrote" not in capsys.readouterr().err
    assert cli.main(["-v", "schema", "-o", str(tmp_path / "s.json")]) == 0
    assert f"fusionkit: info: wrote {tmp_path / 's.json'}" in capsys.readouterr().err


def test_top_level_help_is_written_for_users(capsys):
    assert cli.main(["-h"]) == 0  # main returns the exit code (argparse's SystemExit is caught)
    out = capsys.readouterr().out
    assert "Attitude and heading estimation" in out and "getting started:" in out
    assert "thin; it parses arguments" not in out  # the module docstring is for developers
    for command in ("run", "validate", "plugins", "eval", "batch", "export-fmu", "configs", "schema"):
        assert f"    {command}" in out
