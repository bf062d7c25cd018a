"""Wire messages: round trips and every kind of rejection (pure, no Zenoh)."""

from __future__ import annotations

import json

import pytest

from cpf.agent import Delivery, Telemetry, Transmission
from cpf.errors import MessageError
from cpf.messages import (
    NetEvent,
    Outcome,
    SequenceTracker,
    TopologyAnnouncement,
    delivery_from_wire,
    delivery_to_wire,
    dumps,
    loads,
    net_event_from_wire,
    net_event_to_wire,
    telemetry_from_wire,
    telemetry_to_wire,
    topology_from_wire,
    topology_to_wire,
    transmission_from_wire,
    transmission_to_wire,
    vehicle_id_from_key,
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


def _wire(obj: dict) -> dict:  # type: ignore[type-arg]
    """Through real JSON bytes, as on the network."""
    return loads(dumps(obj))


def test_round_trips() -> None:
    assert telemetry_from_wire(_wire(telemetry_to_wire(TM)), key_id=2) == TM
    assert telemetry_from_wire(_wire(telemetry_to_wire(VIRTUAL))) == VIRTUAL
    tx = Transmission(src=3, seq=4, t=40.0, chi=12.5)
    assert transmission_from_wire(_wire(transmission_to_wire(tx)), key_id=3) == tx
    d = Delivery(t_deliver=40.5, src=3, chi=12.5, t_send=40.0, seq=4)
    assert delivery_from_wire(_wire(delivery_to_wire(d))) == d
    ev = NetEvent(seq=0, src=2, dst=1, tx_seq=0, t_send=0.0, outcome=Outcome.DELIVERED,
                  t_deliver=0.0, delay=0.0)
    assert net_event_from_wire(_wire(net_event_to_wire(ev))) == ev
    dr = NetEvent(seq=1, src=2, dst=1, tx_seq=1, t_send=10.0, outcome=Outcome.DROPPED,
                  reason="loss")
    assert net_event_from_wire(_wire(net_event_to_wire(dr))) == dr
    top = TopologyAnnouncement(version=2, t_effective=200.0, ids=(1, 2, 3),
                               edges=((2, 1), (3, 2), (1, 3)), h=10.0, kc=0.69,
                               Kc=(0.069, 0.069, 0.069), rho=0.5)
    assert topology_from_wire(_wire(topology_to_wire(top))) == top
    assert top.neighbors(1) == (2,) and top.switch_for(3).neighbors == (1,)


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"{not json", "json"),
        (b"[1, 2]", "type"),
        (b'{"v": 2, "id": 1}', "schema"),
        (b'{"id": 1}', "schema"),
    ],
)
def test_loads_rejects(payload: bytes, reason: str) -> None:
    with pytest.raises(MessageError) as ei:
        loads(payload)
    assert ei.value.reason == reason


def _tx(**over: object) -> dict:  # type: ignore[type-arg]
    obj = {"v": 1, "id": 2, "seq": 0, "t": 0.0, "chi": 1.0}
    obj.update(over)
    return obj


@pytest.mark.parametrize(
    ("obj", "key_id", "reason"),
    [
        (_tx(id=3), 2, "sender"),  # sender id differs from the key's id
        (_tx(chi="1.0"), 2, "type"),
        (_tx(chi=True), 2, "type"),  # a bool is not a number
        (_tx(seq=-1), 2, "type"),
        (_tx(seq=1.5), 2, "type"),
        (_tx(t=float("nan")), 2, "nonfinite"),
        (_tx(chi=float("inf")), 2, "nonfinite"),
        ({"v": 1, "id": 2, "seq": 0, "t": 0.0}, 2, "missing"),
    ],
)
def test_transmission_rejects(obj: dict, key_id: int, reason: str) -> None:  # type: ignore[type-arg]
    with pytest.raises(MessageError) as ei:
        transmission_from_wire(obj, key_id=key_id)
    assert ei.value.reason == reason


def test_non_finite_never_encoded() -> None:
    with pytest.raises(ValueError):
        dumps(_tx(chi=float("nan")))
    # json.loads accepts NaN tokens; the field validators refuse them
    obj = json.loads('{"v": 1, "id": 2, "seq": 0, "t": 0.0, "chi": NaN}')
    with pytest.raises(MessageError, match="not finite"):
        transmission_from_wire(obj)


def test_telemetry_rejects_bad_vectors() -> None:
    bad = telemetry_to_wire(TM)
    bad["eta"] = [1.0, 2.0]
    with pytest.raises(MessageError, match="eta"):
        telemetry_from_wire(bad)
    bad = telemetry_to_wire(TM)
    bad["chi_hat"] = {"x": 1.0}
    with pytest.raises(MessageError, match="chi_hat"):
        telemetry_from_wire(bad)


def test_vehicle_id_from_key() -> None:
    assert vehicle_id_from_key("cpf/paper/vehicle/12/chi") == 12
    for bad in ("cpf/paper/net/event", "cpf/paper/vehicle/x/chi", "other/paper/vehicle/1/chi"):
        with pytest.raises(MessageError):
            vehicle_id_from_key(bad)


def test_sequence_tracker_accounts_gaps_and_rejects() -> None:
    tr = SequenceTracker()
    for s in (0, 1, 2, 5, 6, 9):
        tr.check("a", s)
    with pytest.raises(MessageError) as ei:
        tr.check("a", 9)
    assert ei.value.reason == "sequence"
    with pytest.raises(MessageError):
        tr.check("a", 3)
    tr.check("b", 10)
    acc = tr.account()
    assert acc["a"] == {"received": 6, "last_seq": 9, "gaps": 2, "missing": 4, "rejected": 2}
    assert acc["b"]["missing"] == 0
