"""A JSON Schema (draft-07) of the graph format, generated from the plugins' ``Param`` and ``Port`` declarations.

``fusionkit schema`` prints it. Editors that run the YAML language server complete and check a config
whose first line is ``# yaml-language-server: $schema=fusionkit.schema.json`` (a path relative to the
config, or a URL). The schema checks what can be checked without running code: the top-level keys, node
names, the plugin enum, each plugin's parameter names, JSON types, choices, ranges (of plain numbers, in
the canonical unit; a ``"<number> <unit>"`` string is only checked for its form) and input-port names.
``fusionkit validate`` checks everything (units, wiring, record types, plugin rules) and is the authority.
"""

from __future__ import annotations

from typing import Any, Iterable

from .graph import NODE_KEYS, TOP_KEYS
from .node import REQUIRED, Node, Param
from .plugins import Registry

DRAFT = "http://json-schema.org/draft-07/schema#"
IDENTIFIER = r"^[A-Za-z_][A-Za-z0-9_]*$"
WIRE = r"^[A-Za-z_][A-Za-z0-9_]*\.[A-Za-z_][A-Za-z0-9_]*$"
# a number followed by a unit: the form fusionkit.units.parse_quantity reads
QUANTITY = r"^\s*[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?\s*\S.*$"


def _number(p: Param, integer: bool = False) -> dict[str, Any]:
    s: dict[str, Any] = {"type": "integer" if integer else "number"}
    if p.minimum is not None:
        s["minimum"] = p.minimum
    if p.maximum is not None:
        s["maximum"] = p.maximum
    if integer:
        return s
    unit = p.unit or "no unit"
    return {
        "anyOf": [
            s,
            {"type": "string", "pattern": QUANTITY, "description": f"'<number> <unit>', converted into {unit}"},
        ]
    }


def param_schema(p: Param) -> dict[str, Any]:
    """The schema of one parameter's value."""
    t = p.type
    s: dict[str, Any]
    if t == "float":
        s = _number(p)
    elif t == "int":
        s = _number(p, integer=True)
    elif t == "bool":
        s = {"type": "boolean"}
    elif t == "str":
        s = {"type": "string"}
        if p.choices is not None:
            s["enum"] = list(p.choices)
    elif t == "path":
        s = {"type": "string", "minLength": 1}
    elif t == "floats":
        item = _number(p)
        s = {"type": "array", "items": item}
        if p.length is not None:
            s["minItems"] = s["maxItems"] = p.length
        if p.length in (None, 1):  # a single number stands for a one-element list
            s = {"anyOf": [s, item]}
    elif t == "mapping":
        s = {"type": "object"}
    else:  # Param.__post_init__ refuses other types
        raise ValueError(f"unsupported parameter type {t!r}")
    if p.nullable or p.default is None:
        s = {"anyOf": [s, {"type": "null"}]}
    bits = [p.doc] if p.doc else []
    if p.unit:
        bits.append(f"unit: {p.unit}")
    if p.default is REQUIRED:
        bits.append("required")
    else:
        bits.append(f"default: {p.default!r}")
        if _json_plain(p.default):
            s["default"] = list(p.default) if isinstance(p.default, tuple) else p.default
    s["description"] = "; ".join(bits)
    return s


def _json_plain(v: Any) -> bool:
    if v is None or isinstance(v, (bool, int, float, str)):
        return True
    if isinstance(v, (list, tuple)):
        return all(_json_plain(x) for x in v)
    if isinstance(v, dict):
        return all(isinstance(k, str) and _json_plain(x) for k, x in v.items())
    return False


def plugin_node_schema(name: str, cls: type[Node]) -> dict[str, Any]:
    """The schema of a node of plugin ``name``: its parameters and input ports."""
    params = {
        "type": "object",
        "additionalProperties": False,
        "properties": {p.name: param_schema(p) for p in cls.params},
    }
    required = [p.name for p in cls.params if p.required]
    if required:
        params["required"] = required
    inputs: dict[str, Any] = {
        "type": "object",
        "additionalProperties": False,
        "properties": {
            q.name: {
                "type": "string",
                "pattern": WIRE,
                "description": f"'node.port' giving {'/'.join(q.types)} records"
                + ("" if q.required else " (optional)")
                + (f"; {q.doc}" if q.doc else ""),
            }
            for q in cls.inputs
        },
    }
    ports_required = [q.name for q in cls.inputs if q.required]
    if ports_required:
        inputs["required"] = ports_required
    node: dict[str, Any] = {"properties": {"params": params, "inputs": inputs}}
    must = (["params"] if required else []) + (["inputs"] if any(q.required for q in cls.inputs) else [])
    if must:
        node["required"] = must
    return node


def graph_schema(registry: Registry, distributions: Iterable[str] | None = None) -> dict[str, Any]:
    """The JSON Schema of a graph file for the plugins of ``registry`` (only those of ``distributions``
    when given)."""
    keep = None if distributions is None else set(distributions)
    infos = sorted(
        (i for i in registry.plugins.values() if keep is None or i.distribution in keep), key=lambda i: i.name
    )
    definitions = {f"plugin_{i.name}": plugin_node_schema(i.name, i.cls) for i in infos}
    node: dict[str, Any] = {
        "type": "object",
        "required": ["plugin"],
        "additionalProperties": False,
        "properties": {
            "plugin": {
                "enum": [i.name for i in infos],
                "description": "the registered name of a plugin (`fusionkit plugins` lists them)",
            },
            "params": {"type": ["object", "null"]},
            "inputs": {"type": ["object", "null"]},
            "doc": {"type": "string"},
        },
        "allOf": [
            {
                "if": {"properties": {"plugin": {"const": i.name}}, "required": ["plugin"]},
                "then": {"$ref": f"#/definitions/plugin_{i.name}"},
                "description": f"{i.name} ({i.kind}, {i.distribution}): {i.cls.summary}",
            }
            for i in infos
        ],
    }
    assert set(node["properties"]) == set(NODE_KEYS)
    top = {
        "name": {"type": "string"},
        "description": {"type": "string"},
        "chunk": {
            "anyOf": [{"type": "number", "exclusiveMinimum": 0}, {"type": "string", "pattern": QUANTITY}],
            "description": "the runtime's window length; unit: s; default 1 s",
        },
        "nodes": {
            "type": "object",
            "minProperties": 1,
            "propertyNames": {"pattern": IDENTIFIER},
            "additionalProperties": {"$ref": "#/definitions/node"},
        },
        "evaluate": {"type": "object", "description": "read by `fusionkit eval` (windows: ['A:B', ...])"},
        "log": {"type": "object"},
        "fusionkit": {},
    }
    assert set(top) == set(TOP_KEYS)
    return {
        "$schema": DRAFT,
        "title": "fusionkit graph",
        "description": "A fusionkit pipeline: nodes (sources, calibrators, estimators, sinks) wired by "
        "'node.port' strings. Generated by `fusionkit schema` from the installed plugins.",
        "type": "object",
        "required": ["nodes"],
        "additionalProperties": False,
        "properties": top,
        "definitions": {"node": node, **definitions},
    }
