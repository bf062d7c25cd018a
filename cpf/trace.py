"""MCAP traces (docs/design.md, "MCAP trace"): one channel per key, JSON with JSON-schema schemas.

Writer layer: :class:`TraceWriter` registers one schema per message kind and one
channel per key expression (topic = the key), writes zstd chunks and flushes the
open chunk at least every ``flush_interval`` seconds of wall time so a killed
writer loses little.  ``log_time`` is the message's simulated time in ns (so
traces of the simulator, a lockstep fleet and a realtime fleet line up);
``publish_time`` is the wall-clock receive time in ns for fleet traces, equal to
``log_time`` for the simulator.  With ``foxglove`` the writer also derives, from each
telemetry sample, channels in Foxglove's well-known schemas (:mod:`cpf.foxglove`).

Reader layer: :func:`iter_messages` decodes JSON messages; :func:`read_metadata`
returns the metadata records as dicts.
"""

from __future__ import annotations

import enum
import json
import math
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from cpf.errors import MessageError, TraceError
from cpf.messages import KeyKind, parse_key

if TYPE_CHECKING:
    from cpf.foxglove import FoxgloveChannels

LIBRARY = "cpf-fleet"
METADATA_RUN = "cpf.run"


class Kind(enum.Enum):
    """Message kind of a topic, from the last element(s) of its key."""

    STATE = "cpf.State"
    CHI = "cpf.Chi"
    INBOX = "cpf.Inbox"
    NET_EVENT = "cpf.NetEvent"
    TOPOLOGY = "cpf.Topology"
    CONTROL = "cpf.Control"
    ALIVE = "cpf.Alive"
    OTHER = "cpf.Message"


_KIND_OF_KEY = {
    KeyKind.STATE: Kind.STATE,
    KeyKind.CHI: Kind.CHI,
    KeyKind.INBOX: Kind.INBOX,
    KeyKind.NET_EVENT: Kind.NET_EVENT,
    KeyKind.TOPOLOGY: Kind.TOPOLOGY,
    KeyKind.CONTROL_TOPOLOGY: Kind.CONTROL,
    KeyKind.CONTROL_STATUS: Kind.CONTROL,
    KeyKind.ALIVE: Kind.ALIVE,
}


def kind_of_topic(topic: str) -> Kind:
    """The schema kind of a topic (its key parsed by :func:`cpf.messages.parse_key`)."""
    try:
        return _KIND_OF_KEY.get(parse_key(topic).kind, Kind.OTHER)
    except MessageError:
        return Kind.OTHER


_NUM = {"type": "number"}
_NUM_OR_NULL = {"type": ["number", "null"]}
_VEC3 = {"type": ["array", "null"], "items": _NUM, "minItems": 3, "maxItems": 3}

SCHEMAS: dict[Kind, dict[str, Any]] = {
    Kind.STATE: {
        "type": "object",
        "required": ["v", "id", "seq", "t", "xi", "chi", "phi"],
        "properties": {
            "v": {"const": 1},
            "id": {"type": "integer"},
            "seq": {"type": "integer"},
            "t": _NUM,
            "update": {"type": "boolean"},
            "eta": _VEC3,
            "nu": _VEC3,
            "tau": _VEC3,
            "gamma": _NUM_OR_NULL,
            "xi": _NUM,
            "chi": _NUM,
            "phi": _NUM,
            "phi_dot": _NUM,
            "pf_error": _NUM_OR_NULL,
            "zeta": _NUM_OR_NULL,
            "v_d": _NUM_OR_NULL,
            "z1": _VEC3,
            "z2": _VEC3,
            "V": _NUM_OR_NULL,
            "chi_hat": {"type": "object", "additionalProperties": _NUM},
            "topology_version": {"type": "integer"},
        },
    },
    Kind.CHI: {
        "type": "object",
        "required": ["v", "id", "seq", "t", "chi"],
        "properties": {
            "v": {"const": 1},
            "id": {"type": "integer"},
            "seq": {"type": "integer"},
            "t": _NUM,
            "chi": _NUM,
        },
    },
    Kind.NET_EVENT: {
        "type": "object",
        "required": ["v", "seq", "src", "dst", "tx_seq", "t_send", "outcome"],
        "properties": {
            "v": {"const": 1},
            "seq": {"type": "integer"},
            "t": _NUM,
            "src": {"type": "integer"},
            "dst": {"type": "integer"},
            "tx_seq": {"type": "integer"},
            "t_send": _NUM,
            "outcome": {"enum": ["delivered", "dropped"]},
            "t_deliver": _NUM_OR_NULL,
            "delay": _NUM_OR_NULL,
            "reason": {"type": ["string", "null"]},
            "range_m": _NUM,
            "snr_db": _NUM,
            "p_loss": _NUM,
        },
    },
    Kind.TOPOLOGY: {
        "type": "object",
        "required": ["v", "version", "t_effective", "ids", "edges", "Kc"],
        "properties": {
            "v": {"const": 1},
            "version": {"type": "integer"},
            "t_effective": _NUM,
            "ids": {"type": "array", "items": {"type": "integer"}},
            "edges": {"type": "array", "items": {"type": "array"}},
            "Kc": {"type": "array", "items": _NUM},
            "kc": _NUM_OR_NULL,
            "rho": _NUM,
            "h": _NUM,
        },
    },
}


def _schema_bytes(kind: Kind) -> bytes:
    schema = {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": kind.value}
    schema.update(SCHEMAS.get(kind, {"type": "object"}))
    return json.dumps(schema, sort_keys=True).encode()


def seconds_to_ns(t: float) -> int:
    """Simulated time (s, >= 0) to an MCAP timestamp (ns); TraceError otherwise."""
    if not (math.isfinite(t) and 0.0 <= t < 1.8e10):
        raise TraceError(f"time {t!r} s cannot be an MCAP timestamp (need 0 <= t < 1.8e10)")
    return round(t * 1e9)


class TraceWriter:
    """Writes one MCAP file per run.

    Args:
        output: file path or binary stream.
        chunk_size: bytes per chunk before it is closed regardless of time.
        flush_interval: wall seconds after which the open chunk is flushed.
        wall_clock: monotonic clock (s) used for the flush interval.
    """

    def __init__(
        self,
        output: str | Path | IO[bytes],
        *,
        chunk_size: int = 256 * 1024,
        compression: CompressionType = CompressionType.ZSTD,
        flush_interval: float = 1.0,
        wall_clock: Callable[[], float] = time.monotonic,
        foxglove: FoxgloveChannels | None = None,
    ) -> None:
        if isinstance(output, str | Path):
            self._stream: IO[bytes] = open(output, "wb")  # closed in finish()
            self._owns = True
        else:
            self._stream = output
            self._owns = False
        self._writer = Writer(self._stream, chunk_size=chunk_size, compression=compression)
        self._writer.start(profile="", library=LIBRARY)
        self._schemas: dict[Kind, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self._clock = wall_clock
        self._flush_interval = flush_interval
        self._last_flush = wall_clock()
        self._finished = False
        self.messages_written = 0
        # derived channels in Foxglove's well-known schemas (cpf.foxglove), not counted
        self._foxglove = foxglove
        self._fox_schemas: dict[str, int] = {}
        self._fox_channels: dict[str, int] = {}
        self.derived_written = 0

    def channel(self, topic: str) -> int:
        """Channel id of ``topic``, registering schema and channel on first use."""
        cid = self._channels.get(topic)
        if cid is not None:
            return cid
        kind = kind_of_topic(topic)
        sid = self._schemas.get(kind)
        if sid is None:
            sid = self._writer.register_schema(
                name=kind.value, encoding="jsonschema", data=_schema_bytes(kind)
            )
            self._schemas[kind] = sid
        cid = self._writer.register_channel(topic=topic, message_encoding="json", schema_id=sid)
        self._channels[topic] = cid
        return cid

    def write(
        self, topic: str, log_time_ns: int, data: bytes, publish_time_ns: int | None = None,
        *, sample: Mapping[str, Any] | None = None,
    ) -> None:
        """Append one JSON message on ``topic`` at ``log_time_ns``; ``sample``: ``data``
        decoded, if the caller has it (spares the Foxglove derivation a decode)."""
        if self._finished:
            raise TraceError("trace already finished")
        cid = self.channel(topic)
        seq = self._seq.get(cid, 0)
        self._seq[cid] = seq + 1
        self._writer.add_message(
            channel_id=cid,
            log_time=log_time_ns,
            data=data,
            publish_time=log_time_ns if publish_time_ns is None else publish_time_ns,
            sequence=seq,
        )
        self.messages_written += 1
        if self._foxglove is not None:
            self._write_derived(topic, log_time_ns, data, publish_time_ns, sample)
        self.maybe_flush()

    def _write_derived(self, topic: str, log_time_ns: int, data: bytes,
                       publish_time_ns: int | None, sample: Mapping[str, Any] | None) -> None:
        assert self._foxglove is not None
        for dtopic, schema, payload in self._foxglove.derive(
                topic, log_time_ns, data, first=self.derived_written == 0, sample=sample):
            cid = self._fox_channels.get(dtopic)
            if cid is None:
                sid = self._fox_schemas.get(schema)
                if sid is None:
                    from cpf.foxglove import schema_text

                    sid = self._writer.register_schema(name=schema, encoding="jsonschema",
                                                       data=schema_text(schema))
                    self._fox_schemas[schema] = sid
                cid = self._writer.register_channel(topic=dtopic, message_encoding="json",
                                                    schema_id=sid)
                self._fox_channels[dtopic] = cid
            seq = self._seq.get(cid, 0)
            self._seq[cid] = seq + 1
            self._writer.add_message(
                channel_id=cid, log_time=log_time_ns, data=payload,
                publish_time=log_time_ns if publish_time_ns is None else publish_time_ns,
                sequence=seq,
            )
            self.derived_written += 1

    def write_obj(self, topic: str, t: float, obj: Mapping[str, Any]) -> None:
        """Encode ``obj`` as compact JSON and write it at simulated time ``t`` (s)."""
        try:
            data = json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()
        except ValueError:
            raise TraceError(f"{topic} at t = {t}: message holds a non-finite number") from None
        self.write(topic, seconds_to_ns(t), data)

    def maybe_flush(self) -> None:
        now = self._clock()
        if now - self._last_flush >= self._flush_interval:
            self.flush()

    def flush(self) -> None:
        """Close the open chunk and push it to the file."""
        self._writer.flush()
        self._stream.flush()
        self._last_flush = self._clock()

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        self._writer.add_metadata(name=name, data=dict(data))

    def add_attachment(self, name: str, data: bytes, media_type: str, t_ns: int = 0) -> None:
        self._writer.add_attachment(
            create_time=time.time_ns(), log_time=t_ns, name=name, media_type=media_type, data=data
        )

    def finish(self) -> None:
        """Write the summary and close the file (idempotent)."""
        if self._finished:
            return
        self._finished = True
        self._writer.finish()
        self._stream.flush()
        if self._owns:
            self._stream.close()

    def __enter__(self) -> TraceWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.finish()


@dataclass(frozen=True)
class TraceMessage:
    topic: str
    log_time_ns: int
    publish_time_ns: int
    data: dict[str, Any]

    @property
    def t(self) -> float:
        return self.log_time_ns * 1e-9


def iter_messages(path: str | Path, topics: list[str] | None = None) -> Iterator[TraceMessage]:
    """Decode every JSON message of an MCAP file in log-time order."""
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            for _schema, channel, message in reader.iter_messages(topics=topics):
                yield TraceMessage(
                    topic=channel.topic,
                    log_time_ns=message.log_time,
                    publish_time_ns=message.publish_time,
                    data=json.loads(message.data),
                )
    except (OSError, ValueError, McapError) as exc:
        raise TraceError(f"{path}: {exc}") from exc


def read_metadata(path: str | Path) -> dict[str, dict[str, str]]:
    """All metadata records of an MCAP file, by name."""
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            return {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    except (OSError, ValueError, McapError) as exc:
        raise TraceError(f"{path}: {exc}") from exc


def read_attachments(path: str | Path) -> dict[str, bytes]:
    """All attachments of an MCAP file, by name."""
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            return {a.name: bytes(a.data) for a in reader.iter_attachments()}
    except (OSError, ValueError, McapError) as exc:
        raise TraceError(f"{path}: {exc}") from exc
