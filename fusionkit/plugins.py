"""The plugin manager: built-ins and third-party plugins through one path, the ``fusionkit`` entry points.

Each entry point names a module (or object) holding ``@hookimpl`` functions (see :mod:`fusionkit.hookspec`).
Loading is per entry point and never all-or-nothing: an entry point that fails to import, whose hook
has a bad signature, or that registers a class with a duplicate or invalid name is recorded as a
:class:`PluginError` naming its distribution and entry point, and every other plugin stays available.

Disabling: ``Registry.load(disabled=...)`` or the environment variable ``FUSIONKIT_DISABLE_PLUGINS``
(comma-separated) takes entry-point names (``builtin-estimators``) or plugin names (``ekf``).

pluggy as its documentation describes, with one difference: one :class:`pluggy.PluginManager` per
registry holds every plugin object, a disabled entry point is ``set_blocked``, and each hook is called
through ``subset_hook_caller`` for one plugin at a time, so that every class is attributed to the entry
point that returned it and one plugin's failing hook does not hide the others. The entry points are
loaded here one by one rather than with ``load_setuptools_entrypoints``, which stops at the first one
that fails to import.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Iterable

import pluggy

from . import hookspec, plugin_cache
from .plugin_cache import GROUP  # the entry-point group, defined once (the listing cache reads it too)
from .hookspec import load_manifest
from .errors import PluginError
from .node import BASES, KINDS, Node, Param, Port
from .records import ANY, BUILTIN_TYPES, RecordType

if TYPE_CHECKING:
    from importlib import metadata

_KIND_HOOKS = {
    "source": "fusionkit_sources",
    "calibrator": "fusionkit_calibrators",
    "estimator": "fusionkit_estimators",
    "sink": "fusionkit_sinks",
}


@dataclass(frozen=True)
class PluginInfo:
    """A registered plugin class and where it came from."""

    name: str
    kind: str
    cls: type[Node]
    distribution: str
    version: str
    entry_point: str

    @property
    def summary(self) -> str:
        return self.cls.summary


@dataclass
class Registry:
    """Every plugin class by name, the record types, and the load errors (which never hide the others)."""

    plugins: dict[str, PluginInfo] = field(default_factory=dict)
    record_types: dict[str, RecordType] = field(default_factory=lambda: {t.name: t for t in BUILTIN_TYPES})
    errors: list[PluginError] = field(default_factory=list)
    disabled: frozenset[str] = frozenset()
    pm: pluggy.PluginManager = field(default_factory=lambda: _manager(), repr=False)
    # lazy=True: fusionkit's own plugins not imported yet, name -> (kind, "module:class", dist, version, entry point)
    lazy: dict[str, tuple[str, str, str, str, str]] = field(default_factory=dict)

    @classmethod
    def load(
        cls,
        disabled: Iterable[str] = (),
        entry_points: Iterable[metadata.EntryPoint] | None = None,
        lazy: bool = False,
    ) -> Registry:
        """Discover the entry points of the group ``fusionkit`` and register their hook implementations.

        ``lazy``: fusionkit's own entry points are registered from their packages' ``LAZY_PLUGINS`` lists
        (name -> class) without importing the classes; :meth:`get` imports one when it is asked for. A run
        so imports the modules of the plugins its graph names only (``fusionkit run``); third-party entry
        points load as always. Every listing and schema command loads everything.
        """
        env = os.environ.get("FUSIONKIT_DISABLE_PLUGINS", "")
        off = frozenset(disabled) | frozenset(s.strip() for s in env.split(",") if s.strip())
        reg = cls(disabled=off)
        # kept between runs (plugin_cache.entry_points): importlib.metadata is imported only when they change
        eps = list(entry_points) if entry_points is not None else plugin_cache.entry_points(GROUP)
        # a distribution's name and version parse its METADATA file (with the email package) at every read:
        # read once per distribution, not four times per entry point
        dists: dict[int, tuple[str, str]] = {}
        for e in eps:
            if e.dist is not None and id(e.dist) not in dists:
                dists[id(e.dist)] = (e.dist.name, e.dist.version)

        # fusionkit's own entry points first: a third-party plugin can never take a built-in's name
        def dist_name(e: metadata.EntryPoint) -> str:
            return dists[id(e.dist)][0] if e.dist is not None else ""

        for ep in sorted(eps, key=lambda e: (not _is_builtin(dist_name(e)), dist_name(e), e.name)):
            if ep.name in off:
                reg.pm.set_blocked(ep.name)
                continue
            dist, version = dists[id(ep.dist)] if ep.dist is not None else ("?", "?")
            try:
                obj = ep.load()
                manifest = getattr(obj, "LAZY_PLUGINS", None) if lazy and _is_builtin(dist) else None
            except Exception as exc:  # any import-time failure of a third-party module
                reg.errors.append(
                    PluginError(
                        f"plugin entry point {ep.name!r} = {ep.value!r} of distribution {dist!r} {version} failed to "
                        f"import: {type(exc).__name__}: {exc}"
                    )
                )
                continue
            if manifest is not None:
                kind, entries = manifest
                for name, target in entries.items():
                    reg.lazy.setdefault(name, (kind, target, dist, version, ep.name))
                continue
            reg.register(obj, distribution=dist, version=version, entry_point=ep.name)
        return reg

    def _load_lazy(self, name: str) -> None:
        """Import and register the built-in plugin ``name`` of :attr:`lazy` (a failure is a load error)."""
        kind, target, dist, version, ep = self.lazy.pop(name)
        if name in self.disabled:
            return
        where = f"entry point {ep!r} of distribution {dist!r}"
        try:
            plugin_cls = load_manifest({name: target})[0]
        except Exception as exc:
            self.errors.append(
                PluginError(f"{where}: plugin {name!r} ({target}) failed to import: {type(exc).__name__}: {exc}")
            )
            return
        got = getattr(plugin_cls, "name", None)
        if got != name:
            self.errors.append(PluginError(f"{where}: {target} is named {got!r}, not {name!r}"))
            return
        self._add_class(kind, plugin_cls, dist, version, ep, where)

    def load_all(self) -> None:
        """Import every plugin :meth:`load` with ``lazy=True`` left for later."""
        for name in list(self.lazy):
            self._load_lazy(name)

    def register(
        self, obj: Any, distribution: str = "<local>", version: str = "", entry_point: str = "<direct>"
    ) -> None:
        """Register one plugin object (a module or object with ``@hookimpl`` functions)."""
        where = f"entry point {entry_point!r} of distribution {distribution!r}"
        pm = self.pm
        if pm.is_blocked(entry_point):
            return
        try:
            pm.register(obj, name=entry_point)
        except pluggy.PluginValidationError as exc:
            self.errors.append(PluginError(f"{where}: bad hook implementation: {exc}"))
            return
        except ValueError as exc:  # the name or the object is registered already
            self.errors.append(PluginError(f"{where}: {exc}"))
            return
        others = [p for p in pm.get_plugins() if p is not obj]
        try:
            pm.check_pending()  # a hook without a specification: a misspelt name (earlier bad ones were removed)
        except pluggy.PluginValidationError as exc:
            pm.unregister(obj)
            self.errors.append(PluginError(f"{where}: bad hook implementation: {exc}"))
            return

        def call(hook: str) -> list:
            return _flatten(pm.subset_hook_caller(hook, remove_plugins=others)())

        try:
            for rtype in call("fusionkit_record_types"):
                if not isinstance(rtype, RecordType):
                    raise PluginError(f"fusionkit_record_types returned {rtype!r}, not a RecordType")
                self._add_record_type(rtype, where)
            for kind, hook in _KIND_HOOKS.items():
                for plugin_cls in call(hook):
                    self._add_class(kind, plugin_cls, distribution, version, entry_point, where)
        except Exception as exc:
            self.errors.append(
                exc
                if isinstance(exc, PluginError) and where in str(exc)
                else PluginError(f"{where}: {type(exc).__name__}: {exc}")
            )

    def _add_record_type(self, rtype: RecordType, where: str) -> None:
        known = self.record_types.get(rtype.name)
        if known is not None and known != rtype:
            raise PluginError(f"{where}: record type {rtype.name!r} is already defined differently")
        self.record_types[rtype.name] = rtype

    def _add_class(self, kind: str, plugin_cls: Any, dist: str, version: str, ep: str, where: str) -> None:
        base = BASES[kind]
        if not (isinstance(plugin_cls, type) and issubclass(plugin_cls, base)):
            self.errors.append(
                PluginError(
                    f"{where}: {plugin_cls!r} returned by the {kind} hook is not a "
                    f"subclass of fusionkit.node.{base.__name__}"
                )
            )
            return
        name = plugin_cls.name
        problem = _schema_problem(plugin_cls)
        if problem:
            self.errors.append(PluginError(f"{where}: plugin class {plugin_cls.__qualname__}: {problem}"))
            return
        if name in self.disabled:
            return
        if name in self.lazy and not _is_builtin(dist):  # a built-in not imported yet: it still wins
            bkind, _, bdist, _, _ = self.lazy[name]
            self.errors.append(
                PluginError(
                    f"{where}: plugin name {name!r} clashes with the built-in {bkind} of distribution {bdist!r}; the "
                    f"built-in is used and this plugin of {dist!r} {version} is ignored (it must be renamed)"
                )
            )
            return
        if name in self.plugins:
            other = self.plugins[name]
            if _is_builtin(dist) and not _is_builtin(other.distribution):
                # registered directly in the other order: the built-in still wins
                self.errors.append(
                    PluginError(
                        f"entry point {other.entry_point!r} of distribution {other.distribution!r} {other.version}: "
                        f"plugin name {name!r} clashes with the built-in {kind} of distribution {dist!r}; the "
                        f"built-in is used and {other.distribution!r}'s plugin is ignored (it must be renamed)"
                    )
                )
                del self.plugins[name]
            else:
                if _is_builtin(other.distribution):
                    what = (
                        f"clashes with the built-in {other.kind} of distribution {other.distribution!r}; the "
                        f"built-in is used and this plugin of {dist!r} {version} is ignored (it must be renamed)"
                    )
                else:
                    what = (
                        f"is already registered by entry point {other.entry_point!r} of distribution "
                        f"{other.distribution!r} {other.version}; the one from {other.distribution!r} is used "
                        f"and this registration from {dist!r} is ignored"
                    )
                self.errors.append(PluginError(f"{where}: plugin name {name!r} {what}"))
                return
        for rtype in plugin_cls.record_types:
            try:
                self._add_record_type(rtype, where)
            except PluginError as exc:
                self.errors.append(exc)
                return
        self.plugins[name] = PluginInfo(name, kind, plugin_cls, dist, version, ep)

    def get(self, name: str) -> PluginInfo:
        if name in self.plugins:
            return self.plugins[name]
        if name in self.lazy:
            self._load_lazy(name)
            if name in self.plugins:
                return self.plugins[name]
        raise KeyError(self.unknown_message(name))

    def unknown_message(self, name: str) -> str:
        import difflib  # only for this message: a run that finds its plugins does not import it

        close = difflib.get_close_matches(name, [*self.plugins, *self.lazy], n=3, cutoff=0.5)
        hint = f"; did you mean {', '.join(repr(c) for c in close)}?" if close else ""
        if name in self.disabled:
            return f"plugin {name!r} is disabled (FUSIONKIT_DISABLE_PLUGINS or --disable)"
        broken = [str(e) for e in self.errors if repr(name) in str(e)]
        if broken:
            return f"plugin {name!r} failed to load: {broken[0]}"
        return (
            f"unknown plugin {name!r}{hint} (known: {', '.join(sorted([*self.plugins, *self.lazy])) or 'none'}; "
            "`fusionkit plugins` lists them)"
        )

    def by_kind(self, kind: str) -> list[PluginInfo]:
        self.load_all()
        return sorted((p for p in self.plugins.values() if p.kind == kind), key=lambda p: p.name)


BUILTIN_DISTRIBUTION = "fusionkit"


def _is_builtin(distribution: str) -> bool:
    return distribution == BUILTIN_DISTRIBUTION


def _manager() -> pluggy.PluginManager:
    pm = pluggy.PluginManager(hookspec.PROJECT)
    pm.add_hookspecs(hookspec)
    return pm


def _flatten(results: list) -> list:
    out: list[Any] = []
    for r in results:
        if r is None:
            continue
        out.extend(r if isinstance(r, (list, tuple)) else [r])
    return out


def _schema_problem(cls: type[Node]) -> str | None:
    """What is wrong with a plugin class's declared schema, or None."""
    if not isinstance(cls.name, str) or not cls.name.isidentifier():
        return f"name {cls.name!r} must be a non-empty identifier"
    if cls.kind not in KINDS:
        return f"kind {cls.kind!r} is not one of {KINDS}"
    for group in ("params", "inputs", "outputs"):
        items = getattr(cls, group)
        names = [i.name for i in items]
        if len(set(names)) != len(names):
            return f"duplicate names in {group}: {names}"
        want = Param if group == "params" else Port
        for i in items:
            if not isinstance(i, want):
                return f"{group} entry {i!r} is not a fusionkit.node.{want.__name__}"
    for port in cls.outputs:
        if len(port.types) != 1 or port.types[0] == ANY:
            return f"output port {port.name!r} must give exactly one concrete record type, not {port.types}"
    if cls.kind == "source" and cls.inputs:
        return "a source has no inputs"
    return None
