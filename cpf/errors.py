"""Exception hierarchy: one root, specific subclasses (mcap-style)."""

from __future__ import annotations


class CpfError(Exception):
    """Root of every error raised on purpose by this project."""


class ScenarioError(CpfError):
    """A scenario file is invalid; ``field`` names the offending entry (dotted path)."""

    def __init__(self, field: str, message: str) -> None:
        self.field = field
        self.message = message
        super().__init__(f"{field}: {message}")


class GraphError(CpfError):
    """A communication graph is malformed (bad edge syntax, unknown vertex, ...)."""


class NoGloballyReachableVertex(GraphError):
    """Theorem 2's premise fails: the digraph has no globally reachable vertex."""


class GainDesignError(CpfError):
    """The gain-selection optimisation failed."""


class MessageError(CpfError):
    """A wire message failed validation; ``reason`` is a short machine-readable tag."""

    def __init__(self, reason: str, detail: str) -> None:
        self.reason = reason
        self.detail = detail
        super().__init__(f"{reason}: {detail}")


class TraceError(CpfError):
    """An MCAP trace cannot be written or read."""


class CausalityError(CpfError):
    """An agent was asked to apply an event before its current time."""
