"""Robust, fast reading of MCAP traces, including truncated and damaged files.

The MCAP format is a sequence of records ``opcode (u8) | length (u64) | body``
between two magic strings.  :func:`scan_mcap` walks the records itself (the
record *bodies* that are not chunks or messages are parsed with ``mcap.records``)
instead of ``mcap.reader``, because a trace written by a logger that was killed
mid-write has no summary section, may end inside a chunk, and a damaged file may
have a corrupt length field after which ``mcap``'s readers stop.  The scanner

* reads every complete record and, inside a chunk that the file cuts short,
  decompresses what is there (zstd streams decode incrementally) and keeps the
  complete messages;
* checks every chunk's CRC and drops the messages of a chunk that fails it (its
  values cannot be trusted), keeping its schema and channel records;
* after an unreadable record, resynchronises on the next record that passes a
  structural check (chunk, message index, metadata, data end, footer), using the
  summary section's chunk index when the file still has one;
* records every problem as a :class:`Damage` entry saying what is missing.

Messages are not decoded here: :class:`RawTrace` keeps the decompressed chunk
buffers and one numpy row per message (buffer, start, end, channel id, log and
publish time), so columns can be extracted in bulk (:mod:`cpf.analysis.decode`).
"""

from __future__ import annotations

import enum
import io
import struct
import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.records import (
    Attachment,
    Channel,
    Footer,
    Header,
    Metadata,
    Schema,
    Statistics,
)
from numpy.typing import NDArray

from cpf.errors import TraceError

MAGIC = b"\x89MCAP0\r\n"
# what parsing a damaged record body can raise
_PARSE_ERRORS = (struct.error, UnicodeDecodeError, ValueError, EOFError, McapError)


class Op(enum.IntEnum):
    """MCAP record opcodes (format version 0)."""

    HEADER = 0x01
    FOOTER = 0x02
    SCHEMA = 0x03
    CHANNEL = 0x04
    MESSAGE = 0x05
    CHUNK = 0x06
    MESSAGE_INDEX = 0x07
    CHUNK_INDEX = 0x08
    ATTACHMENT = 0x09
    ATTACHMENT_INDEX = 0x0A
    STATISTICS = 0x0B
    METADATA = 0x0C
    METADATA_INDEX = 0x0D
    SUMMARY_OFFSET = 0x0E
    DATA_END = 0x0F


class DamageKind(enum.Enum):
    """What is wrong with a part of a file."""

    TRUNCATED = "truncated"
    """The file ends inside a record (a writer stopped mid-write)."""
    NO_SUMMARY = "no_summary"
    """No data-end record, summary section or footer: the writer never finished."""
    CORRUPT_CHUNK = "corrupt_chunk"
    """A chunk fails to decompress or its CRC does not match: its messages are dropped."""
    BAD_RECORD = "bad_record"
    """Bytes that are not a valid record; the reader skipped to the next valid one."""
    UNKNOWN_CHANNEL = "unknown_channel"
    """Messages whose channel record was lost."""
    MISSING_MESSAGES = "missing_messages"
    """Fewer messages than the summary's statistics announce."""
    BAD_MESSAGE = "bad_message"
    """Messages whose payload could not be decoded (counted, left out)."""
    MISSING_METADATA = "missing_metadata"
    """A metadata record or attachment the analysis uses is absent."""
    INCOMPLETE_RUN = "incomplete_run"
    """The data stop before the run's end time or before the end-of-run status."""
    RECOVERED = "recovered"
    """The file was rewritten by ``cpf recover`` from a damaged source."""


@dataclass(frozen=True)
class Damage:
    """One problem found while reading.

    Attributes:
        kind: what is wrong.
        detail: a sentence for a reader: what is missing and where.
        offset: byte offset in the file (-1 when not tied to one).
        t_start, t_end: simulated time range (s) whose messages are affected, if known.
        messages: number of messages lost or affected, if known.
    """

    kind: DamageKind
    detail: str
    offset: int = -1
    t_start: float | None = None
    t_end: float | None = None
    messages: int | None = None

    def to_json(self) -> dict[str, object]:
        return {
            "kind": self.kind.value,
            "detail": self.detail,
            "offset": self.offset,
            "t_start": self.t_start,
            "t_end": self.t_end,
            "messages": self.messages,
        }


# Packed layout of a message record's fixed part: opcode, length, channel id,
# sequence, log time, publish time (31 bytes, then the payload).
_MSG_HEADER = np.dtype(
    [
        ("op", "u1"),
        ("len", "<u8"),
        ("cid", "<u2"),
        ("seq", "<u4"),
        ("log", "<u8"),
        ("pub", "<u8"),
    ]
)
_MSG_FIXED = 31
_REC = struct.Struct("<BQ")
# chunk: message start/end time, uncompressed size, crc, length of the compression name
_CHUNK_HEAD = struct.Struct("<QQQII")
# message index: channel id, byte length of the (log time, offset) entries
_MI_HEAD = struct.Struct("<HI")
_MAX_UNCOMPRESSED = 1 << 32  # a chunk claiming more than 4 GiB is taken as corrupt
_OP_MESSAGE_INDEX = int(Op.MESSAGE_INDEX)
_KNOWN_OPS = frozenset(int(o) for o in Op)


@dataclass
class MessageTable:
    """One row per message, in file order (numpy arrays of equal length).

    Attributes:
        buf: index into :attr:`RawTrace.buffers` of the buffer holding the payload.
        start, end: payload byte range in that buffer.
        cid: channel id.
        log_ns: log time, ns (the simulated time for cpf traces).
        pub_ns: publish time, ns (wall receive time for fleet traces).
        seq: the record's sequence number (per channel, set by the writer).
    """

    buf: NDArray[np.int32]
    start: NDArray[np.int64]
    end: NDArray[np.int64]
    cid: NDArray[np.int64]
    log_ns: NDArray[np.int64]
    pub_ns: NDArray[np.int64]
    seq: NDArray[np.int64]

    def __len__(self) -> int:
        return int(self.buf.size)

    @staticmethod
    def empty() -> MessageTable:
        z = np.zeros(0, dtype=np.int64)
        return MessageTable(np.zeros(0, dtype=np.int32), z, z, z, z, z, z)

    @staticmethod
    def concat(parts: Sequence[MessageTable]) -> MessageTable:
        if not parts:
            return MessageTable.empty()
        return MessageTable(
            np.concatenate([p.buf for p in parts]),
            np.concatenate([p.start for p in parts]),
            np.concatenate([p.end for p in parts]),
            np.concatenate([p.cid for p in parts]),
            np.concatenate([p.log_ns for p in parts]),
            np.concatenate([p.pub_ns for p in parts]),
            np.concatenate([p.seq for p in parts]),
        )

    def take(self, idx: NDArray[np.intp]) -> MessageTable:
        return MessageTable(
            self.buf[idx],
            self.start[idx],
            self.end[idx],
            self.cid[idx],
            self.log_ns[idx],
            self.pub_ns[idx],
            self.seq[idx],
        )


@dataclass
class RawTrace:
    """Everything that could be read from one MCAP file, undecoded.

    Attributes:
        path: the file.
        size: file size, bytes.
        buffers: payload buffers (index 0 is the file itself, for messages outside chunks;
            then one decompressed buffer per chunk).
        messages: one row per readable message on a known channel, file order.
        schemas, channels: by id.
        metadata: metadata records by name (the last one wins on duplicates).
        attachments: by name.
        header: the header record, if readable.
        statistics: the summary's statistics record, if the file has one.
        complete: True when the file has its data end, footer and closing magic.
        damage: every problem found, in file order.
        chunks: number of chunks read (partial and corrupt ones included).
    """

    path: Path
    size: int
    buffers: list[bytes]
    messages: MessageTable
    schemas: dict[int, Schema]
    channels: dict[int, Channel]
    metadata: dict[str, dict[str, str]]
    attachments: dict[str, Attachment]
    header: Header | None
    statistics: Statistics | None
    complete: bool
    damage: list[Damage]
    chunks: int = 0

    def payload(self, row: int) -> bytes:
        m = self.messages
        return self.buffers[int(m.buf[row])][int(m.start[row]) : int(m.end[row])]

    def payloads(self, rows: NDArray[np.intp]) -> list[bytes]:
        """Payloads of the given message rows (in that order)."""
        m = self.messages
        bufs = self.buffers
        b, s, e = m.buf[rows].tolist(), m.start[rows].tolist(), m.end[rows].tolist()
        if len(bufs) == 1:
            only = bufs[0]
            return [only[x:y] for x, y in zip(s, e, strict=True)]
        return [bufs[k][x:y] for k, x, y in zip(b, s, e, strict=True)]

    def topic_rows(self) -> dict[str, NDArray[np.intp]]:
        """Message rows per topic, each in file order."""
        cid = self.messages.cid
        order = np.argsort(cid, kind="stable")
        ids, first = np.unique(cid[order], return_index=True)
        bounds = [*first.tolist(), len(order)]
        out: dict[str, list[NDArray[np.intp]]] = {}
        for k, c in enumerate(ids.tolist()):
            ch = self.channels.get(int(c))
            if ch is None:
                continue
            out.setdefault(ch.topic, []).append(order[bounds[k] : bounds[k + 1]])
        return {t: (v[0] if len(v) == 1 else np.sort(np.concatenate(v))) for t, v in out.items()}


# --------------------------------------------------------------------------- parsing
def _stream(body: bytes | memoryview) -> ReadDataStream:
    return ReadDataStream(io.BytesIO(bytes(body)))


def _parse_chunk_head(
    data: bytes, body_start: int, body_end: int
) -> tuple[int, int, int, int, str, int, int] | None:
    """(start_ns, end_ns, uncompressed_size, crc, compression, records_len, records_start).

    None if the fixed part does not fit in ``[body_start, body_end)`` or is implausible.
    """
    if body_end - body_start < _CHUNK_HEAD.size:
        return None
    t0, t1, usize, crc, clen = _CHUNK_HEAD.unpack_from(data, body_start)
    p = body_start + _CHUNK_HEAD.size
    if clen > 16 or p + clen + 8 > body_end:
        return None
    try:
        comp = bytes(data[p : p + clen]).decode("ascii")
    except UnicodeDecodeError:
        return None
    if comp not in ("", "zstd", "lz4") or usize > _MAX_UNCOMPRESSED or t1 < t0:
        return None
    p += clen
    (rlen,) = struct.unpack_from("<Q", data, p)
    return t0, t1, usize, crc, comp, rlen, p + 8


def _plausible_record(data: bytes, pos: int, size: int) -> bool:
    """Does a record that passes a structural check start at ``pos``?"""
    if pos + 9 > size:
        return False
    op, ln = _REC.unpack_from(data, pos)
    end = pos + 9 + ln
    if end > size:
        return False
    body = pos + 9
    if op == Op.CHUNK:
        head = _parse_chunk_head(data, body, end)
        return head is not None and head[6] + head[5] == end
    if op == Op.MESSAGE_INDEX:
        if ln < 6:
            return False
        (rlen,) = struct.unpack_from("<I", data, body + 2)
        return rlen % 16 == 0 and 6 + rlen == ln
    if op == Op.DATA_END:
        return ln == 4 and (end == size or _plausible_next(data, end, size))
    if op == Op.FOOTER:
        return ln == 20 and data[end : end + 8] == MAGIC
    if op == Op.METADATA:
        try:
            Metadata.read(_stream(data[body:end]))
        except _PARSE_ERRORS:
            return False
        return True
    return False


def _plausible_next(data: bytes, pos: int, size: int) -> bool:
    if pos + 9 > size:
        return False
    op, ln = _REC.unpack_from(data, pos)
    return op in _KNOWN_OPS and pos + 9 + ln <= size


def _resync(data: bytes, pos: int, size: int, hints: Sequence[int]) -> int | None:
    """Offset of the next plausible record after ``pos``, or None."""
    for h in hints:
        if h > pos and _plausible_record(data, h, size):
            return h
    candidates = (Op.CHUNK, Op.MESSAGE_INDEX, Op.METADATA, Op.DATA_END, Op.FOOTER)
    q = pos + 1
    while q < size:
        nxt = [data.find(bytes([int(op)]), q) for op in candidates]
        nxt = [x for x in nxt if x >= 0]
        if not nxt:
            return None
        q = min(nxt)
        if _plausible_record(data, q, size):
            return q
        q += 1
    return None


@dataclass
class _ChunkResult:
    raw: bytes
    offsets: list[int] | np.ndarray
    schemas: list[Schema] = field(default_factory=list)
    channels: list[Channel] = field(default_factory=list)
    problem: str | None = None
    head: np.ndarray | None = None  # the message headers, when already read


def _walk_chunk(raw: bytes) -> _ChunkResult:
    """Split a decompressed chunk into records; stops at the first incomplete one."""
    offs: list[int] = []
    res = _ChunkResult(raw=raw, offsets=offs)
    n = len(raw)
    off = 0
    unpack = _REC.unpack_from
    msg = int(Op.MESSAGE)
    while off + 9 <= n:
        op, ln = unpack(raw, off)
        end = off + 9 + ln
        if end > n:
            res.problem = f"record at chunk byte {off} runs past the chunk end"
            break
        if op == msg:
            if ln < _MSG_FIXED - 9:
                res.problem = f"message record at chunk byte {off} is too short"
                break
            offs.append(off)
        elif op == Op.SCHEMA:
            res.schemas.append(Schema.read(_stream(raw[off + 9 : end])))
        elif op == Op.CHANNEL:
            res.channels.append(Channel.read(_stream(raw[off + 9 : end])))
        else:
            res.problem = f"unexpected record opcode {op:#04x} at chunk byte {off}"
            break
        off = end
    else:
        if off != n:
            res.problem = f"{n - off} trailing bytes in the chunk"
    return res


def _headers(raw: bytes, offs: np.ndarray) -> np.ndarray:
    """The fixed parts of the message records at ``offs``, as a structured array."""
    a = np.frombuffer(raw, dtype=np.uint8)
    return a[offs[:, None] + np.arange(_MSG_FIXED)].view(_MSG_HEADER).ravel()


def _message_rows(
    raw: bytes, offsets: list[int] | np.ndarray, buf_index: int, head: np.ndarray | None = None
) -> MessageTable:
    """Vectorised read of the fixed part of the message records at ``offsets``."""
    if len(offsets) == 0:
        return MessageTable.empty()
    offs = np.asarray(offsets, dtype=np.int64)
    if head is None:
        head = _headers(raw, offs)
    n = offs.size
    return MessageTable(
        buf=np.full(n, buf_index, dtype=np.int32),
        start=offs + _MSG_FIXED,
        end=offs + 9 + head["len"].astype(np.int64),
        cid=head["cid"].astype(np.int64),
        log_ns=head["log"].astype(np.int64),
        pub_ns=head["pub"].astype(np.int64),
        seq=head["seq"].astype(np.int64),
    )


def _decompress(comp: str, payload: bytes, usize: int, partial: bool) -> bytes:
    if comp == "":
        return payload
    if comp == "zstd":
        if partial:
            return zstandard.ZstdDecompressor().decompressobj().decompress(payload)
        return zstandard.ZstdDecompressor().decompress(payload, max_output_size=usize)
    try:
        import lz4.frame
    except ModuleNotFoundError:
        raise TraceError("lz4-compressed chunk but the lz4 package is not installed") from None
    out: bytes = lz4.frame.decompress(payload)
    return out


def _read_summary(data: bytes, size: int) -> tuple[Footer | None, list[tuple[int, bytes]]]:
    """Footer and the summary section's records (opcode, body), if the file has them."""
    if size < 8 + 29 + 8 or data[size - 8 :] != MAGIC:
        return None, []
    fpos = size - 8 - 29
    op, ln = _REC.unpack_from(data, fpos)
    if op != Op.FOOTER or ln != 20:
        return None, []
    footer = Footer.read(_stream(data[fpos + 9 : fpos + 29]))
    recs: list[tuple[int, bytes]] = []
    pos = footer.summary_start
    if 8 <= pos < fpos:
        while pos + 9 <= fpos:
            op, ln = _REC.unpack_from(data, pos)
            end = pos + 9 + ln
            if end > fpos:
                break
            recs.append((op, data[pos + 9 : end]))
            pos = end
    return footer, recs


def _ns(t: int) -> float:
    return t * 1e-9


def scan_mcap(path: str | Path) -> RawTrace:
    """Read everything readable from an MCAP file.

    Raises:
        TraceError: the file cannot be opened or does not start with the MCAP magic.
    """
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise TraceError(f"{p}: {exc}") from exc
    size = len(data)
    if data[:8] != MAGIC:
        raise TraceError(f"{p}: not an MCAP file (bad magic)")
    damage: list[Damage] = []
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    metadata: dict[str, dict[str, str]] = {}
    attachments: dict[str, Attachment] = {}
    header: Header | None = None
    statistics: Statistics | None = None
    buffers: list[bytes] = [data]
    tables: list[MessageTable] = []
    loose: list[int] = []
    chunk_hints: list[int] = []
    n_chunks = 0

    footer, summary = _read_summary(data, size)
    for op, body in summary:
        try:
            if op == Op.SCHEMA:
                s = Schema.read(_stream(body))
                schemas.setdefault(s.id, s)
            elif op == Op.CHANNEL:
                c = Channel.read(_stream(body))
                channels.setdefault(c.id, c)
            elif op == Op.STATISTICS:
                statistics = Statistics.read(_stream(body))
            elif op == Op.CHUNK_INDEX:
                (off,) = struct.unpack_from("<Q", body, 16)
                chunk_hints.append(int(off))
        except _PARSE_ERRORS:
            damage.append(Damage(DamageKind.BAD_RECORD, "unreadable record in the summary section"))
    chunk_hints.sort()

    # complete chunks and the positions of the message index records that follow each,
    # processed after the walk (the indexes give the message offsets without a record walk)
    pending: list[tuple[int, int, list[int]]] = []
    saw_data_end = False
    saw_footer = False
    pos = 8
    data_limit = size - 8 if footer is not None else size
    unpack = _REC.unpack_from
    while pos < data_limit:
        if pos + 9 > size:
            damage.append(
                Damage(
                    DamageKind.TRUNCATED,
                    f"file ends {size - pos} byte(s) into a record header at byte {pos}",
                    offset=pos,
                )
            )
            break
        op, ln = unpack(data, pos)
        end = pos + 9 + ln
        if op == _OP_MESSAGE_INDEX and end <= size:  # the most frequent record
            if pending:
                pending[-1][2].append(pos)
            pos = end
            continue
        known = op in _KNOWN_OPS
        if not known or end > size:
            nxt = _resync(data, pos, size, chunk_hints)
            if known and end > size and nxt is None:
                if op == Op.CHUNK:
                    n_chunks += 1
                    _partial_chunk(data, pos, size, buffers, tables, schemas, channels, damage)
                else:
                    damage.append(
                        Damage(
                            DamageKind.TRUNCATED,
                            f"file ends inside a {Op(op).name.lower()} record at byte {pos}: "
                            f"{size - pos - 9} of {ln} body bytes present",
                            offset=pos,
                        )
                    )
                break
            lost_to = size if nxt is None else nxt
            damage.append(
                Damage(
                    DamageKind.BAD_RECORD,
                    f"bytes {pos}..{lost_to} are not a valid record (opcode {op:#04x}, "
                    f"length {ln}); "
                    + ("nothing readable follows" if nxt is None else f"resumed at byte {nxt}"),
                    offset=pos,
                )
            )
            if nxt is None:
                break
            pos = nxt
            continue
        body_start = pos + 9
        try:
            if op == Op.CHUNK:
                n_chunks += 1
                pending.append((pos, end, []))
            elif op == Op.MESSAGE:
                loose.append(pos)
            elif op == Op.SCHEMA:
                s = Schema.read(_stream(data[body_start:end]))
                schemas[s.id] = s
            elif op == Op.CHANNEL:
                c = Channel.read(_stream(data[body_start:end]))
                channels[c.id] = c
            elif op == Op.METADATA:
                m = Metadata.read(_stream(data[body_start:end]))
                metadata[m.name] = dict(m.metadata)
            elif op == Op.ATTACHMENT:
                a = Attachment.read(_stream(data[body_start:end]))
                attachments[a.name] = a
            elif op == Op.HEADER:
                header = Header.read(_stream(data[body_start:end]))
            elif op == Op.DATA_END:
                saw_data_end = True
            elif op == Op.STATISTICS and statistics is None:
                statistics = Statistics.read(_stream(data[body_start:end]))
            elif op == Op.FOOTER:
                saw_footer = True
        except _PARSE_ERRORS as exc:
            damage.append(
                Damage(
                    DamageKind.BAD_RECORD,
                    f"{Op(op).name.lower()} record at byte {pos} is unreadable ({exc})",
                    offset=pos,
                )
            )
        pos = end
        if saw_footer:
            break

    # Chunks in file order; a partial chunk at the end (if any) was added during the walk
    # and must stay last.
    partial_tables = tables[:]
    partial_buffers = buffers[1:]
    tables.clear()
    del buffers[1:]
    record_pos: list[int] = []  # file offset of the record holding each table's messages
    for cpos, cend, mi in pending:
        n_before = len(tables)
        _full_chunk(data, cpos, cend, mi, buffers, tables, schemas, channels, damage)
        record_pos.extend([cpos] * (len(tables) - n_before))
    for b, t in zip(partial_buffers, partial_tables, strict=True):
        buffers.append(b)
        t.buf[:] = len(buffers) - 1
        tables.append(t)
        record_pos.append(size)
    messages = MessageTable.concat(tables)
    if loose:  # messages outside chunks: merge them in file order
        lt = _message_rows(data, loose, 0)
        primary = np.concatenate(
            [np.full(len(t), p, dtype=np.int64) for t, p in zip(tables, record_pos, strict=True)]
            + [np.asarray(loose, dtype=np.int64)]
        )
        messages = MessageTable.concat([messages, lt])
        secondary = np.where(messages.buf == 0, 0, messages.start)
        messages = messages.take(np.lexsort((secondary, primary)))
    complete = saw_data_end and (saw_footer or footer is not None) and data[size - 8 :] == MAGIC
    if not complete:
        t_last = _ns(int(messages.log_ns.max())) if len(messages) else None
        damage.append(
            Damage(
                DamageKind.NO_SUMMARY,
                "no data-end record, summary section or footer: the writer did not finish "
                "(index, statistics and any metadata written at finish are missing)"
                + ("" if t_last is None else f"; last readable message at t = {t_last:g} s"),
                t_start=t_last,
            )
        )
    # Messages on channels whose channel record was lost.
    if len(messages):
        known_ids = np.fromiter(channels.keys(), dtype=np.int64, count=len(channels))
        ok = np.isin(messages.cid, known_ids)
        if not ok.all():
            bad = messages.cid[~ok]
            damage.append(
                Damage(
                    DamageKind.UNKNOWN_CHANNEL,
                    f"{bad.size} message(s) on channel id(s) {sorted(set(bad.tolist()))} whose "
                    "channel record is lost: left out",
                    messages=int(bad.size),
                )
            )
            messages = messages.take(np.flatnonzero(ok))
    if statistics is not None:
        got = len(messages)
        if got < statistics.message_count:
            damage.append(
                Damage(
                    DamageKind.MISSING_MESSAGES,
                    f"{got} of the {statistics.message_count} messages the summary announces "
                    f"were readable ({statistics.message_count - got} lost)",
                    messages=statistics.message_count - got,
                )
            )
    return RawTrace(
        path=p,
        size=size,
        buffers=buffers,
        messages=messages,
        schemas=schemas,
        channels=channels,
        metadata=metadata,
        attachments=attachments,
        header=header,
        statistics=statistics,
        complete=complete,
        damage=damage,
        chunks=n_chunks,
    )


def _add_chunk_records(
    res: _ChunkResult,
    keep_messages: bool,
    buffers: list[bytes],
    tables: list[MessageTable],
    schemas: dict[int, Schema],
    channels: dict[int, Channel],
) -> int:
    for s in res.schemas:
        schemas[s.id] = s
    for c in res.channels:
        channels[c.id] = c
    if not keep_messages or len(res.offsets) == 0:
        return 0
    buffers.append(res.raw)
    tables.append(_message_rows(res.raw, res.offsets, len(buffers) - 1, res.head))
    return len(res.offsets)


def _index_offsets(data: bytes, mi_positions: list[int]) -> tuple[np.ndarray, np.ndarray] | None:
    """(offsets, channel ids) of the messages listed by a chunk's message index records."""
    if not mi_positions:
        return None
    parts: list[bytes] = []
    cid_list: list[int] = []
    counts: list[int] = []
    unpack = _MI_HEAD.unpack_from
    size = len(data)
    for p in mi_positions:
        cid, rlen = unpack(data, p + 9)
        if rlen % 16 or p + 15 + rlen > size:
            return None
        parts.append(data[p + 15 : p + 15 + rlen])
        cid_list.append(cid)
        counts.append(rlen // 16)
    e = np.frombuffer(b"".join(parts), dtype="<u8").reshape(-1, 2)
    o = e[:, 1].astype(np.int64)
    c = np.repeat(np.asarray(cid_list, dtype=np.int64), counts)
    order = np.argsort(o, kind="stable")
    return o[order], c[order]


def _indexed_chunk(raw: bytes, offs: np.ndarray, cids: np.ndarray) -> _ChunkResult | None:
    """Check that the indexed messages and the records in the gaps tile the chunk exactly.

    Returns the chunk's records (as :func:`_walk_chunk` would) or None when the index does
    not describe the chunk (then the caller walks it).
    """
    n = len(raw)
    if offs.size == 0 or offs[0] < 0 or offs[-1] + _MSG_FIXED > n:
        return None
    if offs.size > 1 and not np.all(offs[1:] > offs[:-1]):
        return None
    head = _headers(raw, offs)
    if not np.all(head["op"] == Op.MESSAGE) or not np.array_equal(head["cid"], cids):
        return None
    ln = head["len"].astype(np.int64)
    if np.any(ln < _MSG_FIXED - 9):
        return None
    ends = offs + 9 + ln
    if ends[-1] > n or (offs.size > 1 and np.any(ends[:-1] > offs[1:])):
        return None
    res = _ChunkResult(raw=raw, offsets=[])
    gaps = np.flatnonzero(ends[:-1] != offs[1:])
    spans = [(0, int(offs[0]))] + [(int(ends[g]), int(offs[g + 1])) for g in gaps.tolist()]
    spans.append((int(ends[-1]), n))
    for lo, hi in spans:
        off = lo
        while off < hi:
            if off + 9 > hi:
                return None
            op, rl = _REC.unpack_from(raw, off)
            end = off + 9 + rl
            if end > hi:
                return None
            if op == Op.SCHEMA:
                res.schemas.append(Schema.read(_stream(raw[off + 9 : end])))
            elif op == Op.CHANNEL:
                res.channels.append(Channel.read(_stream(raw[off + 9 : end])))
            else:
                return None  # an unindexed message or a foreign record: walk instead
            off = end
    res.offsets = offs
    res.head = head
    return res


def _full_chunk(
    data: bytes,
    pos: int,
    end: int,
    mi_positions: list[int],
    buffers: list[bytes],
    tables: list[MessageTable],
    schemas: dict[int, Schema],
    channels: dict[int, Channel],
    damage: list[Damage],
) -> None:
    head = _parse_chunk_head(data, pos + 9, end)
    if head is None or head[6] + head[5] != end:
        damage.append(Damage(DamageKind.CORRUPT_CHUNK, f"chunk at byte {pos}: bad header", pos))
        return
    t0, t1, usize, crc, comp, rlen, rstart = head
    span = f"chunk at byte {pos} (t = {_ns(t0):g}..{_ns(t1):g} s)"
    try:
        raw = _decompress(comp, data[rstart : rstart + rlen], usize, partial=False)
    except (zstandard.ZstdError, TraceError, RuntimeError, MemoryError) as exc:
        damage.append(
            Damage(
                DamageKind.CORRUPT_CHUNK,
                f"{span} does not decompress ({exc}): its messages are lost",
                pos,
                _ns(t0),
                _ns(t1),
            )
        )
        return
    bad_crc = crc != 0 and zlib.crc32(raw) != crc
    if len(raw) != usize:
        bad_crc = True
    try:
        res = None
        if not bad_crc:
            idx = _index_offsets(data, mi_positions)
            if idx is not None:
                res = _indexed_chunk(raw, idx[0], idx[1])
        if res is None:
            res = _walk_chunk(raw)
    except _PARSE_ERRORS as exc:
        damage.append(
            Damage(
                DamageKind.CORRUPT_CHUNK,
                f"{span} has unreadable records ({exc})",
                pos,
                _ns(t0),
                _ns(t1),
            )
        )
        return
    if bad_crc:
        _add_chunk_records(res, False, buffers, tables, schemas, channels)
        damage.append(
            Damage(
                DamageKind.CORRUPT_CHUNK,
                f"{span} fails its CRC check: its {len(res.offsets)} message(s) are dropped "
                "(schemas and channels kept)",
                pos,
                _ns(t0),
                _ns(t1),
                len(res.offsets),
            )
        )
        return
    _add_chunk_records(res, True, buffers, tables, schemas, channels)
    if res.problem is not None:
        damage.append(
            Damage(DamageKind.CORRUPT_CHUNK, f"{span}: {res.problem}", pos, _ns(t0), _ns(t1))
        )


def _partial_chunk(
    data: bytes,
    pos: int,
    size: int,
    buffers: list[bytes],
    tables: list[MessageTable],
    schemas: dict[int, Schema],
    channels: dict[int, Channel],
    damage: list[Damage],
) -> None:
    """A chunk that the end of the file cuts short: keep its complete messages."""
    head = _parse_chunk_head(data, pos + 9, size)
    if head is None:
        damage.append(
            Damage(
                DamageKind.TRUNCATED,
                f"file ends inside the header of the chunk at byte {pos}: the chunk is lost",
                offset=pos,
            )
        )
        return
    t0, t1, usize, _crc, comp, rlen, rstart = head
    have = size - rstart
    recovered = 0
    t_last: float | None = None
    try:
        raw = _decompress(comp, data[rstart:size], usize, partial=True)
        res = _walk_chunk(raw)
        recovered = _add_chunk_records(res, True, buffers, tables, schemas, channels)
        if recovered:
            t_last = _ns(int(tables[-1].log_ns.max()))
    except (zstandard.ZstdError, TraceError, *_PARSE_ERRORS):
        recovered = 0
    damage.append(
        Damage(
            DamageKind.TRUNCATED,
            f"file ends inside the chunk at byte {pos} (t = {_ns(t0):g}..{_ns(t1):g} s): "
            f"{have} of {rlen} compressed bytes present, {recovered} complete message(s) "
            "recovered"
            + ("" if t_last is None else f" up to t = {t_last:g} s")
            + "; the rest of the chunk is lost",
            offset=pos,
            t_start=t_last if t_last is not None else _ns(t0),
            t_end=_ns(t1),
        )
    )
