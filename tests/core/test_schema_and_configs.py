"""`fusionkit schema` (the JSON Schema of the graph format), the configs' modeline, and the packaged configs."""

from __future__ import annotations

import json
from pathlib import Path

import jsonschema
import pytest
import yaml

from fusionkit.cli import main
from fusionkit.node import Param
from fusionkit.packaged import SCHEMA_FILE, copy_packaged, packaged_configs, resolve_config
from fusionkit.plugins import Registry
from fusionkit.schema import graph_schema, param_schema

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = sorted((ROOT / "configs").glob("*.yaml"))
REPO_DISTRIBUTIONS = ("fusionkit", "fusionkit-peers", "fusionkit-complementary")


@pytest.fixture(scope="module")
def schema(complementary_installed):
    s = graph_schema(Registry.load(), REPO_DISTRIBUTIONS)
    jsonschema.Draft7Validator.check_schema(s)
    return s


def test_the_committed_schema_is_the_generated_one(schema):
    committed = json.loads((ROOT / "configs" / SCHEMA_FILE).read_text())
    assert committed == schema, "configs/fusionkit.schema.json is stale: regenerate it with `make schema`"


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_every_config_has_the_modeline_and_validates_against_the_schema(path, schema):
    text = path.read_text()
    assert text.splitlines()[0] == f"# yaml-language-server: $schema={SCHEMA_FILE}"
    errors = [e.message for e in jsonschema.Draft7Validator(schema).iter_errors(yaml.safe_load(text))]
    assert errors == []


def test_the_schema_refuses_what_validate_refuses(schema):
    v = jsonschema.Draft7Validator(schema)

    def msgs(doc):
        return [e.message for e in v.iter_errors(doc)]

    ok = {
        "nodes": {
            "sim": {"plugin": "sim_vehicle", "params": {"preset": "test1", "duration": "20 s"}},
            "b": {
                "plugin": "bplpo",
                "inputs": {"gyro": "sim.gyro", "accel": "sim.accel"},
                "params": {"mode": "sliding", "horizon": 2.0},
            },
        }
    }
    assert msgs(ok) == []
    assert any("'nope' is not one of" in m for m in msgs({"nodes": {"x": {"plugin": "nope"}}}))
    bad = json.loads(json.dumps(ok))
    bad["nodes"]["b"]["params"]["mode"] = "recursiv"
    assert any("'recursiv' is not one of ['recursive', 'sliding']" in m for m in msgs(bad))
    bad = json.loads(json.dumps(ok))
    bad["nodes"]["b"]["params"]["no_such"] = 1
    assert any("'no_such' was unexpected" in m for m in msgs(bad))
    bad = json.loads(json.dumps(ok))
    del bad["nodes"]["b"]["inputs"]["accel"]
    assert any("'accel' is a required property" in m for m in msgs(bad))
    assert any("was unexpected" in m for m in msgs({**ok, "nodez": {}}))


def test_param_schema_types_units_and_ranges():
    v = jsonschema.Draft7Validator
    s = param_schema(Param("rate", "float", 1.0, "rad/s", 0.0, 2.0, doc="a rate"))
    assert "unit: rad/s" in s["description"] and s["default"] == 1.0
    assert v(s).is_valid(1.5) and v(s).is_valid("3 deg/s") and not v(s).is_valid(2.5)
    assert not v(s).is_valid("fast") and not v(s).is_valid(True)
    n = param_schema(Param("n", "int", 3, minimum=1))
    assert v(n).is_valid(3) and not v(n).is_valid(0) and not v(n).is_valid(1.5)
    f = param_schema(Param("xs", "floats", [0.0, 0.0, 0.0], "rad", length=3))
    assert v(f).is_valid([0, "1 deg", 2]) and not v(f).is_valid([0, 1]) and not v(f).is_valid(0.0)
    one = param_schema(Param("x", "floats", None, "s", length=1))
    assert v(one).is_valid(1.0) and v(one).is_valid([1.0]) and v(one).is_valid(None)
    assert "required" in param_schema(Param("p", "path")).get("description")


def test_schema_command_writes_the_schema(tmp_path, capsys, complementary_installed):
    out = tmp_path / "s.json"
    assert main(["schema", "-o", str(out)]) == 0
    data = json.loads(out.read_text())
    assert (
        "bplpo" in data["properties"]["nodes"]["additionalProperties"]["$ref"]
        or "bplpo" in data["definitions"]["node"]["properties"]["plugin"]["enum"]
    )
    assert main(["schema", "--only", "fusionkit"]) == 0
    only = json.loads(capsys.readouterr().out)
    assert "vqf" not in only["definitions"]["node"]["properties"]["plugin"]["enum"]


# --- packaged configs --------------------------------------------------------------------------------


def test_the_simulated_configs_are_packaged_and_are_the_top_level_files():
    configs = packaged_configs()
    assert set(configs) == {"paper_test1", "paper_test2"}
    for name, f in configs.items():
        assert f.read_text() == (ROOT / "configs" / f"{name}.yaml").read_text()


def test_a_config_resolves_by_name_unless_a_file_of_that_name_exists(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert resolve_config("paper_test1").read_text() == (ROOT / "configs" / "paper_test1.yaml").read_text()
    assert resolve_config("paper_test1.yaml").name == "paper_test1.yaml"
    (tmp_path / "paper_test1").write_text("mine")
    assert resolve_config("paper_test1") == Path("paper_test1")
    assert resolve_config("sub/paper_test1") == Path("sub/paper_test1")


def test_configs_command_lists_and_copies(tmp_path, capsys, monkeypatch):
    assert main(["configs"]) == 0
    out = capsys.readouterr().out
    assert "paper_test1" in out and "paper_test2" in out and "examples" in out
    monkeypatch.chdir(tmp_path)
    assert main(["configs", "copy", "paper_test2"]) == 0
    assert (tmp_path / "paper_test2.yaml").read_text() == (ROOT / "configs" / "paper_test2.yaml").read_text()
    jsonschema.Draft7Validator.check_schema(json.loads((tmp_path / SCHEMA_FILE).read_text()))
    assert main(["configs", "copy", "paper_test2"]) == 2
    assert "exists already" in capsys.readouterr().err
    assert main(["configs", "copy", "nothing"]) == 2
    assert "no packaged config 'nothing'" in capsys.readouterr().err
    target = copy_packaged("examples", tmp_path / "ex")
    assert (target / "README.md").exists()


def test_run_by_a_name_that_is_nothing_says_what_exists(capsys):
    assert main(["validate", "paper_test9"]) == 2
    err = capsys.readouterr().err
    assert "no packaged config of that name (packaged: paper_test1, paper_test2" in err
