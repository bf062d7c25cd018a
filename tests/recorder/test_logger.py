"""The logger's pure core (cpf.recorder.logger.LogSink / pump): validation, accounting, MCAP.

No Zenoh here: the tests feed payload bytes exactly as the subscriber callback would.
"""

from __future__ import annotations

import json
import queue
import threading
from pathlib import Path
from typing import SupportsIndex

import pytest

from cpf.agent import Telemetry, Transmission
from cpf.messages import (
    ChiMessage,
    KeyKind,
    Keys,
    NetEvent,
    Outcome,
    dumps,
    encode_chi,
    encode_net_event,
    encode_telemetry,
    net_event_obj,
)
from cpf.recorder.logger import (
    EndReason,
    LogSink,
    drain,
    pump,
    validate,
)
from cpf.trace import TraceWriter, iter_messages, read_attachments, read_metadata

F = "testfleet-0a1b2c"
K = Keys(F)


def key_chi(_f: str, vid: int) -> str:
    return K.chi(vid)


def key_state(_f: str, vid: int) -> str:
    return K.state(vid)


def key_net_event(_f: str) -> str:
    return K.net_event


def key_status(_f: str) -> str:
    return K.net_status


def key_logger_reject(_f: str) -> str:
    return K.logger_reject


WALL = 1_700_000_000_000_000_000  # ns, an arbitrary wall receive time


def tm(vid: int, seq: int, t: float) -> bytes:
    """A telemetry sample of vehicle ``vid`` as the agent puts it on the wire."""
    return encode_telemetry(
            Telemetry(
                vehicle_id=vid,
                seq=seq,
                t=t,
                update=False,
                xi=0.5 * t,
                chi=0.5 * t,
                phi=0.0,
                phi_dot=0.0,
                chi_hat=((2, 0.25),),
                topology_version=1,
                eta=(1.0, 2.0, 0.1),
                nu=(0.5, 0.0, 0.0),
                tau=(0.0, 0.0, 0.0),
                gamma=1.0,
                pf_error=0.2,
            )
    )


def tx(vid: int, seq: int, t: float) -> bytes:
    return encode_chi(ChiMessage(Transmission(src=vid, seq=seq, t=t, chi=0.1 * seq)))


def status_ended(t: float, expected: dict[str, int]) -> bytes:
    return json.dumps({"v": 1, "state": "ended", "t": t, "expected": expected}).encode()


def new_sink(path: Path) -> LogSink:
    return LogSink(F, TraceWriter(path))


def messages(path: Path) -> list:
    return list(iter_messages(path))


def data_topics(path: Path) -> list[str]:
    return [m.topic for m in messages(path) if m.topic != key_logger_reject(F)]


def rejects(path: Path) -> list[dict]:
    return [m.data for m in messages(path) if m.topic == key_logger_reject(F)]


# --------------------------------------------------------------------------- validation


@pytest.mark.parametrize(
    ("key", "payload", "reason"),
    [
        (key_state(F, 1), b"{not json", "json"),
        (key_state(F, 1), b"\xff\xfe\x00garbage", "json"),
        (key_state(F, 1), b"", "json"),
        (key_state(F, 1), b"[1, 2, 3]", "type"),
        (key_state(F, 1), b'"just a string"', "type"),
        (key_chi(F, 1), b'{"v": 2, "id": 1, "seq": 0, "t": 0.0, "chi": 0.0}', "schema"),
        (key_chi(F, 1), b'{"v": true, "id": 1, "seq": 0, "t": 0.0, "chi": 0.0}', "schema"),
        (key_chi(F, 1), b'{"id": 1, "seq": 0, "t": 0.0, "chi": 0.0}', "schema"),
        # wrong sender id for the key (vehicle 2 on vehicle 1's key)
        (key_chi(F, 1), tx(2, 0, 0.0), "sender"),
        (key_state(F, 3), tm(1, 0, 0.0), "sender"),
        (key_chi(F, 1), b'{"v": 1, "id": true, "seq": 0, "t": 0.0, "chi": 0.0}', "type"),
        (key_chi(F, 1), b'{"v": 1, "seq": 0, "t": 0.0, "chi": 0.0}', "missing"),
        # non-finite numbers: json.loads accepts all of these by default
        (key_chi(F, 1), b'{"v": 1, "id": 1, "seq": 0, "t": 0.0, "chi": NaN}', "nonfinite"),
        (key_chi(F, 1), b'{"v": 1, "id": 1, "seq": 0, "t": Infinity, "chi": 0}', "nonfinite"),
        (key_chi(F, 1), b'{"v": 1, "id": 1, "seq": 0, "t": 0.0, "chi": -Infinity}', "nonfinite"),
        (key_chi(F, 1), b'{"v": 1, "id": 1, "seq": 0, "t": 0.0, "chi": 1e999}', "nonfinite"),
        # non-finite deep inside an unsequenced message is rejected too
        (f"cpf/{F}/net/status", b'{"v": 1, "state": "running", "x": [1, {"y": NaN}]}', "nonfinite"),
        (key_chi(F, 1), b'{"v": 1, "id": 1, "seq": "3", "t": 0.0, "chi": 0.0}', "type"),
        # t beyond a uint64 of ns (~584 years)
        (key_chi(F, 1), b'{"v": 1, "id": 1, "seq": 0, "t": 2e10, "chi": 0.0}', "range"),
        (key_status(F), b'{"v": 1, "state": "running", "t": 1e300}', "range"),
        (key_net_event(F), b'{"v": 1, "seq": 0, "src": 1}', "missing"),
        (key_status(F), b'{"v": 1, "state": "ended", "t": 1.0, "expected": [1]}', "type"),
        (key_status(F), b'{"v": 1, "state": "ended", "t": 1.0, "expected": {"k": 1.5}}', "type"),
        ("cpf/otherfleet/vehicle/1/chi", tx(1, 0, 0.0), "key"),
        (f"cpf/{F}/vehicle/x/chi", tx(1, 0, 0.0), "key"),
    ],
)
def test_bad_messages_are_rejected_with_reason(
    key: str, payload: bytes, reason: str, tmp_path: Path
) -> None:
    sink = new_sink(tmp_path / "t.mcap")
    assert sink.feed(key, payload, WALL) == reason
    sink.close(EndReason.SIGNAL)
    assert sink.rejected == {reason: 1}
    assert (sink.received, sink.written) == (1, 0)
    # not written to any data channel, but recorded on the reject topic
    assert data_topics(tmp_path / "t.mcap") == []
    (rec,) = rejects(tmp_path / "t.mcap")
    assert rec["key"] == key and rec["reason"] == reason and rec["size"] == len(payload)
    meta = read_metadata(tmp_path / "t.mcap")["cpf.logger"]
    assert json.loads(meta["rejected"]) == {reason: 1}
    assert json.loads(meta["rejected_by_key"]) == {key: 1}


def test_valid_messages_of_every_kind_pass(tmp_path: Path) -> None:
    ev = encode_net_event(
        NetEvent(seq=0, src=1, dst=2, tx_seq=0, t_send=10.0, outcome=Outcome.DROPPED, reason="loss")
    )
    cases = [
        (key_state(F, 1), tm(1, 0, 0.0), 0),
        (key_chi(F, 2), tx(2, 4, 10.0), 4),
        (key_net_event(F), ev, 0),
        (
            f"cpf/{F}/vehicle/2/inbox",
            dumps(
                {
                    "v": 1,
                    "kind": "delivery",
                    "t_deliver": 10.0,
                    "src": 1,
                    "chi": 0.5,
                    "t_send": 10.0,
                    "seq": 3,
                }
            ),
            None,
        ),
        (f"cpf/{F}/vehicle/2/inbox",
         dumps({"v": 1, "kind": "start", "wall0": 1.5, "t0": 0.0, "speed": 1.0}), None),
        (key_status(F), status_ended(20.0, {key_state(F, 1): 0}), None),
    ]
    for key, payload, seq in cases:
        acc = validate(K, key, payload)
        assert acc.seq == seq, key


def test_inbox_delivery_is_type_checked(tmp_path: Path) -> None:
    bad = dumps(
        {
            "v": 1,
            "kind": "delivery",
            "t_deliver": "soon",
            "src": 1,
            "chi": 0.5,
            "t_send": 10.0,
            "seq": 3,
        }
    )
    sink = new_sink(tmp_path / "t.mcap")
    assert sink.feed(f"cpf/{F}/vehicle/2/inbox", bad, WALL) == "type"
    sink.close(EndReason.SIGNAL)


# --------------------------------------------------------------------------- sequences


def test_sequence_must_increase_per_key_and_gaps_are_accounted(tmp_path: Path) -> None:
    path = tmp_path / "t.mcap"
    sink = new_sink(path)
    k1, k2 = key_chi(F, 1), key_chi(F, 2)

    def forged(seq: int, t: float) -> bytes:  # a valid message reusing a sequence number
        return encode_chi(ChiMessage(Transmission(src=1, seq=seq, t=t, chi=99.0)))

    verdicts = [
        sink.feed(k1, tx(1, 0, 0.0), WALL),
        sink.feed(k1, tx(1, 1, 10.0), WALL),
        sink.feed(k1, forged(1, 10.0), WALL),  # same seq, other content
        sink.feed(k1, forged(0, 0.0), WALL),  # going back
        sink.feed(k2, tx(2, 0, 0.0), WALL),  # other sender: own sequence
        sink.feed(k1, tx(1, 5, 50.0), WALL),  # gap: 2, 3, 4 missing
        sink.feed(k1, tx(1, 6, 60.0), WALL),
    ]
    assert verdicts == [None, None, "sequence", "sequence", None, None, None]
    sink.close(EndReason.SIGNAL)
    assert sink.rejected == {"sequence": 2}
    seq = {k: json.loads(v) for k, v in read_metadata(path)["cpf.sequence"].items()}
    assert seq[k1] == {"received": 4, "last_seq": 6, "gaps": 1, "missing": 3, "rejected": 2}
    assert seq[k2] == {"received": 1, "last_seq": 0, "gaps": 0, "missing": 0, "rejected": 0}
    written = [m.data["seq"] for m in messages(path) if m.topic == k1]
    assert written == [0, 1, 5, 6]


def test_exact_replays_of_a_restarted_sender_are_kept_once(tmp_path: Path) -> None:
    """A vehicle restarted from its checkpoint publishes again, bit for bit, what it had
    published: dropped and counted as replays, not rejected."""
    path = tmp_path / "t.mcap"
    sink = new_sink(path)
    k1 = key_chi(F, 1)
    for s in (0, 1, 2, 1, 2, 3):
        assert sink.feed(k1, tx(1, s, 10.0 * s), WALL) is None
    sink.close(EndReason.SIGNAL)
    assert sink.rejected == {} and sink.replays.replays == {k1: 2}
    assert [m.data["seq"] for m in messages(path) if m.topic == k1] == [0, 1, 2, 3]
    assert json.loads(read_metadata(path)["cpf.logger"]["replays"]) == {k1: 2}


def test_rejected_message_does_not_advance_the_sequence(tmp_path: Path) -> None:
    sink = new_sink(tmp_path / "t.mcap")
    k = key_chi(F, 1)
    # seq 7 but with a wrong id: rejected before the sequence check, so 1 still passes
    assert sink.feed(k, tx(1, 0, 0.0), WALL) is None
    assert sink.feed(k, tx(3, 7, 1.0), WALL) == "sender"
    assert sink.feed(k, tx(1, 1, 2.0), WALL) is None
    sink.close(EndReason.SIGNAL)


def test_topology_is_sequenced_by_version(tmp_path: Path) -> None:
    def top(version: int) -> bytes:
        return dumps(
            {
                "v": 1,
                "version": version,
                "t": 0.0,
                "t_effective": 0.0,
                "ids": [1, 2],
                "edges": [[1, 2]],
                "h": 10.0,
                "kc": 0.5,
                "Kc": [0.0, 0.05],
                "rho": 0.5,
            }
        )

    sink = new_sink(tmp_path / "t.mcap")
    k = f"cpf/{F}/topology"
    assert [sink.feed(k, top(v), WALL) for v in (1, 2, 2)] == [None, None, "sequence"]
    sink.close(EndReason.SIGNAL)


# --------------------------------------------------------------------------- times, MCAP


def test_log_time_is_t_and_publish_time_is_wall(tmp_path: Path) -> None:
    path = tmp_path / "t.mcap"
    sink = new_sink(path)
    sink.feed(f"cpf/{F}/vehicle/1/inbox", dumps({"v": 1, "kind": "start", "wall0": 1.0}), 5)
    sink.feed(key_state(F, 1), tm(1, 0, 12.25), WALL)
    # no "t": stamped with the last valid t (12.25 s); a non-numeric "t" likewise
    sink.feed(key_status(F), dumps({"v": 1, "state": "running"}), WALL + 1)
    sink.feed(key_status(F), dumps({"v": 1, "state": "running", "t": "late"}), WALL + 2)
    sink.close(EndReason.SIGNAL)
    got = sorted((m.publish_time_ns, m.log_time_ns) for m in messages(path))
    # before any valid t the log time is 0
    assert got == [
        (5, 0),
        (WALL, 12_250_000_000),
        (WALL + 1, 12_250_000_000),
        (WALL + 2, 12_250_000_000),
    ]


def test_simulator_trace_passes_unchanged(paper_trace: Path, tmp_path: Path) -> None:
    """Every message `cpf simulate` writes is valid for the logger and is copied verbatim."""
    path = tmp_path / "copy.mcap"
    sink = LogSink("paper", TraceWriter(path))
    # the fleet's messages (the /foxglove/... channels are derived by the writer itself)
    src = [m for m in iter_messages(paper_trace) if not m.topic.startswith("/foxglove/")]
    for k, m in enumerate(src):
        assert sink.feed(m.topic, json.dumps(m.data).encode(), k) is None, m.topic
    sink.close(EndReason.ENDED)
    assert sink.rejected == {}
    out = list(iter_messages(path))
    key = [(m.topic, m.log_time_ns, json.dumps(m.data, sort_keys=True)) for m in src]
    assert sorted(key) == sorted(
        (m.topic, m.log_time_ns, json.dumps(m.data, sort_keys=True)) for m in out
    )
    seq = read_metadata(path)["cpf.sequence"]
    assert all(json.loads(v)["gaps"] == 0 for v in seq.values())


def _raw_messages(path: Path) -> list[tuple[str, int, bytes]]:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return [(c.topic, m.log_time, bytes(m.data))
                for _s, c, m in make_reader(f).iter_messages(log_time_order=False)]


def test_the_logger_derives_the_simulators_foxglove_channels(
        paper_trace: Path, paper_scenario_path: Path, tmp_path: Path) -> None:
    """The logger hands the Foxglove derivation the telemetry it decoded
    (cpf.foxglove.sample_of), as the simulator does: the derived messages are the
    simulator's, byte for byte, in the same order."""
    from cpf.foxglove import channels_for
    from cpf.scenario import load_scenario

    fox = channels_for(load_scenario(paper_scenario_path))
    path = tmp_path / "copy.mcap"
    sink = LogSink("paper", TraceWriter(path, foxglove=fox))
    src = _raw_messages(paper_trace)
    for k, (topic, _t, data) in enumerate(src):
        if not topic.startswith("/foxglove/"):
            assert sink.feed(topic, data, k) is None, topic
    sink.close(EndReason.ENDED)
    derived = [m for m in src if m[0].startswith("/foxglove/")]
    assert len(derived) > 3 * 3 * 30  # 3 vessels, 3 channels, a sample a second
    assert [m for m in _raw_messages(path) if m[0].startswith("/foxglove/")] == derived


def test_the_logger_derives_from_the_json_it_decoded(tmp_path: Path) -> None:
    """The logger hands the derivation the object it decoded: the derived messages are
    those of a derivation that parses the payload itself, also for a valid sample
    whose numbers are integers (their text in the scene's metadata is unchanged)."""
    from cpf.foxglove import FoxgloveChannels
    from cpf.trace import seconds_to_ns

    obj = json.loads(tm(1, 0, 5.0))
    obj.update({"t": 5, "pf_error": 0, "xi": 12345678901234567, "chi": 0, "eta": [1, 2, 0]})
    payload = dumps(obj)
    key = key_state(F, 1)
    path = tmp_path / "t.mcap"
    sink = LogSink(F, TraceWriter(path, foxglove=FoxgloveChannels()))
    assert sink.feed(key, payload, WALL) is None
    sink.close(EndReason.SIGNAL)
    got = [(topic, data) for topic, _t, data in _raw_messages(path)
           if topic.startswith("/foxglove/")]
    want = [(topic, data) for topic, _schema, data in FoxgloveChannels().derive(
        key, seconds_to_ns(5.0), payload, first=True)]
    assert len(want) == 3 and got == want
    assert b'"value":"12345678901234567"' in got[0][1]  # an int stays an int


def test_parsed_keys_are_kept_bounded_and_bad_keys_never() -> None:
    """parse_key's cache: a flood of distinct valid keys stays within its bound, a bad
    key raises every time and is not kept, nor is a str subclass (it may compare and
    split otherwise); a key parsed again is the kept result."""
    from cpf import messages
    from cpf.errors import MessageError

    for k in range(messages._PARSED_KEYS_MAX + 10):
        assert messages.parse_key(key_state(F, k + 1)).vehicle == k + 1
        assert len(messages._PARSED_KEYS) <= messages._PARSED_KEYS_MAX
    for _ in range(2):
        with pytest.raises(MessageError):
            messages.parse_key(f"cpf/{F}/vehicle/1/nope")
    assert f"cpf/{F}/vehicle/1/nope" not in messages._PARSED_KEYS
    assert messages.parse_key(key_state(F, 7)) is messages.parse_key(key_state(F, 7))

    class Odd(str):
        def split(self, sep: str | None = None, maxsplit: SupportsIndex = -1) -> list[str]:
            return ["cpf", F, "topology"]

    messages._PARSED_KEYS.clear()
    assert messages.parse_key(Odd(key_state(F, 1))).kind is KeyKind.TOPOLOGY
    assert messages._PARSED_KEYS == {}
    assert messages.parse_key(key_state(F, 1)).kind is KeyKind.STATE


def test_metadata_and_attachment_written_once(tmp_path: Path) -> None:
    path = tmp_path / "t.mcap"
    sink = new_sink(path)
    sink.feed(key_state(F, 1), tm(1, 0, 0.0), WALL)
    sink.feed(key_state(F, 1), b"NaN", WALL)
    run_meta = {"fleet": "testfleet", "mode": "lockstep"}
    sink.close(EndReason.ENDED, run_metadata=run_meta, scenario_toml="schema = 1\n")
    sink.close(EndReason.SIGNAL, run_metadata={"fleet": "again"})  # no-op
    meta = read_metadata(path)
    assert meta["cpf.run"] == run_meta
    lg = meta["cpf.logger"]
    assert (lg["received"], lg["written"], lg["rejected_total"], lg["end"]) == (
        "2",
        "1",
        "1",
        "ended",
    )
    assert json.loads(lg["rejected"]) == {"nonfinite": 1}
    assert json.loads(meta["cpf.sequence"][key_state(F, 1)])["last_seq"] == 0
    assert read_attachments(path) == {"scenario.toml": b"schema = 1\n"}


def chunks_on_disk(path: Path) -> int:
    """Chunk records in a (possibly unfinished) MCAP file."""
    from mcap.exceptions import EndOfFile
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    n = 0
    with open(path, "rb") as f:
        try:
            for r in StreamReader(f, skip_magic=False, emit_chunks=True).records:
                n += isinstance(r, Chunk)
        except EndOfFile:
            pass
    return n


def test_pump_flushes_when_idle(tmp_path: Path) -> None:
    """A message written less than a flush interval ago reaches the disk on an idle pass."""
    path = tmp_path / "t.mcap"
    now = [0.0]
    writer = TraceWriter(path, flush_interval=1.0, wall_clock=lambda: now[0])
    sink = LogSink(F, writer)
    now[0] = 0.5
    sink.feed(key_state(F, 1), tm(1, 0, 0.0), WALL)
    assert chunks_on_disk(path) == 0  # still in the open chunk
    now[0] = 1.5
    stop = threading.Event()
    stop.set()  # one pass over an empty queue, then return
    assert pump(sink, queue.SimpleQueue(), stop, poll=0.01,
                clock=lambda: now[0]) is EndReason.SIGNAL
    assert chunks_on_disk(path) == 1
    sink.close(EndReason.SIGNAL)
    assert [m.data["seq"] for m in messages(path)] == [0]


# --------------------------------------------------------------------------- end of run


def test_pump_ends_when_every_expected_seq_arrived(tmp_path: Path) -> None:
    path = tmp_path / "t.mcap"
    sink = new_sink(path)
    rx: queue.SimpleQueue = queue.SimpleQueue()
    ks, kc = key_state(F, 1), key_chi(F, 1)
    expected = {ks: 2, kc: 0, key_net_event(F): -1}  # -1: nothing was sent there
    # the status overtakes the vehicle's last messages (different routes through the router)
    for item in [
        (ks, tm(1, 0, 0.0)),
        (ks, tm(1, 1, 1.0)),
        (key_status(F), status_ended(2.0, expected)),
        (kc, tx(1, 0, 0.0)),
        (ks, tm(1, 2, 2.0)),
        (ks, tm(1, 3, 3.0)),
    ]:
        rx.put((item[0], item[1], WALL))
    end = pump(sink, rx, threading.Event(), end_wait=60.0, poll=0.01)
    assert end is EndReason.ENDED
    assert sink.missing() == {}
    drain(sink, rx)
    sink.close(end)
    assert [m.data["seq"] for m in messages(path) if m.topic == ks] == [0, 1, 2, 3]
    assert json.loads(read_metadata(path)["cpf.logger"]["missing_at_end"]) == {}


def test_pump_reports_missing_after_the_bounded_wait(tmp_path: Path) -> None:
    path = tmp_path / "t.mcap"
    sink = new_sink(path)
    rx: queue.SimpleQueue = queue.SimpleQueue()
    ks = key_state(F, 2)
    rx.put((ks, tm(2, 0, 0.0), WALL))
    rx.put((key_status(F), status_ended(5.0, {ks: 4, key_chi(F, 2): 1}), WALL))
    end = pump(sink, rx, threading.Event(), end_wait=0.0, poll=0.01)
    assert end is EndReason.INCOMPLETE
    sink.close(end)
    lg = read_metadata(path)["cpf.logger"]
    assert lg["end"] == "incomplete"
    assert json.loads(lg["missing_at_end"]) == {
        key_chi(F, 2): {"expected_last_seq": 1, "last_seq": None},
        ks: {"expected_last_seq": 4, "last_seq": 0},
    }
    assert json.loads(lg["t_end"]) == 5.0


def test_pump_stops_on_signal_flag(tmp_path: Path) -> None:
    sink = new_sink(tmp_path / "t.mcap")
    stop = threading.Event()
    stop.set()
    assert pump(sink, queue.SimpleQueue(), stop, poll=0.01) is EndReason.SIGNAL
    sink.close(EndReason.SIGNAL)


def test_mutated_messages_never_crash_the_sink(tmp_path: Path) -> None:
    """Every field of every kind replaced by values of the wrong type: rejected or written,
    never an exception (the logger must survive any payload)."""
    import numpy as np

    ev = net_event_obj(
        NetEvent(
            seq=0,
            src=1,
            dst=2,
            tx_seq=0,
            t_send=10.0,
            outcome=Outcome.DELIVERED,
            t_deliver=10.0,
            delay=0.0,
        )
    )
    top = {
        "v": 1,
        "version": 1,
        "t": 0.0,
        "t_effective": 0.0,
        "ids": [1, 2],
        "edges": [[1, 2]],
        "h": 10.0,
        "kc": 0.5,
        "Kc": [0.0, 0.05],
        "rho": 0.5,
    }
    inbox = {
        "v": 1,
        "kind": "delivery",
        "t_deliver": 10.0,
        "src": 1,
        "chi": 0.5,
        "t_send": 10.0,
        "seq": 3,
    }
    base = [
        (key_state(F, 1), json.loads(tm(1, 0, 0.0))),
        (key_chi(F, 1), json.loads(tx(1, 0, 0.0))),
        (key_net_event(F), ev),
        (f"cpf/{F}/topology", top),
        (f"cpf/{F}/vehicle/1/inbox", inbox),
        (key_status(F), json.loads(status_ended(1.0, {key_state(F, 1): 0}))),
    ]
    odd: list[object] = [None, True, -1, 2**70, 1e308, "x", [], {}, [None], {"a": []}, [[1, "2"]]]
    rng = np.random.default_rng(7)
    sink = new_sink(tmp_path / "t.mcap")
    n = 0
    for key, obj in base:
        for field in obj:
            for val in odd:
                bad = dict(obj)
                bad[field] = val
                sink.feed(key, json.dumps(bad).encode(), WALL)
                n += 1
        raw = json.dumps(obj).encode()
        for _ in range(50):  # random byte flips
            b = bytearray(raw)
            b[int(rng.integers(len(b)))] = int(rng.integers(256))
            sink.feed(key, bytes(b), WALL)
            n += 1
    sink.close(EndReason.SIGNAL)
    assert sink.received == n and sink.written + sink.rejected_total == n
    assert sink.rejected_total > 0


def test_net_event_batches_are_written_event_by_event(tmp_path: Path) -> None:
    from cpf.messages import encode_net_events

    path = tmp_path / "t.mcap"
    sink = new_sink(path)
    key = key_net_event(F)

    def ev(seq: int) -> bytes:
        return encode_net_event(NetEvent(seq=seq, src=2, dst=1, tx_seq=seq, t_send=0.1 * seq,
                                         outcome=Outcome.DELIVERED, t_deliver=0.1 * seq + 1 / 3,
                                         delay=1 / 3))

    assert sink.feed(key, encode_net_events([ev(0), ev(1), ev(2)]), WALL) is None
    assert sink.feed(key, ev(3), WALL) is None  # a single event still passes
    # a batch holding a reused seq: that event is refused, the others are written
    assert sink.feed(key, encode_net_events([ev(1), ev(4)]), WALL) == "sequence"
    bad = encode_net_events([ev(5)])[:-3] + b"]}"  # a damaged batch: refused as a whole
    assert sink.feed(key, bad, WALL) == "json"
    sink.close(EndReason.SIGNAL)
    written = [m for m in messages(path) if m.topic == key]
    assert [m.data["seq"] for m in written] == [0, 1, 2, 3, 4]
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        raw = [m.data for _s, c, m in make_reader(f).iter_messages(topics=[key])]
    assert raw == [ev(k) for k in range(5)]  # byte for byte, as encoded alone
    assert sink.received == 7 and sink.written == 5  # each event counts, the bad batch once
    assert sink.rejected == {"sequence": 1, "json": 1}


def test_a_logger_that_missed_a_stretch_takes_the_stream_up_again(
    paper_scenario_path: Path, tmp_path: Path
) -> None:
    """A logger frozen for a while misses more of a vehicle's telemetry than the sequence
    window (SEQ_WINDOW = 1000): the first sample after the gap is accepted because its
    seq is within what the vehicle's schedule allows since the previous sample's t, and
    the gap is accounted.  A forged seq beyond that, or a t after the end of the run, is
    still refused.  (Seen in a loaded chaos run: vehicle 3's seq 1721 then 3610.)"""
    from cpf.fleet import build_fleet
    from cpf.network.ingress import Bounds, Ingress, RejectLog
    from cpf.scenario import load_scenario

    # the paper's vehicles (telemetry period 1 s, h = 10 s: about 1.1 samples a second)
    # over a run of 10,000 s
    fleet = build_fleet(load_scenario(paper_scenario_path))
    ingress = Ingress(K, Bounds.of(fleet.configs, t_end=10_000.0), RejectLog(lambda _r: None))
    path = tmp_path / "t.mcap"
    sink = LogSink(F, TraceWriter(path), ingress=ingress)
    k3 = key_state(F, 3)
    assert sink.feed(k3, tm(3, 1, 0.0), WALL) is None
    assert sink.feed(k3, tm(3, 2, 1.0), WALL) is None
    # 1,500 samples missed: 1.1 s later in simulated time would allow only ~1,000 + 3
    assert sink.feed(k3, tm(3, 1503, 2.1), WALL) == "sequence"
    # the honest sample after the gap, 1,364 s later, is taken and the gap counted
    assert sink.feed(k3, tm(3, 1503, 1365.0), WALL) is None
    assert sink.feed(k3, tm(3, 1504, 1366.0), WALL) is None
    assert sink.feed(k3, tm(3, 1505, 1e6), WALL) == "time"  # after the end of the run
    sink.close(EndReason.SIGNAL)
    assert sink.rejected == {"sequence": 1, "time": 1}
    seq = json.loads(read_metadata(path)["cpf.sequence"][k3])
    assert seq == {"received": 4, "last_seq": 1504, "gaps": 1, "missing": 1500, "rejected": 1}
