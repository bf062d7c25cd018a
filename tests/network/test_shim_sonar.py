"""The realtime shim with the sonar model (issue 14): frames on air are judged when their
reception has ended (``NetworkCore.settle`` in ``Shim.dispatch``), and their net events and
deliveries go out then, on the shim's own ports (no Zenoh)."""

from __future__ import annotations

import threading
import time
from pathlib import Path

from cpf.agent import Transmission
from cpf.fleet import build_fleet
from cpf.messages import ChiMessage, decode_inbox, decode_net_event, encode_chi
from cpf.network.shim import Inbound, Sample, Shim
from cpf.rundir import Mode, RunInfo
from cpf.scenario import parse_scenario

ROOT = Path(__file__).resolve().parents[2]


class Ports:
    def __init__(self) -> None:
        self.puts: list[tuple[str, bytes]] = []

    def put(self, key: str, data: bytes) -> None:
        self.puts.append((key, data))

    def grant(self, vid: int, n: int, data: bytes) -> None:
        raise AssertionError("no grants in realtime")


class Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_realtime_shim_emits_sonar_frames_when_their_reception_ends() -> None:
    text = (ROOT / "scenarios" / "paper-sonar.toml").read_text()
    text = text.replace('mode = "lockstep"', 'mode = "realtime"', 1)
    fleet = build_fleet(parse_scenario(text))
    run = RunInfo(run_id="t-sonar", fleet=fleet.scenario.fleet, scenario_path="",
                  mode=Mode.REALTIME, speed=1.0, forever=False, router_port=7447, out="",
                  run_dir="")
    ports, clock = Ports(), Clock()
    shim = Shim(run, fleet, ports, Inbound(), threading.Event(), lambda s: None, clock=clock)
    pos = {1: (0.0, 0.0), 2: (0.0, 20.0), 3: (0.0, -30.0)}  # 1->3 over 30 m
    for vid, xy in pos.items():
        shim.core.set_position(vid, xy)
    tx = Transmission(src=1, seq=0, t=0.0, chi=0.5)
    raw = encode_chi(ChiMessage(tx, wall_ns=time.time_ns()))
    clock.now = 0.0
    shim.on_sample(Sample(shim.keys.chi(1), raw, len(raw)))
    net_key, inbox3 = shim.keys.net_event, shim.keys.inbox(3)
    assert [k for k, _ in ports.puts if k in (net_key, inbox3)] == []  # on air
    # reception ends at airtime + d / c = 256 / 2500 + 30 / 1500 = 0.1224 s
    rx_end = 256 / 2500 + 30 / 1500
    assert shim.core.next_due() == rx_end
    clock.now = rx_end - 1e-3
    shim.dispatch(shim.now_sim())
    assert [k for k, _ in ports.puts if k in (net_key, inbox3)] == []
    clock.now = rx_end
    shim.dispatch(shim.now_sim())
    events = [decode_net_event(d) for k, d in ports.puts if k == net_key]
    assert len(events) == 1 and (events[0].src, events[0].dst) == (1, 3)
    ev = events[0]
    assert ev.range_m == 30.0 and ev.snr_db is not None and ev.p_loss is not None
    assert ev.reason is None and 0.0 < ev.p_loss < 0.05  # p_loss(30 m) ~0.006 (seeded draw)
    (dl,) = [decode_inbox(d) for k, d in ports.puts if k == inbox3]
    assert getattr(dl, "t_deliver", None) == rx_end  # delivered at the end of the reception
