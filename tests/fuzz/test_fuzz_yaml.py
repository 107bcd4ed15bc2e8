"""Fuzzing graph files: mutated configs, random types and units, aliases, random bytes.

Every outcome is a valid graph or a ConfigError naming the file (and, past the YAML layer, the line);
never another exception, a hang or a MemoryError.
"""

import math

import yaml
from hypothesis import given, strategies as st

from fusionkit.errors import ConfigError
from fusionkit.graph import load_graph

BASE = {
    "name": "fuzz",
    "chunk": "1 s",
    "nodes": {
        "sim": {
            "plugin": "sim_vehicle",
            "params": {
                "preset": "test1",
                "duration": "20 s",
                "seed": 1,
                "gyro_noise_density": 0.001,
                "gps_outages": [10, 20],
            },
        },
        "cal": {
            "plugin": "gyro_bias",
            "inputs": {"gyro": "sim.gyro", "accel": "sim.accel"},
            "params": {"mode": "given", "window_start": "0 s", "window_end": "10 s"},
        },
        "course": {"plugin": "gps_course", "inputs": {"gps": "sim.gps"}, "params": {"min_speed": "2 m/s"}},
        "ekf": {"plugin": "ekf", "inputs": {"gyro": "cal.gyro", "accel": "sim.accel", "gps_heading": "course.heading"}},
    },
    "evaluate": {"windows": ["5:"]},
}

UNITS = ["s", "ms", "Hz", "rad", "deg", "rad/s", "deg/s", "m/s", "m/s^2", "g", "uT", "gauss", "parsecs", "", "s s"]
scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(10**12), 10**12),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=12),
    st.builds(lambda x, u: f"{x} {u}", st.floats(allow_nan=True, allow_infinity=True), st.sampled_from(UNITS)),
    st.sampled_from([".inf", "-.inf", ".nan", "1e400", "~", "!!str 3", "[", "{a: 1", "*undefined"]),
)
values = st.recursive(
    scalars,
    lambda kids: st.one_of(st.lists(kids, max_size=4), st.dictionaries(st.text(max_size=6), kids, max_size=3)),
    max_leaves=8,
)


def _paths(tree, prefix=()):
    yield prefix
    if isinstance(tree, dict):
        for k, v in tree.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(tree, list):
        for i, v in enumerate(tree):
            yield from _paths(v, prefix + (i,))


@st.composite
def mutated(draw):
    tree = yaml.safe_load(yaml.safe_dump(BASE))
    for _ in range(draw(st.integers(1, 4))):
        paths = [p for p in _paths(tree) if p]
        path = draw(st.sampled_from(paths))
        parent = tree
        for k in path[:-1]:
            parent = parent[k]
        op = draw(st.sampled_from(["replace", "delete", "add"]))
        if op == "replace":
            parent[path[-1]] = draw(values)
        elif op == "delete":
            del parent[path[-1]]
        elif isinstance(parent, dict):
            parent[draw(st.text(max_size=8))] = draw(values)
        if not isinstance(tree, dict):
            break
    text = yaml.safe_dump(tree, sort_keys=False, allow_unicode=True)
    # text-level damage: raw tokens the dumper would have quoted
    if draw(st.booleans()):
        lines = text.splitlines()
        i = draw(st.integers(0, max(0, len(lines) - 1)))
        lines.insert(
            i,
            draw(
                st.sampled_from(
                    [
                        "  &a x",
                        "*a",
                        "x: *a",
                        "!!python/object:os.system",
                        "\t- 1",
                        "nodes: &n {a: *n}",
                        "? [1]\n: 2",
                        "<<: *a",
                        "%YAML 1.1",
                    ]
                )
            ),
        )
        text = "\n".join(lines)
    return text


def _alias_bomb(levels: int, width: int) -> str:
    lines = ["a0: &a0 [x]"] + [f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * width)}]" for i in range(1, levels)]
    return "\n".join(lines) + f"\nnodes: {{sim: {{plugin: sim_vehicle, params: {{preset: *a{levels - 1}}}}}}}\n"


def check(path, registry):
    try:
        graph = load_graph(path, registry)
    except ConfigError as exc:
        msg = str(exc)
        assert str(path) in msg or "<command line" in msg, msg
        assert msg.strip() and "Traceback" not in msg
        return None
    # a graph that passed validation: every float parameter is finite, every node names a plugin
    for spec in graph.nodes.values():
        for q in spec.plugin.cls.params:
            v = spec.params.get(q.name)
            if q.type == "float" and v is not None:
                assert math.isfinite(v), (spec.name, q.name, v)
    return graph


@given(text=mutated())
def test_mutated_configs(tmp_path_factory, registry, text):
    path = tmp_path_factory.mktemp("y") / "graph.yaml"
    path.write_text(text)
    check(path, registry)


@given(data=st.binary(max_size=400), prefix=st.sampled_from([b"", b"nodes:\n  a: ", b"name: x\nnodes: {a: {plugin: "]))
def test_random_bytes(tmp_path_factory, registry, data, prefix):
    path = tmp_path_factory.mktemp("b") / "graph.yaml"
    path.write_bytes(prefix + data)
    check(path, registry)


@given(levels=st.integers(2, 12), width=st.integers(2, 12))
def test_aliases_never_expand_without_bound(tmp_path_factory, registry, levels, width):
    path = tmp_path_factory.mktemp("a") / "graph.yaml"
    path.write_text(_alias_bomb(levels, width))
    check(path, registry)  # either small enough to validate (and fail on 'preset'), or refused at a line
