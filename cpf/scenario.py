"""Scenario files: TOML (schema 1) -> typed frozen dataclasses, strictly validated.

A scenario describes one run of the coordinated path-following example: the fleet
name (used in the Zenoh keys ``cpf/<fleet>/...``), the time grid, the coordination
law (Sec. VI), the path-following gains (Sec. V), the communication digraph, the
formation pattern phi(t) (Sec. III), the named paths and the vehicles.

The loader produces pure data only (floats, ints, strings, tuples, enums) and
validates everything that can be checked on the data itself: types (a boolean is
not a number), finiteness (TOML allows ``inf`` and ``nan``), sizes (TOML's 64-bit
integers; a 400-digit integer is refused, not converted), signs, lengths,
references between tables, continuity of path segments and Theorem 2's premise
(the digraph has a globally reachable vertex). Topologies are not expanded here:
the ``[topology]`` table (and each event's) is handed to :mod:`cpf.graphs`
(:class:`cpf.graphs.GraphSpec`), the same code that validates a live topology
request, and its refusals come back as field-named errors (``topology.edges: ...``).
It does not import the modules that turn the data into objects (paths, vehicle
models).

No input, however malformed (bad TOML, non-UTF-8 bytes, a directory, deep nesting,
huge numbers), makes :func:`load_scenario` raise anything but ScenarioError.

Every refusal raises :class:`cpf.errors.ScenarioError` with ``field`` set to the
dotted path of the offending entry (``time.dt``, ``vehicles[2].heading_deg``,
``formation.changes[0].phi``, ``paths.u1.segments[1].radius``; list indices are
0-based, in file order) and a one-line message saying what was expected and what
was found.

Conventions:

* angles are given in degrees in the file and stored in radians;
* edges ``(j, i)`` mean ``j->i``: vehicle i receives from vehicle j (a_ij = 1);
* vectors "one per vehicle" are in increasing id order (``Scenario.vehicle_ids``),
  virtual vehicles included;
* on a path, gamma is arc length (m) starting at ``gamma_start``; the
  coordination state xi maps to gamma piecewise linearly with slope
  R = d gamma / d xi on each segment, anchored by xi(gamma_ref) = xi_ref.

Schema extensions beyond the original brief (all optional): ``topology.seed``
(random family only, default: the scenario seed) and ``vehicles[k].xi0`` (virtual
vehicles only, their xi(t0), default 0).
"""

from __future__ import annotations

import dataclasses
import datetime
import enum
import math
import re
import tomllib
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from cpf.agent import DEFAULT_EVENT, Compensation, CoordinationLaw, EventTrigger
from cpf.errors import ScenarioError
from cpf.graphs import MAX_VEHICLE_ID, Digraph, Family, GraphSpec, TopologyError
from cpf.netspec import NetworkSpec, parse_network
from cpf.tomlcheck import at_most as _at_most
from cpf.tomlcheck import found as _found
from cpf.tomlcheck import integer as _int
from cpf.tomlcheck import nonneg as _nonneg
from cpf.tomlcheck import number as _float
from cpf.tomlcheck import positive as _positive
from cpf.tomlcheck import show as _show
from cpf.tomlcheck import table as _table

SCHEMA_VERSION = 1
"""The only scenario schema version this loader accepts."""

VIRTUAL_PRESET = "virtual"
"""Vehicle preset name of a virtual leader (no plant, no path)."""

MAX_FILE_BYTES = 16 * 2**20
"""Largest scenario file :func:`load_scenario` reads (a scenario is a few kB)."""

MAX_TIME = 1.8e10
"""Latest instant of a run, s: traces store times as uint64 ns (``cpf.trace``)."""

MAX_PATH_INDEX = 10**6
"""Largest ``index`` of a preset path (the U path of vehicle i has radius 20 i m)."""

MAX_DEPTH = 32
"""Deepest nesting of tables and arrays accepted inside ``[network]``."""

MAX_VEHICLES = 1000
"""Most vehicles in a scenario (bounds the cost of a complete graph: n (n - 1) edges)."""

_NAME_RE = re.compile(r"[a-z0-9_-]+")
_PATH_NAME_RE = re.compile(r"[A-Za-z0-9_-]+")
_E = TypeVar("_E", bound=enum.Enum)
_CONTINUITY_TOL = 1e-6  # m, relative to max(1, |coordinate|): gap allowed between segments


# --------------------------------------------------------------------------- enums


class TimeMode(enum.Enum):
    """How the fleet advances time (docs/design.md: lockstep grants or wall clock)."""

    LOCKSTEP = "lockstep"
    REALTIME = "realtime"


class GainMode(enum.Enum):
    """How the coordination gains K_c are chosen (Sec. VI-C)."""

    AUTO = "auto"  # SOCP (15): K_c = k_c* h^-1 D^+ with the optimal k_c*
    RESTRICTED = "restricted"  # K_c = kc h^-1 D^+ with the given kc
    EXPLICIT = "explicit"  # K_c = diag(Kc), given per vehicle


class SegmentType(enum.Enum):
    """Kind of a path segment."""

    LINE = "line"
    ARC = "arc"


class PathPreset(enum.Enum):
    """Built-in paths: ``u`` is the paper's reconstructed U path (Sec. VII; see
    docs/paper-example.md)."""

    U = "u"


# --------------------------------------------------------------------------- dataclasses


@dataclass(frozen=True)
class TimeSpec:
    """Time grid.

    Attributes:
        t0: initial time, s.
        duration: length of the run, s (> 0).
        dt: integration step, s (0 < dt <= h).
        h: communication period, s; update instants t_k = t0 + k h.
        telemetry_period: telemetry sampling period, s.
        mode: lockstep or realtime.
    """

    t0: float
    duration: float
    dt: float
    h: float
    telemetry_period: float
    mode: TimeMode

    @property
    def t_end(self) -> float:
        """Final time t0 + duration, s."""
        return self.t0 + self.duration


@dataclass(frozen=True)
class CoordinationSpec:
    """Coordination law (Sec. VI).

    Attributes:
        v_L: leader (reference) speed of xi, 1/s (m of xi per s).
        gains: gain selection mode.
        kc: k_c of K_c = k_c h^-1 D^+ (only with ``GainMode.RESTRICTED``).
        Kc: diagonal of K_c per vehicle in id order, 1/s (only with ``GainMode.EXPLICIT``).
        k_max: optional upper bound on the gains used by the gain design.
        compensation: predictor reset compensation.
        law: ``coordination.law``: "periodic" (the paper, default), "zoh" (periodic
            updates, chi_hat held between them), "event" (event-triggered).
        event: ``[coordination.event]``: delta0 (m of xi, > 0, default 0.01), delta1 (m of
            xi, >= 0, default 0), lambda (1/s, >= 0, default 0), min_interval (s, >= 0,
            default 0); validated whenever present, used only with law = "event" (so a
            sweep can cross laws and thresholds).
    """

    v_L: float
    gains: GainMode
    kc: float | None
    Kc: tuple[float, ...] | None
    k_max: float | None
    compensation: Compensation
    law: CoordinationLaw = CoordinationLaw.PERIODIC
    event: EventTrigger = DEFAULT_EVENT


@dataclass(frozen=True)
class ControllerSpec:
    """Path-following gains (Sec. V), diagonals of K1 (1/s) and K2 (> 0)."""

    K1: tuple[float, float, float]
    K2: tuple[float, float, float]


@dataclass(frozen=True)
class TopologySpec:
    """Communication digraph: the spec as written and the graph :mod:`cpf.graphs` made of it.

    Attributes:
        family: the family named in the file (aliases resolved), None for an explicit
            edge list (``family = "edges"``).
        ids: vertex ids (sorted vehicle ids).
        edges: the graph's edges ``(j, i)`` = ``j->i`` (i receives from j), sorted, no
            duplicates, no self-loops (expanded by :meth:`cpf.graphs.GraphSpec.build`).
        leader: the star's centre (star only; the smallest id when not given).
        p: edge probability (random only).
        seed: seed of the random expansion (random only; default the scenario's seed).
    """

    family: Family | None
    ids: tuple[int, ...]
    edges: tuple[tuple[int, int], ...]
    leader: int | None = None
    p: float | None = None
    seed: int | None = None

    @property
    def family_name(self) -> str:
        """The family's name as in the file's schema (``"edges"`` for explicit edges)."""
        return "edges" if self.family is None else self.family.value

    def graph(self) -> Digraph:
        """The digraph (``ids``, ``edges``)."""
        return Digraph(self.ids, frozenset(self.edges))


@dataclass(frozen=True)
class TopologyEvent:
    """A scheduled topology change (``[[events]]`` with ``kind = "topology"``).

    Attributes:
        t: requested instant, s; the change holds from the first update instant
            t_k >= t (the shim announces that instant).
        topology: the new graph, validated like ``[topology]``.
    """

    t: float
    topology: TopologySpec


@dataclass(frozen=True)
class FormationChange:
    """A transition of phi to ``phi`` starting at ``t`` (s) lasting ``duration`` (s, 0 = step)."""

    t: float
    phi: tuple[float, ...]
    duration: float


@dataclass(frozen=True)
class FormationSpec:
    """phi(t0) (m of xi, id order) and the scheduled transitions (sorted, non-overlapping)."""

    initial: tuple[float, ...]
    changes: tuple[FormationChange, ...]


@dataclass(frozen=True)
class LineSpec:
    """Straight segment: from ``start`` (m, inertial) with heading ``heading`` (rad) for
    ``length`` (m); ``R`` = d gamma / d xi on it (m/m)."""

    start: tuple[float, float]
    heading: float
    length: float
    R: float
    type: SegmentType = field(default=SegmentType.LINE, init=False)

    def start_point(self) -> tuple[float, float]:
        """First point, m."""
        return self.start

    def end_point(self) -> tuple[float, float]:
        """Last point, m."""
        return (
            self.start[0] + self.length * math.cos(self.heading),
            self.start[1] + self.length * math.sin(self.heading),
        )


@dataclass(frozen=True)
class ArcSpec:
    """Circular arc of ``radius`` (m) around ``center`` (m), from polar angle
    ``start_angle`` (rad) sweeping ``sweep`` (rad; < 0 clockwise); ``R`` = d gamma / d xi."""

    center: tuple[float, float]
    radius: float
    start_angle: float
    sweep: float
    R: float
    type: SegmentType = field(default=SegmentType.ARC, init=False)

    @property
    def length(self) -> float:
        """Arc length radius * |sweep|, m."""
        return self.radius * abs(self.sweep)

    def _point(self, angle: float) -> tuple[float, float]:
        return (
            self.center[0] + self.radius * math.cos(angle),
            self.center[1] + self.radius * math.sin(angle),
        )

    def start_point(self) -> tuple[float, float]:
        """First point, m."""
        return self._point(self.start_angle)

    def end_point(self) -> tuple[float, float]:
        """Last point, m."""
        return self._point(self.start_angle + self.sweep)


SegmentSpec = LineSpec | ArcSpec
"""A path segment (see ``SegmentType``)."""


@dataclass(frozen=True)
class PathSpec:
    """A named path: segments in order, gamma = arc length from ``gamma_start`` (m).

    xi maps to gamma piecewise linearly with slope R on each segment, with
    xi(gamma_ref) = xi_ref. A preset path (``preset``, ``index``) is expanded into
    its segments by the loader; ``preset``/``index`` record where it came from.
    """

    name: str
    gamma_start: float
    segments: tuple[SegmentSpec, ...]
    xi_ref: float = 0.0
    gamma_ref: float = 0.0
    preset: PathPreset | None = None
    index: int | None = None

    @property
    def length(self) -> float:
        """Total arc length, m."""
        return math.fsum(s.length for s in self.segments)

    @property
    def gamma_end(self) -> float:
        """gamma at the end of the last segment, m."""
        return self.gamma_start + self.length


@dataclass(frozen=True)
class VehicleSpec:
    """One vehicle.

    Attributes:
        id: vehicle id (>= 1).
        preset: vessel model name, or ``"virtual"`` for a virtual leader.
        path: name of its path (None for a virtual vehicle).
        eta0: initial pose (x m, y m, psi rad), inertial frame (None if virtual).
        nu0: initial body velocity (u m/s, v m/s, r rad/s) (None if virtual).
        gamma0: initial path parameter, m; None means the closest point on the path
            (the paper's choice), and is also None for a virtual vehicle.
        xi0: initial coordination state of a virtual vehicle (None for a real one,
            whose xi(t0) follows from gamma0).
        K1, K2: per-vehicle overrides of the path-following gains (None: use the
            scenario's ``controller``).
        clock_offset: s, clock_drift: s/s (reserved for a later issue).
    """

    id: int
    preset: str
    path: str | None
    eta0: tuple[float, float, float] | None
    nu0: tuple[float, float, float] | None
    gamma0: float | None
    xi0: float | None = None
    K1: tuple[float, float, float] | None = None
    K2: tuple[float, float, float] | None = None
    clock_offset: float = 0.0
    clock_drift: float = 0.0

    @property
    def is_virtual(self) -> bool:
        """True for a virtual leader (no plant, no path)."""
        return self.preset == VIRTUAL_PRESET


@dataclass(frozen=True)
class Scenario:
    """A whole validated scenario (schema 1); ``vehicles`` are sorted by id."""

    schema: int
    fleet: str
    seed: int
    description: str
    time: TimeSpec
    coordination: CoordinationSpec
    controller: ControllerSpec
    topology: TopologySpec
    formation: FormationSpec
    paths: tuple[PathSpec, ...]
    vehicles: tuple[VehicleSpec, ...]
    network: NetworkSpec
    events: tuple[TopologyEvent, ...]
    source_text: str
    source_path: str | None

    @property
    def vehicle_ids(self) -> tuple[int, ...]:
        """Vehicle ids in increasing order (the order of every per-vehicle vector)."""
        return tuple(sorted(v.id for v in self.vehicles))

    def vehicle(self, vid: int) -> VehicleSpec:
        """The vehicle with id ``vid`` (KeyError if absent)."""
        for v in self.vehicles:
            if v.id == vid:
                return v
        raise KeyError(vid)

    def path(self, name: str) -> PathSpec:
        """The path named ``name`` (KeyError if absent)."""
        for p in self.paths:
            if p.name == name:
                return p
        raise KeyError(name)

    def controller_for(self, vid: int) -> ControllerSpec:
        """The path-following gains of vehicle ``vid``: defaults with its overrides."""
        v = self.vehicle(vid)
        return ControllerSpec(
            K1=v.K1 if v.K1 is not None else self.controller.K1,
            K2=v.K2 if v.K2 is not None else self.controller.K2,
        )

    def replace(self, **changes: Any) -> Scenario:
        """A copy with some fields replaced (``dataclasses.replace``; not re-validated)."""
        return dataclasses.replace(self, **changes)


# --------------------------------------------------------------------------- primitives


def _join(prefix: str, key: str) -> str:
    return f"{prefix}.{key}" if prefix else key






def _check_keys(
    table: Mapping[str, Any],
    where: str,
    allowed: Iterable[str],
    required: Iterable[str] = (),
) -> None:
    allowed_t = tuple(allowed)
    for key in table:
        if key not in allowed_t:
            raise ScenarioError(
                _join(where, key),
                f"unknown key {_show(key)}; allowed keys: {', '.join(allowed_t)}",
            )
    for key in required:
        if key not in table:
            raise ScenarioError(_join(where, key), "required key is missing")












def _str(value: object, where: str) -> str:
    if not isinstance(value, str):
        raise ScenarioError(where, f"expected a string, found {_found(value)}")
    return value


def _enum(cls: type[_E], value: object, where: str) -> _E:
    text = _str(value, where)
    for member in cls:
        if member.value == text:
            return member
    valid = ", ".join(repr(m.value) for m in cls)
    raise ScenarioError(where, f"expected one of {valid}, found {_show(text)}")


def _vector(
    value: object,
    where: str,
    n: int | None,
    item: Callable[[object, str], float] = _float,
) -> tuple[float, ...]:
    if not isinstance(value, list):
        raise ScenarioError(where, f"expected an array of numbers, found {_found(value)}")
    if n is not None and len(value) != n:
        raise ScenarioError(where, f"expected {n} entries, found {len(value)}")
    return tuple(item(x, f"{where}[{k}]") for k, x in enumerate(value))


def _vec2(value: object, where: str) -> tuple[float, float]:
    x, y = _vector(value, where, 2)
    return (x, y)


def _vec3(
    value: object, where: str, item: Callable[[object, str], float] = _float
) -> tuple[float, float, float]:
    a, b, c = _vector(value, where, 3, item)
    return (a, b, c)


def _raw(value: object, where: str, depth: int = 0) -> Any:
    """A raw TOML value made JSON-safe: refuses non-finite floats, datetimes, deep nesting."""
    if isinstance(value, dict | list) and depth >= MAX_DEPTH:
        raise ScenarioError(where, f"nested more than {MAX_DEPTH} tables or arrays deep")
    if isinstance(value, dict):
        return {k: _raw(v, _join(where, k), depth + 1) for k, v in value.items()}
    if isinstance(value, list):
        return [_raw(v, f"{where}[{k}]", depth + 1) for k, v in enumerate(value)]
    if isinstance(value, float) and not math.isfinite(value):
        raise ScenarioError(where, f"expected a finite number, found {value!r}")
    if isinstance(value, datetime.datetime | datetime.date | datetime.time):
        raise ScenarioError(
            where, f"expected a string, number, array or table, found {_found(value)}"
        )
    return value


# --------------------------------------------------------------------------- sections


def _parse_time(raw: object) -> TimeSpec:
    tbl = _table(raw, "time")
    keys = ("t0", "duration", "dt", "h", "telemetry_period", "mode")
    _check_keys(tbl, "time", keys, required=("duration", "dt", "h", "telemetry_period"))
    t0 = _nonneg(tbl.get("t0", 0.0), "time.t0")  # MCAP log times are sim time in ns >= 0
    duration = _positive(tbl["duration"], "time.duration")
    dt = _positive(tbl["dt"], "time.dt")
    h = _positive(tbl["h"], "time.h")
    telemetry = _positive(tbl["telemetry_period"], "time.telemetry_period")
    if dt > h:
        raise ScenarioError("time.dt", f"expected dt <= h = {h!r}, found {dt!r}")
    if not t0 + duration < MAX_TIME:
        raise ScenarioError(
            "time.duration", f"expected t0 + duration < {MAX_TIME:g} s (the range of trace "
            f"timestamps), found t0 + duration = {t0 + duration!r} s"
        )
    mode = _enum(TimeMode, tbl.get("mode", TimeMode.LOCKSTEP.value), "time.mode")
    return TimeSpec(t0=t0, duration=duration, dt=dt, h=h, telemetry_period=telemetry, mode=mode)


def _parse_coordination(raw: object, n: int) -> CoordinationSpec:
    where = "coordination"
    tbl = _table(raw, where)
    keys = ("v_L", "gains", "kc", "Kc", "k_max", "compensation", "law", "event")
    _check_keys(tbl, where, keys, required=("v_L",))
    v_L = _positive(tbl["v_L"], "coordination.v_L")
    gains = _enum(GainMode, tbl.get("gains", GainMode.AUTO.value), "coordination.gains")
    kc: float | None = None
    Kc: tuple[float, ...] | None = None
    if gains is GainMode.RESTRICTED:
        if "kc" not in tbl:
            raise ScenarioError("coordination.kc", 'required when gains = "restricted"')
        kc = _positive(tbl["kc"], "coordination.kc")
    elif "kc" in tbl:
        raise ScenarioError(
            "coordination.kc",
            f'only allowed with gains = "restricted", found gains = {gains.value!r}',
        )
    if gains is GainMode.EXPLICIT:
        if "Kc" not in tbl:
            raise ScenarioError("coordination.Kc", 'required when gains = "explicit"')
        Kc = _vector(tbl["Kc"], "coordination.Kc", n, _nonneg)
    elif "Kc" in tbl:
        raise ScenarioError(
            "coordination.Kc",
            f'only allowed with gains = "explicit", found gains = {gains.value!r}',
        )
    k_max = _positive(tbl["k_max"], "coordination.k_max") if "k_max" in tbl else None
    compensation = _enum(
        Compensation, tbl.get("compensation", Compensation.NONE.value), "coordination.compensation"
    )
    law = _enum(CoordinationLaw, tbl.get("law", CoordinationLaw.PERIODIC.value),
                "coordination.law")
    if law is CoordinationLaw.ZOH and compensation is Compensation.DELAY:
        raise ScenarioError(
            "coordination.compensation",
            'expected "none" with law = "zoh" (delay compensation is the predictor model (7), '
            'which the zero-order hold does not run), found "delay"',
        )
    event = _parse_event(tbl.get("event", {}))
    return CoordinationSpec(
        v_L=v_L, gains=gains, kc=kc, Kc=Kc, k_max=k_max, compensation=compensation, law=law,
        event=event,
    )


def _parse_event(raw: object) -> EventTrigger:
    where = "coordination.event"
    tbl = _table(raw, where)
    _check_keys(tbl, where, ("delta0", "delta1", "lambda", "min_interval"))
    d = DEFAULT_EVENT
    return EventTrigger(
        delta0=_positive(tbl.get("delta0", d.delta0), f"{where}.delta0"),
        delta1=_nonneg(tbl.get("delta1", d.delta1), f"{where}.delta1"),
        lam=_nonneg(tbl.get("lambda", d.lam), f"{where}.lambda"),
        min_interval=_nonneg(tbl.get("min_interval", d.min_interval), f"{where}.min_interval"),
    )


def _check_event_law(coordination: CoordinationSpec, vehicles: list[VehicleSpec],
                     file_index: Mapping[int, int], network: NetworkSpec) -> None:
    """The event law sends on the integration grid: no TDMA slots, no clock errors
    (``file_index``: each vehicle id's position in the file)."""
    if coordination.law is not CoordinationLaw.EVENT:
        return
    if network.tdma is not None:
        raise ScenarioError("network.tdma", 'not allowed with coordination.law = "event" (the '
                            "event law transmits at integration steps, not in slots)")
    for v in vehicles:
        for name in ("clock_offset", "clock_drift"):
            if getattr(v, name) != 0.0:
                raise ScenarioError(f"vehicles[{file_index[v.id]}].{name}",
                                    f'expected 0 with coordination.law = "event", found '
                                    f'{getattr(v, name)!r}')


def _parse_controller(raw: object) -> ControllerSpec:
    tbl = _table(raw, "controller")
    _check_keys(tbl, "controller", ("K1", "K2"), required=("K1", "K2"))
    return ControllerSpec(
        K1=_vec3(tbl["K1"], "controller.K1", _positive),
        K2=_vec3(tbl["K2"], "controller.K2", _positive),
    )


def _segment(raw: object, where: str) -> SegmentSpec:
    tbl = _table(raw, where)
    if "type" not in tbl:
        raise ScenarioError(_join(where, "type"), "required key is missing")
    kind = _enum(SegmentType, tbl["type"], _join(where, "type"))
    R = _positive(tbl.get("R", 1.0), _join(where, "R"))
    if kind is SegmentType.LINE:
        keys: tuple[str, ...] = ("type", "start", "heading_deg", "length", "R")
        _check_keys(tbl, where, keys, required=("start", "heading_deg", "length"))
        return LineSpec(
            start=_vec2(tbl["start"], _join(where, "start")),
            heading=math.radians(_float(tbl["heading_deg"], _join(where, "heading_deg"))),
            length=_positive(tbl["length"], _join(where, "length")),
            R=R,
        )
    keys = ("type", "center", "radius", "start_angle_deg", "sweep_deg", "R")
    _check_keys(tbl, where, keys, required=("center", "radius", "start_angle_deg", "sweep_deg"))
    sweep_deg = _float(tbl["sweep_deg"], _join(where, "sweep_deg"))
    if sweep_deg == 0.0:
        raise ScenarioError(_join(where, "sweep_deg"), "expected a non-zero sweep, found 0.0")
    return ArcSpec(
        center=_vec2(tbl["center"], _join(where, "center")),
        radius=_positive(tbl["radius"], _join(where, "radius")),
        start_angle=math.radians(_float(tbl["start_angle_deg"], _join(where, "start_angle_deg"))),
        sweep=math.radians(sweep_deg),
        R=R,
    )


def u_path_spec(name: str, index: int) -> PathSpec:
    """The paper's reconstructed U path of vehicle ``index`` (docs/paper-example.md, Sec. VII).

    Line y = -25 + 20 i heading 0 from x = -200 to x = 55 (R = 1, gamma = x there,
    xi = gamma on it); clockwise half circle of radius 20 i centred on (55, -25)
    from polar angle 90 deg (R = i, so it spans 20 pi in xi); line y = -25 - 20 i
    heading -180 deg of length 400 m (R = 1).
    """
    _at_most(_int(index, f"paths.{name}.index", minimum=1), f"paths.{name}.index", MAX_PATH_INDEX)
    i = float(index)
    return PathSpec(
        name=name,
        gamma_start=-200.0,
        segments=(
            LineSpec(start=(-200.0, -25.0 + 20.0 * i), heading=0.0, length=255.0, R=1.0),
            ArcSpec(
                center=(55.0, -25.0),
                radius=20.0 * i,
                start_angle=math.radians(90.0),
                sweep=math.radians(-180.0),
                R=i,
            ),
            LineSpec(
                start=(55.0, -25.0 - 20.0 * i), heading=math.radians(-180.0), length=400.0, R=1.0
            ),
        ),
        xi_ref=0.0,
        gamma_ref=0.0,
        preset=PathPreset.U,
        index=index,
    )


def _parse_path(name: str, raw: object) -> PathSpec:
    where = f"paths.{name}"
    if not _PATH_NAME_RE.fullmatch(name):
        raise ScenarioError(
            where, f"expected a path name matching [A-Za-z0-9_-]+, found {_show(name)}"
        )
    tbl = _table(raw, where)
    if "preset" in tbl:
        _check_keys(tbl, where, ("preset", "index"), required=("index",))
        preset = _enum(PathPreset, tbl["preset"], _join(where, "preset"))
        index = _at_most(
            _int(tbl["index"], _join(where, "index"), minimum=1), _join(where, "index"),
            MAX_PATH_INDEX,
        )
        if preset is PathPreset.U:
            return u_path_spec(name, index)
        raise AssertionError(preset)  # pragma: no cover - every preset handled above
    keys = ("gamma_start", "segments", "xi_ref", "gamma_ref", "preset", "index")
    _check_keys(tbl, where, keys, required=("segments",))
    if "index" in tbl:
        raise ScenarioError(_join(where, "index"), "only allowed together with 'preset'")
    raw_segments = tbl["segments"]
    if not isinstance(raw_segments, list) or not raw_segments:
        raise ScenarioError(
            _join(where, "segments"),
            f"expected a non-empty array of segment tables, found {_found(raw_segments)}",
        )
    segments = tuple(_segment(s, f"{where}.segments[{k}]") for k, s in enumerate(raw_segments))
    for k, seg in enumerate(segments):
        if not all(math.isfinite(c) for c in (*seg.end_point(), seg.length)):
            raise ScenarioError(
                f"{where}.segments[{k}]",
                f"expected a segment of finite length ending at a finite point, found length "
                f"{seg.length!r} ending at {seg.end_point()!r}",
            )
    for k in range(1, len(segments)):
        prev_end = segments[k - 1].end_point()
        start = segments[k].start_point()
        scale = max(1.0, *(abs(c) for c in (*prev_end, *start)))
        gap = math.hypot(start[0] - prev_end[0], start[1] - prev_end[1])
        if gap > _CONTINUITY_TOL * scale:
            raise ScenarioError(
                f"{where}.segments[{k}]",
                f"expected to start where segment {k - 1} ends, at "
                f"({prev_end[0]:.6g}, {prev_end[1]:.6g}), found a start at "
                f"({start[0]:.6g}, {start[1]:.6g}) (gap {gap:.3g} m)",
            )
    spec = PathSpec(
        name=name,
        gamma_start=_float(tbl.get("gamma_start", 0.0), _join(where, "gamma_start")),
        segments=segments,
        xi_ref=_float(tbl.get("xi_ref", 0.0), _join(where, "xi_ref")),
        gamma_ref=_float(tbl.get("gamma_ref", 0.0), _join(where, "gamma_ref")),
    )
    if not math.isfinite(spec.gamma_end):
        raise ScenarioError(
            _join(where, "segments"),
            f"expected a path of finite length, found gamma_start + length = {spec.gamma_end!r}",
        )
    return spec


_REAL_KEYS = (
    "id",
    "preset",
    "path",
    "position",
    "heading_deg",
    "nu0",
    "gamma0",
    "K1",
    "K2",
    "clock_offset",
    "clock_drift",
)
_VIRTUAL_KEYS = ("id", "preset", "xi0", "clock_offset", "clock_drift")


def _parse_vehicle(raw: object, where: str, paths: Mapping[str, PathSpec]) -> VehicleSpec:
    tbl = _table(raw, where)
    for key in ("id", "preset"):
        if key not in tbl:
            raise ScenarioError(_join(where, key), "required key is missing")
    vid = _at_most(_int(tbl["id"], _join(where, "id"), minimum=1), _join(where, "id"),
                   MAX_VEHICLE_ID)
    preset = _str(tbl["preset"], _join(where, "preset"))
    if not _NAME_RE.fullmatch(preset):
        raise ScenarioError(
            _join(where, "preset"), f"expected a name matching [a-z0-9_-]+, found {_show(preset)}"
        )
    clock_offset = _float(tbl.get("clock_offset", 0.0), _join(where, "clock_offset"))
    clock_drift = _float(tbl.get("clock_drift", 0.0), _join(where, "clock_drift"))
    if preset == VIRTUAL_PRESET:
        for key in tbl:
            if key in _REAL_KEYS and key not in _VIRTUAL_KEYS:
                raise ScenarioError(
                    _join(where, key),
                    "not allowed for a virtual vehicle (no plant, no path), found key "
                    f"{_show(key)}",
                )
        _check_keys(tbl, where, _VIRTUAL_KEYS)
        return VehicleSpec(
            id=vid,
            preset=preset,
            path=None,
            eta0=None,
            nu0=None,
            gamma0=None,
            xi0=_float(tbl.get("xi0", 0.0), _join(where, "xi0")),
            clock_offset=clock_offset,
            clock_drift=clock_drift,
        )
    if "xi0" in tbl:
        raise ScenarioError(
            _join(where, "xi0"),
            "only allowed for a virtual vehicle (a real one starts at xi(gamma0))",
        )
    _check_keys(tbl, where, _REAL_KEYS, required=("path", "position", "heading_deg"))
    path_name = _str(tbl["path"], _join(where, "path"))
    if path_name not in paths:
        known = ", ".join(sorted(paths)) or "(none)"
        raise ScenarioError(
            _join(where, "path"), f"unknown path {_show(path_name)}; paths defined: {known}"
        )
    x, y = _vec2(tbl["position"], _join(where, "position"))
    psi = math.radians(_float(tbl["heading_deg"], _join(where, "heading_deg")))
    nu0 = _vec3(tbl["nu0"], _join(where, "nu0")) if "nu0" in tbl else (0.0, 0.0, 0.0)
    gamma0: float | None = None
    raw_gamma0 = tbl.get("gamma0", "closest")
    if isinstance(raw_gamma0, str):
        if raw_gamma0 != "closest":
            raise ScenarioError(
                _join(where, "gamma0"), f'expected "closest" or a number, found {_show(raw_gamma0)}'
            )
    else:
        gamma0 = _float(raw_gamma0, _join(where, "gamma0"))
        p = paths[path_name]
        if not p.gamma_start <= gamma0 <= p.gamma_end:
            raise ScenarioError(
                _join(where, "gamma0"),
                f"expected a value in the domain [{p.gamma_start!r}, {p.gamma_end!r}] of path "
                f"{path_name!r}, found {gamma0!r}",
            )
    K1 = _vec3(tbl["K1"], _join(where, "K1"), _positive) if "K1" in tbl else None
    K2 = _vec3(tbl["K2"], _join(where, "K2"), _positive) if "K2" in tbl else None
    return VehicleSpec(
        id=vid,
        preset=preset,
        path=path_name,
        eta0=(x, y, psi),
        nu0=nu0,
        gamma0=gamma0,
        K1=K1,
        K2=K2,
        clock_offset=clock_offset,
        clock_drift=clock_drift,
    )


def _parse_formation(raw: object, n: int, t0: float) -> FormationSpec:
    tbl = _table(raw, "formation")
    _check_keys(tbl, "formation", ("initial", "changes"), required=("initial",))
    initial = _vector(tbl["initial"], "formation.initial", n)
    raw_changes = tbl.get("changes", [])
    if not isinstance(raw_changes, list):
        raise ScenarioError(
            "formation.changes", f"expected an array of tables, found {_found(raw_changes)}"
        )
    changes: list[FormationChange] = []
    prev_t = -math.inf
    prev_end = -math.inf
    for k, rc in enumerate(raw_changes):
        where = f"formation.changes[{k}]"
        ct = _table(rc, where)
        _check_keys(ct, where, ("t", "phi", "duration"), required=("t", "phi"))
        t = _float(ct["t"], f"{where}.t")
        if t < t0:
            raise ScenarioError(f"{where}.t", f"expected t >= t0 = {t0!r}, found {t!r}")
        if t <= prev_t:
            raise ScenarioError(
                f"{where}.t", f"expected t > {prev_t!r} (strictly increasing), found {t!r}"
            )
        if t < prev_end:
            raise ScenarioError(
                f"{where}.t",
                f"expected t >= {prev_end!r} (end of the previous transition), found {t!r}",
            )
        duration = _nonneg(ct.get("duration", 0.0), f"{where}.duration")
        phi = _vector(ct["phi"], f"{where}.phi", n)
        changes.append(FormationChange(t=t, phi=phi, duration=duration))
        prev_t, prev_end = t, t + duration
    return FormationSpec(initial=initial, changes=tuple(changes))


# --------------------------------------------------------------------------- topology


def _parse_topology(
    raw: object,
    ids: tuple[int, ...],
    virtual: tuple[int, ...],
    seed: int,
    prefix: str = "topology",
) -> TopologySpec:
    """Validate and expand a topology table with :class:`cpf.graphs.GraphSpec`.

    The graph module's refusals become ScenarioError on ``<prefix>.<key>``.
    """
    tbl = _table(raw, prefix)
    try:
        spec = GraphSpec.parse(tbl, default_seed=seed)
        graph = spec.build(ids, no_input=virtual)
    except TopologyError as exc:
        raise ScenarioError(_join(prefix, exc.key), exc.message) from None
    leader = spec.leader
    if spec.family is Family.STAR and leader is None:
        leader = graph.ids[0]
    return TopologySpec(
        family=spec.family,
        ids=graph.ids,
        edges=tuple(sorted(graph.edges)),
        leader=leader,
        p=spec.p,
        seed=spec.seed,
    )


# --------------------------------------------------------------------------- entry points

_TOP_KEYS = (
    "schema",
    "fleet",
    "seed",
    "description",
    "time",
    "coordination",
    "controller",
    "topology",
    "formation",
    "paths",
    "vehicles",
    "network",
    "events",
)
_TOP_REQUIRED = (
    "schema",
    "fleet",
    "seed",
    "time",
    "coordination",
    "controller",
    "topology",
    "formation",
    "paths",
    "vehicles",
)


def parse_scenario(text: str, source: str = "<string>") -> Scenario:
    """Parse and validate scenario TOML text (schema 1).

    Args:
        text: the TOML document.
        source: where it came from (a file path, or ``"<string>"``); stored as
            ``source_path`` unless it is ``"<string>"``.

    Raises:
        ScenarioError: with the dotted field path and a one-line message;
            ``field == "<toml>"`` for TOML syntax errors.
    """
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError("<toml>", f"invalid TOML in {source}: {exc}") from None
    except ValueError as exc:  # an integer of more than 4300 digits
        why = str(exc).split(":")[0][:100]
        raise ScenarioError("<toml>", f"invalid TOML in {source}: {why}") from None
    except RecursionError:
        raise ScenarioError(
            "<toml>", f"invalid TOML in {source}: arrays or inline tables nested too deeply"
        ) from None

    if "schema" in doc:
        schema = _int(doc["schema"], "schema")
        if schema != SCHEMA_VERSION:
            raise ScenarioError("schema", f"expected {SCHEMA_VERSION}, found {_show(schema)}")
    _check_keys(doc, "", _TOP_KEYS, required=_TOP_REQUIRED)
    fleet = _str(doc["fleet"], "fleet")
    if not _NAME_RE.fullmatch(fleet):
        raise ScenarioError("fleet", f"expected a name matching [a-z0-9_-]+, found {_show(fleet)}")
    seed = _int(doc["seed"], "seed", minimum=0)
    description = _str(doc.get("description", ""), "description")

    time = _parse_time(doc["time"])

    raw_paths = _table(doc["paths"], "paths")
    paths = {name: _parse_path(name, rp) for name, rp in raw_paths.items()}

    raw_vehicles = doc["vehicles"]
    if not isinstance(raw_vehicles, list) or not raw_vehicles:
        raise ScenarioError(
            "vehicles", f"expected a non-empty array of tables, found {_found(raw_vehicles)}"
        )
    if len(raw_vehicles) > MAX_VEHICLES:
        raise ScenarioError(
            "vehicles", f"expected at most {MAX_VEHICLES} vehicles, found {len(raw_vehicles)}"
        )
    vehicles: list[VehicleSpec] = []
    seen: dict[int, int] = {}
    for k, rv in enumerate(raw_vehicles):
        v = _parse_vehicle(rv, f"vehicles[{k}]", paths)
        if v.id in seen:
            raise ScenarioError(
                f"vehicles[{k}].id", f"duplicate vehicle id {v.id} (also vehicles[{seen[v.id]}])"
            )
        seen[v.id] = k
        vehicles.append(v)
    vehicles.sort(key=lambda v: v.id)
    ids = tuple(v.id for v in vehicles)
    virtual = tuple(v.id for v in vehicles if v.is_virtual)
    n = len(ids)

    coordination = _parse_coordination(doc["coordination"], n)
    controller = _parse_controller(doc["controller"])
    topology = _parse_topology(doc["topology"], ids, virtual, seed)
    formation = _parse_formation(doc["formation"], n, time.t0)

    network = parse_network(
        _raw(_table(doc.get("network", {}), "network"), "network"),
        ids=ids, h=time.h, t0=time.t0,
    )
    _check_event_law(coordination, vehicles, seen, network)
    raw_events = doc.get("events", [])
    if not isinstance(raw_events, list):
        raise ScenarioError("events", f"expected an array of tables, found {_found(raw_events)}")
    events: list[TopologyEvent] = []
    for k, re_ in enumerate(raw_events):
        where = f"events[{k}]"
        et = _table(re_, where)
        _check_keys(et, where, ("t", "kind", "topology"), required=("t", "kind", "topology"))
        t = _float(et["t"], f"{where}.t")
        if t < time.t0:
            raise ScenarioError(f"{where}.t", f"expected t >= t0 = {time.t0!r}, found {t!r}")
        if events and t <= events[-1].t:
            raise ScenarioError(f"{where}.t", f"events must be in increasing t, found {t!r}")
        kind = _str(et["kind"], f"{where}.kind")
        if kind != "topology":
            raise ScenarioError(f"{where}.kind", f"expected one of: topology; found {_show(kind)}")
        top = _parse_topology(et["topology"], ids, virtual, seed, prefix=f"{where}.topology")
        events.append(TopologyEvent(t=t, topology=top))

    return Scenario(
        schema=SCHEMA_VERSION,
        fleet=fleet,
        seed=seed,
        description=description,
        time=time,
        coordination=coordination,
        controller=controller,
        topology=topology,
        formation=formation,
        paths=tuple(paths.values()),
        vehicles=tuple(vehicles),
        network=network,
        events=tuple(events),
        source_text=text,
        source_path=None if source == "<string>" else source,
    )


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario file (UTF-8 TOML, schema 1).

    Raises:
        ScenarioError: ``field == "<file>"`` if the file cannot be read, otherwise as
            :func:`parse_scenario`.
    """
    p = Path(path)
    try:
        with p.open("rb") as f:
            data = f.read(MAX_FILE_BYTES + 1)
    except (OSError, ValueError) as exc:  # ValueError: a NUL byte in the path
        raise ScenarioError("<file>", f"cannot read scenario {str(p)!r}: {exc}") from None
    if len(data) > MAX_FILE_BYTES:
        raise ScenarioError(
            "<file>", f"cannot read scenario {str(p)!r}: larger than {MAX_FILE_BYTES} bytes"
        )
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ScenarioError(
            "<file>", f"cannot read scenario {str(p)!r}: not UTF-8 text ({exc.reason} at byte "
            f"{exc.start})"
        ) from None
    return parse_scenario(text, source=str(p))


def _to_jsonable(obj: object) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _to_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, enum.Enum):
        return obj.value
    if isinstance(obj, dict):
        return {str(k): _to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_to_jsonable(v) for v in obj]
    return obj


def scenario_to_dict(scn: Scenario, *, include_source: bool = True) -> dict[str, Any]:
    """A JSON-serialisable dict of the validated scenario (for run metadata).

    Enums become their string values, tuples become lists, angles are in radians
    (as stored), topology edges are expanded ``[j, i]`` pairs. ``source_text`` (the
    raw TOML) is left out when ``include_source`` is False.
    """
    out: dict[str, Any] = _to_jsonable(scn)
    out["topology"]["family"] = scn.topology.family_name
    for ev, ev_out in zip(scn.events, out["events"], strict=True):
        ev_out["topology"]["family"] = ev.topology.family_name
    if not include_source:
        out.pop("source_text")
    return out
