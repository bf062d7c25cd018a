"""What a vehicle process does with its inbox: grants are decoded strictly (network
payloads are validated) and applied all or nothing."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from cpf.agent import Delivery, TopologySwitch
from cpf.errors import CausalityError, MessageError
from cpf.fleet import build_fleet
from cpf.messages import Grant, decode_grant, encode_grant
from cpf.scenario import load_scenario
from cpf.sim import ack_of, apply_grant

ROOT = Path(__file__).resolve().parents[2]


def _grant(**over: object) -> bytes:
    g: dict[str, object] = {"v": 1, "kind": "grant", "n": 3, "T": 20.0, "final": False,
                            "deliveries": [], "switches": []}
    g.update(over)
    return json.dumps(g).encode()  # json.dumps writes NaN/Infinity literals


def test_grant_round_trip() -> None:
    d = Delivery(t_deliver=20.0, src=2, chi=1.5, t_send=20.0, seq=2)
    sw = TopologySwitch(t_effective=30.0, version=2, neighbors=(2, 3), kc=0.05)
    g = Grant(n=3, T=20.0, final=True, deliveries=(d,), switches=(sw,))
    assert decode_grant(encode_grant(g)) == g


@pytest.mark.parametrize(
    "over",
    [
        {"kind": "delivery"},
        {"n": -1},
        {"n": True},
        {"T": "20"},
        {"T": float("nan")},
        {"T": float("inf")},
        {"final": 1},
        {"deliveries": {}},
        {"deliveries": [3]},
        {"deliveries": [{"t_deliver": 1.0}]},
        {"switches": [{"kind": "switch", "t_effective": 1.0, "version": 2, "neighbors": ["x"],
                       "kc": 0.1}]},
        {"switches": [{"kind": "switch", "t_effective": 1.0, "version": 2, "neighbors": [1],
                       "kc": -0.1}]},
        {"n": 10**30},
    ],
)
def test_bad_grants_are_refused(over: dict[str, Any]) -> None:
    with pytest.raises(MessageError):
        decode_grant(_grant(**over))


def test_a_grant_with_one_event_in_the_past_is_refused_whole() -> None:
    fleet = build_fleet(load_scenario(ROOT / "scenarios" / "paper.toml"))
    agents = fleet.make_agents()
    a = agents[2]
    apply_grant(a, Grant(n=0, T=10.0, final=False))
    ok = Delivery(t_deliver=10.0, src=1, chi=3.0, t_send=10.0, seq=0)
    past = Delivery(t_deliver=5.0, src=1, chi=3.0, t_send=5.0, seq=1)
    with pytest.raises(CausalityError):
        apply_grant(a, Grant(n=1, T=20.0, final=False, deliveries=(ok, past)))
    assert a.t == 10.0  # nothing integrated, nothing queued
    ack = ack_of(a, 1, ())
    assert ack.unapplied == 1 and ack.non_neighbour == 0
    # the same vehicle then accepts a valid grant as if the bad one never came
    apply_grant(a, Grant(n=2, T=20.0, final=False, deliveries=(ok,)))
    b = build_fleet(load_scenario(ROOT / "scenarios" / "paper.toml")).make_agents()[2]
    apply_grant(b, Grant(n=0, T=10.0, final=False))
    apply_grant(b, Grant(n=1, T=20.0, final=False, deliveries=(ok,)))
    assert a.chi == b.chi and a.t == b.t
