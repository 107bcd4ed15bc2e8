"""The registered bplpo plugin: the Euler model and the quaternion model behind one node."""

import numpy as np
import pytest

from fusionkit.errors import ConfigError
from fusionkit.estimators.bplpo import BPLPOEstimator
from fusionkit.estimators.bplpo_node import Bplpo
from fusionkit.estimators.bplpo_quaternion import QuaternionBplpo
from fusionkit.node import NodeContext
from fusionkit.plugins import Registry
from fusionkit.records import ACCEL, GYRO, MAG, Chunk


def params(**kw):
    return {p.name: p.default for p in Bplpo.params} | kw


def still(n=300, rate=100.0):
    t = np.arange(n) / rate
    return {
        "gyro": Chunk(GYRO, t, np.zeros((n, 3))),
        "accel": Chunk(ACCEL, t, np.tile([0.0, 0.0, -9.80665], (n, 1))),
        "mag": Chunk(MAG, t, np.tile([20.0, 0.0, 40.0], (n, 1))),
    }


def test_registered_bplpo_is_the_two_model_node():
    info = Registry.load().get("bplpo")
    assert info.cls is Bplpo
    model = next(p for p in Bplpo.params if p.name == "model")
    assert model.choices == ("angles", "vector", "quaternion")
    assert {"gps_heading", "mag_heading", "mag"} <= {p.name for p in Bplpo.inputs}


@pytest.mark.parametrize(
    "model,impl", [("angles", BPLPOEstimator), ("vector", BPLPOEstimator), ("quaternion", QuaternionBplpo)]
)
def test_each_model_gives_the_same_output_as_its_implementation(model, impl):
    data = still()
    ports = {p.name for p in impl.inputs}
    inputs = {k: v for k, v in data.items() if k in ports}
    node = Bplpo(params(model=model), NodeContext("b"))
    assert isinstance(node.impl, impl)
    out = node.process(inputs, 10.0)
    direct = impl(
        {p.name: p.default for p in impl.params}
        | {k: v for k, v in params(model=model).items() if k in {p.name for p in impl.params}},
        NodeContext("d"),
    ).process(inputs, 10.0)
    assert set(out) == set(direct)
    for port in out:
        np.testing.assert_array_equal(out[port].values, direct[port].values)


def test_a_port_of_the_other_model_is_refused():
    node = Bplpo(params(model="angles"), NodeContext("b"))
    with pytest.raises(ConfigError, match="node 'b'.*input port\\(s\\) mag are not used by model 'angles'"):
        node.process(still(), 10.0)


# --- validate-time checks per model -----------------------------------------------------------------

from fusionkit.errors import ConfigErrors  # noqa: E402
from fusionkit.graph import parse_graph  # noqa: E402

_SOURCE = """name: t
nodes:
  sim:
    plugin: sim_vehicle
    params: {preset: test1, seed: 1, duration: 60 s}
  b:
    plugin: bplpo
"""


def _errors(tail: str) -> list[str]:
    with pytest.raises(ConfigErrors) as info:
        parse_graph(_SOURCE + tail, Registry.load(), filename="g.yaml")
    return [str(e) for e in info.value.errors]


def test_validate_refuses_a_port_and_a_parameter_of_the_other_model_at_their_lines():
    errs = _errors(
        "    inputs: {gyro: sim.gyro, accel: sim.accel,\n"
        "             mag: sim.mag}\n"
        "    params:\n"
        "      model: angles\n"
        "      mag_noise: 0.2\n"
    )
    assert len(errs) == 2
    assert errs[0].startswith("g.yaml:9:") and "input port 'mag' is not used by model 'angles'" in errs[0]
    assert errs[1].startswith("g.yaml:12:") and "parameter 'mag_noise' is used only by model 'quaternion'" in errs[1]


def test_validate_refuses_a_heading_aid_for_the_quaternion_model():
    errs = _errors(
        "    inputs: {gyro: sim.gyro, accel: sim.accel, gps_heading: sim.gps}\n    params: {model: quaternion}\n"
    )
    assert any("g.yaml:8:" in e and "'gps_heading' is not used by model 'quaternion'" in e for e in errs)


def test_validate_refuses_a_wire_from_an_output_the_model_does_not_give():
    errs = _errors(
        "    inputs: {gyro: sim.gyro, accel: sim.accel}\n"
        "    params: {model: quaternion}\n"
        "  sink:\n"
        "    plugin: csv_sink\n"
        "    inputs: {stream: b.gain}\n    params: {path: out.csv}\n"
    )
    assert any("does not give 'gain'" in e for e in errs), errs


def test_each_model_validates_with_its_own_ports_and_parameters():
    g = parse_graph(
        _SOURCE + "    inputs: {gyro: sim.gyro, accel: sim.accel, mag: sim.mag}\n"
        "    params: {model: quaternion, mag_noise: 0.2}\n",
        Registry.load(),
        filename="g.yaml",
    )
    assert g.nodes["b"].params["model"] == "quaternion"
    parse_graph(
        _SOURCE + "    inputs: {gyro: sim.gyro, accel: sim.accel}\n    params: {model: vector}\n",
        Registry.load(),
        filename="g.yaml",
    )
