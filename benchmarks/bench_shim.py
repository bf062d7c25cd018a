"""The shim's cost per forwarded message with every link model on (issue 4 benchmark).

Usage: python benchmarks/bench_shim.py [--repeats 5]

What the shim does per transmission of a realtime run, without the Zenoh transport:
decode and validate the chi message, route it through ``cpf.sim.NetworkCore`` (topology,
link model decisions, net events, delivery queues), encode one net event per edge and
one delivery per receiver.  Measured for 100 vehicles on a complete graph (99 edges per
transmission) with the ideal network and with every model on (normal delay with
correlation, Gilbert-Elliott loss, duplication, reordering, capacity + quantisation,
acoustic range and loss, an impairment window).  Target: 100 vehicles x 1 transmission
per second x 99 edges = 9,900 forwarded messages per second in realtime without falling
behind; the ratio printed is the headroom (measured rate / required rate).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.scenarios import line_fleet_toml
from cpf.agent import Delivery, Transmission
from cpf.fleet import build_fleet
from cpf.messages import (
    delivery_to_wire,
    dumps,
    loads,
    net_event_to_wire,
    transmission_from_wire,
    transmission_to_wire,
)
from cpf.scenario import parse_scenario

N = 100
REQUIRED = N * (N - 1) * 1.0  # messages/s at h = 1 s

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


def _fleet(network: str):  # type: ignore[no-untyped-def]
    text = line_fleet_toml(N, duration=60.0, h=1.0, topology="complete", mode="realtime")
    return build_fleet(parse_scenario(text + network))


def measure(network: str, periods: int) -> tuple[float, int]:
    """(forwarded messages per second, messages forwarded) over ``periods`` periods."""
    fleet = _fleet(network)
    core = fleet.make_core()
    payloads = []
    for k in range(periods):
        for i in fleet.graph.ids:
            tx = Transmission(src=i, seq=k, t=float(k), chi=float(k) + 0.001 * i)
            payloads.append((i, dumps(transmission_to_wire(tx)), (0.0, 20.0 * i)))
    n = 0
    t0 = time.perf_counter()
    for i, raw, pos in payloads:
        tx = transmission_from_wire(loads(raw), key_id=i)
        core.granted(tx.t)
        for _dst, _dl, ev in core.route(tx, pos):
            dumps(net_event_to_wire(ev))
            n += 1
        for j in fleet.graph.ids:
            for d in core.take(j):
                if isinstance(d, Delivery):
                    dumps(delivery_to_wire(d))
    dt = time.perf_counter() - t0
    return n / dt, n


def main(repeats: int) -> int:
    print(f"{N} vehicles, complete graph, h = 1 s: {REQUIRED:.0f} forwarded messages/s needed")
    print(f"{'network':12s} {'msgs/s':>10s} {'us/msg':>8s} {'headroom':>9s}  (median of {repeats})")
    worst = float("inf")
    for label, net in (("ideal", ""), ("everything", EVERYTHING)):
        rates = [measure(net, 5)[0] for _ in range(repeats)]
        r = statistics.median(rates)
        worst = min(worst, r)
        print(f"{label:12s} {r:10.0f} {1e6 / r:8.1f} {r / REQUIRED:8.1f}x")
    verdict = "keeps up" if worst >= REQUIRED else "FALLS BEHIND"
    print(f"with every model on the shim {verdict}: {worst:.0f} msgs/s for {REQUIRED:.0f} needed "
          f"(ratio {worst / REQUIRED:.1f}, one core)")
    return 0


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    sys.exit(main(ap.parse_args().repeats))
