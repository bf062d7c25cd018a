"""Validation primitives for TOML-derived tables (scenario and network sections).

Every check raises :class:`cpf.errors.ScenarioError` whose ``field`` is the dotted path
``where`` of the value and whose message says what was expected and what was found.
A boolean is not a number; non-finite numbers are refused; integers are TOML's 64-bit
signed integers (tomllib itself accepts any size: a 400-digit integer is refused here,
with a message, at a cost that does not grow with its size).

:func:`show` and :func:`found` format any value read from TOML in a bounded, one-line
form, whatever its size or depth (huge integers, long strings, deep tables).
"""

from __future__ import annotations

import datetime
import difflib
import math
import reprlib
from typing import Any

from cpf.errors import ScenarioError

INT64_MIN = -(2**63)
INT64_MAX = 2**63 - 1
"""TOML integers are 64-bit signed; :func:`integer` refuses anything outside."""

_BIG_BITS = 100  # integers of more bits are shown by their number of digits


def _int_text(x: int) -> str:
    if x.bit_length() <= _BIG_BITS:
        return str(x)
    digits = int(x.bit_length() * math.log10(2)) + 1  # within one of the true count
    return f"{'-' if x < 0 else ''}<integer of about {digits} digits>"


class _ShortRepr(reprlib.Repr):
    def repr_int(self, x: int, level: int) -> str:
        return _int_text(x)


_SHORT = _ShortRepr()
_SHORT.maxlevel = 3
_SHORT.maxstring = 50
_SHORT.maxother = 50
_SHORT.maxlist = 5
_SHORT.maxdict = 5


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


def show(value: object) -> str:
    """A short one-line repr of a value (at most about 60 characters, any size or depth)."""
    if isinstance(value, int) and not isinstance(value, bool):
        return _int_text(value)
    try:
        text = _SHORT.repr(value)
    except (RecursionError, ValueError):  # pragma: no cover - reprlib bounds the depth
        text = f"<{type_name(value)}>"
    if len(text) > 60:
        text = text[:57] + "..."
    return text


def found(value: object) -> str:
    """``<type> <repr>`` of a value, shortened for one-line messages."""
    return f"{type_name(value)} {show(value)}"


def table(value: object, where: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise ScenarioError(where, f"expected a table, found {found(value)}")
    return value


def number(value: object, where: str) -> float:
    """A finite number (int or float, not bool)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ScenarioError(where, f"expected a number, found {found(value)}")
    try:
        x = float(value)
    except OverflowError:  # an integer beyond the float range
        raise ScenarioError(where, f"expected a finite number, found {found(value)}") from None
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
    """An integer (not bool) within the optional bounds and within TOML's 64 bits."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise ScenarioError(where, f"expected an integer, found {found(value)}")
    lo = INT64_MIN if minimum is None else minimum
    hi = INT64_MAX if maximum is None else maximum
    if not lo <= value <= hi:
        if minimum is not None and maximum is not None:
            bounds = f"in [{minimum}, {maximum}]"
        elif value < lo:
            bounds = f">= {lo}"
        else:
            bounds = f"<= {hi}" if maximum is not None else f"<= {hi} (a 64-bit TOML integer)"
        raise ScenarioError(where, f"expected an integer {bounds}, found {show(value)}")
    return value


def at_most(value: int, where: str, maximum: int) -> int:
    """``value`` unless it exceeds ``maximum`` (an upper bound checked after :func:`integer`)."""
    if value > maximum:
        raise ScenarioError(where, f"expected an integer <= {maximum}, found {show(value)}")
    return value


def did_you_mean(key: object, allowed: tuple[str, ...]) -> str:
    """``"; did you mean 'heading_deg'?"`` when ``key`` is close to an allowed key (a typo,
    a missing ``_deg``), else ``""``."""
    if not isinstance(key, str) or len(key) > 100:
        return ""
    close = difflib.get_close_matches(key, allowed, n=1, cutoff=0.6)
    if not close:
        low = key.lower()
        close = [a for a in allowed if a.lower() == low or a.lower().startswith(low + "_")]
    return f"; did you mean {close[0]!r}?" if close else ""
