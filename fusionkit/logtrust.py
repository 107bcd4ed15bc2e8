"""What a log from someone else may make fusionkit do: the review ``fusionkit rerun`` applies first.

A log is data that people send each other. Its metadata holds the graph it was run with, and rerunning
that graph means running plugins with parameters someone else chose. Nothing in it is evaluated as code
(the graph is plain data, read with the safe YAML loader, and plugins are looked up by their registered
names), but a graph can still name files: a sink writing a CSV to a path of the author's choosing, a
calibrator saving to or loading from one, a source reading one. So before a graph from a log runs:

* it is shown, node by node, with each plugin's distribution and version;
* every file path a node would read or write (every parameter of type ``path``) must lie inside the new
  log's folder, and every plugin must be installed at the version the log names; otherwise the command
  refuses, listing each reason, unless the user confirms with ``--yes``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from .errors import SecurityError
from .graph import Graph
from .plugins import Registry


def describe_graph(graph: Graph) -> str:
    """The graph, one line per node: name, plugin, where it comes from, its parameters as given."""
    lines = [f"graph {graph.name!r} from the log ({len(graph.nodes)} nodes):"]
    for name in graph.order:
        spec = graph.nodes[name]
        info = spec.plugin
        params = ", ".join(f"{k}={v!r}" for k, v in spec.raw_params.items())
        wires = ", ".join(f"{p}<-{a}.{b}" for p, (a, b) in spec.inputs.items())
        lines.append(
            f"  {name}: {info.name} ({info.kind}, {info.distribution} {info.version})"
            + (f" params {params}" if params else "")
            + (f" inputs {wires}" if wires else "")
        )
    return "\n".join(lines)


def concerns(graph: Graph, metadata: dict[str, Any], registry: Registry, new_log: str | Path | None) -> list[str]:
    """Why running ``graph`` (taken from a log with ``metadata``) needs the user's confirmation; [] if it does not.

    new_log: the log the rerun writes; its folder is the only place the graph's nodes may touch files.
    None (no log): no folder is allowed, so every file path is a concern.
    """
    out: list[str] = []
    folder = Path(new_log).resolve().parent if new_log is not None else None
    versions = metadata.get("versions") if isinstance(metadata.get("versions"), dict) else {}
    for name in graph.order:
        spec = graph.nodes[name]
        info = spec.plugin
        for q in info.cls.params:
            value = spec.params.get(q.name)
            if q.type != "path" or value is None:
                continue
            p = Path(value).resolve()
            verb = {"read": "reads", "write": "writes"}.get(q.io, "uses")
            if folder is None or not p.is_relative_to(folder):
                out.append(
                    f"node {name!r} ({info.name}) {verb} the file {str(p)!r} (params.{q.name}), outside "
                    f"the new log's folder {str(folder) if folder else '(none)'}"
                )
        logged = versions.get(info.distribution)
        if logged is None:
            out.append(
                f"node {name!r}: plugin {info.name!r} is from distribution {info.distribution!r} "
                f"{info.version}, which the log does not name (it was run with another plugin)"
            )
        elif str(logged) != str(info.version):
            out.append(
                f"node {name!r}: plugin {info.name!r} is installed as {info.distribution!r} {info.version}, "
                f"the log was run with {logged}"
            )
    return out


def check_graph_from_log(
    graph: Graph, metadata: dict[str, Any], registry: Registry, new_log: str | Path | None, confirmed: bool
) -> list[str]:
    """Raise SecurityError listing :func:`concerns` unless there are none or ``confirmed``; returns them."""
    found = concerns(graph, metadata, registry, new_log)
    if found and not confirmed:
        raise SecurityError(
            "the graph in this log needs your confirmation before it runs:\n  - "
            + "\n  - ".join(found)
            + "\nCheck the graph above; rerun with --yes to run it anyway."
        )
    return found
