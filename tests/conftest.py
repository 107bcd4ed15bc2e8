"""Suite-wide: the plugin listing kept between `fusionkit plugins` runs goes into a folder of the session's
(inherited by the child processes the tests start), never into the user's cache."""

import os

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
    time, validation, and the C sources it compiles) is built once per test session and shared by every test
    that asks for the same one. The cache lives in the session's pytest tmp dir (never ~/.cache), and is keyed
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
