"""Robust MCAP reading: complete, truncated, corrupt and odd-but-valid files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, IndexType, Writer

from cpf.analysis.reader import DamageKind, scan_mcap
from cpf.errors import TraceError


def _reference(path: Path) -> list[tuple[str, int, int, bytes]]:
    """(topic, log, publish, payload) of every message, by the mcap library's reader."""
    with open(path, "rb") as f:
        return [
            (c.topic, m.log_time, m.publish_time, bytes(m.data))
            for _s, c, m in make_reader(f).iter_messages(log_time_order=False)
        ]


def _ours(path: Path) -> list[tuple[str, int, int, bytes]]:
    raw = scan_mcap(path)
    m = raw.messages
    return [
        (raw.channels[int(m.cid[r])].topic, int(m.log_ns[r]), int(m.pub_ns[r]), raw.payload(r))
        for r in range(len(m))
    ]


def test_complete_file_matches_mcap_reader(golden: Path) -> None:
    path = golden / "ring3.mcap"
    raw = scan_mcap(path)
    assert raw.complete and raw.damage == []
    assert _ours(path) == _reference(path)
    assert raw.statistics is not None and raw.statistics.message_count == len(raw.messages)
    assert set(raw.metadata) == {"cpf.run"} and set(raw.attachments) == {"scenario.toml"}


def _write_unusual(path: Path, *, chunking: bool, index: IndexType) -> list[bytes]:
    payloads = [
        json.dumps({"v": 1, "id": 1, "seq": k, "t": k * 0.5, "chi": k}).encode() for k in range(40)
    ]
    with open(path, "wb") as f:
        w = Writer(
            f,
            chunk_size=300,
            compression=CompressionType.NONE,
            use_chunking=chunking,
            index_types=index,
        )
        w.start()
        sid = w.register_schema(name="cpf.Chi", encoding="jsonschema", data=b"{}")
        cid = w.register_channel(
            topic="cpf/x/vehicle/1/chi", message_encoding="json", schema_id=sid
        )
        for k, p in enumerate(payloads):
            w.add_message(
                channel_id=cid,
                log_time=k * 500_000_000,
                data=p,
                publish_time=k * 500_000_000,
                sequence=k,
            )
        w.finish()
    return payloads


@pytest.mark.parametrize(
    ("chunking", "index"),
    [(False, IndexType.ALL), (True, IndexType.NONE), (True, IndexType.ALL)],
    ids=["unchunked", "chunks-without-indexes", "small-uncompressed-chunks"],
)
def test_valid_layouts_read_completely(tmp_path: Path, chunking: bool, index: IndexType) -> None:
    path = tmp_path / "x.mcap"
    payloads = _write_unusual(path, chunking=chunking, index=index)
    raw = scan_mcap(path)
    assert [raw.payload(r) for r in range(len(raw.messages))] == payloads
    assert raw.messages.log_ns.tolist() == [k * 500_000_000 for k in range(40)]
    assert raw.complete
    assert [d for d in raw.damage if d.kind is not DamageKind.NO_SUMMARY] == []


def test_truncated_file_reads_a_prefix_and_says_what_is_missing(golden: Path) -> None:
    full = _reference(golden / "ring3.mcap")
    raw = scan_mcap(golden / "ring3_truncated.mcap")
    kinds = {d.kind for d in raw.damage}
    assert DamageKind.TRUNCATED in kinds and DamageKind.NO_SUMMARY in kinds
    assert not raw.complete
    got = _ours(golden / "ring3_truncated.mcap")
    assert 0 < len(got) < len(full)
    assert set(got) <= set(full)  # nothing invented
    trunc = next(d for d in raw.damage if d.kind is DamageKind.TRUNCATED)
    assert "chunk" in trunc.detail and trunc.t_end is not None


def test_every_cut_point_is_readable(golden: Path, tmp_path: Path) -> None:
    """A file cut at any byte never raises and yields a subset of the messages, growing
    with the cut (the logger can be killed anywhere)."""
    data = (golden / "lossy4.mcap").read_bytes()
    full = set(_reference(golden / "lossy4.mcap"))
    previous = 0
    p = tmp_path / "cut.mcap"
    for cut in range(8, len(data), 997):
        p.write_bytes(data[:cut])
        got = _ours(p)
        assert set(got) <= full
        assert len(got) >= previous
        previous = len(got)
    assert previous > 0.9 * len(full)


def test_corrupt_chunk_is_dropped_and_counted(golden: Path) -> None:
    raw = scan_mcap(golden / "ring3_corrupt.mcap")
    corrupt = [d for d in raw.damage if d.kind is DamageKind.CORRUPT_CHUNK]
    assert len(corrupt) == 1
    assert corrupt[0].messages is not None and corrupt[0].messages > 0
    missing = next(d for d in raw.damage if d.kind is DamageKind.MISSING_MESSAGES)
    assert missing.messages == corrupt[0].messages
    assert set(_ours(golden / "ring3_corrupt.mcap")) < set(_reference(golden / "ring3.mcap"))


def test_bad_length_field_resynchronises_on_the_next_chunk(golden: Path) -> None:
    raw = scan_mcap(golden / "ring3_badlength.mcap")
    bad = [d for d in raw.damage if d.kind is DamageKind.BAD_RECORD]
    assert len(bad) == 1 and "resumed at byte" in bad[0].detail
    ours = _ours(golden / "ring3_badlength.mcap")
    full = _reference(golden / "ring3.mcap")
    # exactly the messages of the one skipped chunk are lost, and only those
    lost = set(full) - set(ours)
    lost_t = sorted({log for _t, log, _p, _d in lost})
    assert (
        len(lost) == next(d for d in raw.damage if d.kind is DamageKind.MISSING_MESSAGES).messages
    )
    assert lost_t[-1] - lost_t[0] < 20e9  # one chunk's worth of time


def test_not_an_mcap_file(tmp_path: Path) -> None:
    p = tmp_path / "x.mcap"
    p.write_bytes(b"hello world, not mcap")
    with pytest.raises(TraceError, match="not an MCAP file"):
        scan_mcap(p)
    with pytest.raises(TraceError):
        scan_mcap(tmp_path / "missing.mcap")


def test_only_the_magic(tmp_path: Path) -> None:
    p = tmp_path / "x.mcap"
    p.write_bytes(b"\x89MCAP0\r\n")
    raw = scan_mcap(p)
    assert len(raw.messages) == 0
    assert {d.kind for d in raw.damage} == {DamageKind.NO_SUMMARY}


def test_topic_rows_partition_the_messages(golden: Path) -> None:
    raw = scan_mcap(golden / "lossy4.mcap")
    rows = raw.topic_rows()
    allrows = np.sort(np.concatenate(list(rows.values())))
    assert np.array_equal(allrows, np.arange(len(raw.messages)))
    for topic, r in rows.items():
        assert all(raw.channels[int(c)].topic == topic for c in raw.messages.cid[r])


@pytest.mark.slow
def test_single_byte_damage_anywhere_never_raises(golden: Path, tmp_path: Path) -> None:
    """Flip one byte at many positions: reading never fails and never invents messages
    (every message is in a CRC-checked chunk)."""
    src = golden / "lossy4.mcap"
    data = src.read_bytes()
    full = set(_reference(src))
    p = tmp_path / "bad.mcap"
    lossy = 0
    for pos in range(8, len(data) - 8, 211):
        bad = bytearray(data)
        bad[pos] ^= 0xFF
        p.write_bytes(bytes(bad))
        got = set(_ours(p))
        assert got <= full, pos
        lossy += len(got) < len(full)
    assert lossy > 10  # most flips land in chunk data and cost that chunk
