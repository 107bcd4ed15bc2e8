"""Calibration files (format, kinds, units, non-finite values) and the calibrators' registration."""

import json
import math

import pytest

from fusionkit.calibrators._common import CalibrationError
from fusionkit.calibrators._persist import FORMAT, load_calibration, save_calibration

NAMES = {"gyro_bias", "mag_ellipsoid", "tilt_heading", "heading_swing", "centripetal", "gps_course"}


def test_round_trip_with_units_and_nonfinite(tmp_path):
    path = tmp_path / "sub" / "cal.json"
    save_calibration(
        str(path),
        "gyro_bias",
        "gb",
        {"bias": ([0.1, -0.2, 0.3], "rad/s"), "sigma": ([math.inf, 1e-4, 2e-4], "rad/s")},
        info={"n": 10},
    )
    doc = json.loads(path.read_text())  # strict JSON: no NaN or Infinity literals
    assert doc["format"] == FORMAT and doc["version"] == 1 and doc["node"] == "gb"
    assert doc["values"]["sigma"]["value"][0] is None
    v = load_calibration(str(path), "gyro_bias", "gb2", {"bias": "rad/s", "sigma": "rad/s"})
    assert v["bias"] == [0.1, -0.2, 0.3] and math.isnan(v["sigma"][0]) and v["sigma"][1] == 1e-4


def test_refusals(tmp_path):
    path = tmp_path / "cal.json"
    save_calibration(str(path), "gyro_bias", "gb", {"bias": ([0, 0, 0], "rad/s")})
    with pytest.raises(CalibrationError, match=r"node 'x' \(mag_ellipsoid\).*holds a 'gyro_bias' calibration"):
        load_calibration(str(path), "mag_ellipsoid", "x", {"hard_iron": "uT"})
    with pytest.raises(CalibrationError, match=r"'bias' is in 'rad/s', expected 'deg/s'"):
        load_calibration(str(path), "gyro_bias", "x", {"bias": "deg/s"})
    with pytest.raises(CalibrationError, match=r"has no value 'sigma'"):
        load_calibration(str(path), "gyro_bias", "x", {"sigma": "rad/s"})
    with pytest.raises(CalibrationError, match="does not exist"):
        load_calibration(str(tmp_path / "none.json"), "gyro_bias", "x", {})
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(CalibrationError, match="cannot be read as JSON"):
        load_calibration(str(tmp_path / "bad.json"), "gyro_bias", "x", {})
    (tmp_path / "other.json").write_text('{"a": 1}')
    with pytest.raises(CalibrationError, match="not a fusionkit calibration file"):
        load_calibration(str(tmp_path / "other.json"), "gyro_bias", "x", {})


def test_registered_through_the_plugin_hook_without_errors():
    import fusionkit.calibrators as mod
    from fusionkit.plugins import Registry

    reg = Registry()
    reg.register(mod, distribution="fusionkit", entry_point="builtin-calibrators")
    assert not reg.errors, reg.errors
    assert NAMES <= set(reg.plugins)
    assert {"mag_calibration", "swing_table"} <= set(reg.record_types)


def test_every_default_passes_the_param_checker():
    from fusionkit.calibrators import fusionkit_calibrators
    from fusionkit.graph import check_param

    classes = fusionkit_calibrators()
    assert {c.name for c in classes} == NAMES
    for cls in classes:
        assert cls.kind == "calibrator" and cls.summary
        for p in cls.params:
            assert p.doc, f"{cls.name}.{p.name} has no doc"
            if p.default is not None:
                assert check_param(p, p.default) == p.default, f"{cls.name}.{p.name}"
