"""The plugin listing of `fusionkit plugins`, kept between runs so that listing does not import every plugin.

pluggy registers a plugin by importing its module (and so numpy and every module that module imports),
and finding the entry points imports and runs :mod:`importlib.metadata`: ~0.15 s of CPU before a line is
printed. The listing is therefore kept in a file, found again by what it depends on, all of which is
checked without importing a plugin or reading a distribution's metadata:

- the distributions on ``sys.path`` (the name and modification time of every ``*.dist-info`` /
  ``*.egg-info`` entry: installing, removing or reinstalling one, and with it its entry points, changes
  them), the Python version, and the plugins disabled (``--disable``, ``FUSIONKIT_DISABLE_PLUGINS``);
- every file under the top-level package of each ``fusionkit`` entry point, as listed when the listing
  was made (path, size, modification time): an edited plugin, in an editable install too, is listed anew.

A listing that reported a broken plugin is not kept (its cause may lie outside all of that, a missing
dependency). ``FUSIONKIT_NO_PLUGIN_CACHE=1`` turns the file off; ``FUSIONKIT_CACHE_DIR`` moves it
(default ``$XDG_CACHE_HOME/fusionkit`` or ``~/.cache/fusionkit``). A file that cannot be read or
written is ignored: the listing is then made by loading the plugins, as without it.
"""

from __future__ import annotations

import json
import os
import sys
import zlib
from pathlib import Path
from typing import Iterable

GROUP = "fusionkit"


def cache_dir() -> Path:
    if os.environ.get("FUSIONKIT_CACHE_DIR"):
        return Path(os.environ["FUSIONKIT_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "fusionkit"


def enabled() -> bool:
    return os.environ.get("FUSIONKIT_NO_PLUGIN_CACHE", "") in ("", "0")


def tree_fingerprint(roots: Iterable[str]) -> list[tuple[str, int, int]]:
    """(path, size, mtime ns) of every file under each root (a folder, or a single module file)."""
    out = []
    for root in sorted(set(roots)):
        if os.path.isfile(root):
            st = os.stat(root)
            out.append((root, st.st_size, st.st_mtime_ns))
            continue
        for folder, dirs, files in os.walk(root):
            dirs[:] = sorted(d for d in dirs if d != "__pycache__")
            for name in sorted(files):
                path = os.path.join(folder, name)
                try:
                    st = os.stat(path)
                except OSError:
                    continue
                out.append((path, st.st_size, st.st_mtime_ns))
    return out


def _package_roots(value: str) -> list[str]:
    """The folder (or file) holding the top-level package of an entry point's target ``module:attr``."""
    from importlib import util

    top = value.split(":")[0].strip().split(".")[0]
    try:
        spec = util.find_spec(top)
    except (ImportError, ValueError):
        return []
    if spec is None:
        return []
    if spec.submodule_search_locations:
        return list(spec.submodule_search_locations)
    return [spec.origin] if spec.origin and os.path.isfile(spec.origin) else []


def environment_key(disabled: Iterable[str] = ()) -> str:
    """What the listing depends on besides the plugins' own files (see the module's doc), as text."""
    dists = []
    for p in sys.path:
        try:
            with os.scandir(p or ".") as it:
                dists.append(
                    (
                        p,
                        sorted(
                            (e.name, e.stat().st_mtime_ns)
                            for e in it
                            if e.name.endswith((".dist-info", ".egg-info", ".egg-link", ".pth"))
                        ),
                    )
                )
        except OSError:
            dists.append((p, []))
    parts = {
        "python": sys.version,
        "sys_path": dists,
        "disabled": sorted(disabled),
        "env": os.environ.get("FUSIONKIT_DISABLE_PLUGINS", ""),
    }
    return json.dumps(parts, sort_keys=True)


def _file(key: str) -> Path:
    return cache_dir() / f"plugins-{zlib.crc32(key.encode()):08x}.json"  # the whole key is checked inside


def load(disabled: Iterable[str] = ()) -> str | None:
    """The listing kept for this environment whose plugin files are unchanged, or None."""
    key = environment_key(disabled)
    try:
        data = json.loads(_file(key).read_text())
        if data["key"] != key or data["files"] != [list(f) for f in tree_fingerprint(data["roots"])]:
            return None
        return str(data["listing"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def save(disabled: Iterable[str], listing: str) -> None:
    """Keep ``listing``; any failure to write it is ignored (the file is only a shortcut)."""
    from importlib import metadata

    key = environment_key(disabled)
    roots = sorted({r for ep in metadata.entry_points(group=GROUP) for r in _package_roots(ep.value)})
    path = _file(key)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(json.dumps({"key": key, "roots": roots, "files": tree_fingerprint(roots), "listing": listing}))
        os.replace(tmp, path)
    except OSError:
        pass


# -- the entry points, for a run --------------------------------------------------------------------------

_EP_PATTERN = r"(?P<module>[\w.]+)\s*(:\s*(?P<attr>[\w.]+)\s*)?((?P<extras>\[.*\])\s*)?$"  # importlib.metadata's


class _Dist:
    """What the registry reads of an entry point's distribution: its name and version."""

    __slots__ = ("name", "version")

    def __init__(self, name: str, version: str) -> None:
        self.name, self.version = name, version


class KeptEntryPoint:
    """An entry point as kept in the entry-point file: what :meth:`fusionkit.plugins.Registry.load` reads of an
    :class:`importlib.metadata.EntryPoint` (``name``, ``value``, ``group``, ``dist``, ``load()``, which imports
    the target as importlib.metadata does)."""

    __slots__ = ("name", "value", "group", "dist")

    def __init__(self, name: str, value: str, group: str, dist: _Dist | None) -> None:
        self.name, self.value, self.group, self.dist = name, value, group, dist

    def load(self):
        import importlib
        import re

        m = re.match(_EP_PATTERN, self.value)
        if m is None:
            raise ValueError(f"entry point {self.name!r}: {self.value!r} is not 'module:attribute'")
        obj = importlib.import_module(m.group("module"))
        for part in filter(None, (m.group("attr") or "").split(".")):
            obj = getattr(obj, part)
        return obj


def entry_points(group: str = GROUP) -> list:
    """The entry points of ``group``: kept in a file found again by :func:`environment_key` (the distributions
    on ``sys.path``, whose ``*.dist-info`` hold the entry points), so that a run neither imports
    :mod:`importlib.metadata` (and the email package it parses METADATA with) nor reads every distribution's
    entry points: about 60M of a short run's 880M instructions (callgrind). Made with importlib.metadata
    and kept when the file is missing, stale or unreadable; ``FUSIONKIT_NO_PLUGIN_CACHE=1`` turns it off."""
    key = environment_key(()) if enabled() else ""
    path = cache_dir() / f"entry-points-{zlib.crc32((group + key).encode()):08x}.json" if key else None
    if path is not None:
        try:
            data = json.loads(path.read_text())
            if data["key"] == key and data["group"] == group:
                dists: dict[tuple[str, str], _Dist] = {}
                out = []
                for name, value, dist_name, version in data["entry_points"]:
                    dist = (
                        None if dist_name is None else dists.setdefault((dist_name, version), _Dist(dist_name, version))
                    )
                    out.append(KeptEntryPoint(str(name), str(value), group, dist))
                return out
        except (OSError, ValueError, KeyError, TypeError):
            pass
    from importlib import metadata

    eps = list(metadata.entry_points(group=group))
    if path is not None:
        rows = [
            [e.name, e.value, e.dist.name, e.dist.version] if e.dist else [e.name, e.value, None, None] for e in eps
        ]
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(f".{os.getpid()}.tmp")
            tmp.write_text(json.dumps({"key": key, "group": group, "entry_points": rows}))
            os.replace(tmp, path)
        except OSError:
            pass
    return eps
