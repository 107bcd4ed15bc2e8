"""Checks on the repository itself: the README names only registered plugins, no file cites a document
outside the repository."""

from __future__ import annotations

import re
from pathlib import Path

from fusionkit.plugins import Registry

ROOT = Path(__file__).resolve().parents[1]


def _readme_plugin_names() -> set[str]:
    text = (ROOT / "README.md").read_text()
    section = text.split("## What is in it", 1)[1].split("\n## ", 1)[0]
    names: set[str] = set()
    for line in re.split(r"\n- ", section):
        head = line.split(":", 1)[0].strip()
        if head in ("Sources", "Calibrators", "Estimators", "Sinks"):
            body = line.split(":", 1)[1]
            # plugin names are the back-quoted identifiers that are not parameter settings or paths
            # a back-quoted name right after "preset" or "model:" is a parameter value, not a plugin
            names |= {n for n in re.findall(r"(?<!preset )`([a-z_][a-z0-9_]*)`", body) if n not in ("save", "load")}
    return names


def test_readme_lists_only_plugins_that_fusionkit_plugins_shows():
    names = _readme_plugin_names()
    assert {"bplpo", "ekf", "mekf", "sim_vehicle", "mag_ellipsoid"} <= names  # the parse found the lists
    registered = set(Registry.load().plugins)
    assert names - registered == set()


def test_no_file_cites_a_document_outside_the_repository():
    # data locations (../shared/data) are allowed; design documents are not (docs/ holds them)
    pattern = re.compile(r"shared/design|/work/")
    bad = []
    for folder in ("fusionkit", "core", "fmu", "docs", "tests", "benchmarks", "configs", "examples", "plugins"):
        for path in (ROOT / folder).rglob("*"):
            if path.suffix not in (".py", ".md", ".yaml", ".c", ".h", ".toml") or "fixtures" in path.parts:
                continue
            if path == Path(__file__):
                continue
            for k, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
                if pattern.search(line):
                    bad.append(f"{path.relative_to(ROOT)}:{k}: {line.strip()}")
    for k, line in enumerate((ROOT / "README.md").read_text().splitlines(), 1):
        if pattern.search(line):
            bad.append(f"README.md:{k}: {line.strip()}")
    assert bad == []
