"""A run read from its MCAP trace: typed, columnar tables per topic kind.

:func:`load_run` scans the file (:func:`cpf.analysis.reader.scan_mcap`), classifies
the topics of the key space (docs/protocol.md) (``cpf/F/vehicle/{i}/state`` ...) and decodes
columns on demand (:mod:`cpf.analysis.decode`).  The simulator and a fleet write the
same topics, so one analysis serves both; fleet traces add ``vehicle/{i}/inbox``
and ``net/status``.  Metadata written by a logger at finish may be absent from a
truncated file: gains and topology are then taken from the ``topology`` topic.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cpf.analysis.decode import Block, Decoded, Field, FieldType, decode_fields
from cpf.analysis.reader import Damage, DamageKind, RawTrace, scan_mcap
from cpf.trace import METADATA_RUN, Kind, kind_of_topic

FloatArray = NDArray[np.floating[Any]]
IntArray = NDArray[np.int64]

# Fields of a state sample the summary needs; chi, phi, pf_error are consecutive in
# cpf.messages.telemetry_to_wire after xi.
# xi is not parsed: the agent computes xi = chi + phi (cpf.agent.AgentCore.telemetry), so
# chi + phi reproduces it exactly; Run.states checks this on a sample of messages and parses
# xi when it does not hold.
STATE_FIELDS = (
    Field("chi", "chi", FieldType.FLOAT),
    Field("phi", "phi", FieldType.FLOAT),
    Field("pf_error", "pf_error", FieldType.OPT_FLOAT),
)
XI_FIELD = Field("xi", "xi", FieldType.FLOAT)
STATE_BLOCK = Block(("xi", "chi", "phi", "phi_dot", "pf_error"), frozenset({"xi", "phi_dot"}))
STATE_EXTRA = {
    "x": Field("x", "eta", FieldType.FLOAT, 0),
    "y": Field("y", "eta", FieldType.FLOAT, 1),
    "psi": Field("psi", "eta", FieldType.FLOAT, 2),
    "u": Field("u", "nu", FieldType.FLOAT, 0),
    "v": Field("v", "nu", FieldType.FLOAT, 1),
    "r": Field("r", "nu", FieldType.FLOAT, 2),
    "tau_u": Field("tau_u", "tau", FieldType.FLOAT, 0),
    "tau_v": Field("tau_v", "tau", FieldType.FLOAT, 1),
    "tau_r": Field("tau_r", "tau", FieldType.FLOAT, 2),
    "gamma": Field("gamma", "gamma", FieldType.OPT_FLOAT),
    "update": Field("update", "update", FieldType.BOOL),
    "topology_version": Field("topology_version", "topology_version", FieldType.INT),
    "seq": Field("seq", "seq", FieldType.INT),
    "V": Field("V", "V", FieldType.OPT_FLOAT),
}
CHI_FIELDS = (Field("chi", "chi", FieldType.FLOAT), Field("seq", "seq", FieldType.INT))
NET_FIELDS = (
    Field("seq", "seq", FieldType.INT),
    Field("src", "src", FieldType.INT),
    Field("dst", "dst", FieldType.INT),
    Field("tx_seq", "tx_seq", FieldType.INT),
    Field("t_send", "t_send", FieldType.FLOAT),
    Field("outcome", "outcome", FieldType.OPT_STR),
    Field("t_deliver", "t_deliver", FieldType.OPT_FLOAT),
    Field("delay", "delay", FieldType.OPT_FLOAT),
    Field("reason", "reason", FieldType.OPT_STR),
)
NET_BLOCK = Block(("src", "dst", "tx_seq", "t_send", "outcome", "t_deliver", "delay", "reason"))


@dataclass(frozen=True)
class StateTable:
    """Telemetry of one vehicle, sorted by time.

    Attributes:
        vid: vehicle id.  t_ns: sample instants, ns (the MCAP log time).
        xi, chi, phi: m of xi.  pf_error: m (nan for a virtual vehicle).
        extra: further columns requested (x, y, psi m/rad, gamma m, update, ...).
    """

    vid: int
    t_ns: IntArray
    xi: FloatArray
    chi: FloatArray
    phi: FloatArray
    pf_error: FloatArray
    extra: Mapping[str, np.ndarray] = field(default_factory=dict)

    @property
    def t(self) -> FloatArray:
        """Sample instants, s."""
        out: FloatArray = self.t_ns * 1e-9
        return out


@dataclass(frozen=True)
class ChiTable:
    """Transmissions of one vehicle: chi_i(t_k^-) at its send instants (t_ns, ns)."""

    vid: int
    t_ns: IntArray
    chi: FloatArray
    seq: IntArray
    pub_ns: IntArray


@dataclass(frozen=True)
class NetTable:
    """Network events (one per transmission per edge j->i), sorted by send time.

    ``seq`` is the network's event counter; ``t_deliver``/``delay`` are nan for drops;
    ``reason`` is None for deliveries.
    """

    seq: IntArray
    src: IntArray
    dst: IntArray
    tx_seq: IntArray
    t_send: FloatArray
    delivered: NDArray[np.bool_]
    t_deliver: FloatArray
    delay: FloatArray
    reason: NDArray[np.object_]

    def __len__(self) -> int:
        return int(self.src.size)


@dataclass(frozen=True)
class Topology:
    """One topology announcement (cpf.messages.topology_to_wire)."""

    version: int
    t_effective: float
    ids: tuple[int, ...]
    edges: tuple[tuple[int, int], ...]
    h: float
    Kc: tuple[float, ...]
    rho: float | None
    kc: float | None
    gains_mode: str | None


def _fleet_and_rest(topic: str) -> tuple[str, list[str]] | None:
    parts = topic.split("/")
    if len(parts) < 3 or parts[0] != "cpf":
        return None
    return parts[1], parts[2:]


class Run:
    """A run's trace: metadata, topics and decoded tables (decoded on first use).

    Args:
        raw: the scanned file.
    """

    def __init__(self, raw: RawTrace) -> None:
        self.raw = raw
        self.damage: list[Damage] = list(raw.damage)
        rows = raw.topic_rows()
        fleets: dict[str, int] = {}
        for topic, r in rows.items():
            fr = _fleet_and_rest(topic)
            if fr is not None:
                fleets[fr[0]] = fleets.get(fr[0], 0) + int(r.size)
        self.fleet: str | None = max(fleets, key=lambda f: fleets[f]) if fleets else None
        if len(fleets) > 1:
            others = sorted(f for f in fleets if f != self.fleet)
            self.damage.append(
                Damage(
                    DamageKind.BAD_MESSAGE,
                    f"trace holds several fleets; analysing {self.fleet!r}, ignoring {others}",
                )
            )
        self.topic_rows: dict[str, NDArray[np.intp]] = {}
        self.state_topics: dict[int, str] = {}
        self.chi_topics: dict[int, str] = {}
        self.inbox_topics: dict[int, str] = {}
        self.by_kind: dict[Kind, list[str]] = {}
        self.status_topics: list[str] = []
        #: reject records by who refused the messages: "net" (the shim's ``net/reject``)
        #: and "logger" (``logger/reject``)
        self.reject_topics: dict[str, list[str]] = {"net": [], "logger": []}
        for topic, r in rows.items():
            fr = _fleet_and_rest(topic)
            if fr is None or fr[0] != self.fleet:
                continue
            self.topic_rows[topic] = r
            kind = kind_of_topic(topic)
            self.by_kind.setdefault(kind, []).append(topic)
            rest = fr[1]
            if kind in (Kind.STATE, Kind.CHI, Kind.INBOX):
                try:
                    vid = int(rest[1])
                except (IndexError, ValueError):
                    continue
                {
                    Kind.STATE: self.state_topics,
                    Kind.CHI: self.chi_topics,
                    Kind.INBOX: self.inbox_topics,
                }[kind][vid] = topic
            elif rest[:2] == ["net", "status"]:
                self.status_topics.append(topic)
            elif rest == ["net", "reject"]:
                self.reject_topics["net"].append(topic)
            elif rest == ["logger", "reject"]:
                self.reject_topics["logger"].append(topic)
        self.run_meta: dict[str, str] | None = raw.metadata.get(METADATA_RUN)
        self.gains: dict[str, Any] | None = None
        self.scenario: dict[str, Any] | None = None
        if self.run_meta is not None:
            self.gains = _json_or_none(self.run_meta.get("gains"))
            self.scenario = _json_or_none(self.run_meta.get("scenario"))
        else:
            self.damage.append(
                Damage(
                    DamageKind.MISSING_METADATA,
                    f"metadata record {METADATA_RUN!r} is missing (a fleet logger writes it at "
                    "finish): gains and graph are taken from the topology topic; scenario, "
                    "seed and formation schedule are unknown",
                )
            )
        rec = raw.metadata.get("cpf.recover")
        if rec is not None:
            lost = _json_or_none(rec.get("damage")) or []
            self.damage.append(
                Damage(
                    DamageKind.RECOVERED,
                    f"this file was rewritten by 'cpf recover' from {rec.get('source')!r}, "
                    f"which had {len(lost)} problem(s): "
                    + "; ".join(str(d.get("detail")) for d in lost if isinstance(d, dict)),
                )
            )
        self._scenario_text: str | None = None
        att = raw.attachments.get("scenario.toml")
        if att is not None:
            self._scenario_text = bytes(att.data).decode("utf-8", errors="replace")
        elif self.scenario is not None and isinstance(self.scenario.get("source_text"), str):
            self._scenario_text = self.scenario["source_text"]
        self._states: dict[tuple[str, ...], dict[int, StateTable]] = {}
        self._chi: dict[int, ChiTable] | None = None
        self._net: NetTable | None = None
        self._topologies: list[Topology] | None = None
        self._status: list[dict[str, Any]] | None = None
        self._rejects: dict[str, list[dict[str, Any]]] = {}

    # ----------------------------------------------------------------- metadata
    @property
    def mode(self) -> str | None:
        """ "simulate", "lockstep", "realtime" or None when the metadata is missing."""
        return None if self.run_meta is None else self.run_meta.get("mode")

    @property
    def forever(self) -> bool:
        """A ``cpf up`` fleet: it ran until ``cpf down``, not to the scenario's end."""
        return self.run_meta is not None and self.run_meta.get("forever") == "true"

    @property
    def stopped_by_down(self) -> bool:
        """A ``cpf up`` fleet whose logger was stopped by a signal (``cpf down``): its
        normal end, which comes without the shim's end-of-run status."""
        logger = self.raw.metadata.get("cpf.logger") or {}  # cpf.recorder.logger's record
        return self.forever and logger.get("end") == "signal"

    @property
    def scenario_text(self) -> str | None:
        return self._scenario_text

    @property
    def vehicle_ids(self) -> tuple[int, ...]:
        ids = set(self.state_topics) | set(self.chi_topics)
        for top in self.topologies():
            ids.update(top.ids)
        return tuple(sorted(ids))

    def time_spec(self) -> dict[str, float] | None:
        """t0, duration, h, telemetry_period (s) from the scenario metadata, if present."""
        if self.scenario is None:
            return None
        t = self.scenario.get("time")
        if not isinstance(t, dict):
            return None
        try:
            return {k: float(t[k]) for k in ("t0", "duration", "h", "telemetry_period")}
        except (KeyError, TypeError, ValueError):
            return None

    def v_L(self) -> float:
        """Leader speed from the scenario (1/s); 1 when unknown (it does not enter B)."""
        try:
            return float(self.scenario["coordination"]["v_L"])  # type: ignore[index]
        except (KeyError, TypeError, ValueError):
            return 1.0

    def formation_changes(self) -> list[dict[str, Any]]:
        """Scheduled formation changes (t, duration s, phi id order) from the scenario."""
        try:
            changes = self.scenario["formation"]["changes"]  # type: ignore[index]
        except (KeyError, TypeError):
            return []
        out = []
        for c in changes if isinstance(changes, list) else []:
            try:
                out.append(
                    {
                        "t": float(c["t"]),
                        "duration": float(c["duration"]),
                        "phi": [float(x) for x in c["phi"]],
                    }
                )
            except (KeyError, TypeError, ValueError):
                continue
        return out

    # ----------------------------------------------------------------- decoding
    def _decode(
        self,
        topics: list[str],
        fields: tuple[Field, ...],
        blocks: tuple[Block, ...],
        exclusive: bool,
    ) -> tuple[NDArray[np.intp], Decoded]:
        if not topics:
            return np.zeros(0, dtype=np.intp), decode_fields([], fields)
        rows = np.sort(np.concatenate([self.topic_rows[t] for t in topics]))
        raw = self.raw
        buffers = None
        m = raw.messages
        if exclusive and rows.size and not np.any(m.buf[rows] == 0):
            # Every message of these buffers that can match the block is one of ours:
            # count ours per buffer; the block must match exactly that many times.
            bufs, counts = np.unique(m.buf[rows], return_counts=True)
            buffers = [(raw.buffers[int(b)], int(c)) for b, c in zip(bufs, counts, strict=True)]
            payloads: Any = _LazyPayloads(raw, rows)
        else:
            payloads = raw.payloads(rows)
        dec = decode_fields(payloads, fields, blocks, buffers=buffers)
        if dec.rejected:
            self.damage.append(
                Damage(
                    DamageKind.BAD_MESSAGE,
                    f"{sum(dec.rejected.values())} message(s) on {len(topics)} topic(s) "
                    f"({topics[0]}{', ...' if len(topics) > 1 else ''}) could not be decoded "
                    f"({', '.join(f'{k}: {v}' for k, v in sorted(dec.rejected.items()))}): "
                    "left out",
                    messages=sum(dec.rejected.values()),
                )
            )
        return rows[dec.kept], dec

    def states(self, extra: tuple[str, ...] = ()) -> dict[int, StateTable]:
        """State tables per vehicle id, with the summary columns plus ``extra`` ones."""
        key = tuple(sorted(extra))
        got = self._states.get(key)
        if got is not None:
            return got
        fields = STATE_FIELDS + tuple(STATE_EXTRA[e] for e in key)
        topics = list(self.state_topics.values())
        rows, dec = self._decode(topics, fields, (STATE_BLOCK,), exclusive=True)
        cols = dict(dec.columns)
        xi = cols["chi"] + cols["phi"]
        if not self._xi_identity(rows, xi):
            rows_xi, dec_xi = self._decode(topics, (XI_FIELD,), (), exclusive=False)
            if np.array_equal(rows_xi, rows):
                xi = dec_xi.columns["xi"]
            else:  # some messages decode for one set of fields only: keep the common ones
                keep = np.isin(rows, rows_xi)
                rows = rows[keep]
                cols = {n: a[keep] for n, a in cols.items()}
                xi = dec_xi.columns["xi"][np.isin(rows_xi, rows)]
        cols["xi"] = xi
        out: dict[int, StateTable] = {}
        for vid, sel, log in self._split_by_vehicle(rows, self.state_topics):
            c = {n: a[sel] for n, a in cols.items()}
            out[vid] = StateTable(
                vid=vid,
                t_ns=log,
                xi=c.pop("xi"),
                chi=c.pop("chi"),
                phi=c.pop("phi"),
                pf_error=c.pop("pf_error"),
                extra=c,
            )
        self._states[key] = out
        return out

    def _xi_identity(self, rows: NDArray[np.intp], xi: FloatArray) -> bool:
        """Does the message's xi equal chi + phi on a deterministic sample of messages?"""
        n = rows.size
        picks = range(n) if n <= 64 else np.linspace(0, n - 1, 64).astype(int).tolist()
        for i in picks:
            try:
                obj = json.loads(self.raw.payload(int(rows[i])))
                if float(obj["xi"]) != float(xi[i]):
                    return False
            except (ValueError, KeyError, TypeError):
                return False
        return True

    def _split_by_vehicle(
        self, rows: NDArray[np.intp], topics: Mapping[int, str]
    ) -> list[tuple[int, NDArray[np.intp], IntArray]]:
        """Per vehicle: (id, positions into ``rows`` sorted by log time, log times ns)."""
        m = self.raw.messages
        cid = m.cid[rows]
        log = m.log_ns[rows]
        vid_of_topic = {tp: vid for vid, tp in topics.items()}
        vid_of_cid = {
            c: vid_of_topic[ch.topic]
            for c, ch in self.raw.channels.items()
            if ch.topic in vid_of_topic
        }
        keys = np.unique(cid)
        vids = np.array([vid_of_cid.get(int(c), -1) for c in keys], dtype=np.int64)
        vid_col = vids[np.searchsorted(keys, cid)] if cid.size else np.zeros(0, np.int64)
        order = np.lexsort((np.arange(rows.size), log, vid_col))
        ids, first = np.unique(vid_col[order], return_index=True)
        bounds = [*first.tolist(), order.size]
        out = []
        for k, vid in enumerate(ids.tolist()):
            sel = order[bounds[k] : bounds[k + 1]]
            out.append((int(vid), sel, log[sel]))
        return out

    def chi(self) -> dict[int, ChiTable]:
        """Transmissions per vehicle id, sorted by send instant."""
        if self._chi is not None:
            return self._chi
        out: dict[int, ChiTable] = {}
        topics = [t for _v, t in sorted(self.chi_topics.items())]
        rows, dec = self._decode(topics, CHI_FIELDS, (), exclusive=False)
        pub = self.raw.messages.pub_ns[rows]
        for vid, sel, log in self._split_by_vehicle(rows, self.chi_topics):
            out[vid] = ChiTable(
                vid=vid,
                t_ns=log,
                chi=dec.columns["chi"][sel],
                seq=dec.columns["seq"][sel],
                pub_ns=pub[sel],
            )
        self._chi = out
        return out

    def net(self) -> NetTable:
        """All network events of the fleet, sorted by send time."""
        if self._net is not None:
            return self._net
        topics = self.by_kind.get(Kind.NET_EVENT, [])
        _rows, dec = self._decode(topics, NET_FIELDS, (NET_BLOCK,), exclusive=False)
        c = dec.columns
        outcome = c["outcome"]
        delivered = np.array([o == "delivered" for o in outcome.tolist()], dtype=bool)
        order = np.argsort(c["t_send"], kind="stable")
        self._net = NetTable(
            seq=c["seq"][order],
            src=c["src"][order],
            dst=c["dst"][order],
            tx_seq=c["tx_seq"][order],
            t_send=c["t_send"][order],
            delivered=delivered[order],
            t_deliver=c["t_deliver"][order],
            delay=c["delay"][order],
            reason=c["reason"][order],
        )
        return self._net

    def _json_messages(self, topics: list[str]) -> list[tuple[int, dict[str, Any]]]:
        out: list[tuple[int, dict[str, Any]]] = []
        bad = 0
        for topic in topics:
            rows = self.topic_rows[topic]
            for r, p in zip(rows.tolist(), self.raw.payloads(rows), strict=True):
                try:
                    obj = json.loads(p)
                except (ValueError, UnicodeDecodeError):
                    bad += 1
                    continue
                if isinstance(obj, dict):
                    out.append((int(self.raw.messages.log_ns[r]), obj))
                else:
                    bad += 1
        if bad:
            self.damage.append(
                Damage(
                    DamageKind.BAD_MESSAGE,
                    f"{bad} undecodable message(s) on {topics}",
                    messages=bad,
                )
            )
        out.sort(key=lambda x: x[0])
        return out

    def topologies(self) -> list[Topology]:
        """Distinct topology versions, sorted by effective instant.

        Falls back to the ``gains`` metadata (version 1, effective at t0) when the topic is
        absent.
        """
        if self._topologies is not None:
            return self._topologies
        seen: dict[int, Topology] = {}
        bad = 0
        for _t, obj in self._json_messages(self.by_kind.get(Kind.TOPOLOGY, [])):
            try:
                top = Topology(
                    version=int(obj["version"]),
                    t_effective=float(obj["t_effective"]),
                    ids=tuple(int(i) for i in obj["ids"]),
                    edges=tuple((int(e[0]), int(e[1])) for e in obj["edges"]),
                    h=float(obj["h"]),
                    Kc=tuple(float(k) for k in obj["Kc"]),
                    rho=None if obj.get("rho") is None else float(obj["rho"]),
                    kc=None if obj.get("kc") is None else float(obj["kc"]),
                    gains_mode=obj.get("gains_mode"),
                )
            except (KeyError, TypeError, ValueError, IndexError):
                bad += 1
                continue
            seen.setdefault(top.version, top)
        if bad:
            self.damage.append(
                Damage(
                    DamageKind.BAD_MESSAGE,
                    f"{bad} invalid topology message(s) left out",
                    messages=bad,
                )
            )
        if not seen and self.gains is not None:
            fallback = _topology_from_gains(self.gains, self.time_spec())
            if fallback is not None:
                seen[fallback.version] = fallback
        self._topologies = sorted(seen.values(), key=lambda x: (x.t_effective, x.version))
        return self._topologies

    def status(self) -> list[dict[str, Any]]:
        """``net/status`` messages (fleet runs), in time order."""
        if self._status is None:
            self._status = [o for _t, o in self._json_messages(self.status_topics)]
        return self._status

    def rejects(self, source: str) -> list[dict[str, Any]]:
        """Reject records (cpf.messages.RejectRecord) of ``source`` ("net": the shim's
        ``net/reject``, "logger": ``logger/reject``), in time order."""
        got = self._rejects.get(source)
        if got is None:
            got = [o for _t, o in self._json_messages(self.reject_topics.get(source, []))]
            self._rejects[source] = got
        return got

    def late_deliveries(self) -> dict[int, int]:
        """Per vehicle: the ``late`` counter of its last telemetry sample (deliveries
        applied more than LATE_FRACTION * h after their delivery instant, cumulative; a
        restarted vehicle resumes its counter from its checkpoint).  0 when the samples
        do not have the field (older traces).  Only the last decodable sample of each
        vehicle is read."""
        out: dict[int, int] = {}
        log = self.raw.messages.log_ns
        for vid, topic in sorted(self.state_topics.items()):
            rows = self.topic_rows[topic]
            order = rows[np.argsort(log[rows], kind="stable")]
            value = 0
            for r in order[::-1][:_LAST_TRIES].tolist():
                try:
                    obj = json.loads(self.raw.payload(int(r)))
                except (ValueError, UnicodeDecodeError):
                    continue
                if not isinstance(obj, dict):
                    continue
                late = obj.get("late", 0)
                if isinstance(late, int) and not isinstance(late, bool) and late >= 0:
                    value = late
                break
            out[vid] = value
        return out

    def late_counters(self) -> dict[int, tuple[IntArray, IntArray]]:
        """Per vehicle: (log time ns, cumulative ``late`` counter) of every telemetry sample
        that has the field, in time order (see :meth:`late_deliveries`)."""
        out: dict[int, tuple[IntArray, IntArray]] = {}
        for vid, topic in sorted(self.state_topics.items()):
            pairs = [(t, o["late"]) for t, o in self._json_messages([topic])
                     if isinstance(o.get("late"), int) and not isinstance(o.get("late"), bool)]
            pairs.sort()
            out[vid] = (np.array([t for t, _ in pairs], dtype=np.int64),
                        np.array([n for _, n in pairs], dtype=np.int64))
        return out

    def message_counts(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for kind, topics in self.by_kind.items():
            out[kind.name.lower()] = sum(int(self.topic_rows[t].size) for t in topics)
        out["status"] = sum(int(self.topic_rows[t].size) for t in self.status_topics)
        out["total"] = len(self.raw.messages)
        return dict(sorted(out.items()))


#: Samples tried from the end of a vehicle's telemetry to find one that decodes.
_LAST_TRIES = 16


class _LazyPayloads:
    """Sequence view of message payloads, sliced only when indexed (verification)."""

    def __init__(self, raw: RawTrace, rows: NDArray[np.intp]) -> None:
        self._raw = raw
        self._rows = rows

    def __len__(self) -> int:
        return int(self._rows.size)

    def __getitem__(self, i: int) -> bytes:
        return self._raw.payload(int(self._rows[i]))

    def __iter__(self) -> Any:
        return iter(self._raw.payloads(self._rows))


def _json_or_none(text: str | None) -> Any:
    if text is None:
        return None
    try:
        return json.loads(text)
    except ValueError:
        return None


def _topology_from_gains(gains: dict[str, Any], time: dict[str, float] | None) -> Topology | None:
    from cpf.graphs import parse_edges

    try:
        ids = tuple(int(i) for i in gains["ids"])
        edges = parse_edges(str(gains["edges"]))
        return Topology(
            version=1,
            t_effective=0.0 if time is None else time["t0"],
            ids=ids,
            edges=tuple(sorted(edges)),
            h=float(gains["h"]),
            Kc=tuple(float(k) for k in gains["Kc"]),
            rho=None if gains.get("rho") is None else float(gains["rho"]),
            kc=None if gains.get("kc") is None else float(gains["kc"]),
            gains_mode=gains.get("mode"),
        )
    except (KeyError, TypeError, ValueError):
        return None


def load_run(path: str | Path) -> Run:
    """Scan ``path`` and return the run (decoding happens on first use of a table)."""
    return Run(scan_mcap(path))
