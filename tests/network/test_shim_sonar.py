"""The realtime shim with the sonar model (issue 14): frames on air are judged when their
reception has ended (``NetworkCore.settle`` in ``Shim.dispatch``), and their net events and
deliveries go out then, on the shim's own ports (no Zenoh)."""

from __future__ import annotations

import threading
import time
from pathlib import Path

from conftest import Clock, Ports

from cpf.agent import Transmission
from cpf.fleet import build_fleet
from cpf.messages import ChiMessage, decode_inbox, decode_net_event, encode_chi
from cpf.network.shim import Inbound, Sample, Shim
from cpf.rundir import Mode, RunInfo
from cpf.scenario import parse_scenario

ROOT = Path(__file__).resolve().parents[2]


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
    shim.flush_events()
    assert [k for k, _ in ports.puts if k in (net_key, inbox3)] == []
    clock.now = rx_end
    shim.dispatch(shim.now_sim())
    # the delivery goes out at once, the net event when the main loop flushes them
    assert [k for k, _ in ports.puts if k == net_key] == []
    assert [k for k, _ in ports.puts if k == inbox3] == [inbox3]
    shim.flush_events()
    events = [decode_net_event(d) for k, d in ports.puts if k == net_key]
    assert len(events) == 1 and (events[0].src, events[0].dst) == (1, 3)
    ev = events[0]
    assert ev.range_m == 30.0 and ev.snr_db is not None and ev.p_loss is not None
    assert ev.reason is None and 0.0 < ev.p_loss < 0.05  # p_loss(30 m) ~0.006 (seeded draw)
    (dl,) = [decode_inbox(d) for k, d in ports.puts if k == inbox3]
    assert getattr(dl, "t_deliver", None) == rx_end  # delivered at the end of the reception


def test_frames_still_on_air_at_the_end_get_their_net_events() -> None:
    # realtime: a frame sent just before the end whose reception ends after the shim's
    # last dispatch must still be judged (every transmission has arrived by then, so
    # judging it with an infinite horizon is exact) and counted in the expected events
    from cpf.messages import LoggerDone, decode_status

    text = (ROOT / "scenarios" / "paper-sonar.toml").read_text()
    text = text.replace('mode = "lockstep"', 'mode = "realtime"', 1)
    fleet = build_fleet(parse_scenario(text))
    run = RunInfo(run_id="t-sonar-end", fleet=fleet.scenario.fleet, scenario_path="",
                  mode=Mode.REALTIME, speed=1.0, forever=False, router_port=7447, out="",
                  run_dir="")
    ports, clock = Ports(), Clock()
    shim = Shim(run, fleet, ports, Inbound(), threading.Event(), lambda s: None, clock=clock)
    for vid, xy in {1: (0.0, 0.0), 2: (0.0, 20.0), 3: (0.0, -30.0)}.items():
        shim.core.set_position(vid, xy)
    sends = fleet.configs[1].send_instants(fleet.t_end)  # vehicle 1's last send: t_end
    t_last = sends[-1]
    tx = Transmission(src=1, seq=len(sends) - 1, t=t_last, chi=0.5)
    raw = encode_chi(ChiMessage(tx, wall_ns=time.time_ns()))
    clock.now = t_last
    shim.on_sample(Sample(shim.keys.chi(1), raw, len(raw)))
    assert shim.core.next_due() is not None  # on air until t_last + 0.1224 s
    # every vehicle's last messages have arrived, none is alive, the logger has finished
    for vid in shim.ids:
        for key, seq in shim.final_seqs(vid).items():
            shim.ingress.last[key] = seq
    shim.logger_done = LoggerDone(end="ended", received=0, written=0, rejected=0, missing=0)
    shim.finish()
    net_key = shim.keys.net_event
    events = [decode_net_event(d) for k, d in ports.puts if k == net_key]
    assert [(ev.src, ev.dst, ev.t_send) for ev in events] == [(1, 3, t_last)]
    assert events[0].range_m == 30.0 and events[0].p_loss is not None
    (ended,) = [decode_status(d) for k, d in ports.puts if k == shim.keys.net_status
                and b'"ended"' in d]
    assert ended.expected is not None and ended.expected[net_key] == events[0].seq
