"""Imports run one way: estimators -> native; fmu -> estimators, native; never back."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "fusionkit"


def _imports(path: Path) -> set[str]:
    """Absolute names of the modules ``path`` imports (relative imports resolved against the package)."""
    parts = list(path.relative_to(PKG.parent).with_suffix("").parts)
    package = parts[:-1] if parts[-1] != "__init__" else parts[:-1]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = package[: len(package) - node.level + 1] if node.level else []
            mod = ".".join(base + ([node.module] if node.module else []))
            out.add(mod)
            if not node.module:  # from .. import native
                out |= {f"{mod}.{a.name}" for a in node.names}
    return out


def test_native_depends_on_numpy_and_the_standard_library_only():
    for path in (PKG / "native").glob("*.py"):
        foreign = {
            m
            for m in _imports(path)
            if m.split(".")[0] not in sys.stdlib_module_names
            and m.split(".")[0] != "numpy"
            and not m.startswith("fusionkit.native")
        }
        assert not foreign, f"{path.name} imports {sorted(foreign)}"


def test_estimators_never_import_the_fmu_exporter():
    for path in (PKG / "estimators").glob("*.py"):
        back = {m for m in _imports(path) if m.startswith("fusionkit.fmu")}
        assert not back, f"{path.name} imports {sorted(back)}"
