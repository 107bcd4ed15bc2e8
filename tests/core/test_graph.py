"""Graph validation: every error names the file, line and node, and says what is allowed."""

import pytest

from fusionkit.errors import ConfigError
from fusionkit.graph import load_graph, parse_graph

GOOD = """\
name: demo
nodes:
  src:
    plugin: spin
    params: {duration: 2 s, yaw_rate: 10 deg/s}
  scaled:
    plugin: scale
    inputs: {gyro: src.gyro}
    params: {factor: 2}
  est:
    plugin: complementary
    inputs: {gyro: scaled.gyro, accel: src.accel}
"""


def errors_of(text, registry, overrides=()):
    with pytest.raises(ConfigError) as info:
        parse_graph(text, registry, filename="g.yaml", overrides=overrides)
    return str(info.value)


def test_good_graph_orders_nodes_and_converts_units(registry):
    g = parse_graph(GOOD, registry, filename="g.yaml")
    assert g.order == ["src", "scaled", "est"]
    assert g.nodes["src"].params["yaw_rate"] == pytest.approx(0.17453292519943295)
    assert g.nodes["src"].params["rate"] == 100.0  # default filled in
    assert g.nodes["est"].inputs == {"gyro": ("scaled", "gyro"), "accel": ("src", "accel")}


def test_malformed_yaml_names_line(registry):
    msg = errors_of("nodes:\n  src:\n    plugin: spin\n   params: [\n", registry)
    assert msg.startswith("g.yaml:4:") and "malformed YAML" in msg


def test_unknown_plugin_suggests_closest(registry):
    msg = errors_of(GOOD.replace("plugin: complementary", "plugin: complimentary"), registry)
    assert "g.yaml:11:" in msg and "node 'est'" in msg and "did you mean 'complementary'" in msg


def test_unknown_input_port(registry):
    msg = errors_of(GOOD.replace("{gyro: src.gyro}", "{gyro: src.gyro, magnet: src.mag}"), registry)
    assert "g.yaml:8:" in msg and "node 'scaled'" in msg and "no input port 'magnet'" in msg


def test_unknown_output_port_and_node(registry):
    msg = errors_of(GOOD.replace("gyro: src.gyro}", "gyro: src.gyroscope}"), registry)
    assert "g.yaml:8:" in msg and "has no output port 'gyroscope'" in msg and "outputs: gyro, accel" in msg
    msg = errors_of(GOOD.replace("gyro: src.gyro}", "gyro: sorce.gyro}"), registry)
    assert "no node 'sorce'" in msg and "did you mean 'src'" in msg


def test_wrong_record_type(registry):
    msg = errors_of(GOOD.replace("gyro: src.gyro}", "gyro: src.mag}"), registry)
    assert "g.yaml:8:" in msg and "node 'scaled'" in msg and "takes gyro records, but src.mag gives 'mag'" in msg


def test_missing_required_input(registry):
    msg = errors_of(GOOD.replace("gyro: scaled.gyro, accel: src.accel", "gyro: scaled.gyro"), registry)
    assert "g.yaml:12:" in msg and "node 'est'" in msg and "required input port 'accel'" in msg


def test_cycle(registry):
    text = """\
nodes:
  src: {plugin: spin}
  a: {plugin: scale, inputs: {gyro: b.gyro}}
  b: {plugin: scale, inputs: {gyro: a.gyro}}
"""
    msg = errors_of(text, registry)
    assert "cycle: a -> b -> a" in msg and "g.yaml:3:" in msg


@pytest.mark.parametrize(
    "value,expect",
    [
        ("fast", "cannot read 'fast' as a quantity"),
        ("2 m", "unit 'm' is a m unit, but a value in s is needed"),
        ("-1 s", "out of range [0.1, inf) s"),
        ("[1, 2]", "expected a number"),
    ],
)
def test_bad_parameter_type_unit_range(registry, value, expect):
    msg = errors_of(GOOD.replace("duration: 2 s", f"duration: {value}"), registry)
    assert "g.yaml:5:" in msg and "node 'src'" in msg and "params.duration" in msg and expect in msg


def test_unknown_parameter_and_choice(registry):
    msg = errors_of(GOOD.replace("factor: 2", "factr: 2"), registry)
    assert "no parameter 'factr'" in msg and "did you mean 'factor'" in msg
    msg = errors_of(GOOD.replace("duration: 2 s", "policy: dorp"), registry)
    assert "'dorp' is not allowed" in msg and "'drop'" in msg


def test_all_errors_reported_together(registry):
    msg = errors_of(GOOD.replace("factor: 2", "factor: 20").replace("duration: 2 s", "duration: 0"), registry)
    assert "2 errors" in msg


def test_set_override_validated_the_same_way(registry, write):
    g = load_graph(write(GOOD), registry, ["scaled.factor=3", "src.yaw_rate=5 deg/s"])
    assert g.nodes["scaled"].params["factor"] == 3.0
    assert g.nodes["src"].params["yaw_rate"] == pytest.approx(0.0872664626)
    with pytest.raises(ConfigError) as info:
        load_graph(write(GOOD), registry, ["scaled.factor=300"])
    assert "--set scaled.factor=300" in str(info.value) and "out of range" in str(info.value)
    with pytest.raises(ConfigError) as info:
        load_graph(write(GOOD), registry, ["nope.factor=1"])
    assert "no node 'nope'" in str(info.value)


def test_yaml_cannot_construct_objects(registry):
    text = GOOD.replace("factor: 2", "factor: !!python/object/apply:os.system ['echo hacked']")
    msg = errors_of(text, registry)
    assert "malformed YAML" in msg and "g.yaml:9:" in msg


def test_top_level_and_node_keys(registry):
    msg = errors_of("nodez: {}\n", registry)
    assert "unknown top-level key 'nodez'" in msg
    msg = errors_of(GOOD.replace("    params: {factor: 2}", "    parms: {factor: 2}"), registry)
    assert "unknown key 'parms'" in msg and "allowed: plugin, params, inputs, doc" in msg
