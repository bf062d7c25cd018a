"""``cpf recover``: rewrite what can be read from a damaged MCAP file into a valid one.

Everything :func:`cpf.analysis.reader.scan_mcap` can read is written again with the
``mcap`` writer (zstd chunks, full index and summary): schemas, channels, every
readable message in file order with its log/publish time and sequence number,
metadata records and attachments.  A metadata record ``cpf.recover`` states the
source file and every problem found, so the recovered file says what it lacks.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from mcap.writer import CompressionType, Writer

from cpf.analysis.reader import Damage, scan_mcap
from cpf.errors import TraceError

METADATA_RECOVER = "cpf.recover"


@dataclass(frozen=True)
class RecoveryReport:
    """What :func:`recover` did.

    Attributes:
        source, target: the files.
        source_complete: whether the source had its summary and footer.
        messages: messages written.  channels, metadata, attachments: records written.
        damage: problems found in the source.
    """

    source: Path
    target: Path
    source_complete: bool
    messages: int
    channels: int
    metadata: int
    attachments: int
    damage: tuple[Damage, ...]

    def lines(self) -> list[str]:
        out = [
            f"read {self.source} ({'complete' if self.source_complete else 'damaged'}): "
            f"wrote {self.messages} messages on {self.channels} channels, {self.metadata} "
            f"metadata records and {self.attachments} attachments to {self.target}"
        ]
        out.extend(f"  - {d.detail}" for d in self.damage)
        return out


def recover(
    source: str | Path, target: str | Path, *, chunk_size: int = 256 * 1024
) -> RecoveryReport:
    """Write the readable content of ``source`` into a valid MCAP file ``target``.

    Raises:
        TraceError: ``source`` is not an MCAP file, or ``target`` is ``source``.
    """
    src, dst = Path(source), Path(target)
    if dst.exists() and src.resolve() == dst.resolve():
        raise TraceError(f"{dst}: refusing to overwrite the file being recovered")
    raw = scan_mcap(src)
    m = raw.messages
    used = sorted({int(c) for c in m.cid.tolist()})
    header = raw.header
    with open(dst, "wb") as f:
        w = Writer(f, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        w.start(
            profile="" if header is None else header.profile,
            library="cpf recover" if header is None else header.library,
        )
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        # channels that carry messages first, then the others (kept for completeness)
        for cid in used + sorted(set(raw.channels) - set(used)):
            ch = raw.channels[cid]
            sid = 0
            if ch.schema_id != 0:
                sch = raw.schemas.get(ch.schema_id)
                if sch is not None:
                    sid = schema_ids.get(sch.id, 0)
                    if sid == 0:
                        sid = w.register_schema(
                            name=sch.name, encoding=sch.encoding, data=bytes(sch.data)
                        )
                        schema_ids[sch.id] = sid
            channel_ids[cid] = w.register_channel(
                topic=ch.topic,
                message_encoding=ch.message_encoding,
                schema_id=sid,
                metadata=dict(ch.metadata),
            )
        rows = range(len(m))
        cids, logs, pubs, seqs = (
            m.cid.tolist(),
            m.log_ns.tolist(),
            m.pub_ns.tolist(),
            m.seq.tolist(),
        )
        for r in rows:
            w.add_message(
                channel_id=channel_ids[cids[r]],
                log_time=logs[r],
                data=raw.payload(r),
                publish_time=pubs[r],
                sequence=seqs[r],
            )
        for name, meta in raw.metadata.items():
            if name != METADATA_RECOVER:
                w.add_metadata(name=name, data=dict(meta))
        w.add_metadata(
            name=METADATA_RECOVER,
            data={
                "source": str(src),
                "source_complete": json.dumps(raw.complete),
                "messages": str(len(m)),
                "damage": json.dumps([d.to_json() for d in raw.damage]),
            },
        )
        for a in raw.attachments.values():
            w.add_attachment(
                create_time=a.create_time,
                log_time=a.log_time,
                name=a.name,
                media_type=a.media_type,
                data=bytes(a.data),
            )
        w.finish()
    return RecoveryReport(
        source=src,
        target=dst,
        source_complete=raw.complete,
        messages=len(m),
        channels=len(channel_ids),
        metadata=len(raw.metadata) + 1,
        attachments=len(raw.attachments),
        damage=tuple(raw.damage),
    )
