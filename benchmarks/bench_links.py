"""Link-model decisions per second, the sonar model beside the others (issue 14 benchmark).

Usage: python benchmarks/bench_links.py [--repeats 5] [--periods 200] [--json]

A. **Decisions per second** of the network core on 10 paper vessels on a complete graph
   (90 edges), h = 1 s, one transmission per vehicle per period, positions 20 m apart on
   a line (as ``line_fleet_toml`` places them): ``NetworkCore.route`` of every
   transmission and, each period, ``NetworkCore.settle`` (the one code path of the
   simulator and the shim).  A decision is the fate of one transmission on one edge.
   Models: ``ideal`` (no [network]); ``range`` (the range model of
   scenarios/paper-acoustic.toml: TDMA, modem capacity and quantisation, distance / c,
   range loss, Gilbert-Elliott loss); ``sonar`` (scenarios/paper-sonar.toml's channel:
   the sonar equation with Wenz noise, every frame on the shared medium, half-duplex and
   collisions judged by ``settle``); ``sonar-capture`` (the same with capture_db = 6).
   Printed: decisions/s, us per decision, the ratio to the range model, and the
   decisions/s of the link model alone (``NetworkModel.transmit`` / ``decide`` /
   ``verdict``, without the core's net events and delivery queues).

B. **The shim keeps up with 10 vessels at h = 1 s** (sonar): the real
   ``cpf.network.shim.Shim`` of a 10-vehicle realtime fleet (complete graph, TDMA
   slots of 0.1 s) on counting ports and a clock set to each transmission's instant,
   exactly as ``benchmarks/bench_shim.py`` drives it (``Shim.on_sample``: strict decoding
   and bounds, route, net events, ``Shim.dispatch`` with ``NetworkCore.settle`` and
   ``due``).  Required: 10 x 9 = 90 forwarded messages per simulated second; the ratio
   printed is the headroom (measured rate / required rate), for the range and sonar
   models side by side.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.bench_shim import _check, make_shim, samples
from benchmarks.scenarios import line_fleet_toml
from cpf.agent import Transmission
from cpf.fleet import Fleet, build_fleet
from cpf.scenario import parse_scenario

N = 10
H = 1.0
REQUIRED = N * (N - 1) / H  # forwarded messages per simulated second
FLEET = "benchshim"  # bench_shim's counting ports expect this fleet name

TDMA = f"""
[network.tdma]
slot = {H / N}
guard = 0.02
"""

RANGE = TDMA + """
[network.capacity]
bitrate = 5000.0
frame_bits = 256
chi_bits = 16
chi_range = [-50.0, 50.0]
[network.acoustic]
c = 1500.0
max_range = 2000.0
base_loss = 0.0
loss_at_range = 0.3
loss_exponent = 2.0
[network.loss]
model = "gilbert-elliott"
p_gb = 0.0555555555555556
p_bg = 0.5
loss_good = 0.0
loss_bad = 1.0
"""

SONAR = TDMA + """
[network.capacity]
chi_bits = 16
chi_range = [-50.0, 50.0]
[network.acoustic]
model = "sonar"
c = 1500.0
frequency_khz = 25.0
bandwidth_hz = 5000.0
bitrate = 5000.0
frame_bits = 256
source_level_db = 130.0
noise = "wenz"
shipping = 0.5
wind_speed = 10.0
"""

MODELS = {
    "ideal": "",
    "range": RANGE,
    "sonar": SONAR,
    "sonar-capture": SONAR + "capture_db = 6.0\n",
}


def _fleet(network: str, mode: str) -> Fleet:
    text = line_fleet_toml(N, duration=1e4, h=H, topology="complete", mode=mode, fleet=FLEET)
    return build_fleet(parse_scenario(text + ("\n[network]\n" + network if network else "")))


def decisions(network: str, periods: int) -> tuple[float, int, dict[str, int]]:
    """(decisions per second, decisions, drops by reason) of route + settle."""
    fleet = _fleet(network, "lockstep")
    core = fleet.make_core()
    for i in fleet.graph.ids:
        core.set_position(i, (0.0, 20.0 * i))
    offsets = {i: fleet.configs[i].tx_offset for i in fleet.graph.ids}
    txs = sorted((k * H + offsets[i], i, k) for k in range(periods) for i in fleet.graph.ids)
    n_dec = 0
    pc = time.perf_counter
    t0 = pc()
    last_k = 0
    for t, i, k in txs:
        if k != last_k:  # once per period, as the lockstep driver does every round
            n_dec += len(core.settle(t))
            last_k = k
        n_dec += len(core.route(Transmission(src=i, seq=k, t=t, chi=t + 0.001 * i),
                                core.position(i)))
    n_dec += len(core.settle(math.inf))
    dt = pc() - t0
    return n_dec / dt, n_dec, dict(core.snapshot().dropped_by_reason)


def model_alone(network: str, periods: int) -> float:
    """Decisions per second of the link model alone (``NetworkModel``: ``transmit`` of
    every frame, ``decide`` on every edge, ``verdict`` of every delivered sonar frame),
    without the network core's events and queues."""
    from cpf.links import LinkContext, build_link_model

    fleet = _fleet(network, "lockstep")
    scn = fleet.scenario
    model = build_link_model(scn.network, scn.seed, v_L=scn.coordination.v_L)
    ids = fleet.graph.ids
    pos: dict[int, tuple[float, float] | None] = {i: (0.0, 20.0 * i) for i in ids}
    ctx = {(j, i): LinkContext(pos[j], pos[i]) for j in ids for i in ids if i != j}
    offsets = {i: fleet.configs[i].tx_offset for i in ids}
    txs = sorted((k * H + offsets[i], i, k) for k in range(periods) for i in ids)
    n = 0
    pc = time.perf_counter
    t0 = pc()
    held: list[tuple[int, int, int, float, float]] = []
    last_k = 0
    for t, j, k in txs:
        if k != last_k and held:  # once per period, as NetworkCore.settle(t) does
            keep = []
            for h in held:
                if h[4] <= t:
                    model.verdict(h[0], h[1], h[2])
                else:
                    keep.append(h)
            held = keep
            model.forget(min([t, *(h[3] for h in held)]))
            last_k = k
        tx = Transmission(src=j, seq=k, t=t, chi=0.0)
        model.transmit(tx, pos)
        for i in ids:
            if i != j:
                for dec in model.decide(j, i, tx, ctx[(j, i)]):
                    n += 1
                    if dec.rx_end is not None and dec.rx_start is not None:
                        held.append((j, i, k, dec.rx_start, dec.rx_end))
    for h in held:
        model.verdict(h[0], h[1], h[2])
    return n / (pc() - t0)


def shim_rate(network: str, periods: int) -> tuple[float, int, int]:
    """(forwarded messages per wall second, net events, inbox puts) of the real shim."""
    shim, ports, clock = make_shim(_fleet(network, "realtime"))
    payloads = samples(shim, periods)
    t0 = time.perf_counter()
    for t, sample in payloads:
        clock.now = t
        shim.on_sample(sample)
    shim.dispatch(payloads[-1][0] + 60.0)
    dt = time.perf_counter() - t0
    _check(shim, ports)
    return ports.events / dt, ports.events, ports.inbox


def main(repeats: int, periods: int, as_json: bool) -> int:
    doc: dict[str, Any] = {"vehicles": N, "edges": N * (N - 1), "h": H, "periods": periods,
                           "repeats": repeats, "decisions": {}, "shim": {}}
    # the repeats interleave the models (A B C D A B C D ...): a change of the machine's
    # load hits every model alike
    core_runs: dict[str, list[tuple[float, int, dict[str, int]]]] = {m: [] for m in MODELS}
    alone_runs: dict[str, list[float]] = {m: [] for m in MODELS}
    for _ in range(repeats):
        for label, net in MODELS.items():
            core_runs[label].append(decisions(net, periods))
            alone_runs[label].append(model_alone(net, periods))
    for label, runs in core_runs.items():
        rate = statistics.median(r[0] for r in runs)
        doc["decisions"][label] = {"per_s": rate, "us": 1e6 / rate, "count": runs[0][1],
                                   "dropped": runs[0][2],
                                   "model_alone_per_s": statistics.median(alone_runs[label])}
    ref = doc["decisions"]["range"]["per_s"]
    for d in doc["decisions"].values():
        d["ratio_to_range"] = d["per_s"] / ref
    shim_runs: dict[str, list[tuple[float, int, int]]] = {"range": [], "sonar": []}
    for _ in range(repeats):
        for label, lst in shim_runs.items():
            lst.append(shim_rate(MODELS[label], min(periods, 60)))
    for label, sruns in shim_runs.items():
        rate = statistics.median(r[0] for r in sruns)
        doc["shim"][label] = {"msgs_per_s": rate, "required": REQUIRED,
                              "headroom": rate / REQUIRED, "events": sruns[0][1],
                              "inbox": sruns[0][2]}
    if as_json:
        json.dump(doc, sys.stdout, indent=2)
        print()
        return 0
    print(f"A. {N} vehicles, complete graph ({N * (N - 1)} edges), h = {H:g} s, {periods} "
          f"periods: NetworkCore.route + settle (median of {repeats})")
    print(f"{'model':14s} {'decisions/s':>12s} {'us/dec':>8s} {'vs range':>9s} "
          f"{'model alone/s':>14s}  dropped")
    for label, d in doc["decisions"].items():
        print(f"{label:14s} {d['per_s']:12.0f} {d['us']:8.2f} {d['ratio_to_range']:8.2f}x "
              f"{d['model_alone_per_s']:14.0f}  {d['dropped']}")
    print(f"B. the real Shim.on_sample + dispatch, {N} vehicles at h = {H:g} s: "
          f"{REQUIRED:.0f} forwarded messages per simulated s needed")
    for label, d in doc["shim"].items():
        print(f"{label:14s} {d['msgs_per_s']:10.0f} msgs/s  headroom {d['headroom']:7.1f}x  "
              f"({d['events']} net events, {d['inbox']} inbox puts)")
    worst = min(d["headroom"] for d in doc["shim"].values())
    print(f"the shim {'keeps up' if worst >= 1.0 else 'FALLS BEHIND'} with {N} vessels at "
          f"h = {H:g} s with the sonar model (headroom {doc['shim']['sonar']['headroom']:.0f}x, "
          "one core)")
    return 0


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--periods", type=int, default=200)
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    a = ap.parse_args()
    sys.exit(main(a.repeats, a.periods, a.json))
