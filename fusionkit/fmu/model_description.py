"""Render modelDescription.xml (FMI 2.0 and FMI 3.0), the FMI 3 buildDescription.xml and the C header
``fk_variables.h`` from the one variable description in :mod:`fusionkit.fmu.variables`.

The C header carries the value-reference enum and X-macro tables (``FK_REAL_VARIABLES(X)`` and the
Integer and Boolean ones: ``X(vr, kind, lvalue, start, "name")``), which ``fmu/src/model.c`` expands into
its get/set switches and start values. Never edit a rendered file: change variables.py.
"""

from __future__ import annotations

import math
import re
from datetime import datetime, UTC
from typing import Iterable, Sequence
from xml.sax.saxutils import quoteattr

from .variables import UNITS, Variable

LOG_CATEGORIES = (
    ("logStatusError", "errors: a call refused or failed, with the reason"),
    ("logStatusWarning", "warnings"),
    ("logCalls", "every FMI call (verbose)"),
)

SOURCE_FILES = ("observer.c", "quaternion.c", "model.c", "fmi2_wrapper.c", "fmi3_wrapper.c")
"""The C sources of an FMU (the wrapper of the other FMI version compiles to nothing)."""


def _generation_stamp() -> str:
    return datetime.now(UTC).replace(microsecond=0).isoformat().replace("+00:00", "Z")


def _num(v: float) -> str:
    """An xs:double: repr, except NaN (an input's "no sample" start), which XML spells NaN."""
    return "NaN" if math.isnan(v) else repr(float(v))


def _start_attr(v: Variable, fmi: int) -> str:
    if v.start is None:
        return ""
    if v.type == "Boolean":
        return f' start="{"true" if v.start else "false"}"'
    if v.type == "Integer":
        return f' start="{int(v.start)}"'
    return f' start="{_num(v.start)}"'


def _units_xml(vs: Sequence[Variable], indent: str = "  ") -> str:
    used = sorted({v.unit for v in vs if v.unit})
    if not used:
        return ""
    lines = [f"{indent}<UnitDefinitions>"]
    for name in used:
        exps = dict(UNITS[name])
        factor = exps.pop("factor", None)
        attrs = " ".join(f'{k}="{int(e)}"' for k, e in exps.items())
        if factor is not None:
            attrs += f' factor="{_num(factor)}"'
        lines.append(f"{indent}  <Unit name={quoteattr(name)}><BaseUnit {attrs}/></Unit>")
    lines.append(f"{indent}</UnitDefinitions>")
    return "\n".join(lines) + "\n"


def _log_xml(fmi: int) -> str:
    lines = ["  <LogCategories>"]
    for name, doc in LOG_CATEGORIES:
        lines.append(f"    <Category name={quoteattr(name)} description={quoteattr(doc)}/>")
    lines.append("  </LogCategories>")
    return "\n".join(lines) + "\n"


def _default_experiment(step_size: float, stop_time: float | None) -> str:
    stop = "" if stop_time is None else f' stopTime="{_num(stop_time)}"'
    return f'  <DefaultExperiment startTime="0.0"{stop} stepSize="{_num(step_size)}"/>\n'


def render_fmi2(
    vs: Sequence[Variable],
    model_identifier: str,
    token: str,
    description: str,
    step_size: float = 0.02,
    generation_time: str | None = None,
    stop_time: float | None = None,
) -> str:
    """modelDescription.xml for FMI 2.0 co-simulation."""
    stamp = generation_time or _generation_stamp()
    out = [
        '<?xml version="1.0" encoding="UTF-8"?>',
        f'<fmiModelDescription fmiVersion="2.0" modelName={quoteattr(model_identifier)} guid={quoteattr(token)} '
        f'description={quoteattr(description)} generationTool="fusionkit" generationDateAndTime="{stamp}" '
        f'variableNamingConvention="structured" numberOfEventIndicators="0">',
        f'  <CoSimulation modelIdentifier={quoteattr(model_identifier)} canHandleVariableCommunicationStepSize="true" '
        'canGetAndSetFMUstate="true" canSerializeFMUstate="true" canNotUseMemoryManagementFunctions="false">',
        "    <SourceFiles>",
    ]
    out += [f'      <File name="{f}"/>' for f in SOURCE_FILES]
    out += ["    </SourceFiles>", "  </CoSimulation>"]
    text = "\n".join(out) + "\n" + _units_xml(vs) + _log_xml(2)
    text += _default_experiment(step_size, stop_time) + "  <ModelVariables>\n"
    index = {}
    for i, v in enumerate(vs, start=1):
        index[v.vr] = i
        unit = f" unit={quoteattr(v.unit)}" if v.unit and v.type == "Real" else ""
        text += (
            f'    <!-- index {i} -->\n    <ScalarVariable name={quoteattr(v.name)} valueReference="{v.vr}" '
            f'causality="{v.causality}" variability="{v.variability}" description={quoteattr(v.description)}>'
            f"<{v.type}{unit}{_start_attr(v, 2)}/></ScalarVariable>\n"
        )
    text += "  </ModelVariables>\n  <ModelStructure>\n    <Outputs>\n"
    outputs = [v for v in vs if v.causality == "output"]
    text += "".join(f'      <Unknown index="{index[v.vr]}"/>\n' for v in outputs)
    text += "    </Outputs>\n    <InitialUnknowns>\n"
    text += "".join(f'      <Unknown index="{index[v.vr]}"/>\n' for v in outputs)
    text += "    </InitialUnknowns>\n  </ModelStructure>\n</fmiModelDescription>\n"
    return text


_FMI3_TYPE = {"Real": "Float64", "Integer": "Int32", "Boolean": "Boolean"}


def render_fmi3(
    vs: Sequence[Variable],
    model_identifier: str,
    token: str,
    description: str,
    step_size: float = 0.02,
    generation_time: str | None = None,
    stop_time: float | None = None,
) -> str:
    """modelDescription.xml for FMI 3.0 co-simulation."""
    stamp = generation_time or _generation_stamp()
    text = (
        '<?xml version="1.0" encoding="UTF-8"?>\n'
        f'<fmiModelDescription fmiVersion="3.0" modelName={quoteattr(model_identifier)} '
        f'instantiationToken={quoteattr(token)} description={quoteattr(description)} generationTool="fusionkit" '
        f'generationDateAndTime="{stamp}" variableNamingConvention="structured">\n'
        f'  <CoSimulation modelIdentifier={quoteattr(model_identifier)} canHandleVariableCommunicationStepSize="true" '
        'canGetAndSetFMUState="true" canSerializeFMUState="true" hasEventMode="false" '
        'providesIntermediateUpdate="false" canReturnEarlyAfterIntermediateUpdate="false"/>\n'
    )
    text += _units_xml(vs) + _log_xml(3)
    text += _default_experiment(step_size, stop_time) + "  <ModelVariables>\n"
    for v in vs:
        unit = f" unit={quoteattr(v.unit)}" if v.unit and v.type == "Real" else ""
        text += (
            f'    <{_FMI3_TYPE[v.type]} name={quoteattr(v.name)} valueReference="{v.vr}" '
            f'causality="{v.causality}" variability="{v.variability}" description={quoteattr(v.description)}'
            f"{unit}{_start_attr(v, 3)}/>\n"
        )
    text += "  </ModelVariables>\n  <ModelStructure>\n"
    outputs = [v for v in vs if v.causality == "output"]
    text += "".join(f'    <Output valueReference="{v.vr}"/>\n' for v in outputs)
    text += "".join(f'    <InitialUnknown valueReference="{v.vr}"/>\n' for v in outputs)
    text += "  </ModelStructure>\n</fmiModelDescription>\n"
    return text


def render_build_description(model_identifier: str) -> str:
    """sources/buildDescription.xml (FMI 3.0), so that importers (``fmpy compile``) can rebuild.

    The FMI version switch (FK_FMI_VERSION) is in the rendered fk_variables.h, so no definitions are needed."""
    files = "".join(f'      <SourceFile name="{f}"/>\n' for f in SOURCE_FILES)
    return (
        '<?xml version="1.0" encoding="UTF-8"?>\n<fmiBuildDescription fmiVersion="3.0">\n'
        f"  <BuildConfiguration modelIdentifier={quoteattr(model_identifier)}>\n"
        f'    <SourceFileSet language="C99">\n'
        f"{files}    </SourceFileSet>\n  </BuildConfiguration>\n</fmiBuildDescription>\n"
    )


def c_identifier(name: str) -> str:
    """``soft_iron[1,2]`` -> ``soft_iron_1_2``."""
    return re.sub(r"[^0-9A-Za-z_]", "_", name.replace("]", "")).replace("__", "_").rstrip("_")


def _c_start(v: Variable) -> str:
    if v.start is None:
        return "0"
    if v.type == "Real":
        return "NAN" if math.isnan(v.start) else repr(float(v.start))
    return str(int(v.start))


def _table(vs: Iterable[Variable], macro: str) -> str:
    rows = [f'    X(FK_VR_{c_identifier(v.name)}, {v.kind}, {v.c_ref}, {_c_start(v)}, "{v.name}")' for v in vs]
    return f"#define {macro}(X) \\\n" + " \\\n".join(rows) + "\n" if rows else f"#define {macro}(X)\n"


def render_c_header(
    vs: Sequence[Variable], model_identifier: str, token: str, fmi_version: int, quaternion: bool = False
) -> str:
    """fk_variables.h: identifiers, the value-reference enum and the access tables."""
    enum = ",\n".join(f"    FK_VR_{c_identifier(v.name)} = {v.vr}" for v in vs)
    return (
        "/* Generated by fusionkit.fmu.model_description from fusionkit/fmu/variables.py: do not edit. */\n"
        "#ifndef FK_VARIABLES_H\n#define FK_VARIABLES_H\n\n"
        f'#define FK_MODEL_IDENTIFIER_STRING "{model_identifier}"\n'
        f'#define FK_INSTANTIATION_TOKEN "{token}"\n'
        "#ifndef FK_FMI_VERSION\n"
        f"#define FK_FMI_VERSION {int(fmi_version)}\n"
        "#endif\n"
        f"#define FK_QUATERNION {int(quaternion)}\n\n"
        f"enum fk_value_reference {{\n{enum}\n}};\n#define FK_N_VARIABLES {len(vs)}\n\n"
        "/* X(value reference, access kind, storage lvalue in fk_model_data *d, start, name) */\n"
        + _table([v for v in vs if v.type == "Real"], "FK_REAL_VARIABLES")
        + _table([v for v in vs if v.type == "Integer"], "FK_INTEGER_VARIABLES")
        + _table([v for v in vs if v.type == "Boolean"], "FK_BOOLEAN_VARIABLES")
        + "\n#endif\n"
    )


__all__ = [
    "LOG_CATEGORIES",
    "SOURCE_FILES",
    "c_identifier",
    "render_build_description",
    "render_c_header",
    "render_fmi2",
    "render_fmi3",
]
