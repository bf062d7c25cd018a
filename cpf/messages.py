"""Wire messages (DESIGN.md "Messages"): pure conversions between domain objects and JSON.

Every message is a JSON object with a schema version field ``v``.  Decoders
validate everything (types, finiteness, sender id against the key's id) and raise
:class:`cpf.errors.MessageError` with a short ``reason`` tag; :class:`SequenceTracker`
checks per-sender increasing sequence numbers.  Nothing here does I/O.
"""

from __future__ import annotations

import enum
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from cpf.agent import Delivery, Telemetry, TopologySwitch, Transmission
from cpf.errors import MessageError

SCHEMA_VERSION = 1


class Reason(enum.Enum):
    """Why a message was rejected (the ``reason`` of MessageError)."""

    JSON = "json"
    SCHEMA = "schema"
    TYPE = "type"
    NONFINITE = "nonfinite"
    SENDER = "sender"
    SEQUENCE = "sequence"
    MISSING = "missing"


class Outcome(enum.Enum):
    DELIVERED = "delivered"
    DROPPED = "dropped"


# --------------------------------------------------------------------------- keys
def key_chi(fleet: str, vid: int) -> str:
    return f"cpf/{fleet}/vehicle/{vid}/chi"


def key_state(fleet: str, vid: int) -> str:
    return f"cpf/{fleet}/vehicle/{vid}/state"


def key_inbox(fleet: str, vid: int) -> str:
    return f"cpf/{fleet}/vehicle/{vid}/inbox"


def key_net_event(fleet: str) -> str:
    return f"cpf/{fleet}/net/event"


def key_topology(fleet: str) -> str:
    return f"cpf/{fleet}/topology"


def key_net_status(fleet: str) -> str:
    """Run status published by the shim (running, vehicle-lost, ended with last seqs)."""
    return f"cpf/{fleet}/net/status"


def key_net_reject(fleet: str) -> str:
    """Messages the shim rejected (key, reason, detail)."""
    return f"cpf/{fleet}/net/reject"


def key_logger_reject(fleet: str) -> str:
    """Messages the logger rejected (kept out of the data channels)."""
    return f"cpf/{fleet}/logger/reject"


def key_control(fleet: str, leaf: str) -> str:
    """Operator requests to the shim: ``topology``, ``status``."""
    return f"cpf/{fleet}/control/{leaf}"


def key_alive(fleet: str, role: str, ident: int | str) -> str:
    return f"cpf/{fleet}/alive/{role}/{ident}"


def vehicle_id_from_key(key: str) -> int:
    """The ``{i}`` of ``cpf/F/vehicle/{i}/...``; MessageError if the key is not of that form."""
    parts = key.split("/")
    if len(parts) < 5 or parts[0] != "cpf" or parts[2] != "vehicle":
        raise MessageError(Reason.SENDER.value, f"not a vehicle key: {key!r}")
    try:
        vid = int(parts[3])
    except ValueError:
        raise MessageError(Reason.SENDER.value, f"bad vehicle id in key {key!r}") from None
    return vid


# --------------------------------------------------------------------------- helpers
def dumps(obj: Mapping[str, Any]) -> bytes:
    """Compact JSON; refuses NaN/inf so nothing non-finite goes on the wire."""
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


def loads(payload: bytes | str) -> dict[str, Any]:
    try:
        obj = json.loads(payload)
    except (ValueError, UnicodeDecodeError) as exc:
        raise MessageError(Reason.JSON.value, str(exc)) from None
    if not isinstance(obj, dict):
        raise MessageError(Reason.TYPE.value, "message is not a JSON object")
    if obj.get("v") != SCHEMA_VERSION:
        raise MessageError(Reason.SCHEMA.value, f"schema version {obj.get('v')!r} != 1")
    return obj


def _get(obj: Mapping[str, Any], name: str) -> Any:
    if name not in obj:
        raise MessageError(Reason.MISSING.value, f"field {name!r} missing")
    return obj[name]


def _num(obj: Mapping[str, Any], name: str) -> float:
    val = _get(obj, name)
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
        raise MessageError(Reason.TYPE.value, f"field {name!r} is below {minimum}")
    return val


def _vec3(obj: Mapping[str, Any], name: str) -> tuple[float, float, float] | None:
    val = obj.get(name)
    if val is None:
        return None
    if not isinstance(val, list) or len(val) != 3:
        raise MessageError(Reason.TYPE.value, f"field {name!r} is not a list of 3 numbers")
    out = []
    for k, x in enumerate(val):
        if isinstance(x, bool) or not isinstance(x, int | float):
            raise MessageError(Reason.TYPE.value, f"field {name}[{k}] is not a number")
        if not math.isfinite(x):
            raise MessageError(Reason.NONFINITE.value, f"field {name}[{k}] is not finite")
        out.append(float(x))
    return (out[0], out[1], out[2])


def _check_sender(vid: int, key_id: int | None) -> None:
    if key_id is not None and vid != key_id:
        raise MessageError(Reason.SENDER.value, f"id {vid} does not match the key's id {key_id}")


# --------------------------------------------------------------------------- chi
def transmission_to_wire(tx: Transmission) -> dict[str, Any]:
    return {"v": SCHEMA_VERSION, "id": tx.src, "seq": tx.seq, "t": tx.t, "chi": tx.chi}


def transmission_from_wire(obj: Mapping[str, Any], key_id: int | None = None) -> Transmission:
    vid = _int(obj, "id", 1)
    _check_sender(vid, key_id)
    return Transmission(src=vid, seq=_int(obj, "seq"), t=_num(obj, "t"), chi=_num(obj, "chi"))


# --------------------------------------------------------------------------- state
def telemetry_to_wire(tm: Telemetry) -> dict[str, Any]:
    def v3(x: tuple[float, float, float] | None) -> list[float] | None:
        return None if x is None else [x[0], x[1], x[2]]

    return {
        "v": SCHEMA_VERSION,
        "id": tm.vehicle_id,
        "seq": tm.seq,
        "t": tm.t,
        "update": tm.update,
        "eta": v3(tm.eta),
        "nu": v3(tm.nu),
        "tau": v3(tm.tau),
        "gamma": tm.gamma,
        "xi": tm.xi,
        "chi": tm.chi,
        "phi": tm.phi,
        "phi_dot": tm.phi_dot,
        "pf_error": tm.pf_error,
        "zeta": tm.zeta,
        "v_d": tm.v_d,
        "z1": v3(tm.z1),
        "z2": v3(tm.z2),
        "V": tm.V,
        "chi_hat": {str(j): val for j, val in tm.chi_hat},
        "topology_version": tm.topology_version,
    }


def telemetry_from_wire(obj: Mapping[str, Any], key_id: int | None = None) -> Telemetry:
    vid = _int(obj, "id", 1)
    _check_sender(vid, key_id)
    upd = _get(obj, "update")
    if not isinstance(upd, bool):
        raise MessageError(Reason.TYPE.value, "field 'update' is not a boolean")
    hats_raw = _get(obj, "chi_hat")
    if not isinstance(hats_raw, dict):
        raise MessageError(Reason.TYPE.value, "field 'chi_hat' is not an object")
    hats = []
    for k in hats_raw:
        try:
            j = int(k)
        except ValueError:
            raise MessageError(Reason.TYPE.value, f"chi_hat key {k!r} is not an id") from None
        hats.append((j, _num(hats_raw, k)))
    return Telemetry(
        vehicle_id=vid,
        seq=_int(obj, "seq"),
        t=_num(obj, "t"),
        update=upd,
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
    )


# --------------------------------------------------------------------------- net/event
@dataclass(frozen=True)
class NetEvent:
    """One transmission along one edge j->i: delivered (with delay) or dropped (reason).

    Attributes:
        seq: shim's event counter.  t_send s; t_deliver s (None when dropped);
        delay s (None when dropped); reason: None when delivered.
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


def net_event_to_wire(ev: NetEvent) -> dict[str, Any]:
    return {
        "v": SCHEMA_VERSION,
        "seq": ev.seq,
        "t": ev.t_send,
        "src": ev.src,
        "dst": ev.dst,
        "tx_seq": ev.tx_seq,
        "t_send": ev.t_send,
        "outcome": ev.outcome.value,
        "t_deliver": ev.t_deliver,
        "delay": ev.delay,
        "reason": ev.reason,
    }


def net_event_from_wire(obj: Mapping[str, Any]) -> NetEvent:
    out_raw = _get(obj, "outcome")
    try:
        outcome = Outcome(out_raw)
    except ValueError:
        raise MessageError(Reason.TYPE.value, f"bad outcome {out_raw!r}") from None
    reason = obj.get("reason")
    if reason is not None and not isinstance(reason, str):
        raise MessageError(Reason.TYPE.value, "field 'reason' is not a string")
    return NetEvent(
        seq=_int(obj, "seq"),
        src=_int(obj, "src", 1),
        dst=_int(obj, "dst", 1),
        tx_seq=_int(obj, "tx_seq"),
        t_send=_num(obj, "t_send"),
        outcome=outcome,
        t_deliver=_opt_num(obj, "t_deliver"),
        delay=_opt_num(obj, "delay"),
        reason=reason,
    )


# --------------------------------------------------------------------------- topology
@dataclass(frozen=True)
class TopologyAnnouncement:
    """The current topology: version, edges (j, i), gains, effective instant (s)."""

    version: int
    t_effective: float
    ids: tuple[int, ...]
    edges: tuple[tuple[int, int], ...]
    h: float
    kc: float | None
    Kc: tuple[float, ...]
    rho: float
    gains_mode: str = "auto"
    extra: Mapping[str, Any] = field(default_factory=dict)

    def neighbors(self, vid: int) -> tuple[int, ...]:
        return tuple(sorted(j for j, i in self.edges if i == vid))

    def kc_of(self, vid: int) -> float:
        return self.Kc[self.ids.index(vid)]

    def switch_for(self, vid: int) -> TopologySwitch:
        return TopologySwitch(
            t_effective=self.t_effective,
            version=self.version,
            neighbors=self.neighbors(vid),
            kc=self.kc_of(vid),
        )


def topology_to_wire(top: TopologyAnnouncement) -> dict[str, Any]:
    return {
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


def topology_from_wire(obj: Mapping[str, Any]) -> TopologyAnnouncement:
    ids_raw = _get(obj, "ids")
    edges_raw = _get(obj, "edges")
    kc_raw = _get(obj, "Kc")
    if not isinstance(ids_raw, list) or not all(
        isinstance(i, int) and not isinstance(i, bool) for i in ids_raw
    ):
        raise MessageError(Reason.TYPE.value, "field 'ids' is not a list of integers")
    if not isinstance(edges_raw, list) or not all(
        isinstance(e, list) and len(e) == 2 and all(isinstance(x, int) for x in e)
        for e in edges_raw
    ):
        raise MessageError(Reason.TYPE.value, "field 'edges' is not a list of [j, i] pairs")
    if not isinstance(kc_raw, list) or len(kc_raw) != len(ids_raw):
        raise MessageError(Reason.TYPE.value, "field 'Kc' is not a list with one gain per id")
    kc_vals = tuple(_num({"k": x}, "k") for x in kc_raw)
    return TopologyAnnouncement(
        version=_int(obj, "version"),
        t_effective=_num(obj, "t_effective"),
        ids=tuple(ids_raw),
        edges=tuple((int(e[0]), int(e[1])) for e in edges_raw),
        h=_num(obj, "h"),
        kc=_opt_num(obj, "kc"),
        Kc=kc_vals,
        rho=_num(obj, "rho"),
        gains_mode=str(obj.get("gains_mode", "auto")),
    )


# --------------------------------------------------------------------------- inbox
def delivery_to_wire(d: Delivery) -> dict[str, Any]:
    return {
        "v": SCHEMA_VERSION,
        "kind": "delivery",
        "t_deliver": d.t_deliver,
        "src": d.src,
        "chi": d.chi,
        "t_send": d.t_send,
        "seq": d.seq,
    }


def delivery_from_wire(obj: Mapping[str, Any]) -> Delivery:
    return Delivery(
        t_deliver=_num(obj, "t_deliver"),
        src=_int(obj, "src", 1),
        chi=_num(obj, "chi"),
        t_send=_num(obj, "t_send"),
        seq=_int(obj, "seq"),
    )


def switch_to_wire(sw: TopologySwitch) -> dict[str, Any]:
    return {
        "v": SCHEMA_VERSION,
        "kind": "switch",
        "t_effective": sw.t_effective,
        "version": sw.version,
        "neighbors": list(sw.neighbors),
        "kc": sw.kc,
    }


def switch_from_wire(obj: Mapping[str, Any]) -> TopologySwitch:
    nb = _get(obj, "neighbors")
    if not isinstance(nb, list) or not all(
        isinstance(j, int) and not isinstance(j, bool) and j >= 1 for j in nb
    ):
        raise MessageError(Reason.TYPE.value, "field 'neighbors' is not a list of ids")
    kc = _num(obj, "kc")
    if kc < 0:
        raise MessageError(Reason.TYPE.value, "field 'kc' is negative")
    return TopologySwitch(
        t_effective=_num(obj, "t_effective"),
        version=_int(obj, "version", 1),
        neighbors=tuple(nb),
        kc=kc,
    )


# --------------------------------------------------------------------------- sequences
class SequenceTracker:
    """Per-sender check that sequence numbers increase; counts gaps and rejects."""

    def __init__(self) -> None:
        self.last: dict[str, int] = {}
        self.gaps: dict[str, int] = {}
        self.missing: dict[str, int] = {}
        self.rejected: dict[str, int] = {}
        self.received: dict[str, int] = {}

    def check(self, sender: str, seq: int) -> None:
        """Accept ``seq`` from ``sender`` or raise MessageError(reason='sequence')."""
        prev = self.last.get(sender)
        if prev is not None and seq <= prev:
            self.rejected[sender] = self.rejected.get(sender, 0) + 1
            raise MessageError(
                Reason.SEQUENCE.value, f"{sender}: sequence {seq} not above previous {prev}"
            )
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
