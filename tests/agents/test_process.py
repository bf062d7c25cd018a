"""The vehicle process's pure parts: grant parsing (network payloads are validated)."""

from __future__ import annotations

import pytest

from cpf.agent import Delivery, TopologySwitch
from cpf.agents.process import parse_grant
from cpf.errors import MessageError
from cpf.messages import delivery_to_wire, switch_to_wire


def _grant(**over: object) -> dict:  # type: ignore[type-arg]
    g = {"v": 1, "kind": "grant", "n": 3, "T": 20.0, "final": False, "deliveries": [],
         "switches": []}
    g.update(over)
    return g


def test_grant_round_trip() -> None:
    d = Delivery(t_deliver=20.0, src=2, chi=1.5, t_send=20.0, seq=2)
    sw = TopologySwitch(t_effective=30.0, version=2, neighbors=(2, 3), kc=0.05)
    n, T, final, events = parse_grant(_grant(deliveries=[delivery_to_wire(d)],
                                             switches=[switch_to_wire(sw)], final=True))
    assert (n, T, final) == (3, 20.0, True)
    assert events == [d, sw]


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
        {"switches": [{"t_effective": 1.0, "version": 2, "neighbors": ["x"], "kc": 0.1}]},
        {"switches": [{"t_effective": 1.0, "version": 2, "neighbors": [1], "kc": -0.1}]},
    ],
)
def test_bad_grants_are_refused(over: dict) -> None:  # type: ignore[type-arg]
    with pytest.raises(MessageError):
        parse_grant(_grant(**over))
