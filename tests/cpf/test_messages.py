"""The wire (cpf.messages): one round trip per message, every key built and parsed,
and the strict decoder against hostile bytes (pure, no Zenoh)."""

from __future__ import annotations

import dataclasses
import json
import math
import random
import struct
from collections.abc import Callable
from typing import Any

import pytest

from cpf.agent import Delivery, Telemetry, TopologySwitch, Transmission
from cpf.errors import MessageError
from cpf.messages import (
    LIMITS,
    STATUS_REQUEST,
    Ack,
    ChiMessage,
    Grant,
    Heartbeat,
    KeyKind,
    Keys,
    LoggerDone,
    NetEvent,
    Outcome,
    RejectRecord,
    Role,
    RunState,
    RunStatus,
    SequenceTracker,
    Start,
    TopologyAnnouncement,
    TopologyReply,
    TopologyRequest,
    decode_ack,
    decode_chi,
    decode_grant,
    decode_heartbeat,
    decode_inbox,
    decode_logger_done,
    decode_net_event,
    decode_reject,
    decode_status,
    decode_telemetry,
    decode_topology,
    decode_topology_reply,
    decode_topology_request,
    encode_ack,
    encode_chi,
    encode_chi_unstamped,
    encode_grant,
    encode_heartbeat,
    encode_inbox,
    encode_logger_done,
    encode_net_event,
    encode_reject,
    encode_status,
    encode_telemetry,
    encode_topology,
    encode_topology_reply,
    encode_topology_request,
    parse,
    parse_key,
    stamp_chi,
    user_name,
)

TM = Telemetry(
    vehicle_id=2, seq=7, t=10.0, update=True, xi=1.5, chi=1.25, phi=0.25, phi_dot=0.0,
    chi_hat=((1, 1.0), (3, 2.0)), topology_version=1, eta=(1.0, 2.0, 0.5),
    nu=(0.9, 0.0, 0.01), tau=(10.0, -2.0, 0.1), gamma=1.5, pf_error=0.01, zeta=0.0,
    v_d=1.0, z1=(0.01, 0.0, 0.0), z2=(0.0, 0.0, 0.0), V=1e-4,
)
VIRTUAL = Telemetry(
    vehicle_id=1, seq=1, t=0.0, update=False, xi=0.0, chi=0.0, phi=0.0, phi_dot=0.0,
    chi_hat=(), topology_version=1,
)
TX = Transmission(src=3, seq=4, t=40.0, chi=12.5)
DL = Delivery(t_deliver=40.5, src=3, chi=12.5, t_send=40.0, seq=4)
SW = TopologySwitch(t_effective=50.0, version=2, neighbors=(1, 3), kc=0.05)
ANN = TopologyAnnouncement(version=2, t_effective=50.0, ids=(1, 2, 3),
                           edges=((2, 1), (3, 2), (1, 3)), h=10.0, kc=0.6931,
                           Kc=(0.0693, 0.0693, 0.0693), rho=0.5, requested_by="operator")


# --------------------------------------------------------------------------- round trips
ROUND_TRIPS: list[tuple[str, Any, Callable[[Any], bytes], Callable[[bytes], Any]]] = [
    ("telemetry", TM, encode_telemetry, lambda b: decode_telemetry(b, key_id=2)),
    ("telemetry-virtual", VIRTUAL, encode_telemetry, decode_telemetry),
    ("chi", ChiMessage(TX), encode_chi, lambda b: decode_chi(b, key_id=3)),
    ("chi-realtime", ChiMessage(TX, wall_ns=1_700_000_000_000_000_000), encode_chi,
     decode_chi),
    ("heartbeat", Heartbeat(vid=2, seq=9, t=12.5, wall_ns=1_700_000_000_000_000_000),
     encode_heartbeat, lambda b: decode_heartbeat(b, key_id=2)),
    ("delivery", DL, encode_inbox, decode_inbox),
    ("switch", SW, encode_inbox, decode_inbox),
    ("start", Start(wall0=1.7e9, t0=0.0, speed=30.0), encode_inbox, decode_inbox),
    ("start-rejoin", Start(wall0=1.7e9, t0=0.0, speed=30.0, chi_seq=4, state_seq=41),
     encode_inbox, decode_inbox),
    ("grant", Grant(n=3, T=30.0, final=False, deliveries=(DL,), switches=(SW,)),
     encode_grant, decode_grant),
    ("grant-empty", Grant(n=0, T=0.0, final=True), encode_grant, decode_grant),
    ("ack", Ack(vid=3, n=5, t=40.0, next_send=50.0, state_seq=8, chi_seq=4,
                transmissions=(TX,), p=(1.0, 2.0), p_send=(0.5, 1.5), non_neighbour=1,
                stale=2, unapplied=3), encode_ack, lambda b: decode_ack(b, 3, 5)),
    ("net-event", NetEvent(seq=0, src=2, dst=1, tx_seq=0, t_send=0.0,
                           outcome=Outcome.DELIVERED, t_deliver=0.0, delay=0.0),
     encode_net_event, decode_net_event),
    ("net-event-dropped", NetEvent(seq=1, src=2, dst=1, tx_seq=1, t_send=10.0,
                                   outcome=Outcome.DROPPED, reason="loss"),
     encode_net_event, decode_net_event),
    ("topology", ANN, encode_topology, decode_topology),
    ("status", RunStatus(state=RunState.ENDED, t=300.0, mode="lockstep", fleet="paper",
                         grants=31, delivered=90, dropped=3, dropped_by_reason={"loss": 3},
                         topology_version=2, versions=(ANN,), alive=("cpf/p/alive/shim/0",),
                         rejected={"json": 1}, lost=(2,), remaining_globally_reachable=False,
                         remaining_detail="none", expected={"cpf/p/net/event": 92},
                         faults=("vehicle 2 left",), vehicle=2),
     encode_status, decode_status),
    ("status-rejoined", RunStatus(state=RunState.VEHICLE_REJOINED, t=50.0, vehicle=3,
                                  since=41.5),
     encode_status, decode_status),
    ("reject", RejectRecord(t=1.0, key="cpf/p/vehicle/1/chi", reason="json", detail="bad",
                            size=10, count=4, payload="[["), encode_reject, decode_reject),
    ("logger-done", LoggerDone(end="ended", received=10, written=9, rejected=1, missing=0),
     encode_logger_done, decode_logger_done),
    ("topology-request", TopologyRequest(family="random", leader=1, p=0.5, seed=3),
     encode_topology_request, decode_topology_request),
    ("topology-request-edges", TopologyRequest(edges="2->1,3->2"), encode_topology_request,
     decode_topology_request),
    ("topology-reply", TopologyReply(accepted=True, version=2, t_effective=50.0, rho=0.5,
                                     Kc=(0.1, 0.2), edges="2->1"),
     encode_topology_reply, decode_topology_reply),
    ("topology-reply-refused", TopologyReply(accepted=False, reason="no root"),
     encode_topology_reply, decode_topology_reply),
]


@pytest.mark.parametrize(("name", "value", "enc", "dec"), ROUND_TRIPS,
                         ids=[r[0] for r in ROUND_TRIPS])
def test_round_trip(name: str, value: Any, enc: Callable[[Any], bytes],
                    dec: Callable[[bytes], Any]) -> None:
    data = enc(value)
    assert isinstance(data, bytes)
    assert dec(data) == value
    assert enc(dec(data)) == data  # encoding is canonical


@pytest.mark.parametrize("tx", [
    Transmission(src=1, seq=0, t=0.0, chi=0.0),
    Transmission(src=12, seq=123456, t=1234.5, chi=-3.25e-17),
    Transmission(src=3, seq=7, t=1e-300, chi=1.7976931348623157e308),
])
@pytest.mark.parametrize("wall_ns", [0, 1, 1_765_000_000_123_456_789, 2**63 - 1])
def test_a_chi_stamped_at_its_put_is_the_chi_encoded_with_its_stamp(
        tx: Transmission, wall_ns: int) -> None:
    """A realtime vehicle encodes ahead and stamps at the put: the bytes must be those of
    the plain encoder (the logger and the shim see one encoding)."""
    pre = encode_chi_unstamped(tx)
    assert pre == encode_chi(ChiMessage(tx))
    stamped = stamp_chi(pre, wall_ns)
    assert stamped == encode_chi(ChiMessage(tx, wall_ns))
    assert decode_chi(stamped, key_id=tx.src) == ChiMessage(tx, wall_ns)


_EDGE_FLOATS = [0.0, -0.0, 5e-324, 2.2250738585072014e-308, 1e-300, 0.1, 1.0 / 3.0, 40.0,
                1234.5, 1e16, 1.7976931348623157e308, -3.25e-17]


def test_a_net_event_written_directly_is_the_json_encoding() -> None:
    """encode_net_event writes a plain delivery by hand: the bytes must be those of
    ``dumps(net_event_obj(ev))`` (the logger and the simulator's trace see one
    encoding), for edge floats and ints; anything else takes dumps itself (bools, ints
    as times, reasons, acoustic fields), and a non-finite time is still refused."""
    from cpf.messages import NetEvent, Outcome, dumps, net_event_obj

    rng = random.Random(7)
    ints = [0, 1, 7, 10**9 - 1, 2**63 - 1, 10**19 - 1]
    cases = [NetEvent(seq=rng.choice(ints), src=rng.choice(ints[1:]),
                      dst=rng.choice(ints[1:]), tx_seq=rng.choice(ints),
                      t_send=rng.choice(_EDGE_FLOATS), outcome=Outcome.DELIVERED,
                      t_deliver=rng.choice(_EDGE_FLOATS), delay=rng.choice(_EDGE_FLOATS))
             for _ in range(2000)]
    for _ in range(2000):  # random bit patterns (finite ones)
        x = struct.unpack("<d", rng.getrandbits(64).to_bytes(8, "little"))[0]
        if math.isfinite(x):
            cases.append(NetEvent(seq=3, src=1, dst=2, tx_seq=4, t_send=x,
                                  outcome=Outcome.DELIVERED, t_deliver=x, delay=-x))
    base = NetEvent(seq=3, src=1, dst=2, tx_seq=4, t_send=1.5, outcome=Outcome.DELIVERED,
                    t_deliver=2.0, delay=0.5)
    cases += [dataclasses.replace(base, **kw) for kw in (
        {"outcome": Outcome.DROPPED},  # (the fast path, as the shim never writes it)
        {"outcome": Outcome.DROPPED, "t_deliver": None, "delay": None, "reason": "loss"},
        {"reason": 'q"uote\\ \u00e9'}, {"range_m": 12.5}, {"snr_db": -3.0}, {"p_loss": 0.25},
        {"t_send": 2}, {"delay": 0}, {"seq": True}, {"src": False})]
    for ev in cases:
        assert encode_net_event(ev) == dumps(net_event_obj(ev)), ev
    for bad in (math.inf, -math.inf, math.nan):
        for field in ("t_send", "t_deliver", "delay"):
            with pytest.raises(MessageError):
                kw: dict[str, Any] = {field: bad}
                encode_net_event(dataclasses.replace(base, **kw))
    # what dumps refuses, refused as dumps does (an int beyond str()'s digit limit)
    huge = dataclasses.replace(base, seq=10**5000)
    with pytest.raises(MessageError) as fast:
        encode_net_event(huge)
    with pytest.raises(MessageError) as slow:
        dumps(net_event_obj(huge))
    assert fast.value.reason == slow.value.reason


def test_status_request_is_a_schema_1_object() -> None:
    assert parse(STATUS_REQUEST, max_bytes=100) == {"v": 1, "kind": "status-request"}


# --------------------------------------------------------------------------- keys
def test_keys_build_and_parse_every_key() -> None:
    k = Keys("paper-1a")
    built = {
        k.chi(3): (KeyKind.CHI, 3), k.state(3): (KeyKind.STATE, 3),
        k.inbox(12): (KeyKind.INBOX, 12), k.heartbeat(5): (KeyKind.HEARTBEAT, 5),
        k.net_event: (KeyKind.NET_EVENT, None),
        k.net_status: (KeyKind.NET_STATUS, None), k.net_reject: (KeyKind.NET_REJECT, None),
        k.logger_reject: (KeyKind.LOGGER_REJECT, None),
        k.logger_status: (KeyKind.LOGGER_STATUS, None), k.topology: (KeyKind.TOPOLOGY, None),
        k.control_topology: (KeyKind.CONTROL_TOPOLOGY, None),
        k.control_status: (KeyKind.CONTROL_STATUS, None),
    }
    assert k.chi(3) == "cpf/paper-1a/vehicle/3/chi"
    for key, (kind, vid) in built.items():
        info = k.parse(key)
        assert (info.kind, info.vehicle) == (kind, vid), key
    alive = k.parse(k.alive(Role.VEHICLE, 4))
    assert (alive.kind, alive.role, alive.ident) == (KeyKind.ALIVE, Role.VEHICLE, 4)
    assert k.alive_of(Role.SHIM) == "cpf/paper-1a/alive/shim/**"
    assert k.all_vehicles(KeyKind.CHI) == "cpf/paper-1a/vehicle/*/chi"
    assert user_name(Role.VEHICLE, 4) == "vehicle-4" and user_name(Role.LOGGER) == "logger"


@pytest.mark.parametrize("bad", [
    "cpf/F/vehicle/x/chi", "cpf/F/vehicle/1/other", "cpf/F/vehicle/01/chi",
    "cpf/F/vehicle/1/chi/extra", "other/F/net/event", "cpf/F/net/nope", "cpf",
    "cpf/F/alive/admin/0", "cpf/F/vehicle/99999999999/chi", "x" * 300,
])
def test_unknown_keys_are_refused(bad: str) -> None:
    with pytest.raises(MessageError) as info:
        parse_key(bad)
    assert info.value.reason == "key"


def test_keys_of_another_fleet_are_refused() -> None:
    with pytest.raises(MessageError, match="outside"):
        Keys("a").parse("cpf/b/net/event")
    with pytest.raises(MessageError):
        Keys("bad/name")


# --------------------------------------------------------------------------- strict parser
@pytest.mark.parametrize(("payload", "reason"), [
    (b"[" * 100_000, "json"),                      # RecursionError inside json
    (b'{"v":1,"a":' + b"[" * 7 + b"]" * 7 + b"}", "depth"),
    (b'{"v":1,"t":' + b"9" * 401 + b"}", "range"),  # 401-digit integer
    (b'{"v":1,"t":1e999}', "nonfinite"),
    (b'{"v":1,"t":NaN}', "nonfinite"),
    (b'{"v":1,"t":-Infinity}', "nonfinite"),
    (b'{"v":true}', "schema"),                      # True == 1 in Python: refused
    (b'{"v":1.0}', "schema"),
    (b'{"v":2}', "schema"),
    (b"[1,2]", "type"),
    (b"\xff\xfe", "json"),
    (b"", "json"),
    (b"x" * (LIMITS.chi + 1), "size"),
])
def test_strict_parser_refuses_hostile_payloads(payload: bytes, reason: str) -> None:
    with pytest.raises(MessageError) as info:
        parse(payload, max_bytes=max(len(payload), 1) if reason != "size" else LIMITS.chi)
    assert info.value.reason == reason


def test_decoders_check_types_sender_and_kind() -> None:
    good = json.loads(encode_chi(ChiMessage(TX)))
    mutations: list[tuple[dict[str, object], str]] = [
        ({"id": 2}, "sender"), ({"seq": -1}, "range"), ({"seq": 1.5}, "type"),
        ({"chi": "1"}, "type"), ({"t": None}, "type"), ({"id": True}, "type"),
    ]
    for mutation, reason in mutations:
        with pytest.raises(MessageError) as info:
            decode_chi(json.dumps({**good, **mutation}).encode(), key_id=3)
        assert info.value.reason == reason, mutation
    with pytest.raises(MessageError, match="missing"):
        decode_chi(json.dumps({k: v for k, v in good.items() if k != "chi"}).encode())
    with pytest.raises(MessageError, match="grant"):
        decode_grant(encode_inbox(DL))
    with pytest.raises(MessageError, match="not the ack"):
        decode_ack(encode_ack(Ack(vid=3, n=5, t=0.0, next_send=1.0, state_seq=-1, chi_seq=-1,
                                  transmissions=())), 3, 6)
    with pytest.raises(MessageError):
        TopologyRequest()  # neither edges nor family


def test_decoders_raise_only_message_error_on_random_mutations() -> None:
    """Seeded mutations of every valid message: nothing but MessageError escapes."""
    import numpy as np

    rng = np.random.default_rng(20261216)
    seeds = [enc(val) for _n, val, enc, _d in ROUND_TRIPS]
    decoders = [d for *_x, d in ROUND_TRIPS]
    outcomes = {"ok": 0, "rejected": 0}
    for _ in range(3000):
        data = bytearray(seeds[int(rng.integers(len(seeds)))])
        for _m in range(int(rng.integers(1, 4))):
            pos = int(rng.integers(len(data)))
            op = int(rng.integers(3))
            if op == 0:
                data[pos] = int(rng.integers(256))
            elif op == 1:
                del data[pos]
            else:
                data[pos:pos] = bytes(rng.choice(list(b'[]{}",:0123456789e-.tn'), 3))
        dec = decoders[int(rng.integers(len(decoders)))]
        try:
            dec(bytes(data))
            outcomes["ok"] += 1
        except MessageError:
            outcomes["rejected"] += 1
    assert outcomes["rejected"] > 2000  # most mutations are invalid, and all were refused


# --------------------------------------------------------------------------- sequences
def test_sequence_tracker() -> None:
    st = SequenceTracker()
    for s in (0, 1, 2, 5):
        st.check("a", s)
    with pytest.raises(MessageError):
        st.check("a", 5)
    acc = st.account()["a"]
    assert acc == {"received": 4, "last_seq": 5, "gaps": 1, "missing": 2, "rejected": 1}


def test_sequence_window_refuses_far_jumps_without_adopting_them() -> None:
    st = SequenceTracker(window=10)
    st.check("a", 0)
    with pytest.raises(MessageError, match="more than 10"):
        st.check("a", 10**18)
    st.check("a", 1)  # the forged number was not adopted
    assert st.last["a"] == 1


# --------------------------------------------------------------------------- batches
def test_inbox_batch_round_trips_and_holds_items_as_encoded_alone() -> None:
    from cpf.messages import INBOX_BATCH_MAX, InboxBatch, encode_batch, encode_inbox_item

    dl = Delivery(t_deliver=10.0, src=2, chi=3.25, t_send=10.0, seq=1)
    sw = TopologySwitch(t_effective=20.0, version=2, neighbors=(1, 3), kc=0.4)
    batch = InboxBatch((dl, sw, dl))
    data = encode_inbox(batch)
    assert decode_inbox(data) == batch
    # the shim's way: the items encoded once, then framed
    assert encode_batch([encode_inbox_item(i) for i in batch.items]) == data
    assert json.loads(data)["items"][0] == json.loads(encode_inbox(dl))
    full = encode_batch([encode_inbox_item(dl)] * INBOX_BATCH_MAX)
    assert len(full) <= LIMITS.inbox  # the largest batch of deliveries fits the limit
    assert len(decode_inbox(full).items) == INBOX_BATCH_MAX  # type: ignore[union-attr]


@pytest.mark.parametrize(("items", "reason"), [
    ([], "range"),
    ([json.loads(encode_inbox(Start(1.0, 0.0, 1.0)))], "type"),  # only deliveries, switches
    ([{"kind": "delivery", "src": 1}], "missing"),
    ([json.loads(encode_inbox(Delivery(1.0, 2, 0.5, 1.0, 0)))] * 65, "range"),
    (["x"], "type"),
])
def test_bad_inbox_batches_are_refused(items: list[Any], reason: str) -> None:
    raw = json.dumps({"v": 1, "kind": "batch", "items": items}).encode()
    with pytest.raises(MessageError) as err:
        decode_inbox(raw)
    assert err.value.reason == reason


def test_inbox_batch_encoder_refuses_an_empty_or_oversized_batch() -> None:
    from cpf.messages import INBOX_BATCH_MAX, encode_batch

    for n in (0, INBOX_BATCH_MAX + 1):
        with pytest.raises(MessageError):
            encode_batch([b"{}"] * n)


def test_net_event_batch_splits_into_each_event_as_encoded_alone() -> None:
    from cpf.messages import encode_net_events, is_net_event_batch, split_net_events

    evs = [NetEvent(seq=k, src=2, dst=1, tx_seq=k, t_send=0.1 * k, outcome=Outcome.DELIVERED,
                    t_deliver=0.1 * k + 1 / 3, delay=1 / 3) for k in range(5)]
    evs.append(NetEvent(seq=5, src=2, dst=3, tx_seq=5, t_send=0.5, outcome=Outcome.DROPPED,
                        reason="loss", range_m=1234.5678, p_loss=0.1 + 0.2))
    alone = [encode_net_event(e) for e in evs]
    batch = encode_net_events(alone)
    assert is_net_event_batch(batch) and not is_net_event_batch(alone[0])
    assert split_net_events(batch) == alone  # byte for byte: floats round-trip
    assert [decode_net_event(b) for b in split_net_events(batch)] == evs


_GOOD_EVENT = {"v": 1, "seq": 7, "src": 2, "dst": 1, "tx_seq": 3, "t_send": 30.0,
               "outcome": "delivered", "t_deliver": 30.5, "delay": 0.5}


@pytest.mark.parametrize("change", [
    {}, {"v": 2}, {"v": True}, {"v": 1.0}, {"seq": -1}, {"src": 0}, {"outcome": "lost"},
    {"outcome": None}, {"t_send": "30"}, {"delay": [0.5]}, {"reason": "x" * 65},
    {"range_m": -1.0}, {"p_loss": 1.5}, {"snr_db": 1e12}, {"dst": 10**18},
    {"pad": "y" * 5000},
])
def test_an_event_of_a_batch_gets_the_verdict_it_gets_alone(change: dict[str, Any]) -> None:
    """The logger checks each event of a batch from the batch's one parse
    (net_event_of): the same event, or the same refusal, as decode_net_event alone."""
    from cpf.messages import encode_net_events, net_event_of, split_net_event_items

    item = {k: v for k, v in {**_GOOD_EVENT, **change}.items()}
    alone = json.dumps(item, separators=(",", ":")).encode()
    ((data, obj),) = split_net_event_items(encode_net_events([alone]))
    assert data == alone

    def verdict(f: Callable[[], Any]) -> Any:
        try:
            return f()
        except MessageError as exc:
            return exc.reason

    assert verdict(lambda: net_event_of(data, obj)) == verdict(lambda: decode_net_event(alone))


@pytest.mark.parametrize(("raw", "reason"), [
    (b'{"v":1,"kind":"events","events":[]}', "range"),
    (b'{"v":1,"kind":"events","events":[1]}', "type"),
    (b'{"v":1,"kind":"events"}', "missing"),
    (b'{"v":1,"kind":"events","events":[' + b",".join([b"{}"] * 257) + b"]}", "range"),
    (b'{"v":1,"kind":"events","events":[' + b'{"a":' * 10 + b"1" + b"}" * 10 + b"]}", "depth"),
    (b'{"v":1,"kind":"events","events":[' + b"{}," * 400_000 + b"{}]}", "size"),
])
def test_bad_net_event_batches_are_refused(raw: bytes, reason: str) -> None:
    from cpf.messages import split_net_events

    with pytest.raises(MessageError) as err:
        split_net_events(raw)
    assert err.value.reason == reason
