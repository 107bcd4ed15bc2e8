from ..core.conftest import complementary_installed, registry, write  # noqa: F401  (shared fixtures)
