"""The fuzz suite's budget. CI: a fixed number of examples per test, derandomized (the same examples on
every run, so a failure is reproducible) and well under 60 s in all. A longer run for docs/reliability.md:

    FUSIONKIT_FUZZ=long python -m pytest -q -p no:cacheprovider tests/fuzz

Hypothesis explores fresh examples then (not derandomized) and prints its statistics with
``--hypothesis-show-statistics``.
"""

import os

import pytest
from hypothesis import HealthCheck, settings

from ..core.conftest import complementary_installed, registry, write  # noqa: F401  (shared fixtures)

_COMMON = dict(deadline=None, suppress_health_check=list(HealthCheck), database=None, print_blob=True)
settings.register_profile(
    "ci", max_examples=int(os.environ.get("FUSIONKIT_FUZZ_EXAMPLES", "25")), derandomize=True, **_COMMON
)
settings.register_profile("long", max_examples=int(os.environ.get("FUSIONKIT_FUZZ_EXAMPLES", "1000")), **_COMMON)
settings.load_profile(os.environ.get("FUSIONKIT_FUZZ", "ci"))


def pytest_collection_modifyitems(items):
    for item in items:
        if "tests/fuzz/" in str(item.fspath).replace("\\", "/"):
            item.add_marker(pytest.mark.fuzz)
