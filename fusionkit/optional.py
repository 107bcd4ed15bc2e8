"""Optional dependencies: each serves one feature and comes with one extra of the fusionkit distribution.

``require`` imports one when the feature is used and, when it is missing, raises a
:class:`~fusionkit.errors.MissingDependencyError` that names the feature, the package and the extra to
install. ``pip install 'fusionkit[all]'`` (and ``make run`` / ``make test``) installs every one.
"""

from __future__ import annotations

import importlib
from types import ModuleType

from .errors import MissingDependencyError

EXTRAS: dict[str, tuple[str, str]] = {
    # import name -> (distribution on PyPI, extra of fusionkit)
    "matplotlib": ("matplotlib", "plots"),
    "pyulog": ("pyulog", "ulog"),
    "h5py": ("h5py", "hdf5"),
    "dask.distributed": ("dask[distributed]", "batch"),
    "fsspec": ("fsspec", "batch"),
    "fmpy": ("fmpy", "fmu"),
}


def require(module: str, feature: str) -> ModuleType:
    """``import module`` for ``feature`` (a few words: what needs it), or a MissingDependencyError."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        dist, extra = EXTRAS[module]
        raise MissingDependencyError(
            f"{feature} needs the Python package {dist!r}, which is not installed ({exc}); install it with "
            f"`pip install 'fusionkit[{extra}]'` (or 'fusionkit[all]' for every optional feature)"
        ) from None
