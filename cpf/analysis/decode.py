"""Bulk extraction of JSON fields into numpy columns.

Decoding every message with ``json.loads`` builds a dict per message and parses
every number, although the analysis needs a handful of fields.  Here the
payloads of one message kind are joined into one byte string and each needed
field is pulled out of it with one compiled regular expression, in three tiers:

1. *block*: one pattern that captures a run of consecutive fields in the order
   :mod:`cpf.messages` writes them (``"xi":..,"chi":..,"phi":..`` in a state);
2. *fields*: one pattern per field (any key order, any whitespace);
3. *json*: ``json.loads`` per message with type checks; messages that fail are
   counted by reason and left out.

A tier is accepted only if every pattern matched exactly once per message (values
must end at a delimiter), every captured number is valid JSON (:func:`_json_numbers`)
and a deterministic sample of messages (first, last and evenly spaced ones, up to
:data:`VERIFY_SAMPLE`) decoded with ``json.loads`` gives identical values; otherwise
the next tier runs.  Values are compared exactly (a float parsed from its JSON text
by ``float`` and by ``json`` is the same double).  For the state messages of a trace
the blocks are searched in the decompressed chunks themselves (no slicing), where
each chunk must yield exactly as many matches as it holds selected messages.
"""

from __future__ import annotations

import contextlib
import enum
import functools
import gc
import json
import math
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

VERIFY_SAMPLE = 33
SMALL = 48  # at most this many messages: straight to json

_INT = rb"-?(?:0|[1-9][0-9]*)"
_BOOL = rb"true|false"
_OPT_STR = rb'null|"[^"\\]*"'


class FieldType(enum.Enum):
    """JSON type of a field and its column dtype."""

    FLOAT = "float"  # number -> float64
    OPT_FLOAT = "opt_float"  # number or null -> float64, null = nan
    INT = "int"  # integer -> int64
    BOOL = "bool"  # true/false -> bool
    OPT_STR = "opt_str"  # string or null -> object array of str | None


# Number capture patterns are loose (a character class is several times faster for the
# regex engine than the number grammar): float() then rejects most malformed values and
# :func:`_json_numbers` the few spellings float() accepts but JSON does not.
_LOOSE_NUM = rb"-?[0-9][-+0-9.eE]*|NaN|-?Infinity"
_VALUE = {
    FieldType.FLOAT: _LOOSE_NUM,
    FieldType.OPT_FLOAT: _LOOSE_NUM + rb"|null",
    FieldType.INT: _INT,
    FieldType.BOOL: _BOOL,
    FieldType.OPT_STR: _OPT_STR,
}
_END = rb"(?=\s*[,}\]])"  # a value ends at a delimiter (so "012" is not read as 0)
_LEADING_ZERO = re.compile(rb"\n-?0[0-9]")


def _json_numbers(col: Sequence[bytes]) -> bool:
    """False if a value is one float() accepts but JSON does not.

    The capture ``-?[0-9][-+0-9.eE]*`` starts with a digit, and float() rejects a sign
    or dot out of place (``1+2``, ``1.2.3``, ``1e``); what remains is a dot not followed
    by a digit (``1.``, ``1.e5``) and a leading zero before a digit (``01``).
    """
    if not col:
        return True
    j = b"\n" + b"\n".join(col) + b"\n"
    if b".\n" in j or b".e" in j or b".E" in j:
        return False
    return _LEADING_ZERO.search(j) is None


@dataclass(frozen=True)
class Field:
    """A column to extract.

    Attributes:
        name: column name.
        key: JSON key at the top level of the message.
        type: value type (for an element, the element's type; a null array gives nan).
        element: index into an array value (``"eta": [x, y, psi]``), or None for a scalar.
    """

    name: str
    key: str
    type: FieldType
    element: int | None = None


@dataclass(frozen=True)
class Block:
    """A run of consecutive fields in their canonical order, captured by one pattern.

    ``layout`` lists the keys in order; keys in ``skip`` are matched but not captured.
    """

    layout: tuple[str, ...]
    skip: frozenset[str] = frozenset()


@dataclass
class Decoded:
    """Columns of the messages that decoded.

    Attributes:
        columns: name -> array, one entry per kept message.
        kept: indices (into the input list) of the messages that decoded, ascending.
        rejected: reason -> count of messages left out.
        tier: "block", "fields" or "json" (how the columns were obtained).
    """

    columns: dict[str, np.ndarray]
    kept: NDArray[np.intp]
    rejected: dict[str, int] = field(default_factory=dict)
    tier: str = "json"


def _pattern(f: Field) -> bytes:
    key = re.escape(f.key.encode())
    if f.element is None:
        return b'"' + key + rb'"\s*:\s*(' + _VALUE[f.type] + b")" + _END
    # "eta": null  or  "eta": [a, b, c]: capture element f.element (empty when null).
    pre = rb"\s*,\s*".join([rb"(?:" + _LOOSE_NUM + rb")"] * f.element)
    sep = rb"\s*,\s*" if f.element else b""
    return b'"' + key + rb'"\s*:\s*(?:null|\[\s*' + pre + sep + rb"(" + _LOOSE_NUM + rb"))"


def _block_pattern(block: Block, fields: dict[str, Field]) -> bytes:
    parts = []
    for k in block.layout:
        val = _VALUE[fields[k].type] if k in fields else _VALUE[FieldType.OPT_FLOAT]
        if k in block.skip:
            parts.append(b'"' + re.escape(k.encode()) + b'":(?:' + val + b")")
        else:
            parts.append(b'"' + re.escape(k.encode()) + b'":(' + val + b")")
    return b",".join(parts)


@functools.lru_cache(maxsize=128)
def _compile(p: bytes) -> re.Pattern[bytes]:
    return re.compile(p)


def _to_float(col: Sequence[bytes]) -> NDArray[np.float64] | None:
    """Floats of the captured values (null and an empty capture give nan); None if one
    is not a number (``1e``, ``--1``: the tier fails)."""
    try:
        return np.array(list(map(float, col)), dtype=np.float64)
    except ValueError:
        pass
    try:
        return np.array(
            [math.nan if (x == b"null" or x == b"") else float(x) for x in col], dtype=np.float64
        )
    except ValueError:
        return None


def _convert(col: Sequence[bytes], t: FieldType) -> np.ndarray | None:
    """The column of captured values as an array, or None when a value does not convert."""
    if t is FieldType.FLOAT or t is FieldType.OPT_FLOAT:
        if not _json_numbers(col):
            return None
        return _to_float(col)
    if t is FieldType.INT:
        return np.array(list(map(int, col)), dtype=np.int64)
    if t is FieldType.BOOL:
        return np.array([x == b"true" for x in col], dtype=bool)
    # the pattern admits no backslash, so the JSON string is its bytes between the quotes
    return np.array([None if x == b"null" else x[1:-1].decode() for x in col], dtype=object)


def _json_value(obj: Any, f: Field) -> Any:
    """The value of ``f`` in a decoded message, or raise KeyError/TypeError."""
    v = obj[f.key]
    if f.element is not None:
        if v is None:
            return math.nan
        if not isinstance(v, list) or len(v) <= f.element:
            raise TypeError(f"{f.key} is not an array")
        v = v[f.element]
        t = FieldType.FLOAT
    else:
        t = f.type
    if t is FieldType.FLOAT or t is FieldType.OPT_FLOAT:
        if v is None and t is FieldType.OPT_FLOAT:
            return math.nan
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise TypeError(f"{f.key} is not a number")
        return float(v)
    if t is FieldType.INT:
        if isinstance(v, bool) or not isinstance(v, int):
            raise TypeError(f"{f.key} is not an integer")
        return v
    if t is FieldType.BOOL:
        if not isinstance(v, bool):
            raise TypeError(f"{f.key} is not a boolean")
        return v
    if v is not None and not isinstance(v, str):
        raise TypeError(f"{f.key} is not a string")
    return v


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (math.isnan(a) and math.isnan(b))
    return bool(a == b)


def _sample(n: int) -> list[int]:
    if n <= VERIFY_SAMPLE:
        return list(range(n))
    return sorted(set(np.linspace(0, n - 1, VERIFY_SAMPLE).astype(int).tolist()))


def _verify(
    payloads: Sequence[bytes], fields: Sequence[Field], cols: dict[str, np.ndarray]
) -> bool:
    for i in _sample(len(payloads)):
        try:
            obj = json.loads(payloads[i])
            for f in fields:
                got = cols[f.name][i]
                want = _json_value(obj, f)
                got = got.item() if isinstance(got, np.generic) else got
                if not _same(got, want):
                    return False
        except (ValueError, KeyError, TypeError, IndexError):
            return False
    return True


def _by_json(payloads: Sequence[bytes], fields: Sequence[Field]) -> Decoded:
    rows: list[list[Any]] = []
    kept: list[int] = []
    rejected: dict[str, int] = {}
    try:
        objs: list[Any] = json.loads(b"[" + b",".join(payloads) + b"]")
        if len(objs) != len(payloads):
            raise ValueError("count")
    except (ValueError, UnicodeDecodeError):
        objs = []
        for p in payloads:
            try:
                objs.append(json.loads(p))
            except (ValueError, UnicodeDecodeError):
                objs.append(_BAD_JSON)
    for i, obj in enumerate(objs):
        if obj is _BAD_JSON:
            rejected["json"] = rejected.get("json", 0) + 1
            continue
        if not isinstance(obj, dict):
            rejected["type"] = rejected.get("type", 0) + 1
            continue
        try:
            rows.append([_json_value(obj, f) for f in fields])
        except KeyError:
            rejected["missing"] = rejected.get("missing", 0) + 1
            continue
        except TypeError:
            rejected["type"] = rejected.get("type", 0) + 1
            continue
        kept.append(i)
    cols: dict[str, np.ndarray] = {}
    for k, f in enumerate(fields):
        vals = [r[k] for r in rows]
        t = FieldType.FLOAT if f.element is not None else f.type
        if t is FieldType.FLOAT or t is FieldType.OPT_FLOAT:
            cols[f.name] = np.array(vals, dtype=np.float64).reshape(len(vals))
        elif t is FieldType.INT:
            cols[f.name] = np.array(vals, dtype=np.int64).reshape(len(vals))
        elif t is FieldType.BOOL:
            cols[f.name] = np.array(vals, dtype=bool).reshape(len(vals))
        else:
            cols[f.name] = np.array(vals, dtype=object).reshape(len(vals))
    return Decoded(cols, np.asarray(kept, dtype=np.intp), rejected, "json")


_BAD_JSON = object()


class _Source:
    """Where patterns are searched: one joined blob, or the chunk buffers themselves.

    ``buffers`` mode is used for a message kind whose block pattern can only match inside
    messages of that kind (``exclusive``): each buffer is searched as it is and must yield
    exactly as many matches as it holds selected messages, in file order.  That skips
    slicing and joining the payloads.
    """

    def __init__(
        self,
        payloads: Sequence[bytes],
        buffers: Sequence[tuple[bytes, int]] | None = None,
    ) -> None:
        self.payloads = payloads
        self.buffers = buffers
        self._blob: bytes | None = None

    @property
    def blob(self) -> bytes:
        if self._blob is None:
            self._blob = b"\n".join(self.payloads)
        return self._blob

    def findall(self, pattern: bytes, in_buffers: bool) -> list[Any] | None:
        rx = _compile(pattern)
        n = len(self.payloads)
        if in_buffers and self.buffers is not None:
            out: list[Any] = []
            for buf, count in self.buffers:
                found = rx.findall(buf)
                if len(found) != count:
                    return None
                out.extend(found)
            return out if len(out) == n else None
        found = rx.findall(self.blob)
        return found if len(found) == n else None


def decode_fields(
    payloads: Sequence[bytes],
    fields: Sequence[Field],
    blocks: Sequence[Block] = (),
    *,
    buffers: Sequence[tuple[bytes, int]] | None = None,
) -> Decoded:
    """Extract ``fields`` from JSON ``payloads`` (see the module docstring for the tiers).

    Args:
        payloads: one JSON message each (a sequence; only indexed for the verification
            sample when ``buffers`` is given, so it may be lazy).
        fields: the columns to extract.
        blocks: canonical runs of fields, tried first.
        buffers: optional ``(buffer, count)`` pairs holding exactly these messages, in
            order, where the blocks' patterns match nothing else (see :class:`_Source`).
    """
    n = len(payloads)
    if n <= SMALL:
        return _by_json(payloads, fields)
    with _gc_paused():
        return _decode(payloads, fields, blocks, buffers)


@contextlib.contextmanager
def _gc_paused() -> Iterator[None]:
    """Pause the cyclic garbage collector while bulk-creating acyclic objects.

    The tiers create several objects per message (bytes, tuples, floats), none in a
    reference cycle; each generation-0 collection would traverse all the survivors, which
    costs ~15 % of the decoding of a large trace.  The previous state is restored.
    """
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


def _decode(
    payloads: Sequence[bytes],
    fields: Sequence[Field],
    blocks: Sequence[Block],
    buffers: Sequence[tuple[bytes, int]] | None,
) -> Decoded:
    n = len(payloads)
    src = _Source(payloads, buffers)
    by_key = {f.key: f for f in fields if f.element is None}
    # tier 1: blocks (in the buffers when allowed), remaining fields by pattern
    cols: dict[str, np.ndarray] | None = {}
    used_block = False
    for b in blocks:
        assert cols is not None
        if not all(k in by_key or k in b.skip for k in b.layout):
            continue
        found = src.findall(_block_pattern(b, by_key), in_buffers=True)
        if found is None:
            cols = None
            break
        used_block = True
        names = [k for k in b.layout if k not in b.skip]
        columns = [found] if len(names) == 1 else list(zip(*found, strict=True))
        for j, k in enumerate(names):
            f = by_key[k]
            col = columns[j]
            arr = _convert(col, f.type)
            if arr is None:
                cols = None
                break
            cols[f.name] = arr
        if cols is None:
            break
    if cols is not None and used_block:
        got = _fields_tier(src, [f for f in fields if f.name not in cols])
        if got is not None:
            cols.update(got)
            if _verify(payloads, fields, cols):
                return Decoded(cols, np.arange(n, dtype=np.intp), {}, "block")
    # tier 2: one pattern per field
    got = _fields_tier(src, fields)
    if got is not None and _verify(payloads, fields, got):
        return Decoded(got, np.arange(n, dtype=np.intp), {}, "fields")
    # tier 3
    return _by_json(list(payloads), fields)


def _fields_tier(src: _Source, fields: Sequence[Field]) -> dict[str, np.ndarray] | None:
    cols: dict[str, np.ndarray] = {}
    for f in fields:
        found = src.findall(_pattern(f), in_buffers=False)
        if found is None:
            return None
        t = FieldType.OPT_FLOAT if f.element is not None else f.type
        arr = _convert(found, t)
        if arr is None:
            return None
        cols[f.name] = arr
    return cols
