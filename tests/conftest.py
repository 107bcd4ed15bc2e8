"""Suite-wide: the plugin listing kept between `fusionkit plugins` runs goes into a folder of the session's
(inherited by the child processes the tests start), never into the user's cache."""

import os
from pathlib import Path

import pytest


@pytest.fixture(autouse=True, scope="session")
def _plugin_cache_dir(tmp_path_factory):
    old = os.environ.get("FUSIONKIT_CACHE_DIR")
    os.environ["FUSIONKIT_CACHE_DIR"] = str(tmp_path_factory.mktemp("fusionkit_cache"))
    yield
    if old is None:
        os.environ.pop("FUSIONKIT_CACHE_DIR", None)
    else:
        os.environ["FUSIONKIT_CACHE_DIR"] = old


@pytest.fixture(autouse=True, scope="session")
def _fmu_compiler_cache(tmp_path_factory):
    """The FMU exports made in the test processes (``export_fmu``, ``fusionkit export-fmu``) compile through
    tests/cc_cache.py: the C core every FMU shares is compiled once per session (both xdist workers share the
    cache, in the run's pytest tmp dir) and each FMU's own files every time, with the flags export_fmu passes.
    The compiler is the one ``find_compiler`` finds; ``compile_library`` builds the command as always."""
    import shlex
    import stat
    import sys

    from fusionkit.fmu import export

    real = export.find_compiler()
    if real is None:  # the tests that need a compiler skip, or see export_fmu's own error
        yield
        return
    base = tmp_path_factory.getbasetemp()
    shared = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base  # the run's folder under xdist
    cache = shared / "cc_cache"
    cache.mkdir(exist_ok=True)
    shim = tmp_path_factory.mktemp("cc") / "cc"
    script = Path(__file__).with_name("cc_cache.py")
    words = " ".join(shlex.quote(str(w)) for w in (sys.executable, script, real, cache))
    shim.write_text(f'#!/bin/sh\nexec {words} "$@"\n')
    shim.chmod(shim.stat().st_mode | stat.S_IXUSR)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(export, "find_compiler", lambda: str(shim))
        yield


@pytest.fixture
def ecospy():
    """The ecospy FMU importer, or a skip that says what is missing: its native library needs Debian's
    libtbb12 (``make`` installs it when run as root), and without it the import fails with an OSError that
    ``pytest.importorskip`` does not catch."""
    try:
        import ecospy
    except ImportError as e:
        pytest.skip(f"ecospy is not installed ({e})")
    except OSError as e:
        pytest.skip(f"ecospy's native library does not load ({e}); install Debian's libtbb12")
    return ecospy


@pytest.fixture(scope="session")
def fmu_build(tmp_path_factory):
    """``export_fmu`` with a session cache: each FMU (estimator, params, calibration, FMI version, step, stop
    time, validation, and the C sources it compiles) is built once per test process (each xdist worker has its
    own session) and shared by every test in it that asks for the same one. The cache lives in the session's pytest tmp dir (never ~/.cache), and is keyed
    by a hash of the arguments and of the C sources' bytes, so a changed source is a new build.

    Callers must not modify the returned file (copy it to their tmp_path first)."""
    import hashlib
    import json

    from fusionkit import native
    from fusionkit.fmu.export import C_SOURCES, export_fmu

    root = tmp_path_factory.mktemp("fmu_cache")

    def _plain(value):  # numpy arrays and scalars in params or calibrations: their exact values
        if hasattr(value, "tolist"):
            return value.tolist()
        raise TypeError(f"fmu_build cannot key an argument of type {type(value).__name__}: {value!r}")

    def build(estimator, params, calibration, fmi_version, *, validate=True, step_size=0.02, stop_time=None):
        h = hashlib.sha256(
            json.dumps(
                [estimator, params, calibration, fmi_version, validate, step_size, stop_time],
                sort_keys=True,
                default=_plain,
            ).encode()
        )
        sources = native.c_sources()
        for name in C_SOURCES:
            h.update(name.encode())
            h.update((sources / name).read_bytes())
        path = root / f"{estimator}-fmi{fmi_version}-{h.hexdigest()[:20]}.fmu"
        if not path.exists():  # export_fmu writes a .partial file and renames it: a file here is complete
            export_fmu(
                estimator,
                params,
                calibration,
                fmi_version,
                path,
                validate=validate,
                step_size=step_size,
                stop_time=stop_time,
            )
        return path

    return build


# --- the order the files run in ---------------------------------------------------------------------------
# `make test` deals whole files out to the workers (pytest-xdist, --dist loadfile) in the order collected, and
# the slow files sit at the end of that order (tests/test_*.py): dealt last, one of them is the run's tail,
# one worker busy and the other idle. So the files of SLOWEST (the slowest measured on the 2-core machine,
# session 7, with the compiler cache, by the sum of their tests' setup, call and teardown seconds) run
# first, slowest first; every other file keeps its collected place after them. Only the files' order
# changes, never a file's tests' order.
SLOWEST = (
    "tests/estimators/test_quaternion_c.py",
    "tests/test_examples.py",
    "tests/test_packaging.py",
    "tests/estimators/test_backends.py",
    "tests/fmu/test_fmu_export.py",
    "tests/estimators/test_quaternion_dispatch.py",
    "tests/test_wheel.py",
    "tests/evaluate/test_batch.py",
    "tests/reliability/test_dask_cluster.py",
    "tests/estimators/test_gps_causes.py",
    "tests/core/test_log_cli.py",
    "tests/reliability/test_dask_no_shared_fs.py",
    "tests/fmu/test_fmu_quaternion.py",
    "tests/fmu/test_fmu_recorded.py",
)


def pytest_configure(config):
    # xdist deals files out by their number of tests unless told to keep the order collected
    if hasattr(config.option, "loadscopereorder"):
        config.option.loadscopereorder = False
    missing = [name for name in SLOWEST if not (config.rootpath / name).is_file()]
    if missing:
        raise pytest.UsageError(
            f"tests/conftest.py: SLOWEST names {', '.join(missing)}, which is not a file of the suite "
            "(renamed or removed? SLOWEST lists existing test files, relative to the repository root)"
        )


def pytest_collection_modifyitems(session, config, items):
    rank = {name: i for i, name in enumerate(SLOWEST)}
    first = len(SLOWEST)
    items.sort(key=lambda item: rank.get(item.nodeid.split("::", 1)[0], first))  # stable: the rest keep order
