"""Saving a calibrator's fitted parameters from one run and loading them in another.

File format (JSON, one object)::

    {"format": "fusionkit-calibration", "version": 1, "calibrator": "mag_ellipsoid",
     "node": "mag_cal", "fusionkit_version": "0.1.0",
     "values": {"hard_iron": {"value": [1.0, 2.0, 3.0], "unit": "uT"}, ...},
     "info": {...free-form quality figures...}}

``calibrator`` is the registered plugin name; a file made by one kind of calibrator is refused by
another. Non-finite numbers are written as null (strict JSON) and read back as NaN.
"""

from __future__ import annotations

import json
import math
import os
from typing import Any, Mapping

import numpy as np

from ._common import CalibrationError

FORMAT = "fusionkit-calibration"
VERSION = 1


def _to_json(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if isinstance(value, (list, tuple)):
        return [_to_json(v) for v in value]
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, (np.integer,)):
        return int(value)
    return value


def _from_json(value: Any) -> Any:
    if isinstance(value, list):
        return [_from_json(v) for v in value]
    return math.nan if value is None else value


def save_calibration(
    path: str, calibrator: str, node: str, values: Mapping[str, tuple[Any, str]], info: Mapping[str, Any] | None = None
) -> None:
    """Write ``values`` (name -> (value, unit)) as the calibration of ``calibrator`` made by ``node``.

    The file is written to a temporary name and renamed, so a reader never sees half a file.
    """
    from .. import __version__

    doc = {
        "format": FORMAT,
        "version": VERSION,
        "calibrator": calibrator,
        "node": node,
        "fusionkit_version": __version__,
        "values": {k: {"value": _to_json(v), "unit": u} for k, (v, u) in values.items()},
        "info": _to_json(dict(info or {})) if info else {},
    }
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w", encoding="utf-8") as fh:
        json.dump(doc, fh, indent=2, allow_nan=False)
        fh.write("\n")
    os.replace(tmp, path)


def load_calibration(path: str, calibrator: str, node: str, expected: Mapping[str, str]) -> dict[str, Any]:
    """The values of a calibration file, checked: its kind is ``calibrator`` and it holds every name of
    ``expected`` (name -> unit) in that unit. Raises CalibrationError naming the node, file and problem."""
    where = f"node {node!r} ({calibrator}): calibration file {path!r}"
    try:
        with open(path, encoding="utf-8") as fh:
            doc = json.load(fh)
    except FileNotFoundError:
        raise CalibrationError(f"{where} does not exist; run once with 'save' set to make it") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise CalibrationError(f"{where} cannot be read as JSON: {exc}") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise CalibrationError(f'{where} is not a fusionkit calibration file (no "format": "{FORMAT}")')
    if doc.get("calibrator") != calibrator:
        raise CalibrationError(
            f"{where} holds a {doc.get('calibrator')!r} calibration (made by node "
            f"{doc.get('node')!r}), not a {calibrator!r} one; load a file saved by a "
            f"{calibrator!r} node"
        )
    if not isinstance(doc.get("version"), int) or doc["version"] > VERSION:
        raise CalibrationError(
            f"{where} has format version {doc.get('version')!r}; this fusionkit reads versions up to {VERSION}"
        )
    values = doc.get("values", {})
    out: dict[str, Any] = {}
    for name, unit in expected.items():
        entry = values.get(name)
        if not isinstance(entry, dict) or "value" not in entry:
            raise CalibrationError(f"{where} has no value {name!r}; it has {', '.join(values) or 'none'}")
        if entry.get("unit", "") != unit:
            raise CalibrationError(f"{where}: {name!r} is in {entry.get('unit')!r}, expected {unit!r}")
        out[name] = _from_json(entry["value"])
    return out
