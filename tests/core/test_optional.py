"""Each optional dependency, when missing, is named with the extra that installs it (absence simulated)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from fusionkit.cli import main
from fusionkit.errors import MissingDependencyError
from fusionkit.node import NodeContext, default_params
from fusionkit.optional import EXTRAS, require
from fusionkit.plugins import Registry

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"


def hide(monkeypatch, *modules: str) -> None:
    for m in modules:  # a None entry makes `import m` raise ImportError
        monkeypatch.setitem(sys.modules, m, None)


@pytest.mark.parametrize("module", sorted(EXTRAS))
def test_require_names_the_package_and_the_extra(monkeypatch, module):
    hide(monkeypatch, module)
    with pytest.raises(MissingDependencyError, match=rf"fusionkit\[{EXTRAS[module][1]}\]"):
        require(module, "a feature")


def test_plots_without_matplotlib(monkeypatch):
    from fusionkit import report

    hide(monkeypatch, "matplotlib", "matplotlib.figure", "matplotlib.backends.backend_agg")
    with pytest.raises(MissingDependencyError, match=r"plotting .*'matplotlib'.*fusionkit\[plots\]"):
        report._figure(1, 1, (2.0, 2.0))


def test_the_ulog_source_reads_without_pyulog(monkeypatch):
    """It has its own reader of the data section (pyulog holds a whole log in memory)."""
    hide(monkeypatch, "pyulog")
    cls = Registry.load().get("ulog").cls
    src = cls(default_params(cls, path=str(FIXTURES / "px4" / "sample_log_small.ulg")), NodeContext("log"))
    assert len(src.stream("gyro")) > 1000


def test_broad_hdf5_without_h5py_but_mat_still_reads(monkeypatch):
    hide(monkeypatch, "h5py")
    cls = Registry.load().get("broad").cls
    with pytest.raises(MissingDependencyError, match=r"HDF5 .*fusionkit\[hdf5\]"):
        cls(
            default_params(cls, path=str(FIXTURES / "broad" / "02_undisturbed_slow_rotation_B_cut.hdf5")),
            NodeContext("imu"),
        )
    cls(
        default_params(cls, path=str(FIXTURES / "broad" / "01_undisturbed_slow_rotation_A_cut.mat")), NodeContext("imu")
    )


def test_batch_scheduler_without_dask(monkeypatch):
    from fusionkit import batch

    hide(monkeypatch, "dask", "dask.distributed")
    with pytest.raises(MissingDependencyError, match=r"--scheduler.*fusionkit\[batch\]"):
        list(batch._dask_results(None, None, [], None, "tcp://127.0.0.1:1"))


def test_the_cli_says_it_without_a_traceback(monkeypatch, tmp_path, capsys):
    hide(monkeypatch, "h5py")
    cfg = tmp_path / "g.yaml"
    trial = FIXTURES / "broad" / "02_undisturbed_slow_rotation_B_cut.hdf5"
    cfg.write_text(f"nodes:\n  imu:\n    plugin: broad\n    params: {{path: {trial}}}\n")
    assert main(["run", str(cfg), "--no-log", "-q"]) == 2
    err = capsys.readouterr().err
    assert "fusionkit[hdf5]" in err and "Traceback" not in err
