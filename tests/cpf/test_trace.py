"""MCAP writer and reader: round trip, refusals, periodic flush (no Zenoh)."""

from __future__ import annotations

from pathlib import Path

import pytest

from cpf.errors import TraceError
from cpf.trace import (
    TraceWriter,
    iter_messages,
    kind_of_topic,
    read_attachments,
    read_metadata,
    seconds_to_ns,
)


def test_round_trip_channels_metadata_attachments(tmp_path: Path) -> None:
    p = tmp_path / "t.mcap"
    with TraceWriter(p) as w:
        w.add_metadata("cpf.run", {"seed": "1"})
        w.add_attachment("scenario.toml", b"schema = 1\n", "application/toml")
        w.write_obj("cpf/F/vehicle/1/state", 1.0, {"v": 1, "id": 1, "t": 1.0})
        w.write_obj("cpf/F/vehicle/1/chi", 0.5, {"v": 1, "id": 1, "t": 0.5, "chi": 2.0})
        w.write_obj("cpf/F/vehicle/1/state", 2.0, {"v": 1, "id": 1, "t": 2.0})
    msgs = list(iter_messages(p))
    assert [(m.topic, m.log_time_ns) for m in msgs] == [
        ("cpf/F/vehicle/1/chi", 500_000_000),
        ("cpf/F/vehicle/1/state", 1_000_000_000),
        ("cpf/F/vehicle/1/state", 2_000_000_000),
    ]
    assert msgs[0].data["chi"] == 2.0
    assert read_metadata(p) == {"cpf.run": {"seed": "1"}}
    assert read_attachments(p) == {"scenario.toml": b"schema = 1\n"}
    assert kind_of_topic("cpf/F/net/event").value == "cpf.NetEvent"


def test_non_finite_and_negative_times_are_refused(tmp_path: Path) -> None:
    w = TraceWriter(tmp_path / "t.mcap")
    with pytest.raises(TraceError, match="non-finite"):
        w.write_obj("cpf/F/vehicle/1/state", 1.0, {"v": 1, "pf_error": float("nan")})
    for t in (-1.0, float("nan"), float("inf")):
        with pytest.raises(TraceError, match="MCAP timestamp"):
            seconds_to_ns(t)
    w.finish()
    assert list(iter_messages(tmp_path / "t.mcap")) == []  # nothing half-written
    with pytest.raises(TraceError, match="finished"):
        w.write_obj("cpf/F/vehicle/1/state", 1.0, {"v": 1})


def test_open_chunk_is_flushed_after_the_interval(tmp_path: Path) -> None:
    """A killed writer loses at most flush_interval of data: after the interval the chunk
    is on disk even though the file is not finished (fake clock, no sleeping)."""
    from cpf.analysis.reader import scan_mcap  # reads unfinished files as far as they go

    now = [0.0]
    p = tmp_path / "t.mcap"
    w = TraceWriter(p, flush_interval=1.0, wall_clock=lambda: now[0])
    w.write_obj("cpf/F/vehicle/1/state", 0.0, {"v": 1, "t": 0.0})
    # still in the open chunk, in memory: nothing readable on disk yet
    with pytest.raises(TraceError):
        scan_mcap(p)
    now[0] = 1.5
    w.write_obj("cpf/F/vehicle/1/state", 1.0, {"v": 1, "t": 1.0})
    partial = scan_mcap(p)
    assert len(partial.messages) == 2 and not partial.complete  # on disk, unfinished
    w.finish()


def test_reading_garbage_is_a_trace_error(tmp_path: Path) -> None:
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file at all")
    with pytest.raises(TraceError):
        list(iter_messages(bad))
    with pytest.raises(TraceError):
        read_metadata(bad)
