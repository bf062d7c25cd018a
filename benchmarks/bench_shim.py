"""The shim's cost per forwarded message with every link model on (issue 4 benchmark).

Usage: python benchmarks/bench_shim.py [--repeats 5]

What the shim does per transmission of a realtime run, without the Zenoh transport:
``cpf.network.shim.Shim.on_sample`` on a chi sample, i.e. ``Ingress.accept`` (the
strict decoder of ``cpf.messages`` plus the scenario's bounds and the sequence window),
``NetworkCore.route`` (topology, link model decisions, net events, delivery timers),
one ``encode_net_event`` + put per edge, and ``Shim.dispatch`` (``NetworkCore.due``
and one ``encode_inbox`` per distinct delivery, put to each receiver's inbox).  The
shim runs on its injected ports (puts are counted, not sent) and on a clock the
benchmark sets to each transmission's instant; the vehicles' positions are set as
their telemetry would.  Measured for 100 vehicles on a complete graph (99 edges per
transmission) with the ideal network and with every model on (normal delay with
correlation, Gilbert-Elliott loss, duplication, reordering, capacity + quantisation,
acoustic range and loss, an impairment window).  Target: 100 vehicles x 1
transmission per second x 99 edges = 9,900 forwarded messages per second in realtime
without falling behind; the ratio printed is the headroom (measured rate / required
rate).  A second pass times the same steps one by one (per transmission).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.scenarios import line_fleet_toml
from cpf.agent import Transmission
from cpf.fleet import Fleet, build_fleet
from cpf.messages import ChiMessage, encode_chi, encode_net_event
from cpf.network.shim import Inbound, Sample, Shim
from cpf.rundir import Mode, RunInfo
from cpf.scenario import parse_scenario

N = 100
REQUIRED = N * (N - 1) * 1.0  # messages/s at h = 1 s
FLEET = "benchshim"

EVERYTHING = """
[network]
[network.delay]
model = "normal"
mean = 0.2
jitter = 0.05
correlation = 0.25
[network.loss]
model = "gilbert-elliott"
p_gb = 0.05
p_bg = 0.5
loss_good = 0.0
loss_bad = 1.0
[network.duplicate]
p = 0.01
[network.reorder]
p = 0.02
[network.capacity]
bitrate = 100000.0
frame_bits = 64
chi_bits = 16
chi_range = [-50.0, 50.0]
[network.acoustic]
c = 1500.0
max_range = 3000.0
base_loss = 0.0
loss_at_range = 0.3
loss_exponent = 2.0
[[network.windows]]
kind = "loss-burst"
t_start = 10.0
t_end = 12.0
p = 0.5
"""


def _fleet(network: str) -> Fleet:
    text = line_fleet_toml(N, duration=60.0, h=1.0, topology="complete", mode="realtime",
                           fleet=FLEET)
    return build_fleet(parse_scenario(text + network))


class CountingPorts:
    """The shim's ports: count what is put per kind instead of publishing it (the items
    of a batch each count: net events and deliveries, not messages)."""

    def __init__(self, net_event_key: str) -> None:
        self.net_event_key = net_event_key
        self.events = 0
        self.inbox = 0
        self.messages = 0
        self.other: list[str] = []

    def put(self, key: str, data: bytes) -> None:
        if key == self.net_event_key:
            self.events += data.count(b'"outcome":')
            self.messages += 1
        elif key.endswith("/inbox"):
            self.inbox += data.count(b'"kind":"delivery"')
            self.messages += 1
        else:
            self.other.append(key)

    def grant(self, vid: int, n: int, data: bytes) -> None:
        raise AssertionError("no grants in realtime")


class Clock:
    """The shim's wall clock, set by the benchmark (speed 1, wall0 = 0: now_sim = now)."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def make_shim(fleet: Fleet) -> tuple[Shim, CountingPorts, Clock]:
    run = RunInfo(run_id="bench-shim", fleet=FLEET, scenario_path="", mode=Mode.REALTIME,
                  speed=1.0, forever=False, router_port=7447, out="", run_dir="")
    clock = Clock()
    ports = CountingPorts(f"cpf/{FLEET}/net/event")
    shim = Shim(run, fleet, ports, Inbound(), threading.Event(), lambda s: None, clock=clock)
    ports.net_event_key = shim.keys.net_event
    for i in fleet.graph.ids:  # as the vehicles' telemetry would (acoustic model)
        shim.core.set_position(i, (0.0, 20.0 * i))
    return shim, ports, clock


def samples(shim: Shim, periods: int) -> list[tuple[float, Sample]]:
    """(instant s, chi sample) of every vehicle for ``periods`` periods, in time order."""
    out = []
    b = shim.ingress.bounds
    for k in range(periods):
        for i in shim.ids:
            t = b.send_instant(i, k)
            raw = encode_chi(ChiMessage(Transmission(src=i, seq=k, t=t, chi=t + 0.001 * i),
                                        wall_ns=time.time_ns()))
            out.append((t, Sample(shim.keys.chi(i), raw, len(raw))))
    return out


def _check(shim: Shim, ports: CountingPorts) -> None:
    if shim.rejects.total or ports.other:
        raise SystemExit(f"bench_shim: the shim rejected {shim.rejects.by_reason} / "
                         f"published on {sorted(set(ports.other))}")


def measure(network: str, periods: int) -> tuple[float, int, int]:
    """(forwarded messages per second, net events, deliveries) over ``periods`` periods."""
    shim, ports, clock = make_shim(_fleet(network))
    payloads = samples(shim, periods)
    t0 = time.perf_counter()
    for t, sample in payloads:
        clock.now = t
        shim.on_sample(sample)
        shim.send_due()  # the main loop, once its queue is drained (one chi at a time)
    shim.dispatch(payloads[-1][0] + 60.0)
    shim.flush_events()  # what the link models still hold back
    dt = time.perf_counter() - t0
    _check(shim, ports)
    return ports.events / dt, ports.events, ports.inbox


def breakdown(network: str, periods: int) -> dict[str, float]:
    """The steps of ``Shim.on_sample`` timed one by one: us per transmission."""
    shim, ports, clock = make_shim(_fleet(network))
    payloads = samples(shim, periods)
    core, ingress, put, ev_key = shim.core, shim.ingress, ports.put, shim.keys.net_event
    acc = route = enc = disp = 0.0
    pc = time.perf_counter
    for t, sample in payloads:
        clock.now = t
        a = pc()
        tx = ingress.accept(sample.key, sample.raw, shim.now_sim())
        b = pc()
        assert isinstance(tx, Transmission)
        routed = core.route(tx, core.position(tx.src))
        c = pc()
        for _dst, _dl, nev in routed:
            put(ev_key, encode_net_event(nev))
        d = pc()
        shim.dispatch(shim.now_sim())
        e = pc()
        acc, route, enc, disp = acc + b - a, route + c - b, enc + d - c, disp + e - d
    a = pc()
    shim.dispatch(payloads[-1][0] + 60.0)
    disp += pc() - a
    _check(shim, ports)
    n = len(payloads)
    return {"accept": 1e6 * acc / n, "route": 1e6 * route / n, "net events": 1e6 * enc / n,
            "dispatch": 1e6 * disp / n}


def main(repeats: int) -> int:
    print(f"{N} vehicles, complete graph, h = 1 s: {REQUIRED:.0f} forwarded messages/s needed")
    print("path: Shim.on_sample = Ingress.accept + NetworkCore.route + encode_net_event + "
          "Shim.dispatch (NetworkCore.due + encode_inbox)")
    print(f"{'network':12s} {'msgs/s':>10s} {'us/msg':>8s} {'headroom':>9s} {'events':>7s} "
          f"{'inbox':>7s}  (median of {repeats})")
    worst = float("inf")
    for label, net in (("ideal", ""), ("everything", EVERYTHING)):
        runs = [measure(net, 5) for _ in range(repeats)]
        r = statistics.median(x[0] for x in runs)
        worst = min(worst, r)
        print(f"{label:12s} {r:10.0f} {1e6 / r:8.1f} {r / REQUIRED:8.1f}x {runs[0][1]:7d} "
              f"{runs[0][2]:7d}")
    for label, net in (("ideal", ""), ("everything", EVERYTHING)):
        steps = [breakdown(net, 5) for _ in range(repeats)]
        med = {k: statistics.median(s[k] for s in steps) for k in steps[0]}
        total = sum(med.values())
        print(f"{label:12s} us per transmission (99 edges), step by step: "
              + ", ".join(f"{k} {v:.1f}" for k, v in med.items())
              + f"; sum {total:.0f} = {total / (N - 1):.1f} us per edge")
    verdict = "keeps up" if worst >= REQUIRED else "FALLS BEHIND"
    print(f"with every model on the shim {verdict}: {worst:.0f} msgs/s for {REQUIRED:.0f} needed "
          f"(ratio {worst / REQUIRED:.1f}, one core)")
    return 0


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    sys.exit(main(ap.parse_args().repeats))
