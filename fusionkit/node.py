"""What a plugin provides: node classes with a declared parameter schema and typed ports.

A plugin kind is a class deriving from :class:`Source`, :class:`Calibrator`, :class:`Estimator` or
:class:`Sink`. The class declares, as class attributes, its registered ``name``, a one-line ``summary``,
its parameters (:class:`Param`: type, canonical unit, default, range) and its input and output ports
(:class:`Port`: record-type names). The graph validator, ``fusionkit plugins NAME`` and the docs all read
this one schema.

The runtime drives nodes in time windows ``[t_start, t_end)``. A source's :meth:`Source.read` returns
every record it has with ``t < t_end`` not yet returned. A processing node's :meth:`Processor.process`
receives, for each connected input port, all records of the window, and returns its outputs for the same
window: records stamped before the window's start are refused (they would make results depend on the
chunk size), so a node that needs a calibration window emits nothing, or records flagged invalid, until
it has it. Nodes carry their state across calls, so the result of a run does not depend on the window
length; :func:`fusionkit.records.merge_order` gives the time order across ports.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import AbstractSet, Any, ClassVar, Mapping, Sequence

import numpy as np

from .records import Chunk, RecordType
from .timebase import TimeOrigin

REQUIRED = object()
"""Sentinel default of a parameter that the config must give."""

PARAM_TYPES = ("float", "int", "bool", "str", "floats", "path", "mapping")


@dataclass(frozen=True)
class Param:
    """One parameter of a plugin.

    type: one of "float", "int", "bool", "str", "floats" (a list of numbers), "path" (a file path,
    resolved against the config's folder), "mapping" (a free-form dict, checked by the plugin).
    unit: the canonical unit of a "float" or "floats" value; a config may write "<number> <unit>".
    minimum, maximum: inclusive range of a number (each element of "floats").
    choices: the allowed values of a "str".
    length: the required length of a "floats" (None: any).
    allow_inf: whether +-inf is a meaningful value of a number; without it only finite numbers pass, so an
    open range (no maximum) means "any finite value".
    io: for a "path": "read" (the file must exist when the graph is validated), "write" (the node writes
    it) or "" (unknown). ``fusionkit rerun`` refuses graphs from logs whose paths leave the new log's folder.
    """

    name: str
    type: str
    default: Any = REQUIRED
    unit: str = ""
    minimum: float | None = None
    maximum: float | None = None
    choices: tuple[Any, ...] | None = None
    length: int | None = None
    doc: str = ""
    nullable: bool = False
    allow_inf: bool = False
    io: str = ""

    def __post_init__(self) -> None:
        if self.type not in PARAM_TYPES:
            raise ValueError(f"parameter {self.name!r}: type {self.type!r} is not one of {PARAM_TYPES}")

    @property
    def required(self) -> bool:
        return self.default is REQUIRED

    def describe_range(self) -> str:
        if self.choices is not None:
            return "one of " + ", ".join(map(str, self.choices))
        # finite numbers only unless allow_inf: an open end reads "(-inf" / "inf)"
        lo = ("[-inf" if self.allow_inf else "(-inf") if self.minimum is None else f"[{self.minimum:g}"
        hi = ("inf]" if self.allow_inf else "inf)") if self.maximum is None else f"{self.maximum:g}]"
        return "" if self.minimum is None and self.maximum is None else f"{lo}, {hi}"


@dataclass(frozen=True)
class Port:
    """An input or output port. ``types``: the record-type names it takes (inputs) or gives (outputs, one)."""

    name: str
    types: tuple[str, ...] | str  # one name may be given alone; stored as a tuple
    required: bool = True
    doc: str = ""

    def __post_init__(self) -> None:
        if isinstance(self.types, str):
            object.__setattr__(self, "types", (self.types,))


@dataclass
class NodeContext:
    """What the runtime gives a node: its name, counters for the run summary, warnings, the config's folder,
    and which of its outputs the run reads.

    ``consumed``: the output ports whose values somebody reads in this run (wired to another node, logged or
    tapped); None, the default, means all of them. A node may skip computing the values of a port not in it,
    but it still returns that port's records with their true times, the values being :func:`uncomputed`
    (so the run summary's record counts and the node's counters stay what a full run reports).
    """

    name: str
    base_dir: str = "."
    counters: dict[str, int] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    max_warnings: int = 20
    consumed: frozenset[str] | None = None

    def wants(self, port: str) -> bool:
        """Whether anything in this run reads the values of output ``port`` (see ``consumed``)."""
        return self.consumed is None or port in self.consumed

    def count(self, key: str, n: int = 1) -> None:
        """Add ``n`` to the counter ``key`` (for example "nan_dropped"); counters appear in the summary and log."""
        if n:
            self.counters[key] = self.counters.get(key, 0) + int(n)

    def warn(self, message: str, t: float | None = None) -> None:
        """Record a warning (the first ``max_warnings`` are kept verbatim, the rest are counted)."""
        text = f"t={t:.3f} s: {message}" if t is not None and math.isfinite(t) else message
        if len(self.warnings) < self.max_warnings:
            self.warnings.append(text)
        self.count("warnings")


def uncomputed(n: int, width: int) -> np.ndarray:
    """Values (n, width) of records nobody reads (see :attr:`NodeContext.consumed`): NaN, read-only, no memory."""
    return np.broadcast_to(_NAN, (n, width))


_NAN = np.float64(np.nan)


class Node:
    """Common base of every plugin kind. Subclasses set the class attributes below."""

    kind: ClassVar[str] = ""
    name: ClassVar[str] = ""
    summary: ClassVar[str] = ""
    params: ClassVar[Sequence[Param]] = ()
    inputs: ClassVar[Sequence[Port]] = ()
    outputs: ClassVar[Sequence[Port]] = ()
    record_types: ClassVar[Sequence[RecordType]] = ()
    """Record types of the outputs, where they are not built-in ones (diagnostics, gains)."""

    def __init__(self, params: Mapping[str, Any], ctx: NodeContext) -> None:
        """``params`` has been validated against :attr:`params` and converted to canonical units."""
        self.p = dict(params)
        self.ctx = ctx

    @classmethod
    def check_config(
        cls, params: Mapping[str, Any], connected_inputs: AbstractSet[str], given_params: AbstractSet[str]
    ) -> list[tuple[str, str]]:
        """Checks across parameters and ports that the per-parameter schema cannot express; run by
        ``fusionkit validate`` (and before every run) once each parameter has passed its own checks.

        params: every parameter, canonical units, defaults filled in; connected_inputs: the input ports
        the config wires; given_params: the parameters the config writes (not defaulted).
        Returns ``(field, message)`` pairs, ``field`` being ``"params.NAME"`` or ``"inputs.PORT"`` (the
        error then points at that key's file and line) or ``""`` (at the node). Empty: nothing wrong.
        """
        return []

    @classmethod
    def output_ports(cls, params: Mapping[str, Any]) -> Sequence[Port]:
        """The output ports a node with these parameters gives (default: all of :attr:`outputs`); a wire
        from any other declared output is refused at validate time."""
        return cls.outputs

    def state_metadata(self) -> dict[str, Any]:
        """Fitted or learnt values worth storing in the log (calibration coefficients); JSON-serialisable."""
        return {}


class Source(Node):
    kind = "source"

    def start_time(self) -> float:
        """The time of the source's first record, s (the runtime starts its windows there)."""
        raise NotImplementedError

    def end_time(self) -> float:
        """The time of its last record, s, or math.inf for an open-ended stream (for progress display)."""
        return math.inf

    def read(self, t_end: float) -> dict[str, Chunk]:
        """Every record with ``t < t_end`` not returned yet, per output port. An exhausted source returns empty chunks."""
        raise NotImplementedError

    @property
    def exhausted(self) -> bool:
        raise NotImplementedError

    def next_time(self) -> float | None:
        """The time of the next record ``read`` would return (math.inf when none is left), or None if unknown.

        The runtime asks it after a window in which no source had a record, and jumps over the windows
        before the earliest answer instead of stepping through them one by one (a recording with a
        stamp far ahead of the others, a long pause). None (the default, and a live source's answer): every
        window is stepped.
        """
        return None

    def time_origin(self) -> TimeOrigin | None:
        """The UTC time of this source's ``t = 0 s`` where the recording knows it, else None.

        The stage logger writes log times as ``origin + t`` (see :mod:`fusionkit.timebase`); a source
        that returns None is logged from the documented default epoch.
        """
        return None


class Processor(Node):
    """A node that consumes streams: a calibrator, an estimator or a sink."""

    def process(self, inputs: Mapping[str, Chunk], t_end: float) -> dict[str, Chunk]:
        """Consume this window's records (every connected input port is present, possibly empty).

        Returns output chunks for this window (ports may be omitted when there is nothing to give).
        """
        raise NotImplementedError

    def finish(self) -> dict[str, Chunk]:
        """Called once after the last window; returns any final records (stamped in the last window).

        Final records are records like any other: counted, logged, tapped and passed downstream, where
        each node processes its inputs' final records (one more :meth:`process` call) before its own
        ``finish``.
        """
        return {}


class Calibrator(Processor):
    kind = "calibrator"


class Estimator(Processor):
    kind = "estimator"


class Sink(Processor):
    kind = "sink"

    def close(self) -> None:
        """Release files; called once, also when the run fails."""


def default_params(cls: type[Node], **overrides: Any) -> dict[str, Any]:
    """Every parameter of the plugin class ``cls`` at its default, with ``overrides`` (for tests and scripts).

    The values are not checked or unit-converted (:func:`fusionkit.graph.check_param` does that for configs);
    a required parameter without an override stays the :data:`REQUIRED` sentinel.
    """
    out = {p.name: p.default for p in cls.params}
    unknown = set(overrides) - set(out)
    if unknown:
        raise KeyError(f"{cls.name}: unknown params {sorted(unknown)}; known: {sorted(out)}")
    out.update(overrides)
    return out


KINDS = ("source", "calibrator", "estimator", "sink")
BASES: dict[str, type[Node]] = {"source": Source, "calibrator": Calibrator, "estimator": Estimator, "sink": Sink}
