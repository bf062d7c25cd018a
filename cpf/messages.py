"""The wire: every Zenoh key and every message of the fleet, in one place.

Nothing here does I/O.  This module owns:

* :class:`Keys` -- builds every key expression of one fleet's key space
  ``cpf/F/...`` and parses a received key back into a :class:`KeyInfo`
  (the ACL generator, the shim, the vehicles, the logger and the trace writer all
  use it; no other module spells a key);
* the Zenoh user names of the fleet's processes (:func:`user_name`);
* one frozen typed value per message, each with exactly one encoder
  (``encode_*``, value -> bytes) and one decoder (``decode_*``, bytes -> value):

  ======================  ============================  =============================
  message                 key                           value
  ======================  ============================  =============================
  chi                     ``vehicle/{i}/chi``           :class:`ChiMessage`
  telemetry               ``vehicle/{i}/state``         :class:`cpf.agent.Telemetry`
  heartbeat               ``vehicle/{i}/heartbeat``     :class:`Heartbeat`
  delivery                ``vehicle/{i}/inbox``         :class:`cpf.agent.Delivery`
  topology switch         ``vehicle/{i}/inbox``         :class:`cpf.agent.TopologySwitch`
  start (realtime)        ``vehicle/{i}/inbox``         :class:`Start`
  end                     ``vehicle/{i}/inbox``         :class:`End`
  grant (lockstep query)  ``vehicle/{i}/inbox``         :class:`Grant`
  ack (reply to a grant)  ``vehicle/{i}/inbox``         :class:`Ack`
  net event               ``net/event``                 :class:`NetEvent`
  run status              ``net/status``, control reply :class:`RunStatus`
  reject record           ``net/reject``, ``logger/..`` :class:`RejectRecord`
  logger done             ``logger/status``             :class:`LoggerDone`
  topology                ``topology``                  :class:`TopologyAnnouncement`
  control request         ``control/topology``          :class:`TopologyRequest`
  control reply           ``control/topology``          :class:`TopologyReply`
  ======================  ============================  =============================

Every decoder goes through one strict parser, :func:`parse`: a size limit per
message kind (:class:`Limits`), valid UTF-8 JSON, an object, schema version ``v``
exactly the integer 1 (``true`` is not 1), no ``NaN``/``Infinity``, no float that
overflows, no integer of more than 19 digits, nesting at most :data:`MAX_DEPTH`.
A decoder raises :class:`cpf.errors.MessageError` (with a :class:`Reason`) and
nothing else, whatever the bytes.  Semantic checks that need the run (bounds on
chi and t, sequence windows) belong to the receiver (see ``cpf.network.shim``).
"""

from __future__ import annotations

import enum
import json
import math
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, TypeVar

from cpf.agent import Delivery, Telemetry, TopologySwitch, Transmission
from cpf.errors import MessageError

SCHEMA_VERSION = 1
#: Deepest JSON nesting any message of the protocol needs (status: versions/edges/pair).
MAX_DEPTH = 6
#: Digits of the largest integer accepted (|n| < 10**19, beyond any seq, id or count).
MAX_INT_DIGITS = 19


class Reason(enum.Enum):
    """Why a message was rejected (the ``reason`` of MessageError)."""

    SIZE = "size"
    JSON = "json"
    DEPTH = "depth"
    SCHEMA = "schema"
    TYPE = "type"
    NONFINITE = "nonfinite"
    RANGE = "range"
    SENDER = "sender"
    SEQUENCE = "sequence"
    MISSING = "missing"
    KEY = "key"
    TIME = "time"


class Outcome(enum.Enum):
    DELIVERED = "delivered"
    DROPPED = "dropped"


# =========================================================================== keys
class Role(enum.Enum):
    """Role segment of liveliness keys ``cpf/F/alive/{role}/{id}`` and of user names."""

    SHIM = "shim"
    LOGGER = "logger"
    VEHICLE = "vehicle"
    OPERATOR = "operator"


def user_name(role: Role, ident: int = 0) -> str:
    """Zenoh user name of a process: ``vehicle-<i>``, ``logger``, ``operator``, ``shim``."""
    return f"vehicle-{ident}" if role is Role.VEHICLE else role.value


class KeyKind(enum.Enum):
    """What a key of the fleet's key space carries."""

    CHI = "chi"
    STATE = "state"
    INBOX = "inbox"
    HEARTBEAT = "heartbeat"
    NET_EVENT = "net/event"
    NET_STATUS = "net/status"
    NET_REJECT = "net/reject"
    LOGGER_REJECT = "logger/reject"
    LOGGER_STATUS = "logger/status"
    TOPOLOGY = "topology"
    CONTROL_TOPOLOGY = "control/topology"
    CONTROL_STATUS = "control/status"
    ALIVE = "alive"


_VEHICLE_LEAVES = {"chi": KeyKind.CHI, "state": KeyKind.STATE, "inbox": KeyKind.INBOX,
                   "heartbeat": KeyKind.HEARTBEAT}
_FLEET_KEYS = {k.value: k for k in KeyKind if "/" in k.value or k is KeyKind.TOPOLOGY}
_FLEET_RE = re.compile(r"^[A-Za-z0-9_-]+$")
_ID_RE = re.compile(r"^(0|[1-9][0-9]{0,8})$")


@dataclass(frozen=True)
class KeyInfo:
    """A parsed key: its kind, the vehicle id of ``vehicle/{i}/...`` keys, the role and
    id of ``alive/{role}/{id}`` keys."""

    kind: KeyKind
    vehicle: int | None = None
    role: Role | None = None
    ident: int | None = None


@dataclass(frozen=True)
class Keys:
    """The key space ``cpf/{fleet}/...`` of one fleet run: builds and parses every key.

    Args:
        fleet: the run's fleet name, one key chunk of ``[A-Za-z0-9_-]``.
    """

    fleet: str

    def __post_init__(self) -> None:
        if not isinstance(self.fleet, str) or not _FLEET_RE.match(self.fleet):
            raise MessageError(Reason.KEY.value, f"fleet {self.fleet!r} must match "
                                                 "[A-Za-z0-9_-]+")

    @property
    def prefix(self) -> str:
        return f"cpf/{self.fleet}"

    @property
    def everything(self) -> str:
        """``cpf/F/**``: the logger's subscription."""
        return f"{self.prefix}/**"

    # ---------------------------------------------------------------- vehicle keys
    def vehicle(self, vid: int, kind: KeyKind) -> str:
        if kind not in _VEHICLE_LEAVES.values():
            raise MessageError(Reason.KEY.value, f"{kind} is not a vehicle key")
        return f"{self.prefix}/vehicle/{_vid(vid)}/{kind.value}"

    def chi(self, vid: int) -> str:
        return self.vehicle(vid, KeyKind.CHI)

    def state(self, vid: int) -> str:
        return self.vehicle(vid, KeyKind.STATE)

    def inbox(self, vid: int) -> str:
        return self.vehicle(vid, KeyKind.INBOX)

    def heartbeat(self, vid: int) -> str:
        return self.vehicle(vid, KeyKind.HEARTBEAT)

    def all_vehicles(self, kind: KeyKind) -> str:
        """``cpf/F/vehicle/*/<leaf>``: one leaf of every vehicle."""
        if kind not in _VEHICLE_LEAVES.values():
            raise MessageError(Reason.KEY.value, f"{kind} is not a vehicle key")
        return f"{self.prefix}/vehicle/*/{kind.value}"

    # ---------------------------------------------------------------- fleet keys
    def of(self, kind: KeyKind) -> str:
        """A fleet-wide key (net/event, net/status, net/reject, logger/reject, topology,
        control/topology, control/status)."""
        if kind not in _FLEET_KEYS.values():
            raise MessageError(Reason.KEY.value, f"{kind} is not a fleet-wide key")
        return f"{self.prefix}/{kind.value}"

    @property
    def net_event(self) -> str:
        return self.of(KeyKind.NET_EVENT)

    @property
    def net_status(self) -> str:
        return self.of(KeyKind.NET_STATUS)

    @property
    def net_reject(self) -> str:
        return self.of(KeyKind.NET_REJECT)

    @property
    def logger_reject(self) -> str:
        return self.of(KeyKind.LOGGER_REJECT)

    @property
    def logger_status(self) -> str:
        return self.of(KeyKind.LOGGER_STATUS)

    @property
    def topology(self) -> str:
        return self.of(KeyKind.TOPOLOGY)

    @property
    def control_topology(self) -> str:
        return self.of(KeyKind.CONTROL_TOPOLOGY)

    @property
    def control_status(self) -> str:
        return self.of(KeyKind.CONTROL_STATUS)

    # ---------------------------------------------------------------- liveliness
    def alive(self, role: Role, ident: int = 0) -> str:
        return f"{self.prefix}/alive/{role.value}/{_vid(ident)}"

    def alive_of(self, role: Role | None = None) -> str:
        """``cpf/F/alive/**`` or ``cpf/F/alive/{role}/**``."""
        return f"{self.prefix}/alive/**" if role is None else f"{self.prefix}/alive/{role.value}/**"

    # ---------------------------------------------------------------- parsing
    def parse(self, key: str) -> KeyInfo:
        """The kind (and vehicle id, or role and id) of a key of this fleet.

        Raises:
            MessageError(reason='key'): not a key of this fleet's key space.
        """
        info = parse_key(key)
        if not key.startswith(f"cpf/{self.fleet}/"):
            raise MessageError(Reason.KEY.value, f"key {key[:120]!r} is outside {self.prefix}/**")
        return info


#: Keys parsed lately (the fleet's few keys come again and again: about 90,000 parses
#: a wall second in a logger at speed 60).  Bounded: a flood of distinct keys only
#: evicts; a bad key raises and is never kept.
_PARSED_KEYS: dict[str, KeyInfo] = {}
_PARSED_KEYS_MAX = 4096


def parse_key(key: str) -> KeyInfo:
    """The kind of a key ``cpf/<any fleet>/...``; MessageError(reason='key') otherwise."""
    if type(key) is not str:  # (a str subclass may compare or split otherwise: not kept)
        return _parse_key(key)
    info = _PARSED_KEYS.get(key)
    if info is None:
        info = _parse_key(key)  # raises for a bad key: never kept
        if len(_PARSED_KEYS) >= _PARSED_KEYS_MAX:
            _PARSED_KEYS.clear()  # bounded, and cheaper than LRU order for a rare flood
        _PARSED_KEYS[key] = info  # KeyInfo is frozen: sharing it is safe
    return info


def _parse_key(key: str) -> KeyInfo:
    if not isinstance(key, str) or len(key) > 256:
        raise MessageError(Reason.KEY.value, "key is not a string of at most 256 characters")
    parts = key.split("/")
    if len(parts) < 3 or parts[0] != "cpf" or not _FLEET_RE.match(parts[1]):
        raise MessageError(Reason.KEY.value, f"not a cpf key: {key[:120]!r}")
    rest = parts[2:]
    if rest[0] == "vehicle":
        if len(rest) == 3 and _ID_RE.match(rest[1]) and rest[2] in _VEHICLE_LEAVES:
            return KeyInfo(_VEHICLE_LEAVES[rest[2]], vehicle=int(rest[1]))
    elif rest[0] == "alive":
        if len(rest) == 3 and _ID_RE.match(rest[2]):
            try:
                role = Role(rest[1])
            except ValueError:
                pass
            else:
                return KeyInfo(KeyKind.ALIVE, role=role, ident=int(rest[2]))
    else:
        kind = _FLEET_KEYS.get("/".join(rest))
        if kind is not None:
            return KeyInfo(kind)
    raise MessageError(Reason.KEY.value, f"unknown key {key[:120]!r}")


def _vid(vid: int) -> int:
    if isinstance(vid, bool) or not isinstance(vid, int) or not 0 <= vid < 10**9:
        raise MessageError(Reason.KEY.value, f"id {vid!r} must be an integer in [0, 1e9)")
    return vid


# =========================================================================== strict parser
@dataclass(frozen=True)
class Limits:
    """Largest accepted payload of each message kind, bytes.

    A chi message is about 100 bytes and a telemetry sample about 1 KiB plus 30
    bytes per neighbour; the bounds leave a wide margin for fleets of 1,000
    vehicles on a complete graph while keeping one message's cost bounded.
    """

    chi: int = 1024
    heartbeat: int = 512
    state: int = 64 * 1024
    inbox: int = 32 * 1024
    grant: int = 4 * 1024 * 1024
    ack: int = 256 * 1024
    event: int = 4096
    event_batch: int = 1024 * 1024
    status: int = 4 * 1024 * 1024
    control: int = 64 * 1024
    topology: int = 1024 * 1024
    reject: int = 8192


LIMITS = Limits()


def _reject_constant(name: str) -> float:
    raise MessageError(Reason.NONFINITE.value, f"{name} is not a finite number")


def _finite_float(text: str) -> float:
    x = float(text)
    if not math.isfinite(x):
        raise MessageError(Reason.NONFINITE.value, f"{text[:40]} overflows a float")
    return x


def _bounded_int(text: str) -> int:
    digits = len(text) - (text[0] == "-")
    if digits > MAX_INT_DIGITS:
        raise MessageError(Reason.RANGE.value, f"integer of {digits} digits")
    return int(text)


def _depth_ok(obj: Any, limit: int) -> bool:
    """Whether the container ``obj`` nests at most ``limit`` levels (scalars are not
    visited: only containers can make a value deep)."""
    if limit <= 0:
        return False
    values = obj.values() if type(obj) is dict else obj
    for v in values:
        tv = type(v)
        if (tv is dict or tv is list) and not _depth_ok(v, limit - 1):
            return False
    return True


#: A payload without a run of 20 digits and without a three-digit exponent holds no
#: integer of more than 19 digits and no float literal that overflows (at most 19
#: integer digits times 10**99): it is decoded by the C parser without per-number
#: hooks (:data:`_FAST_JSON`).  Any other payload takes the strict path, number by
#: number (:data:`_STRICT_JSON`); both give the same result or the same error.
_NUMBER_CLASSES = bytes(
    0x30 if 0x30 <= b <= 0x39 else 0x65 if b in (0x45, 0x65) else 0x2B if b == 0x2B else 0x20
    for b in range(256))  # digits -> "0", e/E -> "e", "+" stays, anything else -> " "


def _number_risk(data: bytes) -> bool:
    """Whether ``data`` may hold an integer of more than 19 digits or an overflowing
    float literal (a run of 20 digits, or a three-digit non-negative exponent); two
    passes in C, not a regular expression."""
    t = data.translate(_NUMBER_CLASSES)
    return b"00000000000000000000" in t or b"e000" in t or b"e+000" in t


_FAST_JSON = json.JSONDecoder(parse_constant=_reject_constant)
_STRICT_JSON = json.JSONDecoder(parse_constant=_reject_constant, parse_float=_finite_float,
                                parse_int=_bounded_int)


def parse(raw: bytes | bytearray | memoryview | str, *, max_bytes: int) -> dict[str, Any]:
    """The one strict decoder of the protocol: bytes -> a JSON object of schema 1.

    Raises:
        MessageError: reason ``size`` (over ``max_bytes``), ``json`` (not UTF-8 JSON),
            ``nonfinite``, ``range`` (integer of more than 19 digits), ``depth``
            (nested deeper than MAX_DEPTH), ``type`` (not an object), ``schema``
            (``v`` is not the integer 1).  Never anything else.
    """
    if isinstance(raw, str):
        raw = raw.encode("utf-8", errors="surrogatepass")
    if len(raw) > max_bytes:
        raise MessageError(Reason.SIZE.value, f"{len(raw)} bytes, more than {max_bytes}")
    data = bytes(raw)
    try:
        decoder = _STRICT_JSON if _number_risk(data) else _FAST_JSON
        obj = decoder.decode(data.decode("utf-8"))
    except MessageError:
        raise
    except (ValueError, RecursionError) as exc:  # UnicodeDecodeError is a ValueError
        raise MessageError(Reason.JSON.value, f"not JSON: {str(exc)[:120]}") from None
    if not isinstance(obj, dict):
        raise MessageError(Reason.TYPE.value, f"message is a JSON {type(obj).__name__}, "
                                              "not an object")
    # fewer brackets than levels: shallow enough without a walk
    if (data.count(b"[") + data.count(b"{") > MAX_DEPTH
            and not _depth_ok(obj, MAX_DEPTH)):
        raise MessageError(Reason.DEPTH.value, f"nested deeper than {MAX_DEPTH}")
    v = obj.get("v")
    if isinstance(v, bool) or not isinstance(v, int) or v != SCHEMA_VERSION:
        raise MessageError(Reason.SCHEMA.value,
                           f"schema version {str(v)[:20]!r} != {SCHEMA_VERSION}")
    return obj


_ENCODER = json.JSONEncoder(separators=(",", ":"), allow_nan=False)


def dumps(obj: Mapping[str, Any]) -> bytes:
    """Compact JSON; refuses NaN/inf so nothing non-finite goes on the wire."""
    try:
        return _ENCODER.encode(obj).encode()
    except ValueError as exc:
        raise MessageError(Reason.NONFINITE.value, f"cannot encode: {exc}") from None


# =========================================================================== field readers
def _get(obj: Mapping[str, Any], name: str) -> Any:
    if name not in obj:
        raise MessageError(Reason.MISSING.value, f"field {name!r} missing")
    return obj[name]


def _num(obj: Mapping[str, Any], name: str) -> float:
    val = obj[name] if name in obj else _get(obj, name)
    if type(val) is float:  # the common case, first
        if val - val == 0.0:  # finite (inf - inf and nan - nan are nan)
            return val
        raise MessageError(Reason.NONFINITE.value, f"field {name!r} is not finite")
    if isinstance(val, bool) or not isinstance(val, int | float):
        raise MessageError(Reason.TYPE.value, f"field {name!r} is not a number")
    f = float(val)
    if not math.isfinite(f):
        raise MessageError(Reason.NONFINITE.value, f"field {name!r} is not finite")
    return f


def _opt_num(obj: Mapping[str, Any], name: str) -> float | None:
    if obj.get(name) is None:
        return None
    return _num(obj, name)


def _int(obj: Mapping[str, Any], name: str, minimum: int = 0) -> int:
    val = _get(obj, name)
    if isinstance(val, bool) or not isinstance(val, int):
        raise MessageError(Reason.TYPE.value, f"field {name!r} is not an integer")
    if val < minimum:
        raise MessageError(Reason.RANGE.value, f"field {name!r} is below {minimum}")
    return val


def _opt_int(obj: Mapping[str, Any], name: str, minimum: int = 0) -> int | None:
    if obj.get(name) is None:
        return None
    return _int(obj, name, minimum)


def _seq_or_none(obj: Mapping[str, Any], name: str) -> int:
    """A sequence number that may be absent or null (-1: none)."""
    return -1 if obj.get(name) is None else _int(obj, name, -1)


def _bool(obj: Mapping[str, Any], name: str) -> bool:
    val = _get(obj, name)
    if not isinstance(val, bool):
        raise MessageError(Reason.TYPE.value, f"field {name!r} is not a boolean")
    return val


def _str(obj: Mapping[str, Any], name: str, max_len: int = 1024) -> str:
    val = _get(obj, name)
    if not isinstance(val, str) or len(val) > max_len:
        raise MessageError(Reason.TYPE.value, f"field {name!r} is not a string of at most "
                                              f"{max_len} characters")
    return val


def _opt_str(obj: Mapping[str, Any], name: str, max_len: int = 1024) -> str | None:
    if obj.get(name) is None:
        return None
    return _str(obj, name, max_len)


def _list(obj: Mapping[str, Any], name: str) -> list[Any]:
    val = _get(obj, name)
    if not isinstance(val, list):
        raise MessageError(Reason.TYPE.value, f"field {name!r} is not a list")
    return val


def _objects(obj: Mapping[str, Any], name: str) -> list[Mapping[str, Any]]:
    items = _list(obj, name)
    if not all(isinstance(x, dict) for x in items):
        raise MessageError(Reason.TYPE.value, f"an item of {name!r} is not an object")
    return items


def _kind(obj: Mapping[str, Any], want: str) -> None:
    if obj.get("kind") != want:
        raise MessageError(Reason.TYPE.value,
                           f"expected a {want!r} message, got kind {str(obj.get('kind'))[:40]!r}")


def _vec(obj: Mapping[str, Any], name: str, n: int) -> tuple[float, ...] | None:
    val = obj.get(name)
    if val is None:
        return None
    if not isinstance(val, list) or len(val) != n:
        raise MessageError(Reason.TYPE.value, f"field {name!r} is not a list of {n} numbers")
    if all(type(x) is float and x - x == 0.0 for x in val):  # finite floats: the common case
        return tuple(val)
    return tuple(_num({name: x}, name) for x in val)


def _vec3(obj: Mapping[str, Any], name: str) -> tuple[float, float, float] | None:
    v = _vec(obj, name, 3)
    return None if v is None else (v[0], v[1], v[2])


def _vec2(obj: Mapping[str, Any], name: str) -> tuple[float, float] | None:
    v = _vec(obj, name, 2)
    return None if v is None else (v[0], v[1])


def _int_counts(obj: Mapping[str, Any], name: str) -> dict[str, int]:
    val = obj.get(name, {})
    if not isinstance(val, dict) or not all(
        isinstance(v, int) and not isinstance(v, bool) for v in val.values()
    ):
        raise MessageError(Reason.TYPE.value, f"field {name!r} is not an object of counts")
    return dict(val)


def _check_sender(vid: int, key_id: int | None) -> None:
    if key_id is not None and vid != key_id:
        raise MessageError(Reason.SENDER.value, f"id {vid} does not match the key's id {key_id}")


T = TypeVar("T")


def _decode(raw: bytes | bytearray | memoryview | str, max_bytes: int,
            build: Callable[[dict[str, Any]], T]) -> T:
    return build(parse(raw, max_bytes=max_bytes))


# =========================================================================== chi
@dataclass(frozen=True)
class ChiMessage:
    """One transmission of chi_i on ``vehicle/{i}/chi``.

    Attributes:
        tx: the transmission (sender id, seq, send time t s, chi).
        wall_ns: realtime only: the sender's wall clock at the put, ns since the epoch.
    """

    tx: Transmission
    wall_ns: int | None = None


def _chi_obj(tx: Transmission) -> dict[str, Any]:
    return {"v": SCHEMA_VERSION, "id": tx.src, "seq": tx.seq, "t": tx.t, "chi": tx.chi}


def _chi_from(obj: Mapping[str, Any], key_id: int | None) -> Transmission:
    vid = _int(obj, "id", 1)
    _check_sender(vid, key_id)
    return Transmission(src=vid, seq=_int(obj, "seq"), t=_num(obj, "t"), chi=_num(obj, "chi"))


def encode_chi(msg: ChiMessage) -> bytes:
    obj = _chi_obj(msg.tx)
    if msg.wall_ns is not None:
        obj["wall_ns"] = msg.wall_ns
    return dumps(obj)


def encode_chi_unstamped(tx: Transmission) -> bytes:
    """A transmission encoded ahead of its put, without its wall stamp: :func:`stamp_chi`
    adds the stamp at the put in a few bytes' concatenation (the encoding itself costs
    tens of us, which a realtime vehicle spends before its instant instead of at it)."""
    return dumps(_chi_obj(tx))


def stamp_chi(unstamped: bytes, wall_ns: int) -> bytes:
    """``unstamped`` (from :func:`encode_chi_unstamped`) with its wall stamp: the bytes
    ``encode_chi(ChiMessage(tx, wall_ns))`` gives (``wall_ns`` is the last member)."""
    return b"%b,\"wall_ns\":%d}" % (unstamped[:-1], wall_ns)


def decode_chi(raw: bytes | str, key_id: int | None = None) -> ChiMessage:
    """A chi message; ``key_id``: the id of the key it arrived on (must equal ``id``)."""
    def build(obj: dict[str, Any]) -> ChiMessage:
        return ChiMessage(_chi_from(obj, key_id), _opt_int(obj, "wall_ns"))

    return _decode(raw, LIMITS.chi, build)


# =========================================================================== heartbeat
@dataclass(frozen=True)
class Heartbeat:
    """A vehicle is alive and running (sent every HEARTBEAT_PERIOD_S of wall time, by a
    thread of its own): a frozen process (SIGSTOP, a debugger, swapping) stops them.

    Attributes:
        vid: the vehicle.  seq: the number of heartbeat periods since the epoch (strictly
        increasing, also across restarts of the vehicle).  t: its simulated time, s.
        wall_ns: its wall clock, ns since the epoch.
    """

    vid: int
    seq: int
    t: float
    wall_ns: int


#: Wall seconds between two heartbeats of a vehicle (the shim's freeze bound is at
#: least 2 s: four missed heartbeats).
HEARTBEAT_PERIOD_S = 0.5
#: A realtime vehicle's answer to the shim's probe of its inbox with no direct edge
#: (:func:`encode_ready`).
INBOX_READY = b'{"v":1,"kind":"ready"}'
#: Largest number of direct senders a ready message may list.
READY_DIRECT_MAX = 4096


def encode_ready(direct: Sequence[int] = ()) -> bytes:
    """A realtime vehicle's answer to the shim's probe of its inbox (a query on the inbox
    key, answered by a queryable declared after the inbox subscriber and after the
    subscribers of its direct edges): the shim's router knows the route to these
    subscriptions (docs/protocol.md, "Realtime start").  ``direct``: the senders whose
    chi the vehicle subscribed to (its direct edges), ascending."""
    if not direct:
        return INBOX_READY
    return dumps({"v": SCHEMA_VERSION, "kind": "ready", "direct": sorted(direct)})


def decode_ready(raw: bytes | str) -> tuple[int, ...]:
    """The direct senders listed by a ready message (MessageError if it is not one)."""
    def build(obj: dict[str, Any]) -> tuple[int, ...]:
        _kind(obj, "ready")
        if "direct" not in obj:
            return ()
        ids = _list(obj, "direct")
        if len(ids) > READY_DIRECT_MAX or not all(
                isinstance(j, int) and not isinstance(j, bool) and j >= 1 for j in ids):
            raise MessageError(Reason.TYPE.value, "field 'direct' is not a list of ids")
        return tuple(sorted(set(ids)))

    return _decode(raw, LIMITS.inbox, build)


def encode_heartbeat(hb: Heartbeat) -> bytes:
    return dumps({"v": SCHEMA_VERSION, "id": hb.vid, "seq": hb.seq, "t": hb.t,
                  "wall_ns": hb.wall_ns})


def decode_heartbeat(raw: bytes | str, key_id: int | None = None) -> Heartbeat:
    def build(obj: dict[str, Any]) -> Heartbeat:
        vid = _int(obj, "id", 1)
        _check_sender(vid, key_id)
        return Heartbeat(vid=vid, seq=_int(obj, "seq"), t=_num(obj, "t"),
                         wall_ns=_int(obj, "wall_ns"))

    return _decode(raw, LIMITS.heartbeat, build)


# =========================================================================== telemetry
def _v3(x: tuple[float, float, float] | None) -> list[float] | None:
    return None if x is None else [x[0], x[1], x[2]]


def encode_telemetry(tm: Telemetry) -> bytes:
    return dumps({
        "v": SCHEMA_VERSION,
        "id": tm.vehicle_id,
        "seq": tm.seq,
        "t": tm.t,
        "update": tm.update,
        "eta": _v3(tm.eta),
        "nu": _v3(tm.nu),
        "tau": _v3(tm.tau),
        "gamma": tm.gamma,
        "xi": tm.xi,
        "chi": tm.chi,
        "phi": tm.phi,
        "phi_dot": tm.phi_dot,
        "pf_error": tm.pf_error,
        "zeta": tm.zeta,
        "v_d": tm.v_d,
        "z1": _v3(tm.z1),
        "z2": _v3(tm.z2),
        "V": tm.V,
        "chi_hat": {str(j): val for j, val in tm.chi_hat},
        "topology_version": tm.topology_version,
        "late": tm.late,
    })


def decode_telemetry(raw: bytes | str, key_id: int | None = None) -> Telemetry:
    """A telemetry sample; ``key_id``: the id of the key it arrived on."""
    return decode_telemetry_obj(raw, key_id)[0]


def decode_telemetry_obj(raw: bytes | str, key_id: int | None = None
                         ) -> tuple[Telemetry, dict[str, Any]]:
    """:func:`decode_telemetry`, with the JSON object it was decoded from (for a reader
    of the raw fields, such as the logger's Foxglove derivation, without a second
    parse)."""
    def build(obj: dict[str, Any]) -> Telemetry:
        vid = _int(obj, "id", 1)
        _check_sender(vid, key_id)
        hats_raw = _get(obj, "chi_hat")
        if not isinstance(hats_raw, dict):
            raise MessageError(Reason.TYPE.value, "field 'chi_hat' is not an object")
        hats = []
        for k in hats_raw:
            if not _ID_RE.match(k):
                raise MessageError(Reason.TYPE.value, f"chi_hat key {k[:20]!r} is not an id")
            hats.append((int(k), _num(hats_raw, k)))
        return Telemetry(
            vehicle_id=vid,
            seq=_int(obj, "seq"),
            t=_num(obj, "t"),
            update=_bool(obj, "update"),
            xi=_num(obj, "xi"),
            chi=_num(obj, "chi"),
            phi=_num(obj, "phi"),
            phi_dot=_num(obj, "phi_dot"),
            chi_hat=tuple(sorted(hats)),
            topology_version=_int(obj, "topology_version"),
            eta=_vec3(obj, "eta"),
            nu=_vec3(obj, "nu"),
            tau=_vec3(obj, "tau"),
            gamma=_opt_num(obj, "gamma"),
            pf_error=_opt_num(obj, "pf_error"),
            zeta=_opt_num(obj, "zeta"),
            v_d=_opt_num(obj, "v_d"),
            z1=_vec3(obj, "z1"),
            z2=_vec3(obj, "z2"),
            V=_opt_num(obj, "V"),
            late=_opt_int(obj, "late") or 0,
        )

    obj = parse(raw, max_bytes=LIMITS.state)
    return build(obj), obj


# =========================================================================== inbox
def _delivery_obj(d: Delivery) -> dict[str, Any]:
    return {"v": SCHEMA_VERSION, "kind": "delivery", "t_deliver": d.t_deliver, "src": d.src,
            "chi": d.chi, "t_send": d.t_send, "seq": d.seq}


def _delivery_from(obj: Mapping[str, Any]) -> Delivery:
    _kind(obj, "delivery")
    return Delivery(t_deliver=_num(obj, "t_deliver"), src=_int(obj, "src", 1),
                    chi=_num(obj, "chi"), t_send=_num(obj, "t_send"), seq=_int(obj, "seq"))


def _switch_obj(sw: TopologySwitch) -> dict[str, Any]:
    return {"v": SCHEMA_VERSION, "kind": "switch", "t_effective": sw.t_effective,
            "version": sw.version, "neighbors": list(sw.neighbors), "kc": sw.kc}


def _switch_from(obj: Mapping[str, Any]) -> TopologySwitch:
    _kind(obj, "switch")
    nb = _list(obj, "neighbors")
    if not all(isinstance(j, int) and not isinstance(j, bool) and j >= 1 for j in nb):
        raise MessageError(Reason.TYPE.value, "field 'neighbors' is not a list of ids")
    kc = _num(obj, "kc")
    if kc < 0:
        raise MessageError(Reason.RANGE.value, "field 'kc' is negative")
    return TopologySwitch(t_effective=_num(obj, "t_effective"), version=_int(obj, "version", 1),
                          neighbors=tuple(nb), kc=kc)


@dataclass(frozen=True)
class Start:
    """Realtime start: simulated time t0 (s) corresponds to wall time ``wall0`` (s since
    the epoch); the fleet runs at ``speed`` simulated seconds per wall second.

    To a restarted vehicle (a rejoin) the shim also gives the last sequence numbers it
    accepted from it, ``chi_seq`` and ``state_seq`` (-1: none): the vehicle, resumed from
    its checkpoint, publishes nothing up to them (its predecessor already did).
    """

    wall0: float
    t0: float
    speed: float
    chi_seq: int = -1
    state_seq: int = -1


@dataclass(frozen=True)
class End:
    """The shim has received this vehicle's last transmission and telemetry sample: the
    vehicle may close its session (closing earlier could lose what is still queued)."""

    t: float


#: Items of one :class:`InboxBatch` at most (the shim sends a longer dispatch in several).
INBOX_BATCH_MAX = 64


@dataclass(frozen=True)
class InboxBatch:
    """Realtime: the deliveries and topology switches the shim has for one receiver at
    one dispatch, in the order the receiver queues them (one put instead of one each).
    At most :data:`INBOX_BATCH_MAX` items, and at least one."""

    items: tuple[Delivery | TopologySwitch, ...]


InboxMessage = Delivery | TopologySwitch | Start | End | InboxBatch

_BATCH_HEAD = b'{"v":%d,"kind":"batch","items":[' % SCHEMA_VERSION


def encode_inbox_item(item: Delivery | TopologySwitch) -> bytes:
    """One delivery or switch as encoded alone (also an item of a batch)."""
    return dumps(_delivery_obj(item) if isinstance(item, Delivery) else _switch_obj(item))


def encode_batch(items: Sequence[bytes]) -> bytes:
    """An :class:`InboxBatch` from its items encoded by :func:`encode_inbox_item` (the
    shim encodes a delivery once for all its receivers)."""
    if not 1 <= len(items) <= INBOX_BATCH_MAX:
        raise MessageError(Reason.RANGE.value,
                           f"a batch holds 1 to {INBOX_BATCH_MAX} items, not {len(items)}")
    return _BATCH_HEAD + b",".join(items) + b"]}"


def encode_inbox(msg: InboxMessage) -> bytes:
    """A realtime inbox message (delivery, topology switch, batch of them, start, end)."""
    if isinstance(msg, Delivery | TopologySwitch):
        return encode_inbox_item(msg)
    if isinstance(msg, InboxBatch):
        return encode_batch([encode_inbox_item(i) for i in msg.items])
    if isinstance(msg, End):
        return dumps({"v": SCHEMA_VERSION, "kind": "end", "t": msg.t})
    return dumps({"v": SCHEMA_VERSION, "kind": "start", "wall0": msg.wall0, "t0": msg.t0,
                  "speed": msg.speed, "chi_seq": msg.chi_seq, "state_seq": msg.state_seq})


def decode_inbox(raw: bytes | str) -> InboxMessage:
    def build(obj: dict[str, Any]) -> InboxMessage:
        kind = obj.get("kind")
        if kind == "delivery":
            return _delivery_from(obj)
        if kind == "switch":
            return _switch_from(obj)
        if kind == "start":
            speed = _num(obj, "speed")
            if speed <= 0:
                raise MessageError(Reason.RANGE.value, "field 'speed' is not positive")
            return Start(wall0=_num(obj, "wall0"), t0=_num(obj, "t0"), speed=speed,
                         chi_seq=_seq_or_none(obj, "chi_seq"),
                         state_seq=_seq_or_none(obj, "state_seq"))
        if kind == "end":
            return End(t=_num(obj, "t"))
        if kind == "batch":
            items = _objects(obj, "items")
            if not 1 <= len(items) <= INBOX_BATCH_MAX:
                raise MessageError(Reason.RANGE.value, f"a batch of {len(items)} items (1 to "
                                                       f"{INBOX_BATCH_MAX})")
            return InboxBatch(tuple(_switch_from(i) if i.get("kind") == "switch"
                                    else _delivery_from(i) for i in items))
        raise MessageError(Reason.TYPE.value, f"unknown inbox kind {str(kind)[:40]!r}")

    return _decode(raw, LIMITS.inbox, build)


# =========================================================================== grant / ack
@dataclass(frozen=True)
class Grant:
    """Lockstep grant number ``n``: advance to T (s), applying ``events`` on the way;
    ``final`` ends the run."""

    n: int
    T: float
    final: bool
    deliveries: tuple[Delivery, ...] = ()
    switches: tuple[TopologySwitch, ...] = ()


def encode_grant(g: Grant) -> bytes:
    return dumps({"v": SCHEMA_VERSION, "kind": "grant", "n": g.n, "T": g.T, "final": g.final,
                  "deliveries": [_delivery_obj(d) for d in g.deliveries],
                  "switches": [_switch_obj(s) for s in g.switches]})


def decode_grant(raw: bytes | str) -> Grant:
    def build(obj: dict[str, Any]) -> Grant:
        _kind(obj, "grant")
        return Grant(n=_int(obj, "n"), T=_num(obj, "T"), final=_bool(obj, "final"),
                     deliveries=tuple(_delivery_from(d) for d in _objects(obj, "deliveries")),
                     switches=tuple(_switch_from(s) for s in _objects(obj, "switches")))

    return _decode(raw, LIMITS.grant, build)


@dataclass(frozen=True)
class Ack:
    """A vehicle's acknowledgement of grant ``n``.

    Attributes:
        vid: the vehicle.  n: the grant.  t: its time after the grant, s.
        p: its position (x, y) m after the grant; p_send: at its last transmission.
        next_send: its next transmission instant, s.
        state_seq, chi_seq: last sequence numbers it published (-1: none yet).
        transmissions: what it transmitted during the grant, in time order.
        non_neighbour: deliveries ignored because the sender is not a neighbour.
        stale: deliveries ignored as stale or duplicate.
        unapplied: deliveries refused because their instant was already past.
    """

    vid: int
    n: int
    t: float
    next_send: float
    state_seq: int
    chi_seq: int
    transmissions: tuple[Transmission, ...]
    p: tuple[float, float] | None = None
    p_send: tuple[float, float] | None = None
    non_neighbour: int = 0
    stale: int = 0
    unapplied: int = 0


def encode_ack(a: Ack) -> bytes:
    return dumps({
        "v": SCHEMA_VERSION, "kind": "ack", "id": a.vid, "n": a.n, "t": a.t,
        "p": None if a.p is None else list(a.p),
        "p_send": None if a.p_send is None else list(a.p_send),
        "next_send": a.next_send, "state_seq": a.state_seq, "chi_seq": a.chi_seq,
        "ignored": {"non_neighbour": a.non_neighbour, "stale": a.stale,
                    "unapplied": a.unapplied},
        "transmissions": [_chi_obj(tx) for tx in a.transmissions],
    })


def decode_ack(raw: bytes | str, vid: int, n: int) -> Ack:
    """The ack of grant ``n`` from vehicle ``vid``; anything else is a MessageError."""
    def build(obj: dict[str, Any]) -> Ack:
        _kind(obj, "ack")
        if _int(obj, "id", 1) != vid or _int(obj, "n") != n:
            raise MessageError(Reason.SEQUENCE.value, f"not the ack of grant {n} from {vid}")
        ignored = _int_counts(obj, "ignored")
        return Ack(
            vid=vid, n=n, t=_num(obj, "t"), next_send=_num(obj, "next_send"),
            state_seq=_int(obj, "state_seq", -1), chi_seq=_int(obj, "chi_seq", -1),
            transmissions=tuple(_chi_from(x, vid) for x in _objects(obj, "transmissions")),
            p=_vec2(obj, "p"), p_send=_vec2(obj, "p_send"),
            non_neighbour=ignored.get("non_neighbour", 0), stale=ignored.get("stale", 0),
            unapplied=ignored.get("unapplied", 0),
        )

    return _decode(raw, LIMITS.ack, build)


# =========================================================================== net/event
@dataclass(frozen=True)
class NetEvent:
    """One transmission along one edge j->i: delivered (with delay) or dropped (reason).

    Attributes:
        seq: shim's event counter.  t_send s; t_deliver s (None when dropped);
        delay s (None when dropped); reason: None when delivered.
        range_m: acoustic edge: sender-receiver distance at the send instant, m, in
            [0, MAX_RANGE_M].  snr_db: sonar model: SNR at the receiver, dB, |snr| <=
            MAX_ABS_SNR_DB.  p_loss: acoustic edge: the loss probability the channel's
            draw was made against, in [0, 1].  Each None (and absent from the JSON) when
            it does not apply.
    """

    seq: int
    src: int
    dst: int
    tx_seq: int
    t_send: float
    outcome: Outcome
    t_deliver: float | None = None
    delay: float | None = None
    reason: str | None = None
    range_m: float | None = None
    snr_db: float | None = None
    p_loss: float | None = None


#: Bounds of the acoustic fields of a net event (a decoder refuses values beyond them).
#: The SNR bound covers every SNR the sonar model produces over ranges up to MAX_RANGE_M
#: with any valid parameters: SNR <= SL <= 250 dB; SNR >= 50 - TL - (140 + 60) dB with
#: TL <= 2 * 10 log10(1e9) + alpha(1000 kHz) * 1e6 km = 180 + 318.9 * 1e6 dB, ~ -3.2e8 dB
#: (a 1 MHz carrier loses 1e4 dB in 31 km already).
MAX_RANGE_M = 1e9
MAX_ABS_SNR_DB = 1e9


def net_event_obj(ev: NetEvent) -> dict[str, Any]:
    """The JSON object of a net event (also what the simulator's trace holds); the
    acoustic fields only when set."""
    obj: dict[str, Any] = {
        "v": SCHEMA_VERSION, "seq": ev.seq, "t": ev.t_send, "src": ev.src, "dst": ev.dst,
        "tx_seq": ev.tx_seq, "t_send": ev.t_send, "outcome": ev.outcome.value,
        "t_deliver": ev.t_deliver, "delay": ev.delay, "reason": ev.reason}
    if ev.range_m is not None:
        obj["range_m"] = ev.range_m
    if ev.snr_db is not None:
        obj["snr_db"] = ev.snr_db
    if ev.p_loss is not None:
        obj["p_loss"] = ev.p_loss
    return obj


def _opt_bounded(obj: Mapping[str, Any], name: str, lo: float, hi: float) -> float | None:
    x = _opt_num(obj, name)
    if x is not None and not lo <= x <= hi:
        raise MessageError(Reason.RANGE.value, f"field {name!r} = {x!r} outside [{lo}, {hi}]")
    return x


def encode_net_event(ev: NetEvent) -> bytes:
    """``dumps(net_event_obj(ev))``, byte for byte; a delivery without acoustic fields
    (what a realtime shim encodes about 5,000 times a second at speed 60) is written
    directly, at a third of the cost."""
    t, dl, de = ev.t_send, ev.t_deliver, ev.delay
    if (ev.reason is None and ev.range_m is None and ev.snr_db is None and ev.p_loss is None
            and type(t) is float and type(dl) is float and type(de) is float
            and t - t == 0.0 and dl - dl == 0.0 and de - de == 0.0  # finite
            and type(ev.seq) is int and type(ev.src) is int and type(ev.dst) is int
            and type(ev.tx_seq) is int):
        try:  # json writes a float as float.__repr__ and an int as int.__repr__
            return (f'{{"v":{SCHEMA_VERSION},"seq":{ev.seq},"t":{t!r},"src":{ev.src},'
                    f'"dst":{ev.dst},"tx_seq":{ev.tx_seq},"t_send":{t!r},"outcome":'
                    f'{_OUTCOME_JSON[ev.outcome]},"t_deliver":{dl!r},"delay":{de!r},'
                    '"reason":null}').encode()
        except (KeyError, ValueError):  # not an Outcome; an int beyond str()'s limit
            pass  # dumps says what is wrong, as for any other event
    return dumps(net_event_obj(ev))


_OUTCOME_JSON = {o: json.dumps(o.value) for o in Outcome}


#: Net events in one :func:`encode_net_events` batch at most.
NET_EVENT_BATCH_MAX = 256

_EVENTS_HEAD = b'{"v":%d,"kind":"events","events":[' % SCHEMA_VERSION


def encode_net_events(encoded: Sequence[bytes]) -> bytes:
    """1 to :data:`NET_EVENT_BATCH_MAX` net events, each encoded by
    :func:`encode_net_event`, in one message on ``net/event`` (the shim's batches: one
    put per realtime dispatch or lockstep round; the logger writes each event as its
    own record, byte for byte as encoded alone)."""
    if not 1 <= len(encoded) <= NET_EVENT_BATCH_MAX:
        raise MessageError(Reason.RANGE.value, f"a batch holds 1 to {NET_EVENT_BATCH_MAX} "
                                               f"net events, not {len(encoded)}")
    return _EVENTS_HEAD + b",".join(encoded) + b"]}"


def is_net_event_batch(raw: bytes) -> bool:
    """Whether a ``net/event`` payload is a batch (:func:`encode_net_events`)."""
    return raw.startswith(_EVENTS_HEAD)


def split_net_events(raw: bytes | str) -> list[bytes]:
    """The events of a batch, each as :func:`encode_net_event` encodes it alone (to be
    decoded and checked one by one); MessageError if the batch itself is bad."""
    return [data for data, _obj in split_net_event_items(raw)]


def split_net_event_items(raw: bytes | str) -> list[tuple[bytes, Mapping[str, Any]]]:
    """The events of a batch, each as encoded alone and as parsed (one strict parse of
    the whole batch: its bounds on depth, numbers and integers hold for every event);
    :func:`net_event_of` then checks one without parsing it again.  MessageError if the
    batch itself is bad."""
    obj = parse(raw, max_bytes=LIMITS.event_batch)
    _kind(obj, "events")
    items = _objects(obj, "events")
    if not 1 <= len(items) <= NET_EVENT_BATCH_MAX:
        raise MessageError(Reason.RANGE.value, f"a batch of {len(items)} net events (1 to "
                                               f"{NET_EVENT_BATCH_MAX})")
    return [(dumps(item), item) for item in items]


def _build_net_event(obj: Mapping[str, Any]) -> NetEvent:
    out_raw = _get(obj, "outcome")
    try:
        outcome = Outcome(out_raw)
    except (ValueError, TypeError):
        raise MessageError(Reason.TYPE.value, f"bad outcome {str(out_raw)[:40]!r}") from None
    return NetEvent(seq=_int(obj, "seq"), src=_int(obj, "src", 1), dst=_int(obj, "dst", 1),
                    tx_seq=_int(obj, "tx_seq"), t_send=_num(obj, "t_send"), outcome=outcome,
                    t_deliver=_opt_num(obj, "t_deliver"), delay=_opt_num(obj, "delay"),
                    reason=_opt_str(obj, "reason", 64),
                    range_m=_opt_bounded(obj, "range_m", 0.0, MAX_RANGE_M),
                    snr_db=_opt_bounded(obj, "snr_db", -MAX_ABS_SNR_DB, MAX_ABS_SNR_DB),
                    p_loss=_opt_bounded(obj, "p_loss", 0.0, 1.0))


def decode_net_event(raw: bytes | str) -> NetEvent:
    return _decode(raw, LIMITS.event, _build_net_event)


def net_event_of(data: bytes, obj: Mapping[str, Any]) -> NetEvent:
    """:func:`decode_net_event` of ``data``, an event of a batch, given ``obj``, its
    parsed form (:func:`split_net_event_items`): the same verdict without a second
    parse (size, schema and fields are checked here; depth and numbers were checked
    with the batch, and an event nests one level less than its batch)."""
    if len(data) > LIMITS.event:
        raise MessageError(Reason.SIZE.value, f"{len(data)} bytes, more than {LIMITS.event}")
    v = obj.get("v")
    if isinstance(v, bool) or not isinstance(v, int) or v != SCHEMA_VERSION:
        raise MessageError(Reason.SCHEMA.value,
                           f"schema version {str(v)[:20]!r} != {SCHEMA_VERSION}")
    return _build_net_event(obj)


# =========================================================================== topology
@dataclass(frozen=True)
class TopologyAnnouncement:
    """The current topology: version, edges (j, i), gains, effective instant (s).

    ``requested_by``: the role that asked for this version (None: the scenario).
    """

    version: int
    t_effective: float
    ids: tuple[int, ...]
    edges: tuple[tuple[int, int], ...]
    h: float
    kc: float | None
    Kc: tuple[float, ...]
    rho: float
    gains_mode: str = "auto"
    requested_by: str | None = None
    extra: Mapping[str, Any] = field(default_factory=dict)

    def neighbors(self, vid: int) -> tuple[int, ...]:
        return tuple(sorted(j for j, i in self.edges if i == vid))

    def kc_of(self, vid: int) -> float:
        return self.Kc[self.ids.index(vid)]

    def switch_for(self, vid: int) -> TopologySwitch:
        return TopologySwitch(t_effective=self.t_effective, version=self.version,
                              neighbors=self.neighbors(vid), kc=self.kc_of(vid))


def topology_obj(top: TopologyAnnouncement) -> dict[str, Any]:
    """The JSON object of an announcement (also embedded in status and run metadata)."""
    obj: dict[str, Any] = {
        "v": SCHEMA_VERSION,
        "version": top.version,
        "t": top.t_effective,
        "t_effective": top.t_effective,
        "ids": list(top.ids),
        "edges": [[j, i] for j, i in top.edges],
        "edges_text": ",".join(f"{j}->{i}" for j, i in top.edges),
        "h": top.h,
        "kc": top.kc,
        "Kc": list(top.Kc),
        "rho": top.rho,
        "gains_mode": top.gains_mode,
        **dict(top.extra),
    }
    if top.requested_by is not None:
        obj["requested_by"] = top.requested_by
    return obj


def topology_from_obj(obj: Mapping[str, Any]) -> TopologyAnnouncement:
    """An announcement from its JSON object (validated; MessageError otherwise)."""
    ids_raw = _list(obj, "ids")
    edges_raw = _list(obj, "edges")
    kc_raw = _list(obj, "Kc")
    if not all(isinstance(i, int) and not isinstance(i, bool) and i >= 0 for i in ids_raw):
        raise MessageError(Reason.TYPE.value, "field 'ids' is not a list of integers")
    if not all(
        isinstance(e, list) and len(e) == 2
        and all(isinstance(x, int) and not isinstance(x, bool) for x in e)
        for e in edges_raw
    ):
        raise MessageError(Reason.TYPE.value, "field 'edges' is not a list of [j, i] pairs")
    if len(kc_raw) != len(ids_raw):
        raise MessageError(Reason.TYPE.value, "field 'Kc' is not a list with one gain per id")
    return TopologyAnnouncement(
        version=_int(obj, "version"),
        t_effective=_num(obj, "t_effective"),
        ids=tuple(ids_raw),
        edges=tuple((int(e[0]), int(e[1])) for e in edges_raw),
        h=_num(obj, "h"),
        kc=_opt_num(obj, "kc"),
        Kc=tuple(_num({"k": x}, "k") for x in kc_raw),
        rho=_num(obj, "rho"),
        gains_mode=_opt_str(obj, "gains_mode", 64) or "auto",
        requested_by=_opt_str(obj, "requested_by", 64),
    )


def encode_topology(top: TopologyAnnouncement) -> bytes:
    return dumps(topology_obj(top))


def decode_topology(raw: bytes | str) -> TopologyAnnouncement:
    return _decode(raw, LIMITS.topology, topology_from_obj)


# =========================================================================== run status
class RunState(enum.Enum):
    """What a run status says."""

    RUNNING = "running"
    VEHICLE_LOST = "vehicle-lost"  # its token went away before the end (killed, crashed)
    VEHICLE_FROZEN = "vehicle-frozen"  # no heartbeat for longer than the freeze bound
    VEHICLE_RESUMED = "vehicle-resumed"  # heartbeats again; ``since``: when it froze
    VEHICLE_REJOINED = "vehicle-rejoined"  # restarted and back; ``since``: when it left
    #: realtime: the fleet does not keep up with its speed: a transmission of
    #: ``vehicle`` of instant ``since`` arrived more than h after it, or (no vehicle) a
    #: pass of the shim's loop at ``since`` took more than h
    BEHIND = "behind"
    FAULT = "fault"  # the run failed; ``faults`` says why
    ENDED = "ended"


@dataclass(frozen=True)
class RunStatus:
    """The shim's status: published on ``net/status`` and answered on ``control/status``.

    Attributes:
        state: running, vehicle-lost (``vehicle`` left), fault, ended.
        t: simulated time, s.  mode: lockstep/realtime.  fleet: the fleet name.
        grants, delivered, dropped: counters; dropped_by_reason: drops per reason.
        topology_version: the version holding at t; versions: every announcement.
        alive: liveliness keys alive.  rejected: rejected messages per reason.
        lost: vehicles that left before the end; remaining_globally_reachable and
        remaining_detail: what the graph without them keeps.
        expected: with ``ended``: last sequence number per key (the logger's goal).
        faults: what went wrong so far, one line each (lost, frozen, restarted
        vehicles with their intervals; the failure of a ``fault`` status).
        vehicle: with the ``vehicle-*`` states: the vehicle concerned.
        since: with ``vehicle-resumed``/``vehicle-rejoined``: the simulated time at which
        the outage began, s (the status's ``t`` is when it ended); with ``behind``: the
        instant of the late message.
    """

    state: RunState
    t: float
    mode: str = ""
    fleet: str = ""
    grants: int = 0
    delivered: int = 0
    dropped: int = 0
    dropped_by_reason: Mapping[str, int] = field(default_factory=dict)
    topology_version: int = 0
    versions: tuple[TopologyAnnouncement, ...] = ()
    alive: tuple[str, ...] = ()
    rejected: Mapping[str, int] = field(default_factory=dict)
    lost: tuple[int, ...] = ()
    remaining_globally_reachable: bool = True
    remaining_detail: str = ""
    expected: Mapping[str, int] | None = None
    faults: tuple[str, ...] = ()
    vehicle: int | None = None
    since: float | None = None


def status_obj(st: RunStatus) -> dict[str, Any]:
    obj: dict[str, Any] = {
        "v": SCHEMA_VERSION, "state": st.state.value, "t": st.t, "mode": st.mode,
        "fleet": st.fleet, "grants": st.grants, "delivered": st.delivered,
        "dropped": st.dropped, "dropped_by_reason": dict(st.dropped_by_reason),
        "topology_version": st.topology_version,
        "versions": [topology_obj(v) for v in st.versions],
        "alive": list(st.alive), "rejected": dict(st.rejected), "lost": list(st.lost),
        "remaining_globally_reachable": st.remaining_globally_reachable,
        "remaining_detail": st.remaining_detail, "faults": list(st.faults),
    }
    if st.expected is not None:
        obj["expected"] = dict(st.expected)
    if st.vehicle is not None:
        obj["vehicle"] = st.vehicle
    if st.since is not None:
        obj["since"] = st.since
    return obj


def encode_status(st: RunStatus) -> bytes:
    return dumps(status_obj(st))


def decode_status(raw: bytes | str) -> RunStatus:
    def build(obj: dict[str, Any]) -> RunStatus:
        try:
            state = RunState(obj.get("state"))
        except ValueError:
            raise MessageError(Reason.TYPE.value,
                               f"bad status state {str(obj.get('state'))[:40]!r}") from None
        expected = None
        if obj.get("expected") is not None:
            expected = _int_counts(obj, "expected")
        alive = _list(obj, "alive") if "alive" in obj else []
        lost = _list(obj, "lost") if "lost" in obj else []
        faults = _list(obj, "faults") if "faults" in obj else []
        if not all(isinstance(a, str) for a in alive + faults):
            raise MessageError(Reason.TYPE.value, "'alive'/'faults' are not lists of strings")
        if not all(isinstance(i, int) and not isinstance(i, bool) for i in lost):
            raise MessageError(Reason.TYPE.value, "'lost' is not a list of ids")
        versions = _objects(obj, "versions") if "versions" in obj else []
        rgr = obj.get("remaining_globally_reachable", True)
        if not isinstance(rgr, bool):
            raise MessageError(Reason.TYPE.value, "'remaining_globally_reachable' is not a bool")
        return RunStatus(
            state=state, t=_num(obj, "t"), mode=_opt_str(obj, "mode", 32) or "",
            fleet=_opt_str(obj, "fleet", 128) or "", grants=_opt_int(obj, "grants") or 0,
            delivered=_opt_int(obj, "delivered") or 0, dropped=_opt_int(obj, "dropped") or 0,
            dropped_by_reason=_int_counts(obj, "dropped_by_reason"),
            topology_version=_opt_int(obj, "topology_version") or 0,
            versions=tuple(topology_from_obj(v) for v in versions),
            alive=tuple(alive), rejected=_int_counts(obj, "rejected"), lost=tuple(lost),
            remaining_globally_reachable=rgr,
            remaining_detail=_opt_str(obj, "remaining_detail", 4096) or "",
            expected=expected, faults=tuple(faults), vehicle=_opt_int(obj, "vehicle"),
            since=_opt_num(obj, "since"),
        )

    return _decode(raw, LIMITS.status, build)


# =========================================================================== rejects
@dataclass(frozen=True)
class RejectRecord:
    """A message a receiver refused (``net/reject`` by the shim, ``logger/reject``).

    Attributes:
        t: simulated time of the refusal, s.  key: where the message arrived.
        reason: the :class:`Reason` value.  detail: one line.  size: payload bytes.
        count: refusals of this (sender key, reason) summarised by this record (the
        shim records at most one per second per sender and reason).
        payload: the start of the payload (logger only).
    """

    t: float
    key: str
    reason: str
    detail: str
    size: int = 0
    count: int = 1
    payload: str | None = None


def encode_reject(r: RejectRecord) -> bytes:
    obj: dict[str, Any] = {"v": SCHEMA_VERSION, "t": r.t, "key": r.key[:256],
                           "reason": r.reason, "detail": r.detail[:512], "size": r.size,
                           "count": r.count}
    if r.payload is not None:
        obj["payload"] = r.payload
    return dumps(obj)


def decode_reject(raw: bytes | str) -> RejectRecord:
    def build(obj: dict[str, Any]) -> RejectRecord:
        return RejectRecord(t=_num(obj, "t"), key=_str(obj, "key", 256),
                            reason=_str(obj, "reason", 64), detail=_str(obj, "detail", 1024),
                            size=_opt_int(obj, "size") or 0, count=_opt_int(obj, "count") or 1,
                            payload=_opt_str(obj, "payload", 4096))

    return _decode(raw, LIMITS.reject, build)


# =========================================================================== logger
@dataclass(frozen=True)
class LoggerDone:
    """The logger has finished the trace (``logger/status``, after the shim's ``ended``):
    how it ended (``ended`` or ``incomplete``) and its counts.  The shim takes the
    logger as finished only on this message, never on its token's disappearance alone
    (a frozen logger loses its token too)."""

    end: str
    received: int
    written: int
    rejected: int
    missing: int


def encode_logger_done(d: LoggerDone) -> bytes:
    return dumps({"v": SCHEMA_VERSION, "kind": "logger-done", "end": d.end,
                  "received": d.received, "written": d.written, "rejected": d.rejected,
                  "missing": d.missing})


def decode_logger_done(raw: bytes | str) -> LoggerDone:
    def build(obj: dict[str, Any]) -> LoggerDone:
        _kind(obj, "logger-done")
        return LoggerDone(end=_str(obj, "end", 32), received=_int(obj, "received"),
                          written=_int(obj, "written"), rejected=_int(obj, "rejected"),
                          missing=_int(obj, "missing"))

    return _decode(raw, LIMITS.reject, build)


# =========================================================================== control
@dataclass(frozen=True)
class TopologyRequest:
    """``cpf topology set``: exactly one of ``edges`` ("j->i,...") or ``family``
    (with optional ``leader``, ``p``, ``seed``)."""

    edges: str | None = None
    family: str | None = None
    leader: int | None = None
    p: float | None = None
    seed: int | None = None

    def __post_init__(self) -> None:
        if (self.edges is None) == (self.family is None):
            raise MessageError(Reason.TYPE.value, "give exactly one of 'edges' or 'family'")

    def as_spec(self) -> dict[str, Any]:
        """The request as a mapping with only the fields that were given."""
        return {k: v for k, v in (("edges", self.edges), ("family", self.family),
                                  ("leader", self.leader), ("p", self.p),
                                  ("seed", self.seed)) if v is not None}


def encode_topology_request(r: TopologyRequest) -> bytes:
    return dumps({"v": SCHEMA_VERSION, "kind": "topology-request", **r.as_spec()})


def decode_topology_request(raw: bytes | str) -> TopologyRequest:
    def build(obj: dict[str, Any]) -> TopologyRequest:
        _kind(obj, "topology-request")
        p = _opt_num(obj, "p")
        if p is not None and not 0.0 <= p <= 1.0:
            raise MessageError(Reason.RANGE.value, "field 'p' is not a probability")
        return TopologyRequest(edges=_opt_str(obj, "edges", 16384),
                               family=_opt_str(obj, "family", 64),
                               leader=_opt_int(obj, "leader"), p=p, seed=_opt_int(obj, "seed"))

    return _decode(raw, LIMITS.control, build)


@dataclass(frozen=True)
class TopologyReply:
    """The shim's answer to a topology request: accepted (the version, its edges, the
    update instant from which it holds, rho, the gains) or rejected (the reason)."""

    accepted: bool
    reason: str = ""
    version: int | None = None
    t_effective: float | None = None
    rho: float | None = None
    Kc: tuple[float, ...] = ()
    edges: str = ""


def encode_topology_reply(r: TopologyReply) -> bytes:
    return dumps({"v": SCHEMA_VERSION, "kind": "topology-reply", "accepted": r.accepted,
                  "reason": r.reason, "version": r.version, "t_effective": r.t_effective,
                  "rho": r.rho, "Kc": list(r.Kc), "edges": r.edges})


def decode_topology_reply(raw: bytes | str) -> TopologyReply:
    def build(obj: dict[str, Any]) -> TopologyReply:
        _kind(obj, "topology-reply")
        kc = _list(obj, "Kc") if "Kc" in obj else []
        return TopologyReply(accepted=_bool(obj, "accepted"),
                             reason=_opt_str(obj, "reason", 4096) or "",
                             version=_opt_int(obj, "version"),
                             t_effective=_opt_num(obj, "t_effective"), rho=_opt_num(obj, "rho"),
                             Kc=tuple(_num({"k": x}, "k") for x in kc),
                             edges=_opt_str(obj, "edges", 65536) or "")

    return _decode(raw, LIMITS.control, build)


STATUS_REQUEST = dumps({"v": SCHEMA_VERSION, "kind": "status-request"})
"""The payload of a ``control/status`` query (the answer is a :class:`RunStatus`)."""


# =========================================================================== sequences
class ReplayFilter:
    """Recognises exact replays of recently accepted messages: a sender restarted from a
    checkpoint publishes again, bit for bit, what it had published before it died.  A
    replay is dropped and counted, not rejected; a message that reuses a sequence number
    with other content is still a sequence error.

    Args:
        depth: accepted messages remembered per key.
    """

    def __init__(self, depth: int = 1024) -> None:
        self.depth = depth
        self._seen: dict[str, dict[int, int]] = {}
        self.replays: dict[str, int] = {}

    def is_replay(self, key: str, seq: int, raw: bytes) -> bool:
        """Whether ``raw`` is exactly what was accepted as ``seq`` on ``key`` (counted)."""
        if self._seen.get(key, {}).get(seq) != hash(raw):
            return False
        self.replays[key] = self.replays.get(key, 0) + 1
        return True

    def remember(self, key: str, seq: int, raw: bytes) -> None:
        seen = self._seen.setdefault(key, {})
        seen[seq] = hash(raw)
        if len(seen) > self.depth:  # sequence numbers only increase: the first is oldest
            del seen[next(iter(seen))]

    @property
    def total(self) -> int:
        return sum(self.replays.values())


class SequenceTracker:
    """Per-sender check that sequence numbers increase; counts gaps and rejects.

    Args:
        window: largest accepted jump above the previous number (None: any); a
            number further ahead is refused (reason ``sequence``) and NOT adopted, so
            one forged ``seq = 10**18`` cannot make every later real message stale.
    """

    def __init__(self, window: int | None = None) -> None:
        self.window = window
        self.last: dict[str, int] = {}
        self.gaps: dict[str, int] = {}
        self.missing: dict[str, int] = {}
        self.rejected: dict[str, int] = {}
        self.received: dict[str, int] = {}

    def check(self, sender: str, seq: int, *, bounded: bool = True, allow: int = 0) -> None:
        """Accept ``seq`` from ``sender`` or raise MessageError(reason='sequence');
        ``bounded=False`` skips the window (heartbeats, numbered by wall time); ``allow``
        widens it for this message (what the sender's schedule allows since the previous
        one, see :meth:`cpf.network.ingress.Bounds.seq_allowance`)."""
        prev = self.last.get(sender)
        if prev is not None and seq <= prev:
            self.rejected[sender] = self.rejected.get(sender, 0) + 1
            raise MessageError(
                Reason.SEQUENCE.value, f"{sender}: sequence {seq} not above previous {prev}"
            )
        base = -1 if prev is None else prev
        if bounded and self.window is not None and seq > base + self.window + allow:
            self.rejected[sender] = self.rejected.get(sender, 0) + 1
            raise MessageError(Reason.SEQUENCE.value,
                               f"{sender}: sequence {seq} more than {self.window + allow} "
                               f"above {base}")
        if prev is not None and seq > prev + 1:
            self.gaps[sender] = self.gaps.get(sender, 0) + 1
            self.missing[sender] = self.missing.get(sender, 0) + (seq - prev - 1)
        self.last[sender] = seq
        self.received[sender] = self.received.get(sender, 0) + 1

    def account(self) -> dict[str, dict[str, int]]:
        return {
            s: {
                "received": self.received.get(s, 0),
                "last_seq": self.last[s],
                "gaps": self.gaps.get(s, 0),
                "missing": self.missing.get(s, 0),
                "rejected": self.rejected.get(s, 0),
            }
            for s in sorted(self.last)
        }

