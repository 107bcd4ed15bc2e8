"""YAML graph -> validated graph. Every error names the file, line, column, node and field.

A graph file::

    name: paper_test1
    chunk: 1 s                 # optional window length of the runtime (default 1 s)
    nodes:
      sim:
        plugin: sim_vehicle
        params: {preset: test1, seed: 1}
      ekf:
        plugin: ekf
        inputs: {gyro: sim.gyro, accel: sim.accel}
    evaluate: {...}            # optional, read by `fusionkit eval`

The YAML is read with PyYAML's safe loader (no tags that construct objects), and plugins are named only
by their registered names, so nothing in a config can import or run code. Parameters are checked
against the plugin's schema (type, unit, range, choices) and converted to canonical units; ``--set
node.param=value`` overrides pass through the same checks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import yaml

from .errors import ConfigError, ConfigErrors, Location
from .node import Param, Port
from .plugins import PluginInfo, Registry
from .records import ANY
from .units import UnitError, parse_quantity

TOP_KEYS = ("name", "description", "chunk", "nodes", "evaluate", "log", "fusionkit")
NODE_KEYS = ("plugin", "params", "inputs", "doc")


def _close_matches(word: str, options: list[str], n: int = 1) -> list[str]:
    """``difflib.get_close_matches``, imported only for an error message (a valid graph does not need it)."""
    import difflib

    return difflib.get_close_matches(word, options, n=n)


@dataclass
class NodeSpec:
    """One validated node: its plugin, canonical parameter values and input wiring."""

    name: str
    plugin: PluginInfo
    params: dict[str, Any]
    raw_params: dict[str, Any]
    inputs: dict[str, tuple[str, str]]  # input port -> (source node, source port)
    location: Location


@dataclass
class Graph:
    path: str
    name: str
    nodes: dict[str, NodeSpec]
    order: list[str]
    chunk_seconds: float
    raw: dict[str, Any]
    base_dir: str = "."
    overrides: list[str] = field(default_factory=list)

    def as_run(self) -> dict[str, Any]:
        """The graph as run (raw parameters after overrides), for the log's metadata."""
        return {
            "name": self.name,
            "chunk": self.chunk_seconds,
            "nodes": {
                n: {
                    "plugin": s.plugin.name,
                    "params": s.raw_params,
                    "inputs": {p: f"{a}.{b}" for p, (a, b) in s.inputs.items()},
                }
                for n, s in self.nodes.items()
            },
            **({"evaluate": self.raw["evaluate"]} if "evaluate" in self.raw else {}),
        }


# ---------------------------------------------------------------------------------------------- YAML


class _Marked:
    """Locations of every mapping key and value in a YAML document, by path (tuple of keys)."""

    def __init__(self, filename: str) -> None:
        self.filename = filename
        self.marks: dict[tuple, Location] = {}

    def at(self, path: tuple, default: Location | None = None) -> Location:
        while path and path not in self.marks:
            path = path[:-1]
        return self.marks.get(path, default or Location(self.filename))


MAX_YAML_NODES = 20_000
"""Most values one YAML document may expand to (aliases included). A graph has a few hundred; an alias
bomb (aliases of aliases) has billions, and would exhaust the memory before any check could run."""


class _Budget:
    def __init__(self, limit: int) -> None:
        self.left = limit


def load_yaml(text: str, filename: str = "<config>", max_nodes: int = MAX_YAML_NODES) -> tuple[Any, _Marked]:
    """Parse YAML safely, keeping the line and column of every value; refuse documents that expand to more
    than ``max_nodes`` values."""
    marks = _Marked(filename)
    loader = None
    try:
        loader = yaml.SafeLoader(text)  # already reads the text: a non-printable character fails here
        node = loader.get_single_node()
        if node is None:
            return None, marks
        return _construct(loader, node, (), marks, _Budget(max_nodes)), marks
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        loc = Location(filename, mark.line + 1, mark.column + 1) if mark else Location(filename)
        raise ConfigError(f"malformed YAML: {exc.problem or exc}", loc) from None
    except yaml.reader.ReaderError as exc:
        line = text.count("\n", 0, exc.position) + 1
        col = exc.position - (text.rfind("\n", 0, exc.position) + 1) + 1
        raise ConfigError(
            f"malformed YAML: {exc.reason} {exc.character!r} (a binary file?)", Location(filename, line, col)
        ) from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"malformed YAML: {exc}", Location(filename)) from None
    except RecursionError:
        raise ConfigError("malformed YAML: nested too deeply (or a recursive alias)", Location(filename)) from None
    finally:
        if loader is not None:
            loader.dispose()


def _construct(loader: yaml.SafeLoader, node: yaml.Node, path: tuple, marks: _Marked, budget: _Budget) -> Any:
    here = Location(marks.filename, node.start_mark.line + 1, node.start_mark.column + 1)
    budget.left -= 1
    if budget.left < 0:
        raise ConfigError(
            f"the YAML expands to more than {MAX_YAML_NODES:,} values (aliases of aliases: an alias "
            "bomb?); a graph needs a few hundred. Refused here, while expanding",
            here,
        )
    marks.marks[path] = here
    plain = {yaml.MappingNode: "tag:yaml.org,2002:map", yaml.SequenceNode: "tag:yaml.org,2002:seq"}
    if type(node) in plain and node.tag != plain[type(node)]:
        raise ConfigError(f"malformed YAML: tag {node.tag!r} is not allowed (configs hold plain data only)", here)
    if isinstance(node, yaml.MappingNode):
        out: dict[Any, Any] = {}
        for k_node, v_node in node.value:
            k_loc = Location(marks.filename, k_node.start_mark.line + 1, k_node.start_mark.column + 1)
            if not isinstance(k_node, yaml.ScalarNode):
                raise ConfigError("mapping keys must be plain scalars, not a list or mapping", k_loc)
            key = loader.construct_object(k_node, deep=True)
            if not isinstance(key, (str, int, float, bool)):
                raise ConfigError(f"mapping keys must be plain scalars, not {key!r}", k_loc)
            if key in out:
                raise ConfigError(f"duplicate key {key!r}", k_loc)
            out[key] = _construct(loader, v_node, path + (key,), marks, budget)
        return out
    if isinstance(node, yaml.SequenceNode):
        return [_construct(loader, v, path + (i,), marks, budget) for i, v in enumerate(node.value)]
    return loader.construct_object(node, deep=True)


def decode_text(data: bytes, filename: str) -> str:
    """``data`` as UTF-8 text, or a ConfigError naming the file, line and the byte that is not UTF-8."""
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = data[: exc.start].count(b"\n") + 1
        col = exc.start - (data.rfind(b"\n", 0, exc.start) + 1) + 1
        raise ConfigError(
            f"the file is not UTF-8 text (byte 0x{data[exc.start]:02x}); save it as UTF-8",
            Location(filename, line, col),
        ) from None


# --------------------------------------------------------------------------------------- parameters


def check_param(param: Param, value: Any, base_dir: str = ".") -> Any:
    """``value`` from a config checked against ``param`` and converted to its canonical unit.

    Raises ValueError with a message that says what is wrong and what is allowed.
    """
    if value is None:
        if param.nullable or param.default is None:
            return None
        raise ValueError(f"a value is required ({_allowed(param)})")
    t = param.type
    if t == "float":
        return _check_range(param, _number(param, value))
    if t == "int":
        if isinstance(value, bool) or not (isinstance(value, int) or (isinstance(value, float) and value.is_integer())):
            raise ValueError(f"{value!r} is not an integer ({_allowed(param)})")
        return int(_check_range(param, int(value)))
    if t == "bool":
        if not isinstance(value, bool):
            raise ValueError(f"{value!r} is not true or false")
        return value
    if t == "str":
        if not isinstance(value, str):
            raise ValueError(f"{value!r} is not a string ({_allowed(param)})")
        if param.choices is not None and value not in param.choices:
            close = _close_matches(value, [str(c) for c in param.choices], n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise ValueError(f"{value!r} is not allowed: use one of {', '.join(map(repr, param.choices))}{hint}")
        return value
    if t == "path":
        if not isinstance(value, str) or not value:
            raise ValueError(f"{value!r} is not a file path")
        p = Path(value).expanduser()
        return str(p if p.is_absolute() else (Path(base_dir) / p))
    if t == "floats":
        if isinstance(value, (int, float, str)) and not isinstance(value, bool) and param.length in (None, 1):
            value = [value]
        if not isinstance(value, list):
            raise ValueError(f"{value!r} is not a list of numbers ({_allowed(param)})")
        if param.length is not None and len(value) != param.length:
            raise ValueError(f"has {len(value)} elements, {param.length} are needed")
        return [_check_range(param, _number(param, v)) for v in value]
    if t == "mapping":
        if not isinstance(value, dict):
            raise ValueError(f"{value!r} is not a mapping")
        return value
    raise ValueError(f"unsupported parameter type {t!r}")


def _number(param: Param, value: Any) -> float:
    try:
        x = parse_quantity(value, param.unit)
    except UnitError as exc:
        raise ValueError(str(exc)) from None
    if math.isnan(x):
        raise ValueError("NaN is not allowed")
    if math.isinf(x) and not param.allow_inf:
        raise ValueError(f"{value!r} is infinite; a finite number is needed ({_allowed(param)})")
    return x


def _check_range(param: Param, x: float) -> float:
    if (param.minimum is not None and x < param.minimum) or (param.maximum is not None and x > param.maximum):
        unit = f" {param.unit}" if param.unit else ""
        raise ValueError(f"{x:g}{unit} is out of range {param.describe_range()}{unit}")
    return x


def _allowed(param: Param) -> str:
    parts = [param.type + (f"[{param.length}]" if param.length else "")]
    if param.unit:
        parts.append(f"in {param.unit} or '<number> <unit>'")
    rng = param.describe_range()
    if rng:
        parts.append(rng)
    return ", ".join(parts)


# ------------------------------------------------------------------------------------------ the graph


def parse_override(text: str) -> tuple[str, str, Any]:
    """``node.param=value`` -> (node, param, value); the value is read as a YAML scalar, safely."""
    key, sep, val = text.partition("=")
    node, dot, param = key.strip().partition(".")
    if not sep or not dot or not node or not param:
        raise ConfigError(f"--set {text!r}: write --set NODE.PARAM=VALUE", Location("<command line>"))
    try:
        value = load_yaml(val, f"<command line: --set {text}>")[0] if val.strip() else None
    except ConfigError as exc:
        raise ConfigError(
            f"--set {text!r}: the value is not valid YAML: {exc.message}", Location("<command line>")
        ) from None
    return node, param, value


def load_graph(path: str | Path, registry: Registry, overrides: Iterable[str] = ()) -> Graph:
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"cannot read the graph file: {exc.strerror}", Location(str(path))) from None
    text = decode_text(data, str(path))
    # absolute, so that a path resolved here is never joined to the folder a second time by a node
    return parse_graph(text, registry, filename=str(path), base_dir=str(path.parent.resolve()), overrides=overrides)


def parse_graph(
    text: str, registry: Registry, filename: str = "<config>", base_dir: str = ".", overrides: Iterable[str] = ()
) -> Graph:
    """Parse and validate a graph; all problems found are reported together (ConfigErrors)."""
    data, marks = load_yaml(text, filename)
    errors: list[ConfigError] = []
    loc = marks.at

    def err(msg: str, p: tuple, node: str | None = None, fld: str | None = None) -> None:
        errors.append(ConfigError(msg, loc(p), node, fld))

    if not isinstance(data, dict):
        raise ConfigError("a graph is a mapping with a 'nodes' section", loc(()))
    for k in data:
        if k not in TOP_KEYS:
            err(f"unknown top-level key {k!r}; allowed: {', '.join(TOP_KEYS)}", (k,))
    nodes_raw = data.get("nodes")
    if not isinstance(nodes_raw, dict) or not nodes_raw:
        raise ConfigErrors(
            errors + [ConfigError("'nodes' must be a non-empty mapping of node names to nodes", loc(("nodes",)))]
        )
    chunk = 1.0
    if "chunk" in data:
        try:
            chunk = parse_quantity(data["chunk"], "s")
            if not (chunk > 0 and math.isfinite(chunk)):
                raise UnitError(f"{chunk} s is not a positive, finite window length")
        except UnitError as exc:
            err(f"chunk: {exc}", ("chunk",))

    # overrides are applied to the raw tree, then validated exactly as if they were in the file
    cmdline = Location("<command line>")
    override_list = list(overrides)
    for text_ov in override_list:
        node, param, value = parse_override(text_ov)
        if node not in nodes_raw:
            errors.append(
                ConfigError(
                    f"--set {text_ov!r}: no node {node!r} in the graph (nodes: {', '.join(nodes_raw)})", cmdline
                )
            )
            continue
        spec = nodes_raw[node] if isinstance(nodes_raw[node], dict) else {}
        params = spec.setdefault("params", {}) or {}
        spec["params"] = params
        params[param] = value
        marks.marks[("nodes", node, "params", param)] = Location(f"<command line: --set {text_ov}>")

    specs: dict[str, NodeSpec] = {}
    wiring: dict[str, dict[str, tuple[str, str, tuple]]] = {}
    for name, spec in nodes_raw.items():
        p = ("nodes", name)
        if not isinstance(name, str) or not name.isidentifier():
            err(f"node name {name!r} must be an identifier (letters, digits, _)", p)
            continue
        if not isinstance(spec, dict):
            err("a node is a mapping with 'plugin', and optional 'params' and 'inputs'", p, name)
            continue
        for k in spec:
            if k not in NODE_KEYS:
                err(f"unknown key {k!r}; allowed: {', '.join(NODE_KEYS)}", p + (k,), name, k)
        plugin_name = spec.get("plugin")
        if not isinstance(plugin_name, str):
            err("'plugin' (the registered name of a plugin) is required", p, name, "plugin")
            continue
        try:
            info = registry.get(plugin_name)
        except KeyError as exc:
            err(exc.args[0], p + ("plugin",), name, "plugin")
            continue
        raw_params = spec.get("params") or {}
        if not isinstance(raw_params, dict):
            err("'params' must be a mapping", p + ("params",), name, "params")
            raw_params = {}
        values = _check_params(info, raw_params, base_dir, name, p, err)
        inputs_raw = spec.get("inputs") or {}
        if not isinstance(inputs_raw, dict):
            err("'inputs' must be a mapping of input port to 'node.port'", p + ("inputs",), name, "inputs")
            inputs_raw = {}
        wires: dict[str, tuple[str, str, tuple]] = {}
        port_names = [q.name for q in info.cls.inputs]
        for port, src in inputs_raw.items():
            pp = p + ("inputs", port)
            if port not in port_names:
                close = _close_matches(str(port), port_names, n=1)
                hint = f"; did you mean {close[0]!r}?" if close else ""
                err(
                    f"plugin {info.name!r} has no input port {port!r}{hint} (inputs: "
                    f"{', '.join(port_names) or 'none'})",
                    pp,
                    name,
                    f"inputs.{port}",
                )
                continue
            if not isinstance(src, str) or src.count(".") != 1:
                err(f"wire {src!r}: write the source as 'node.port'", pp, name, f"inputs.{port}")
                continue
            a, b = src.split(".")
            wires[port] = (a, b, pp)
        for q in info.cls.inputs:
            if q.required and q.name not in wires and q.name in port_names and q.name not in inputs_raw:
                err(
                    f"required input port {q.name!r} ({'/'.join(q.types)}) is not connected",
                    p + ("inputs",) if "inputs" in spec else p,
                    name,
                    f"inputs.{q.name}",
                )
        if all(q.name in values for q in info.cls.params):
            _check_node(info, values, set(wires), set(raw_params), name, p, err)
        wiring[name] = wires
        specs[name] = NodeSpec(name, info, values, dict(raw_params), {}, loc(p))

    # wires: existing node, existing output port, accepted record type
    for name, wires in wiring.items():
        spec = specs[name]
        ports = {q.name: q for q in spec.plugin.cls.inputs}
        for port, (a, b, pp) in wires.items():
            fld = f"inputs.{port}"
            if a not in specs:
                if a in nodes_raw:
                    continue  # that node's own error is reported already
                close = _close_matches(a, list(nodes_raw), n=1)
                hint = f"; did you mean {close[0]!r}?" if close else ""
                err(f"wire {a}.{b}: no node {a!r}{hint}", pp, name, fld)
                continue
            outs = {q.name: q for q in specs[a].plugin.cls.outputs}
            if b not in outs:
                err(
                    f"wire {a}.{b}: node {a!r} ({specs[a].plugin.name}) has no output port {b!r} (outputs: "
                    f"{', '.join(outs) or 'none'})",
                    pp,
                    name,
                    fld,
                )
                continue
            active = _active_outputs(specs[a])
            if b not in active:
                err(
                    f"wire {a}.{b}: node {a!r} ({specs[a].plugin.name}) does not give {b!r} with these "
                    f"parameters (it gives: {', '.join(active) or 'nothing'})",
                    pp,
                    name,
                    fld,
                )
                continue
            given = outs[b].types[0]
            accepted = ports[port].types
            if ANY not in accepted and given not in accepted:
                err(
                    f"input port {port!r} takes {'/'.join(accepted)} records, but {a}.{b} gives {given!r}",
                    pp,
                    name,
                    fld,
                )
                continue
            spec.inputs[port] = (a, b)

    order = _topological(specs, errors, loc)
    if errors:
        raise ConfigErrors(errors)
    return Graph(
        filename,
        str(data.get("name") or Path(filename).stem),
        specs,
        order,
        chunk,
        data,
        base_dir=base_dir,
        overrides=override_list,
    )


def _check_params(info: PluginInfo, raw: dict, base_dir: str, node: str, p: tuple, err) -> dict[str, Any]:
    schema = {q.name: q for q in info.cls.params}
    values: dict[str, Any] = {}
    for k, v in raw.items():
        if k not in schema:
            close = _close_matches(str(k), list(schema), n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            err(
                f"plugin {info.name!r} has no parameter {k!r}{hint} (parameters: {', '.join(schema) or 'none'})",
                p + ("params", k),
                node,
                f"params.{k}",
            )
            continue
        try:
            values[k] = check_param(schema[k], v, base_dir)
        except ValueError as exc:
            err(f"{exc}", p + ("params", k), node, f"params.{k}")
    complete = len(values) == len(raw)
    for q in info.cls.params:
        if q.name not in raw:
            if q.required:
                err(f"required parameter {q.name!r} is missing ({_allowed(q)})", p, node, f"params.{q.name}")
                complete = False
            else:
                values[q.name] = q.default
    if not complete:
        return values  # an invalid value: a missing path would only repeat it
    for q in info.cls.params:
        if q.type == "path" and q.io == "read" and values.get(q.name) is not None and not Path(values[q.name]).exists():
            err(
                f"{values[q.name]!r} does not exist (the file this node reads)",
                p + ("params", q.name),
                node,
                f"params.{q.name}",
            )
    return values


def active_output_ports(spec: NodeSpec) -> Sequence[Port]:
    """The output ports the node gives with its parameters (``output_ports``), or every declared one when
    its parameters are in error (reported already) or the plugin's hook fails (the run reports that)."""
    cls = spec.plugin.cls
    if not all(q.name in spec.params for q in cls.params):
        return cls.outputs
    try:
        return cls.output_ports(spec.params)
    except Exception:  # a broken plugin hook: let the run report it, the wiring itself is declared
        return cls.outputs


def _active_outputs(spec: NodeSpec) -> list[str]:
    return [q.name for q in active_output_ports(spec)]


def _check_node(
    info: PluginInfo, values: dict[str, Any], connected: set[str], given: set[str], node: str, p: tuple, err
) -> None:
    """The plugin's own cross-parameter and port checks (:meth:`fusionkit.node.Node.check_config`)."""
    try:
        issues = list(info.cls.check_config(values, frozenset(connected), frozenset(given)))
    except Exception as exc:  # a plugin's check must not turn into a traceback in front of the user
        err(
            f"plugin {info.name!r} ({info.distribution}): its check_config failed: {type(exc).__name__}: {exc}", p, node
        )
        return
    for fld, message in issues:
        kind, _, key = fld.partition(".")
        where = p + (kind, key) if kind in ("params", "inputs") and key else p
        err(message, where, node, fld or None)


def _topological(specs: dict[str, NodeSpec], errors: list[ConfigError], loc) -> list[str]:
    """Nodes in an order where every node comes after its inputs' nodes (stable: file order); reports cycles."""
    deps = {n: {a for a, _ in s.inputs.values()} for n, s in specs.items()}
    order: list[str] = []
    done: set[str] = set()
    remaining = list(specs)
    while remaining:
        ready = [n for n in remaining if deps[n] <= done]
        if not ready:
            cycle = _find_cycle(deps, remaining)
            errors.append(
                ConfigError(
                    f"the graph has a cycle: {' -> '.join(cycle)}; a node cannot depend on its "
                    "own output (feed back through a calibrator's saved file instead)",
                    loc(("nodes", cycle[0])),
                    cycle[0],
                )
            )
            return order
        for n in ready:
            order.append(n)
            done.add(n)
        remaining = [n for n in remaining if n not in done]
    return order


def _find_cycle(deps: dict[str, set[str]], nodes: list[str]) -> list[str]:
    start = nodes[0]
    path = [start]
    seen = {start: 0}
    cur = start
    while True:
        nxt = next(d for d in sorted(deps[cur]) if d in nodes)
        if nxt in seen:
            return path[seen[nxt] :] + [nxt]
        seen[nxt] = len(path)
        path.append(nxt)
        cur = nxt


def describe_port(port: Port) -> str:
    return f"{port.name} ({'/'.join(port.types)}{'' if port.required else ', optional'})"
