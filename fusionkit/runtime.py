"""Runs a validated graph over timestamped, multi-rate streams, in time windows.

The runtime cuts time into windows ``[t, t + chunk)``. In each window it asks every source for its
records before the window's end, then calls every other node, in topological order, with all records of
the window on each of its connected inputs. Nodes therefore see only the past, and each sees its inputs
complete up to the window's end, so with nodes that keep their state across calls the result does not
depend on the window length (tested). Streams move as columnar :class:`~fusionkit.records.Chunk` objects.

Every output port is logged to MCAP as ``/<node>/<port>`` when a log path is given. A failure in a node
stops the run with :class:`~fusionkit.errors.NodeRunError` naming the node and the time; the log written
so far is closed properly, with the error in its summary.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from . import __version__
from .errors import FusionkitError, NodeRunError
from .graph import Graph, load_graph, parse_graph
from .log import StageLogger, topic_of
from .node import Estimator, Node, NodeContext, Processor, Source
from .plugins import Registry
from .records import Chunk


@dataclass
class RunSummary:
    """What a run did: per node its counters and warnings, per port its record count, and the log file."""

    graph: str
    output: Path | None
    nodes: dict[str, str]  # node -> plugin
    samples: dict[str, int]  # "/node/port" -> records
    counters: dict[str, dict[str, int]]
    warnings: dict[str, list[str]]
    wall_seconds: float
    sim_seconds: float
    status: str = "ok"
    error: str | None = None
    fitted: dict[str, dict[str, Any]] = field(default_factory=dict)
    node_seconds: dict[str, float] = field(default_factory=dict)  # wall time inside each node's read/process
    log_seconds: float = 0.0  # wall time spent writing the log

    def as_dict(self) -> dict[str, Any]:
        return {"graph": self.graph, "output": str(self.output) if self.output else None, "nodes": self.nodes,
                "samples": self.samples, "counters": self.counters, "warnings": self.warnings,
                "wall_seconds": self.wall_seconds, "sim_seconds": self.sim_seconds, "status": self.status,
                "error": self.error, "fitted": self.fitted, "node_seconds": self.node_seconds,
                "log_seconds": self.log_seconds}

    def text(self) -> str:
        lines = [f"graph {self.graph}: {self.status}, {len(self.nodes)} nodes, "
                 f"{self.sim_seconds:.1f} s of data in {self.wall_seconds:.2f} s"]
        for node, plugin in self.nodes.items():
            n = sum(v for k, v in self.samples.items() if k.startswith(f"/{node}/"))
            extra = ", ".join(f"{k} {v}" for k, v in sorted(self.counters.get(node, {}).items()))
            secs = self.node_seconds.get(node, 0.0)
            lines.append(f"  {node:<14} {plugin:<16} {n:>9} records {secs:>7.2f} s" + (f"  ({extra})" if extra else ""))
        for node, ws in self.warnings.items():
            for w in ws[:5]:
                lines.append(f"  warning: {node}: {w}")
            if len(ws) > 5:
                lines.append(f"  warning: {node}: ... {len(ws) - 5} more")
        if self.error:
            lines.append(f"  error: {self.error}")
        if self.output:
            lines.append(f"  log: {self.output} ({self.log_seconds:.2f} s writing)")
        return "\n".join(lines)


def versions(registry: Registry) -> dict[str, str]:
    out = {"fusionkit": __version__, "python": sys.version.split()[0], "numpy": np.__version__}
    for p in registry.plugins.values():
        out.setdefault(p.distribution, p.version)
    return out


def instantiate(graph: Graph) -> tuple[dict[str, Node], dict[str, NodeContext]]:
    nodes: dict[str, Node] = {}
    ctxs: dict[str, NodeContext] = {}
    for name in graph.order:
        spec = graph.nodes[name]
        ctx = NodeContext(name, base_dir=graph.base_dir)
        try:
            nodes[name] = spec.plugin.cls(spec.params, ctx)
        except FusionkitError:
            raise
        except Exception as exc:
            raise NodeRunError(name, math.nan, exc) from exc
        ctxs[name] = ctx
    return nodes, ctxs


def run_graph(graph: Graph, registry: Registry, output: str | Path | None = None, chunk_seconds: float | None = None,
              progress: bool = False, command: Iterable[str] | None = None,
              taps: Iterable[Any] = ()) -> RunSummary:
    """Run ``graph``; log every port to ``output`` (MCAP) if given. ``taps`` get ``tap(topic, chunk)`` calls."""
    started = time.perf_counter()
    chunk = float(chunk_seconds or graph.chunk_seconds)
    if not chunk > 0:
        raise FusionkitError(f"the window length must be positive, not {chunk}")
    nodes, ctxs = instantiate(graph)
    sources = {n: node for n, node in nodes.items() if isinstance(node, Source)}
    if not sources:
        raise FusionkitError(f"graph {graph.name!r} has no source node")
    logger = None
    if output is not None:
        origin, origins = time_origin(sources)
        logger = StageLogger(output, {"graph": graph.as_run(), "versions": versions(registry),
                                      "command": list(command) if command is not None else sys.argv,
                                      "config": graph.path, "base_dir": str(Path(graph.base_dir).resolve()),
                                      "overrides": graph.overrides, "time_origins": origins},
                             time_origin=origin)
    taps = list(taps)
    samples: dict[str, int] = {}
    last_t: dict[str, float] = {}
    t0 = min(s.start_time() for s in sources.values())
    t_last = max(s.end_time() for s in sources.values())
    bar = _progress(progress, t0, t_last)
    t = t0
    node_seconds = dict.fromkeys(graph.order, 0.0)
    log_seconds = 0.0
    clock = time.perf_counter
    status, error = "ok", None
    current = ""
    try:
        while not all(s.exhausted for s in sources.values()):
            t_end = t + chunk
            window: dict[str, dict[str, Chunk]] = {}
            for name in graph.order:
                current = name
                node = nodes[name]
                spec = graph.nodes[name]
                c0 = clock()
                if isinstance(node, Source):
                    outs = node.read(t_end)
                else:
                    assert isinstance(node, Processor)  # every plugin kind is one of the two (plugins.BASES)
                    ins = {port: window[a].get(b) or Chunk.empty(_out_type(graph, a, b, registry))
                           for port, (a, b) in spec.inputs.items()}
                    outs = node.process(ins, t_end)
                node_seconds[name] += clock() - c0
                outs = _check_outputs(name, node, outs or {}, t, t_end, last_t)
                c0 = clock()
                window[name] = outs
                for port, ch in outs.items():
                    if len(ch):
                        topic = topic_of(name, port)
                        samples[topic] = samples.get(topic, 0) + len(ch)
                        if logger is not None:
                            logger.log(topic, ch)
                        for tap in taps:
                            tap(topic, ch)
                log_seconds += clock() - c0
            t = t_end
            if bar is not None:
                bar.update(min(t, t_last) - bar.n - t0 if math.isfinite(t_last) else 0)
        for name in graph.order:
            current = name
            node = nodes[name]
            if isinstance(node, Processor):
                outs = _check_outputs(name, node, node.finish() or {}, -math.inf, math.inf, last_t)
                for port, ch in outs.items():
                    if len(ch):
                        samples[topic_of(name, port)] = samples.get(topic_of(name, port), 0) + len(ch)
                        if logger is not None:
                            logger.log(topic_of(name, port), ch)
        for name in graph.order:
            # an estimator with no output is a run nobody should trust as "ok" without a word
            if isinstance(nodes[name], Estimator) and not any(k.startswith(f"/{name}/") for k in samples):
                ctxs[name].warn("produced no records (its inputs were empty, or every record was dropped; see the "
                                "sources' counters)")
    except Exception as exc:
        if isinstance(exc, NodeRunError):
            status, error = "failed", str(exc)
            raise
        err = NodeRunError(current, t, exc)
        status, error = "failed", str(err)
        raise err from exc
    except BaseException:
        status, error = "interrupted", f"interrupted at t = {t:.3f} s"
        raise
    finally:
        if bar is not None:
            bar.close()
        for node in nodes.values():
            close = getattr(node, "close", None)
            if close is not None:
                try:
                    close()
                except Exception as exc:  # a failing close must not hide the run's own error
                    ctxs[_name_of(nodes, node)].warn(f"close failed: {exc}")
        summary = RunSummary(
            graph.name, Path(output) if output is not None else None,
            {n: graph.nodes[n].plugin.name for n in graph.order}, samples,
            {n: dict(c.counters) for n, c in ctxs.items() if c.counters},
            {n: list(c.warnings) for n, c in ctxs.items() if c.warnings},
            time.perf_counter() - started, max(0.0, min(t, t_last) - t0) if math.isfinite(t_last) else t - t0,
            status, error, {n: m for n, node in nodes.items() if (m := _fitted(node))}, node_seconds, log_seconds)
        if logger is not None:
            # a run that did not end ok keeps its log under the .partial name, beside any good one
            summary.output = logger.close(summary.as_dict() | {"output": str(output)})
    return summary


def time_origin(sources: dict[str, Source]):
    """The time origin of the log (the first source, in graph order, that knows it) and every source's."""
    found = {}
    for name, src in sources.items():
        origin = src.time_origin()
        if origin is not None:
            found[name] = origin
    first = next(iter(found.values()), None)
    return first, {name: o.as_dict() for name, o in found.items()}


def run_config(config: str | Path, output: str | Path | None = None, overrides: Iterable[str] = (),
               chunk_seconds: float | None = None, progress: bool = False, registry: Registry | None = None,
               disabled: Iterable[str] = (), command: Iterable[str] | None = None) -> RunSummary:
    """Load, validate and run a YAML graph file; see :func:`run_graph`."""
    registry = registry or Registry.load(disabled=disabled)
    graph = load_graph(config, registry, overrides)
    return run_graph(graph, registry, output, chunk_seconds, progress, command)


def graph_from_log(log: str | Path, registry: Registry) -> Graph:
    """The graph a log was written by, rebuilt from its metadata alone (relative paths as they were resolved)."""
    import yaml

    from .log import read_metadata

    meta = read_metadata(log)
    if "graph" not in meta:
        raise FusionkitError(f"{log}: the log has no 'fusionkit' metadata with the graph it was run with")
    if not isinstance(meta["graph"], dict):
        raise FusionkitError(f"{log}: the log's 'graph' metadata is not a graph (a mapping with 'nodes')")
    base_dir = meta.get("base_dir", ".")
    try:
        text = yaml.safe_dump(meta["graph"], sort_keys=False)
    except (yaml.YAMLError, RecursionError) as exc:
        raise FusionkitError(f"{log}: the log's 'graph' metadata cannot be read as a graph: {exc}") from None
    return parse_graph(text, registry, filename=f"{log} (graph as run)",
                       base_dir=base_dir if isinstance(base_dir, str) else ".")


def _out_type(graph: Graph, node: str, port: str, registry: Registry):
    cls = graph.nodes[node].plugin.cls
    tname = next(p.types[0] for p in cls.outputs if p.name == port)
    for rt in cls.record_types:
        if rt.name == tname:
            return rt
    return registry.record_types[tname]


def _check_outputs(name: str, node: Node, outs: dict[str, Chunk], t0: float, t1: float,
                   last_t: dict[str, float]) -> dict[str, Chunk]:
    declared = {p.name: p.types[0] for p in node.outputs}
    for port, ch in outs.items():
        if port not in declared:
            raise FusionkitError(f"node {name!r} returned records on port {port!r}, which it does not declare "
                                 f"(outputs: {', '.join(declared)})")
        if ch.rtype.name != declared[port]:
            raise FusionkitError(f"node {name!r} returned {ch.rtype.name!r} records on port {port!r}, "
                                 f"which declares {declared[port]!r}")
        if len(ch) == 0:
            continue
        key = f"{name}.{port}"
        prev = last_t.get(key, -math.inf)
        if ch.t[0] < t0 or ch.t[-1] >= t1 or ch.t[0] <= prev or (len(ch) > 1 and np.any(np.diff(ch.t) <= 0)):
            raise FusionkitError(
                f"node {name!r}, port {port!r}: records must be strictly increasing in time and inside the window "
                f"[{t0:.6f}, {t1:.6f}) s (after {prev:.6f}); got {ch.t[0]:.6f} .. {ch.t[-1]:.6f}. A node may not "
                "emit records stamped in the past: that would make results depend on the window length")
        last_t[key] = float(ch.t[-1])
    return outs


def _fitted(node: Node) -> dict[str, Any]:
    try:
        return node.state_metadata() or {}
    except Exception as exc:
        return {"error": f"state_metadata failed: {exc}"}


def _name_of(nodes: dict[str, Node], node: Node) -> str:
    return next(n for n, v in nodes.items() if v is node)


def _progress(enabled: bool, t0: float, t1: float):
    if not enabled or not sys.stderr.isatty() or not math.isfinite(t1):
        return None
    from tqdm import tqdm

    return tqdm(total=t1 - t0, unit="s", unit_scale=False, desc="run", bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} s [{elapsed}<{remaining}]")
