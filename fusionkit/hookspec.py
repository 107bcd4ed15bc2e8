"""The hooks by which a plugin contributes to fusionkit.

A plugin is a module (or any object) with functions marked ``@fusionkit.hookimpl`` whose names are the
hooks below. It is found through an entry point in the group ``fusionkit``::

    [project.entry-points.fusionkit]
    my-filters = "my_package.fusionkit_plugin"

fusionkit's own sources, calibrators, estimators and sinks are registered the same way, by the entry
points of the fusionkit distribution itself, so there is one mechanism, not two. Every hook returns a
list of classes; each class derives from the base of its kind in :mod:`fusionkit.node` and declares its
``name`` (unique across all plugins), ``summary``, ``params`` and ports.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import pluggy

if TYPE_CHECKING:
    from .node import Calibrator, Estimator, Sink, Source
    from .records import RecordType

PROJECT = "fusionkit"
hookspec = pluggy.HookspecMarker(PROJECT)
hookimpl = pluggy.HookimplMarker(PROJECT)


@hookspec
def fusionkit_record_types() -> list[RecordType]:
    """Record types this plugin defines, beyond the built-in ones of :mod:`fusionkit.records`.

    Names must be unique; a port accepts a stream whose record-type name it lists.
    """


@hookspec
def fusionkit_sources() -> list[type[Source]]:
    """Source classes: nodes with no inputs that produce timestamped streams (files, simulators, live devices).

    Sources convert into the canonical frames (NED, body FRD) and units (rad, rad/s, m/s^2, uT, s) and
    apply their bad-record policy (drop, hold or fail; see :mod:`fusionkit.sanitize`) before returning.
    """


@hookspec
def fusionkit_calibrators() -> list[type[Calibrator]]:
    """Calibrator classes: nodes that transform streams (bias removal, hard/soft iron, heading tables)."""


@hookspec
def fusionkit_estimators() -> list[type[Estimator]]:
    """Estimator classes: nodes that turn sensor streams into an attitude estimate (record type "attitude")."""


@hookspec
def fusionkit_sinks() -> list[type[Sink]]:
    """Sink classes: nodes that consume streams and write them somewhere (files, reports)."""


def load_manifest(manifest: dict[str, str]) -> list[type]:
    """The classes of a built-in package's manifest (plugin name -> ``"module:class"``), imported in its order.

    fusionkit's own entry-point packages list their classes so (``LAZY_PLUGINS``): their hooks return them
    all, and :meth:`fusionkit.plugins.Registry.load` with ``lazy=True`` imports only those a graph names.
    """
    from importlib import import_module

    out = []
    for target in manifest.values():
        module, _, attr = target.partition(":")
        out.append(getattr(import_module(module), attr))
    return out
