"""From a YAML graph's estimator node to an FMU: its tuned parameters and the calibrations that feed it.

The FMU applies inside itself what the graph's calibrators do in front of the estimator: gyro bias,
magnetometer hard and soft iron, the swing table and the GPS speed gate. Their values are taken, in this
order, from a run log of the same graph (the fitted values every calibrator stores in the log's summary),
from the calibrator's ``load`` file, or from its ``given`` parameters. A fitted calibration that none of
these supplies is an error that says to pass the log of a run.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import FusionkitError
from ..graph import Graph
from .export import export_fmu


def _upstream(graph: Graph, node: str, port: str) -> tuple[str, str] | None:
    return graph.nodes[node].inputs.get(port)


def _chain(graph: Graph, node: str, port: str) -> list[str]:
    """Nodes feeding ``node.port``, nearest first, following each calibrator's first input."""
    out = []
    src = _upstream(graph, node, port)
    while src is not None:
        name, _ = src
        spec = graph.nodes[name]
        if spec.plugin.kind != "calibrator":
            break
        out.append(name)
        first = next(iter(spec.plugin.cls.inputs)).name
        src = spec.inputs.get(first)
    return out


def _fitted(name: str, graph: Graph, fitted: dict[str, dict], what: str, givable: bool = True) -> dict[str, Any]:
    """The fitted values of calibrator ``name``: from the log, else its load file, else (``givable``) its
    given parameters, which the caller reads."""
    spec = graph.nodes[name]
    if name in fitted:
        return fitted[name]
    if spec.params.get("load"):
        from ..calibrators import _persist  # noqa: F401  (the calibrators read their own files)

        node = spec.plugin.cls(spec.params, _context(name))
        return node.state_metadata()
    if givable and spec.params.get("mode") == "given":
        return {}
    raise FusionkitError(
        f"node {name!r} ({spec.plugin.name}) fits its {what} during a run; export with "
        "--log RUN.mcap (a log of a run of this graph), or give the calibrator a 'load' file"
        + (" or mode: given" if givable else "")
    )


def _context(name: str):
    from ..node import NodeContext

    return NodeContext(name)


def calibration_of(graph: Graph, node: str, log: str | Path | None = None) -> dict[str, Any]:
    """The FMU calibration (see :func:`fusionkit.fmu.variables.full_calibration`) of the estimator ``node``."""
    fitted: dict[str, dict] = {}
    if log is not None:
        from ..log import read_metadata

        fitted = read_metadata(log).get("summary", {}).get("fitted", {}) or {}
    cal: dict[str, Any] = {"use_magnetometer": False}
    for name in _chain(graph, node, "gyro"):
        spec = graph.nodes[name]
        if spec.plugin.name == "gyro_bias":
            # gyro_bias's mode 'given' gives the window, not the bias: the bias comes from a run
            values = _fitted(name, graph, fitted, "gyro bias", givable=False)
            bias = values.get("bias_rad_s")
            if bias is None:
                raise FusionkitError(f"node {name!r}: the run {log} estimated no gyro bias")
            cal["gyro_bias"] = [float(b) for b in bias]
    mag_chain = _chain(graph, node, "mag_heading")
    if mag_chain:
        cal["use_magnetometer"] = True
    for name in mag_chain:
        spec = graph.nodes[name]
        plugin = spec.plugin.name
        if plugin == "heading_swing":
            values = _fitted(name, graph, fitted, "swing table")
            coeff = values.get("coefficients_rad")
            if coeff is None and values:
                raise FusionkitError(f"node {name!r}: the run {log} ended before its swing table was fitted")
            cal["swing"] = list(coeff.values()) if coeff else list(spec.params["coefficients"])
        elif plugin == "tilt_heading":
            if spec.params.get("tilt_from", "accel") != "accel" or spec.params.get("declination", 0.0):
                raise FusionkitError(
                    f"node {name!r}: the FMU levels with the accelerometer and has no declination "
                    "term (the swing table's constant absorbs it); set tilt_from: accel, "
                    "declination: 0"
                )
        elif plugin == "mag_ellipsoid":
            values = _fitted(name, graph, fitted, "hard and soft iron")
            if values and not values.get("calibrated"):
                raise FusionkitError(f"node {name!r}: the run {log} ended before its hard and soft iron were fitted")
            cal["hard_iron"] = list(values.get("hard_iron_uT", spec.params["hard_iron"]))
            cal["soft_iron"] = list(np.ravel(values.get("soft_iron", spec.params["soft_iron"])))
        else:
            raise FusionkitError(
                f"node {name!r}: the FMU has no counterpart of calibrator {plugin!r} on the "
                "magnetometer heading path (it supports mag_ellipsoid, tilt_heading, heading_swing)"
            )
    for name in _chain(graph, node, "gps_heading"):
        if graph.nodes[name].plugin.name == "gps_course":
            cal["min_gps_speed"] = float(graph.nodes[name].params["min_speed"])
    return cal


def export_from_graph(
    graph: Graph,
    node: str,
    fmi_version: int,
    output: Path,
    log: str | Path | None = None,
    stop_time: float | None = None,
    step_size: float = 0.02,
) -> Path:
    """Export the estimator node ``node`` of ``graph`` as an FMU (see :func:`fusionkit.fmu.export.export_fmu`).

    The default experiment stops at ``stop_time`` if given, else, with a log, after the run's duration (the
    node's first to last estimate) plus one ``step_size``: the step that reports the last sample's estimate.
    """
    if node not in graph.nodes:
        raise FusionkitError(f"the graph has no node {node!r} (nodes: {', '.join(graph.nodes)})")
    spec = graph.nodes[node]
    if spec.plugin.name not in ("bplpo", "ekf", "mekf"):
        raise FusionkitError(f"node {node!r} is a {spec.plugin.name!r}; only bplpo, ekf and mekf nodes export as FMUs")
    if spec.plugin.name == "mekf" or spec.params.get("model") == "quaternion":
        return _export_quaternion(graph, node, fmi_version, output, log, stop_time, step_size)
    from ..estimators.bplpo import BPLPOEstimator

    euler = {p.name for p in BPLPOEstimator.params} if spec.plugin.name == "bplpo" else set(spec.params)
    params = {k: v for k, v in spec.params.items() if k in euler}
    att = _attitude(log, node) if log is not None else None
    if params.get("initial") == "rest":
        # the FMU has no alignment window: it starts where the Python estimator's alignment ended
        start = [float(x) for x in att.values[0, :3]] if att is not None else None
        if start is None:
            warnings.warn(
                f"node {node!r} aligns at rest; the FMU starts from initial_attitude "
                f"{params['initial_attitude']} (pass --log to start from the run's alignment)",
                stacklevel=2,
            )
        else:
            params["initial_attitude"] = start
        params["initial"] = "given"
    if stop_time is None and att is not None:
        stop_time = float(att.t[-1] - att.t[0]) + step_size
    if stop_time is None:
        _warn_no_stop_time()
    return export_fmu(
        spec.plugin.name,
        params,
        calibration_of(graph, node, log),
        fmi_version,
        output,
        stop_time=stop_time,
        step_size=step_size,
    )


def _export_quaternion(graph: Graph, node: str, fmi_version: int, output: Path, log, stop_time, step_size) -> Path:
    """A quaternion-family node (mekf, bplpo with model quaternion): its params (the GPS ones among them), the
    gyro bias of a gyro_bias calibrator on its gyro port, the hard and soft iron of a mag_ellipsoid on its mag
    port, and which of its optional magnetic ports are connected. The records its gps and mag_heading ports
    receive, whatever made them, become the FMU's gps_* and mag_heading inputs (a heading that tilt_heading
    and heading_swing compute upstream is computed outside the FMU too)."""
    from ..estimators.bplpo_quaternion import QuaternionBplpo
    from ..estimators.mekf import Mekf

    spec = graph.nodes[node]
    estimator = "mekf" if spec.plugin.name == "mekf" else "bplpo_quaternion"
    known = {p.name for p in (Mekf if estimator == "mekf" else QuaternionBplpo).params} - {"backend"}
    params = {k: v for k, v in spec.params.items() if k in known}
    fitted: dict[str, dict] = {}
    if log is not None:
        from ..log import read_metadata

        fitted = read_metadata(log).get("summary", {}).get("fitted", {}) or {}
    cal: dict[str, Any] = {"use_magnetometer": "mag" in spec.inputs, "use_mag_heading": "mag_heading" in spec.inputs}
    for name in _chain(graph, node, "gyro"):
        if graph.nodes[name].plugin.name != "gyro_bias":
            raise FusionkitError(
                f"node {name!r}: the FMU has no counterpart of calibrator "
                f"{graph.nodes[name].plugin.name!r} on the gyro path (it supports gyro_bias)"
            )
        bias = _fitted(name, graph, fitted, "gyro bias", givable=False).get("bias_rad_s")
        if bias is None:
            raise FusionkitError(f"node {name!r}: the run {log} estimated no gyro bias")
        cal["gyro_bias"] = [float(b) for b in bias]
    for name in _chain(graph, node, "mag"):
        sub = graph.nodes[name]
        if sub.plugin.name != "mag_ellipsoid":
            raise FusionkitError(
                f"node {name!r}: the FMU has no counterpart of calibrator {sub.plugin.name!r} on "
                "the magnetometer path (it supports mag_ellipsoid)"
            )
        values = _fitted(name, graph, fitted, "hard and soft iron")
        if values and not values.get("calibrated"):
            raise FusionkitError(f"node {name!r}: the run {log} ended before its hard and soft iron were fitted")
        cal["hard_iron"] = list(values.get("hard_iron_uT", sub.params["hard_iron"]))
        cal["soft_iron"] = list(np.ravel(values.get("soft_iron", sub.params["soft_iron"])))
    if stop_time is None and log is not None:
        # the node's first row is at its second gyro sample: the run spans its gyro input's stamps
        from ..log import read_streams

        src, port = spec.inputs["gyro"]
        gyro = read_streams(log, [f"/{src}/{port}"]).get(f"/{src}/{port}")
        if gyro is not None and len(gyro):
            stop_time = float(gyro.t[-1] - gyro.t[0]) + step_size
    if stop_time is None:
        _warn_no_stop_time()
    return export_fmu(estimator, params, cal, fmi_version, output, stop_time=stop_time, step_size=step_size)


def _attitude(log: str | Path, node: str):
    """The node's attitude records in the log (a Chunk), or None if it has none."""
    from ..log import read_streams

    att = read_streams(log, [f"/{node}/attitude"]).get(f"/{node}/attitude")
    return att if att is not None and len(att) else None


def _warn_no_stop_time() -> None:
    warnings.warn(
        "the FMU's default experiment has no stop time (importers such as fmpy stop at 1 s); "
        "pass --stop-time S or --log RUN.mcap",
        stacklevel=3,
    )
