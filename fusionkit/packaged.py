"""The configs and examples that ship inside the package, so that an installed wheel runs them by name.

``fusionkit run paper_test1`` finds ``paper_test1.yaml`` here when no such file exists in the current
folder; ``fusionkit configs`` lists them and ``fusionkit configs copy NAME [DEST]`` copies one (or the
examples folder) out to edit. In a source checkout ``fusionkit/configs/*.yaml`` are links to the files
in the top-level ``configs/`` and ``fusionkit/examples`` a link to ``examples/``: there is one copy of
each, and a wheel build stores the files themselves.

Only configs that need no external data are shipped (the simulated experiment); the recorded-data
configs stay in the source tree's ``configs/``, next to the data they point to.
"""

from __future__ import annotations

import shutil
import tempfile
from importlib import resources
from importlib.resources.abc import Traversable
from pathlib import Path

from .errors import UsageError

EXAMPLES = "examples"
SCHEMA_FILE = "fusionkit.schema.json"  # what the configs' yaml-language-server modeline names


def _root() -> Traversable:
    return resources.files("fusionkit")


def packaged_configs() -> dict[str, Traversable]:
    """Packaged config name (file stem) -> its file."""
    folder = _root() / "configs"
    if not folder.is_dir():
        return {}
    return {f.name[:-5]: f for f in sorted(folder.iterdir(), key=lambda f: f.name) if f.name.endswith(".yaml")}


def config_summary(f: Traversable) -> str:
    """The first comment line of a config (what it is), without the ``#``."""
    for line in f.read_text().splitlines():
        s = line.strip()
        if s.startswith("#") and "yaml-language-server" not in s:
            return s.lstrip("# ").strip().rstrip(":")
        if s and not s.startswith("#"):
            break
    return ""


def resolve_config(arg: str | Path) -> Path:
    """The graph file for a ``config`` argument: an existing path as it is, else a packaged config by name
    (``paper_test1`` or ``paper_test1.yaml``). A path that exists nowhere is returned unchanged, so the
    loader reports it as unreadable (and the CLI adds the packaged names)."""
    path = Path(arg)
    if path.exists() or len(path.parts) > 1:
        return path
    configs = packaged_configs()
    stem = path.name[:-5] if path.name.endswith(".yaml") else path.name
    if stem in configs:
        f = configs[stem]
        if isinstance(f, Path):  # an installed package on the file system: the file itself
            return f
        # a package inside a zip: a private copy (the packaged configs name no other file)
        copy = Path(tempfile.mkdtemp(prefix="fusionkit-config-")) / f.name
        copy.write_text(f.read_text())
        return copy
    return path


def copy_packaged(name: str, dest: str | Path | None = None) -> Path:
    """Copy a packaged config (or ``examples``, the whole folder) to ``dest`` (a folder or a file name;
    default the current folder). Refuses to overwrite. Returns the written path."""
    dest = Path(dest) if dest is not None else Path.cwd()
    configs = packaged_configs()
    stem = name[:-5] if name.endswith(".yaml") else name
    if stem == EXAMPLES:
        src = _root() / EXAMPLES
        if not src.is_dir():
            raise UsageError("this installation has no examples folder")
        target = dest / EXAMPLES if dest.is_dir() else dest
        if target.exists():
            raise UsageError(f"{target} exists already; remove it or name another destination")
        with resources.as_file(src) as real:
            shutil.copytree(real, target, ignore=shutil.ignore_patterns("__pycache__", "*.egg-info", "build"))
        return target
    if stem not in configs:
        raise UsageError(f"no packaged config {name!r}; packaged: {', '.join([*configs, EXAMPLES]) or 'none'}")
    target = dest / f"{stem}.yaml" if dest.is_dir() else dest
    if target.exists():
        raise UsageError(f"{target} exists already; remove it or name another destination")
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_text(configs[stem].read_text())
    _write_schema_beside(target)
    return target


def _write_schema_beside(config: Path) -> None:
    """The schema the config's modeline names, for the plugins installed here, unless one is there."""
    import json

    from .plugins import Registry
    from .schema import graph_schema

    schema = config.parent / SCHEMA_FILE
    if not schema.exists():
        schema.write_text(json.dumps(graph_schema(Registry.load()), indent=1) + "\n")
