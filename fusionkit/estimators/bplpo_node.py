"""The registered `bplpo` plugin: one observer construction, two models.

``model: angles`` or ``vector`` is the paper's Euler-angle observer (:class:`~fusionkit.estimators.bplpo.BPLPOEstimator`,
heading aids and an optional gyro-bias input); ``model: quaternion`` is the multiplicative quaternion
observer with gyro-bias states for any motion (:class:`~fusionkit.estimators.bplpo_quaternion.QuaternionBplpo`,
magnetometer input). Both take their gains from the same dual hybrid-function construction
(:func:`fusionkit.math.lq.observer_gain`). The node declares the union of the two models' parameters
and ports; :meth:`Bplpo.check_config` refuses at validate time, at the file and line of the key, an input
wired or a parameter written that the chosen model does not use, and :meth:`Bplpo.output_ports` the
outputs it does not give.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

from ..errors import ConfigError
from ..node import Estimator, NodeContext, Param
from .bplpo import BPLPOEstimator
from .bplpo_quaternion import QuaternionBplpo

_EULER = {p.name: p for p in BPLPOEstimator.params}
_QUATERNION = {p.name: p for p in QuaternionBplpo.params}
_MODEL = _EULER["model"]


def _params() -> tuple[Param, ...]:
    model = Param(
        "model",
        "str",
        _MODEL.default,
        choices=(*_MODEL.choices, "quaternion"),
        doc=_MODEL.doc + "; 'quaternion': error-state quaternion with gyro-bias states (any motion, "
        "magnetometer input; the parameters below marked [quaternion])",
    )
    quaternion_only = tuple(
        Param(
            p.name,
            p.type,
            p.default,
            p.unit,
            p.minimum,
            p.maximum,
            p.choices,
            p.length,
            f"[quaternion] {p.doc}",
            p.nullable,
        )
        for p in QuaternionBplpo.params
        if p.name not in _EULER
    )
    return (model, *(p for p in BPLPOEstimator.params if p.name != "model"), *quaternion_only)


def _union(*groups: Sequence[Any]) -> tuple[Any, ...]:
    seen: dict[str, Any] = {}
    for group in groups:
        for item in group:
            seen.setdefault(item.name, item)
    return tuple(seen.values())


class Bplpo(Estimator):
    name = "bplpo"
    summary = (
        "Block-pulse functions and Legendre polynomials observer (Keighobadi et al. 2021): the paper's "
        "Euler-angle model, or a quaternion model with gyro-bias states"
    )
    params = _params()
    inputs = _union(BPLPOEstimator.inputs, QuaternionBplpo.inputs)
    outputs = _union(BPLPOEstimator.outputs, QuaternionBplpo.outputs)
    record_types = _union(BPLPOEstimator.record_types, QuaternionBplpo.record_types)

    @staticmethod
    def _impl(params: Mapping[str, Any]) -> type[BPLPOEstimator] | type[QuaternionBplpo]:
        return QuaternionBplpo if params["model"] == "quaternion" else BPLPOEstimator

    @classmethod
    def check_config(cls, params, connected_inputs, given_params):
        impl = cls._impl(params)
        model = params["model"]
        own = {p.name for p in impl.params}
        ports = [p.name for p in impl.inputs]
        issues = []
        for port in sorted(set(connected_inputs) - set(ports)):
            issues.append(
                (
                    f"inputs.{port}",
                    f"input port {port!r} is not used by model {model!r} (its inputs: {', '.join(ports)})",
                )
            )
        for name in sorted(set(given_params) - own - {"model"}):
            other = "quaternion" if impl is BPLPOEstimator else "angles/vector"
            issues.append(
                (
                    f"params.{name}",
                    f"parameter {name!r} is used only by model {other!r}, not by "
                    f"model {model!r}; remove it or change 'model'",
                )
            )
        for port in impl.inputs:
            if port.required and port.name not in connected_inputs:
                issues.append(("inputs", f"model {model!r} needs its input port {port.name!r} connected"))
        return issues

    @classmethod
    def output_ports(cls, params):
        return cls._impl(params).outputs

    def __init__(self, params: Mapping[str, Any], ctx: NodeContext) -> None:
        super().__init__(params, ctx)
        impl = QuaternionBplpo if params["model"] == "quaternion" else BPLPOEstimator
        names = _QUATERNION if impl is QuaternionBplpo else _EULER
        self.impl = impl({k: v for k, v in params.items() if k in names}, ctx)
        self._ports = {p.name for p in impl.inputs}
        self._checked = False

    def process(self, inputs, t_end):
        if not self._checked:
            wrong = sorted(set(inputs) - self._ports)
            if wrong:
                raise ConfigError(
                    f"input port(s) {', '.join(wrong)} are not used by model {self.p['model']!r} "
                    f"(it takes {', '.join(sorted(self._ports))})",
                    node=self.ctx.name,
                )
            self._checked = True
        return self.impl.process(inputs, t_end)

    def finish(self):
        return self.impl.finish()

    def state_metadata(self):
        return self.impl.state_metadata()
