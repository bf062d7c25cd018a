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


class ModelError(CpfError):
    """A vehicle model is invalid (M not symmetric positive definite, bad parameter, ...)."""


class UnknownPresetError(ModelError):
    """A named vehicle preset does not exist; ``valid`` lists the known names."""

    def __init__(self, name: str, valid: tuple[str, ...]) -> None:
        self.name = name
        self.valid = valid
        super().__init__(f"unknown vehicle preset {name!r}; valid presets: {', '.join(valid)}")


class PathError(CpfError):
    """A path, path segment or path reparameterization is invalid."""


class PathDiscontinuityError(PathError):
    """Consecutive path segments do not meet; ``joint`` is the index of the later segment."""

    def __init__(self, joint: int, gap: float) -> None:
        self.joint = joint
        self.gap = gap
        super().__init__(
            f"path is discontinuous at joint {joint} (between segments {joint - 1} and {joint}):"
            f" gap {gap:.3e} m exceeds 1e-9 m"
        )


class ControlParameterError(CpfError):
    """A control-law parameter (gain, ...) is invalid."""


class CoordinationParameterError(ControlParameterError):
    """A coordination parameter is out of range (h <= 0, k_ci <= 0 where d_i > 0, k_max <= 0,
    wrong length, not finite); ``name`` names the parameter."""

    def __init__(self, name: str, message: str) -> None:
        self.name = name
        self.message = message
        super().__init__(f"{name}: {message}")


class DivergenceError(CpfError):
    """A simulated state became non-finite (unstable integration or configuration)."""
