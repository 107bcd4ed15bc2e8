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
