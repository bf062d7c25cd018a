"""Sweep files (TOML, schema 1): a base scenario, overrides, axes and replicates.

::

    schema = 1
    base = "../scenarios/paper.toml"   # a scenario, relative to this file
    replicates = 3                     # seeds: the point's seed + 0, 1, 2
    description = "..."                # optional
    [set]                              # fixed overrides, by dotted scenario path
    "network.loss.model" = "bernoulli"
    [[axes]]                           # the grid is the product of the axes
    field = "network.loss.p"
    values = [0.0, 0.2, 0.4]
    [[axes]]                           # a zipped axis: several fields move together
    fields = ["coordination.law", "coordination.event.delta0"]
    values = [["periodic", 0.01], ["event", 0.01], ["event", 0.1]]

A dotted path names an entry of the scenario TOML exactly as the scenario loader's
errors do (``time.h``, ``topology.family``, ``vehicles[2].heading_deg``, list indices
0-based): a missing table on the way is created, a list index must exist.  Every
scenario field can be set or swept (numbers, strings, arrays, tables), except
``seed`` on an axis (the replicates set it: seed = the point's seed + replicate).

The points are the product of the axes in file order (the first axis varies
slowest), each run ``replicates`` times.  :func:`plan_points` expands every (point,
replicate), writes it as scenario TOML and hands it to
:func:`cpf.scenario.parse_scenario`: the scenario's own validation, nothing
duplicated here.  An invalid point is refused before anything runs with a
:class:`SweepError` naming the point and the scenario field.

No input, however malformed, makes :func:`load_sweep` raise anything but
:class:`SweepError` (a :class:`cpf.errors.ScenarioError`, ``field`` the dotted path of
the sweep file's entry, ``axes[1].values[2]``; or the scenario's field prefixed by
the point).
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cpf.errors import ScenarioError
from cpf.scenario import MAX_FILE_BYTES, Scenario, load_scenario, parse_scenario
from cpf.tomlcheck import found, integer, show, table

SWEEP_SCHEMA = 1
"""The only sweep schema version accepted."""

MAX_RUNS = 100_000
"""Most runs (points x replicates) in one sweep."""

MAX_REPLICATES = 10_000

_SEGMENT_RE = re.compile(r"([A-Za-z0-9_-]+)((?:\[[0-9]+\])*)")
_INDEX_RE = re.compile(r"\[([0-9]+)\]")


class SweepError(ScenarioError):
    """A sweep file (or one of its points) is invalid; ``field`` names the entry."""


# --------------------------------------------------------------------------- data


@dataclass(frozen=True)
class Axis:
    """One axis of the grid: ``fields`` (dotted scenario paths; several for a zipped
    axis) and ``values`` (one tuple per grid step, one entry per field)."""

    fields: tuple[str, ...]
    values: tuple[tuple[Any, ...], ...]


@dataclass(frozen=True)
class SweepSpec:
    """A validated sweep file.

    Attributes:
        source: path of the sweep file.
        base_path: the base scenario (absolute).
        base_doc: the base scenario's TOML document.
        replicates: runs per point (seeds base + 0 .. replicates - 1).
        overrides: the ``[set]`` table as (dotted path, value) in file order.
        axes: the grid's axes in file order.
        description: free text.
        text: the sweep file's text.
    """

    source: str
    base_path: str
    base_doc: Mapping[str, Any]
    replicates: int
    overrides: tuple[tuple[str, Any], ...]
    axes: tuple[Axis, ...]
    description: str
    text: str

    @property
    def axis_fields(self) -> tuple[str, ...]:
        """Every swept field in axis order (the results' first columns)."""
        return tuple(f for ax in self.axes for f in ax.fields)

    @property
    def n_points(self) -> int:
        return math.prod(len(ax.values) for ax in self.axes)


@dataclass(frozen=True)
class RunPoint:
    """One run of the sweep: a validated scenario and where it sits in the grid.

    Attributes:
        index: position in the results (points in grid order, replicates inside).
        point: grid point index.  replicate: 0 .. replicates - 1.  seed: its seed.
        values: (field, value) of every axis at this point.
        text: the run's scenario as TOML (what the worker parses again).
        scenario: the validated scenario.
        run_id: a digest of (point, replicate, text): the key of its row when resuming.
    """

    index: int
    point: int
    replicate: int
    seed: int
    values: tuple[tuple[str, Any], ...]
    text: str
    scenario: Scenario
    run_id: str

    def label(self) -> str:
        """``point 3 (time.h = 5.0, ...) replicate 1``: how errors and logs name the run."""
        return run_label(self.point, self.values, self.replicate)


def run_label(point: int, values: Sequence[tuple[str, Any]], replicate: int) -> str:
    """The name of a run in messages (see :meth:`RunPoint.label`)."""
    vals = ", ".join(f"{f} = {show(v)}" for f, v in values)
    return f"point {point} ({vals}) replicate {replicate}" if vals else (
        f"replicate {replicate}")


# --------------------------------------------------------------------------- dotted paths


def parse_dotted(path: str, where: str) -> tuple[str | int, ...]:
    """``"vehicles[2].heading_deg"`` -> ``("vehicles", 2, "heading_deg")``."""
    if not isinstance(path, str) or not path:
        raise SweepError(where, f"expected a dotted scenario path, found {found(path)}")
    steps: list[str | int] = []
    for seg in path.split("."):
        m = _SEGMENT_RE.fullmatch(seg)
        if m is None:
            raise SweepError(
                where, f"expected a dotted path of names [A-Za-z0-9_-]+ with optional [index], "
                f"found {show(path)}"
            )
        steps.append(m.group(1))
        steps.extend(int(k) for k in _INDEX_RE.findall(m.group(2)))
    return tuple(steps)


def set_dotted(doc: dict[str, Any], path: str, value: Any, where: str) -> None:
    """Set ``doc[path] = value`` (``path`` dotted); tables on the way are created."""
    steps = parse_dotted(path, where)
    cur: Any = doc
    walked = ""
    for k, step in enumerate(steps):
        last = k == len(steps) - 1
        nxt = None if last else steps[k + 1]
        if isinstance(step, int):
            if not isinstance(cur, list):
                raise SweepError(where, f"{walked} is {found(cur)}, not an array: cannot index "
                                 f"it in {path!r}")
            if step >= len(cur):
                raise SweepError(where, f"{walked} has {len(cur)} entries: no index {step} "
                                 f"in {path!r}")
            walked += f"[{step}]"
            if last:
                cur[step] = value
            else:
                cur = cur[step]
            continue
        if not isinstance(cur, dict):
            raise SweepError(where, f"{walked or 'the scenario'} is {found(cur)}, not a table: "
                             f"cannot set {path!r}")
        walked = f"{walked}.{step}" if walked else step
        if last:
            cur[step] = value
        elif step not in cur:
            if isinstance(nxt, int):
                raise SweepError(where, f"{walked} is not in the base scenario: cannot index it "
                                 f"in {path!r}")
            cur[step] = {}
            cur = cur[step]
        else:
            cur = cur[step]


# --------------------------------------------------------------------------- TOML out


def _toml_string(s: str) -> str:
    # JSON escapes are TOML escapes (\" \\ \b \f \n \r \t \uXXXX); DEL must be escaped too
    return json.dumps(s, ensure_ascii=False).replace("\x7f", "\\u007f")


def _toml_value(v: Any, where: str) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return _toml_string(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x, f"{where}[{k}]") for k, x in enumerate(v)) + "]"
    if isinstance(v, dict):
        items = ", ".join(f"{_toml_string(str(k))} = {_toml_value(x, f'{where}.{k}')}"
                          for k, x in v.items())
        return "{ " + items + " }" if items else "{}"
    raise SweepError(where, f"expected a string, number, boolean, array or table, found "
                     f"{found(v)}")


def to_toml(doc: Mapping[str, Any]) -> str:
    """A TOML document with the same content as ``doc`` (one ``key = value`` line per
    top-level key, tables inline): ``tomllib.loads(to_toml(d)) == d``."""
    return "".join(f"{_toml_string(k)} = {_toml_value(v, k)}\n" for k, v in doc.items())


# --------------------------------------------------------------------------- loading


def _no_datetimes(value: Any, where: str) -> Any:
    if isinstance(value, dict):
        return {k: _no_datetimes(v, f"{where}.{k}") for k, v in value.items()}
    if isinstance(value, list):
        return [_no_datetimes(v, f"{where}[{k}]") for k, v in enumerate(value)]
    if isinstance(value, bool | int | float | str):
        return value
    raise SweepError(where, f"expected a string, number, boolean, array or table, found "
                     f"{found(value)}")


def _axis(raw: object, where: str) -> Axis:
    tbl = _table(raw, where)
    for key in tbl:
        if key not in ("field", "fields", "values"):
            raise SweepError(f"{where}.{key}", f"unknown key {show(key)}; allowed keys: field, "
                             "fields, values")
    if ("field" in tbl) == ("fields" in tbl):
        raise SweepError(f"{where}.field", "give exactly one of 'field' (one path) or 'fields' "
                         "(paths moving together)")
    if "values" not in tbl:
        raise SweepError(f"{where}.values", "required key is missing")
    raw_values = tbl["values"]
    if not isinstance(raw_values, list) or not raw_values:
        raise SweepError(f"{where}.values", f"expected a non-empty array, found "
                         f"{found(raw_values)}")
    if "field" in tbl:
        fields: tuple[str, ...] = (_field(tbl["field"], f"{where}.field"),)
        values = tuple((_no_datetimes(v, f"{where}.values[{k}]"),)
                       for k, v in enumerate(raw_values))
    else:
        raw_fields = tbl["fields"]
        if not isinstance(raw_fields, list) or not raw_fields:
            raise SweepError(f"{where}.fields", f"expected a non-empty array of dotted paths, "
                             f"found {found(raw_fields)}")
        fields = tuple(_field(f, f"{where}.fields[{k}]") for k, f in enumerate(raw_fields))
        rows = []
        for k, v in enumerate(raw_values):
            if not isinstance(v, list) or len(v) != len(fields):
                raise SweepError(f"{where}.values[{k}]", f"expected an array of {len(fields)} "
                                 f"values (one per field), found {found(v)}")
            rows.append(tuple(_no_datetimes(x, f"{where}.values[{k}][{m}]")
                              for m, x in enumerate(v)))
        values = tuple(rows)
    seen: dict[str, int] = {}
    for k, v in enumerate(values):
        key = json.dumps(v, sort_keys=True)
        if key in seen:
            raise SweepError(f"{where}.values[{k}]", f"duplicate of values[{seen[key]}]: "
                             f"{show(v[0] if len(v) == 1 else list(v))}")
        seen[key] = k
    return Axis(fields=fields, values=values)


def _table(raw: object, where: str) -> dict[str, Any]:
    try:
        return table(raw, where)
    except ScenarioError as exc:
        raise SweepError(exc.field, exc.message) from None


def _field(raw: object, where: str) -> str:
    if not isinstance(raw, str):
        raise SweepError(where, f"expected a dotted scenario path, found {found(raw)}")
    parse_dotted(raw, where)
    if raw in ("seed", "schema"):
        raise SweepError(where, f"{raw!r} cannot be an axis (replicates set the seed)"
                         if raw == "seed" else "'schema' cannot be an axis")
    return raw


_TOP_KEYS = ("schema", "base", "replicates", "description", "set", "axes")


def parse_sweep(text: str, source: str) -> SweepSpec:
    """Parse and validate a sweep file's text; ``source`` is its path (the base scenario
    is relative to it).  The points are not expanded here (see :func:`plan_points`)."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SweepError("<toml>", f"invalid TOML in {source}: {exc}") from None
    except (ValueError, RecursionError) as exc:
        raise SweepError("<toml>", f"invalid TOML in {source}: {str(exc)[:100]}") from None
    for key in doc:
        if key not in _TOP_KEYS:
            raise SweepError(key, f"unknown key {show(key)}; allowed keys: {', '.join(_TOP_KEYS)}")
    for key in ("schema", "base"):
        if key not in doc:
            raise SweepError(key, "required key is missing")
    try:
        schema = integer(doc["schema"], "schema")
        replicates = integer(doc.get("replicates", 1), "replicates", minimum=1,
                             maximum=MAX_REPLICATES)
    except ScenarioError as exc:
        raise SweepError(exc.field, exc.message) from None
    if schema != SWEEP_SCHEMA:
        raise SweepError("schema", f"expected {SWEEP_SCHEMA}, found {show(schema)}")
    base = doc["base"]
    if not isinstance(base, str) or not base:
        raise SweepError("base", f"expected the path of a scenario file, found {found(base)}")
    description = doc.get("description", "")
    if not isinstance(description, str):
        raise SweepError("description", f"expected a string, found {found(description)}")
    base_path = (Path(source).resolve().parent / base).resolve()
    try:
        load_scenario(base_path)  # the base itself must be a valid scenario
    except ScenarioError as exc:
        raise SweepError(f"base ({base}) {exc.field}", exc.message) from None
    base_doc = tomllib.loads(base_path.read_text(encoding="utf-8"))

    raw_set = _table(doc.get("set", {}), "set")
    overrides = tuple(
        (_overridable(k, f'set."{k}"'), _no_datetimes(v, f'set."{k}"'))
        for k, v in raw_set.items()
    )
    raw_axes = doc.get("axes", [])
    if not isinstance(raw_axes, list):
        raise SweepError("axes", f"expected an array of tables, found {found(raw_axes)}")
    axes = tuple(_axis(a, f"axes[{k}]") for k, a in enumerate(raw_axes))
    where_of: dict[str, str] = {p: f'set."{p}"' for p, _ in overrides}
    for k, ax in enumerate(axes):
        for m, f in enumerate(ax.fields):
            here = f"axes[{k}].field" if len(ax.fields) == 1 else f"axes[{k}].fields[{m}]"
            clash = next((w for p, w in where_of.items() if _overlaps(p, f)), None)
            if clash is not None:
                raise SweepError(here, f"{f!r} overlaps {clash}: a field is set in one place")
            where_of[f] = here
    spec = SweepSpec(source=source, base_path=str(base_path), base_doc=base_doc,
                     replicates=replicates, overrides=overrides, axes=axes,
                     description=description, text=text)
    runs = spec.n_points * replicates
    if runs > MAX_RUNS:
        raise SweepError("axes", f"{spec.n_points} points x {replicates} replicates = {runs} "
                         f"runs exceeds {MAX_RUNS}")
    return spec


def _overridable(path: str, where: str) -> str:
    parse_dotted(path, where)
    if path == "schema":
        raise SweepError(where, "'schema' cannot be overridden")
    return path


def _overlaps(a: str, b: str) -> bool:
    """Whether one dotted path is the other or lies inside it."""
    sa, sb = parse_dotted(a, a), parse_dotted(b, b)
    n = min(len(sa), len(sb))
    return sa[:n] == sb[:n]


def load_sweep(path: str | Path) -> SweepSpec:
    """Read and validate a sweep file (UTF-8 TOML, schema 1)."""
    p = Path(path)
    try:
        with p.open("rb") as f:
            data = f.read(MAX_FILE_BYTES + 1)
    except (OSError, ValueError) as exc:
        raise SweepError("<file>", f"cannot read sweep file {str(p)!r}: {exc}") from None
    if len(data) > MAX_FILE_BYTES:
        raise SweepError("<file>", f"cannot read sweep file {str(p)!r}: larger than "
                         f"{MAX_FILE_BYTES} bytes")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise SweepError("<file>", f"cannot read sweep file {str(p)!r}: not UTF-8 text "
                         f"({exc.reason} at byte {exc.start})") from None
    return parse_sweep(text, str(p))


# --------------------------------------------------------------------------- points


def point_document(spec: SweepSpec, values: Sequence[tuple[str, Any]], where: str
                   ) -> dict[str, Any]:
    """The base document with the overrides and one point's axis values applied."""
    doc = copy.deepcopy(dict(spec.base_doc))
    for path, value in spec.overrides:
        set_dotted(doc, path, copy.deepcopy(value), f'set."{path}"')
    for path, value in values:
        set_dotted(doc, path, copy.deepcopy(value), where)
    return doc


def grid(spec: SweepSpec) -> list[tuple[tuple[str, Any], ...]]:
    """Every point's (field, value) pairs, in grid order (first axis slowest)."""
    out = []
    for combo in itertools.product(*(ax.values for ax in spec.axes)):
        pairs: list[tuple[str, Any]] = []
        for ax, vals in zip(spec.axes, combo, strict=True):
            pairs.extend(zip(ax.fields, vals, strict=True))
        out.append(tuple(pairs))
    return out


def plan_points(spec: SweepSpec) -> list[RunPoint]:
    """Every (point, replicate) of the sweep, each validated by the scenario loader.

    Raises:
        SweepError: the first invalid run, ``field`` = ``"point K (...) replicate R:
            <scenario field>"``.
    """
    out: list[RunPoint] = []
    for p, values in enumerate(grid(spec)):
        where = f"point {p}"
        doc = point_document(spec, values, where)
        seed0 = doc.get("seed")
        if isinstance(seed0, bool) or not isinstance(seed0, int):
            raise SweepError(f"{where}: seed", f"expected an integer, found {found(seed0)}")
        for r in range(spec.replicates):
            doc["seed"] = seed0 + r
            text = to_toml(doc)
            label = run_label(p, values, r)
            try:
                scn = parse_scenario(text, source=f"{spec.source} {label}")
            except ScenarioError as exc:
                raise SweepError(f"{label}: {exc.field}", exc.message) from None
            digest = hashlib.sha256(f"{p}\n{r}\n{text}".encode()).hexdigest()[:20]
            out.append(RunPoint(index=len(out), point=p, replicate=r, seed=seed0 + r,
                                values=values, text=text, scenario=scn, run_id=digest))
    return out
