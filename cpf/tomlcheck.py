"""Validation primitives for TOML-derived tables (scenario and network sections).

Every check raises :class:`cpf.errors.ScenarioError` whose ``field`` is the dotted path
``where`` of the value and whose message says what was expected and what was found.
A boolean is not a number; non-finite numbers are refused.
"""

from __future__ import annotations

import datetime
import math
from typing import Any

from cpf.errors import ScenarioError


def type_name(value: object) -> str:
    """The TOML name of a value's type (boolean, integer, float, string, array, table...)."""
    if isinstance(value, bool):
        return "boolean"
    if isinstance(value, int):
        return "integer"
    if isinstance(value, float):
        return "float"
    if isinstance(value, str):
        return "string"
    if isinstance(value, list):
        return "array"
    if isinstance(value, dict):
        return "table"
    if isinstance(value, datetime.datetime | datetime.date | datetime.time):
        return "datetime"
    return type(value).__name__


def found(value: object) -> str:
    """``<type> <repr>`` of a value, shortened for one-line messages."""
    text = repr(value)
    if len(text) > 60:
        text = text[:57] + "..."
    return f"{type_name(value)} {text}"


def table(value: object, where: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise ScenarioError(where, f"expected a table, found {found(value)}")
    return value


def number(value: object, where: str) -> float:
    """A finite number (int or float, not bool)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ScenarioError(where, f"expected a number, found {found(value)}")
    x = float(value)
    if not math.isfinite(x):
        raise ScenarioError(where, f"expected a finite number, found {x!r}")
    return x


def positive(value: object, where: str) -> float:
    x = number(value, where)
    if x <= 0.0:
        raise ScenarioError(where, f"expected a number > 0, found {x!r}")
    return x


def nonneg(value: object, where: str) -> float:
    x = number(value, where)
    if x < 0.0:
        raise ScenarioError(where, f"expected a number >= 0, found {x!r}")
    return x


def integer(value: object, where: str, minimum: int | None = None,
            maximum: int | None = None) -> int:
    """An integer (not bool) within the optional bounds."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise ScenarioError(where, f"expected an integer, found {found(value)}")
    if (minimum is not None and value < minimum) or (maximum is not None and value > maximum):
        if maximum is None:
            bounds = f">= {minimum}"
        elif minimum is None:
            bounds = f"<= {maximum}"
        else:
            bounds = f"in [{minimum}, {maximum}]"
        raise ScenarioError(where, f"expected an integer {bounds}, found {value}")
    return value
