"""Errors that teach: each says where (file, line, column, node, field), what is wrong, and what is allowed."""

from __future__ import annotations

import math
from dataclasses import dataclass


class FusionkitError(Exception):
    """Base of every error fusionkit reports to a user (the CLI prints it without a traceback)."""


@dataclass
class Location:
    file: str = "<config>"
    line: int | None = None  # 1-based
    column: int | None = None  # 1-based

    def __str__(self) -> str:
        if self.line is None:
            return self.file
        return f"{self.file}:{self.line}:{self.column or 1}"


class ConfigError(FusionkitError):
    """A graph that cannot be run: malformed YAML, unknown plugin, bad wiring, bad parameter."""

    def __init__(
        self, message: str, location: Location | None = None, node: str | None = None, field: str | None = None
    ) -> None:
        self.location = location or Location()
        self.node = node
        self.field = field
        self.message = message
        where = str(self.location)
        if node:
            where += f": node {node!r}"
        if field:
            where += f", {field}"
        super().__init__(f"{where}: {message}")


class ConfigErrors(ConfigError):
    """Several config errors found in one pass (the validator reports them all, not only the first)."""

    def __init__(self, errors: list[ConfigError]) -> None:
        self.errors = errors
        first = errors[0]
        super().__init__(first.message, first.location, first.node, first.field)
        self.args = ("\n".join(str(e) for e in errors) + f"\n({len(errors)} error{'s' * (len(errors) > 1)})",)

    def __str__(self) -> str:
        return self.args[0]


class PluginError(FusionkitError):
    """A plugin that could not be loaded or registered; names its distribution and entry point."""


class UsageError(FusionkitError):
    """A command line that cannot be carried out as written (bad option value, unusable output path)."""


class DataError(FusionkitError):
    """Input data that cannot be used (unreadable, binary, empty, truncated); names the file and line."""


class SecurityError(FusionkitError):
    """A graph taken from a log that would read or write outside its folder, or run an unknown plugin."""


class NodeRunError(FusionkitError):
    """A node failed while the graph ran; names the node and the time of the window it failed in."""

    def __init__(self, node: str, t: float, cause: BaseException) -> None:
        self.node = node
        self.t = t
        self.cause = cause
        # before the first window (building the node) there is no time to name
        when = f"at t = {t:.3f} s" if math.isfinite(t) else "while starting (before the first window)"
        super().__init__(f"node {node!r} failed {when}: {type(cause).__name__}: {cause}")


# The exit codes of the `fusionkit` command (docs/reliability.md): 0 ok, 1 a run or batch that failed,
# 2 a usage or configuration error, 130 interrupted. Usage-like errors are those found before any data is read.
EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130


def exit_code(exc: BaseException) -> int:
    """The exit code the command line gives for ``exc``."""
    if isinstance(exc, KeyboardInterrupt):
        return EXIT_INTERRUPTED
    if isinstance(exc, (ConfigError, PluginError, UsageError, SecurityError, MissingDependencyError)):
        return EXIT_USAGE
    return EXIT_FAILED


class MissingDependencyError(FusionkitError):
    """An optional dependency that a feature needs is not installed; names the extra that installs it."""
