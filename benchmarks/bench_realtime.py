"""Realtime benchmarks: latency the shim adds, and jitter of the transmission instants.

Usage::

    python benchmarks/bench_realtime.py [--vehicles 10] [--duration 60] [--speed 1]
                                        [--micro 2000] [--skip-fleet] [--skip-micro]
                                        [--via-shim | --compare-via-shim] [--json FILE]
    python benchmarks/bench_realtime.py --skip-micro --speed 60 --duration 600 --keep-up 3

With direct edges (docs/protocol.md, "Direct edges", the default of ``cpf run``) an
ideal edge's chi goes from the sender to the receiver through the router alone: such a
delivery's path is the one called *direct* below (the receiver is a client of the
router like the observer), the shim adds 0 to it, and the inbox holds no delivery for
it.  ``--compare-via-shim`` runs A twice, side by side: direct edges, then
``cpf run --via-shim`` (every delivery through the shim, the old path).  D
(``--keep-up R``) runs R pairs of the two, alternating, and counts the messages the
shim's keep-up watchdog found more than h late.

A. **Fleet run** (real processes): ``line_fleet_toml(n, h = 1 s, topology "complete",
   mode "realtime")`` run with ``cpf run --mode realtime --speed S``.  Every chi_j
   transmission carries ``wall_ns`` (the sender's wall clock when it published); the
   shim forwards it to each receiver's inbox as a delivery (src, seq).  For each
   delivery of (src, seq) to receiver r:

   * direct = receive time of the chi message - wall_ns (vehicle -> router -> client);
   * via shim = receive time of the inbox delivery at r - wall_ns (vehicle -> router ->
     shim session -> shim main loop -> put -> router -> client);
   * added = via - direct (per delivery; p50/p99; target p50 <= 0.3 ms, p99 <= 1.5 ms).

   The receive times come from two clients measured side by side in the same run:
   the logger (``publish_time`` of its MCAP records, the method of the issue) and an
   *observer* session opened by this script (Zenoh user ``logger`` with the run's own
   per-run password from ``RUN/secrets``; its callbacks only take the time and append,
   so its stamps do not wait for the logger's main thread to release the GIL).

   Jitter of a transmission = wall_ns - (wall0 + (t_k - t0) / speed), with wall0 and
   speed from the shim's "start" message (recorded on every inbox); target p99 <= 1 ms.
   It is also split by the rank of the sender among the n vehicles transmitting at the
   same instant t_k (all vehicles share the grid t0 + k h), which shows the queueing of
   n vehicles on the machine's cores.

E. **The jitter floor** (``--floor``, after A's run with direct edges): ``bench_jitter_floor.py``
   with the same n, instants and pacing: n bare processes that only wake, stamp and put
   at the fleet's instants, with the fleet's traffic around them (``callback``) and
   without any puts (``wake``).  What the fleet's jitter cannot go below on the machine.

B. **Micro-benchmark** (one process, no fleet): a router session and two client
   sessions on loopback (the shim's configuration without ACL).  Client A puts a chi
   message; client B receives it either directly (A -> router -> B) or after the
   router-side session forwarded it (A -> router session subscriber -> put on another
   key -> router -> B), in three variants: forwarded inline in the Zenoh callback (Zenoh's
   own cost), through a queue and a forwarding thread (the shim's structure), and the
   same with the shim's per-message work: the real ``cpf.network.shim.Shim.on_sample``
   (``Ingress.accept``: strict decoding and the scenario's bounds; ``NetworkCore.route``;
   ``encode_net_event`` and its put; ``Shim.dispatch``: ``NetworkCore.due`` and
   ``encode_inbox``, put to the receiver's inbox) of a 2-vehicle realtime fleet whose
   ports are the router session's publishers.  And C: a burst like one realtime instant
   (n chi at once over the complete graph) drained by one forwarding thread, through
   ``Shim.on_sample`` (the shim's order) and through the same pure parts (``Ingress``,
   ``NetworkCore``, the encoders) in four other orders of the puts.  In both, the shim's
   clock is held at 1e9 s: every chi is in its past and every (ideal, zero-delay)
   delivery is due at once.  Pings are sequential (the next put waits for the previous
   receipt) and the variants are interleaved; latencies are ``perf_counter_ns``
   differences in one process.

Figures printed: p50/p99 (ms) and the ratios against the targets.  The machine is
shared and noisy: quote the medians/percentiles of one invocation.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import re
import shutil
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.bench_fleet import BenchError, Observer, Record, run_fleet  # noqa: E402
from benchmarks.scenarios import LINE_DT, line_fleet_toml  # noqa: E402
from cpf.messages import KeyKind, Keys, parse_key  # noqa: E402

TARGET_ADDED_P50_MS = 0.3
TARGET_ADDED_P99_MS = 1.5
TARGET_JITTER_P99_MS = 1.0


def pct(xs: Sequence[float] | np.ndarray, q: float) -> float:
    return float(np.percentile(np.asarray(xs, dtype=float), q))


def fmt_dist(xs: Sequence[float] | np.ndarray) -> str:
    a = np.asarray(xs, dtype=float)
    if a.size == 0:
        return "(no samples)"
    return (f"p50 {pct(a, 50):7.3f}  p90 {pct(a, 90):7.3f}  p99 {pct(a, 99):7.3f}  "
            f"max {a.max():7.3f} ms  (n = {a.size})")


# --------------------------------------------------------------------------- analysis
@dataclass(frozen=True)
class Received:
    """What one client received: chi (src, seq) -> (t, wall_ns, recv ns), deliveries, starts."""

    chi: dict[tuple[int, int], tuple[float, int, int]]
    deliveries: list[tuple[int, int, int, int]]  # (receiver, src, seq, recv ns)
    starts: list[dict[str, Any]]


def _vid(key: str) -> int:
    vid = parse_key(key).vehicle
    assert vid is not None, key
    return vid


def collect(records: Sequence[Record]) -> Received:
    chi: dict[tuple[int, int], tuple[float, int, int]] = {}
    dels: list[tuple[int, int, int, int]] = []
    starts: list[dict[str, Any]] = []
    for key, obj, recv in records:
        leaf = key.rsplit("/", 1)[-1]
        if leaf == "chi" and "wall_ns" in obj:
            chi[(int(obj["id"]), int(obj["seq"]))] = (float(obj["t"]), int(obj["wall_ns"]), recv)
        elif leaf == "inbox" and obj.get("kind") in ("delivery", "batch"):
            for it in obj["items"] if obj["kind"] == "batch" else (obj,):
                if it.get("kind") == "delivery":
                    dels.append((_vid(key), int(it["src"]), int(it["seq"]), recv))
        elif leaf == "inbox" and obj.get("kind") == "start":
            starts.append(obj)
    return Received(chi=chi, deliveries=dels, starts=starts)


def from_mcap(path: Path) -> Received:
    from cpf.trace import iter_messages

    recs = [(m.topic, m.data, m.publish_time_ns) for m in iter_messages(path)
            if m.topic.endswith(("/chi", "/inbox"))]
    return collect(recs)


def from_observer(obs: Observer) -> Received:
    return collect(obs.records())


@dataclass(frozen=True)
class Latency:
    direct_ms: np.ndarray
    via_ms: np.ndarray
    added_ms: np.ndarray
    unmatched: int
    added_by_rank_p50_ms: list[float]  # by the rank of the chi's send among those of its t_k


def send_ranks(rx: Received) -> dict[tuple[int, int], int]:
    """(src, seq) -> rank (0 = first) of its wall_ns among the chi of the same instant t_k."""
    by_t: dict[float, list[tuple[int, tuple[int, int]]]] = {}
    for key, (t, wall, _recv) in rx.chi.items():
        by_t.setdefault(round(t, 9), []).append((wall, key))
    return {key: k for group in by_t.values() for k, (_w, key) in enumerate(sorted(group))}


def latencies(rx: Received) -> Latency:
    direct, via, added = [], [], []
    ranks = send_ranks(rx)
    by_rank: dict[int, list[float]] = {}
    unmatched = 0
    for _r, src, seq, recv in rx.deliveries:
        c = rx.chi.get((src, seq))
        if c is None:
            unmatched += 1
            continue
        _t, wall, recv_chi = c
        d = (recv_chi - wall) / 1e6
        v = (recv - wall) / 1e6
        direct.append(d)
        via.append(v)
        added.append(v - d)
        by_rank.setdefault(ranks[(src, seq)], []).append(v - d)
    return Latency(np.array(direct), np.array(via), np.array(added), unmatched,
                   [pct(by_rank[k], 50) for k in sorted(by_rank)])


@dataclass(frozen=True)
class Jitter:
    all_ms: np.ndarray
    by_rank_p50_ms: list[float]  # p50 of the k-th sender to transmit at the same t_k
    by_rank_p99_ms: list[float]


def jitter(rx: Received) -> Jitter:
    if not rx.starts:
        raise BenchError("no start message in the trace")
    st = rx.starts[0]
    wall0, t0, speed = float(st["wall0"]), float(st["t0"]), float(st["speed"])
    by_t: dict[float, list[float]] = {}
    out = []
    for (_src, _seq), (t, wall, _recv) in rx.chi.items():
        j = (wall / 1e9 - (wall0 + (t - t0) / speed)) * 1e3
        out.append(j)
        by_t.setdefault(round(t, 9), []).append(j)
    n = max(len(v) for v in by_t.values())
    ranks: list[list[float]] = [[] for _ in range(n)]
    for js in by_t.values():
        for k, j in enumerate(sorted(js)):
            ranks[k].append(j)
    return Jitter(np.array(out), [pct(r, 50) for r in ranks if r],
                  [pct(r, 99) for r in ranks if r])


#: The module of each fleet role, as it appears on the process's command line.
ROLE_MODULES = {"shim": "cpf.network.shim", "logger": "cpf.recorder.logger",
                "vehicle": "cpf.agents.process"}


def renice(run_dir: Path, nice: dict[str, int]) -> str:
    """Give every thread of the run's processes of each role its nice value (experiment)."""
    import psutil

    done: dict[str, int] = {}
    for p in psutil.process_iter(["cmdline"]):
        cmd = p.info["cmdline"] or []
        if str(run_dir) not in cmd:
            continue
        for role, n in nice.items():
            if ROLE_MODULES[role] in cmd:
                for t in p.threads():
                    os.setpriority(os.PRIO_PROCESS, t.id, n)
                done[role] = done.get(role, 0) + 1
    return ", ".join(f"{done.get(r, 0)} {r} process(es) at nice {n}" for r, n in nice.items())


def parse_nice(items: list[str]) -> dict[str, int]:
    """``ROLE=N`` options as {role: nice}; SystemExit naming a bad one."""
    out: dict[str, int] = {}
    for item in items:
        role, _, n = item.partition("=")
        if role not in ROLE_MODULES or not n.lstrip("-").isdigit():
            raise SystemExit(f"bench_realtime: --nice {item!r}: want ROLE=N with ROLE one of "
                             f"{', '.join(ROLE_MODULES)} and N an integer")
        out[role] = int(n)
    return out


def direct_count(run_dir: Path) -> int:
    """Deliveries the shim accounted on direct edges (its summary line)."""
    text = (run_dir / "logs" / "shim.log").read_text()
    m = re.search(r"shim: (\d+) of the deliveries were on direct edges", text)
    return 0 if m is None else int(m.group(1))


def bench_fleet_realtime(work: Path, n: int, duration: float, speed: float,
                         topology: str = "complete", nice: dict[str, int] | None = None,
                         tdma_slot: float | None = None, via_shim: bool = False
                         ) -> dict[str, Any]:
    """One realtime fleet run; its figures (ms) as a dict for ``--json``."""
    how = ("--via-shim: the shim forwards every delivery" if via_shim else
           "direct edges: Zenoh carries chi_j to the receivers, the shim accounts")
    print(f"== A. realtime fleet: line_fleet_toml({n}), {topology} topology, h = 1 s, "
          f"{duration:g} s at speed {speed:g}, {os.cpu_count()} cores; {how}")
    scn = work / f"rt{n}.toml"
    text = line_fleet_toml(n, duration=duration, h=1.0, topology=topology, mode="realtime",
                           fleet=f"rt{n}")
    if tdma_slot is not None:
        text += f"[network.tdma]\nslot = {tdma_slot!r}\nguard = 0.0\n"
        print(f"   with a TDMA frame: vehicle k sends at t_k + (k - 1) {tdma_slot:g} s")
    scn.write_text(text)
    run_dir = work / ("rt-run-via-shim" if via_shim else "rt-run")
    obs = Observer(run_dir, (KeyKind.CHI, KeyKind.INBOX))
    reniced: list[str] = []

    def on_line(line: str) -> None:
        obs.on_line(line)
        if nice and not reniced and line.startswith("all "):
            reniced.append(renice(run_dir, nice))

    try:
        f = run_fleet(scn, run_dir, work / f"{run_dir.name}.mcap", mode="realtime",
                      speed=speed, label=f"realtime {n}", sample=False, on_line=on_line,
                      extra=("--via-shim",) if via_shim else ())
    finally:
        obs.close()
    if reniced:
        print(f"experiment: {reniced[0]} once all processes were alive")
    print(f"run: {f.wall_total:.1f} s wall, start-up {f.launcher_alive:.2f} s, shim: "
          f"{f.delivered} delivered in {f.run_phase:.1f} s; cores busy: the run "
          f"{f.cpu_total / f.wall_total:.2f}, other processes of the machine "
          f"{(f.machine_busy - f.cpu_total) / f.wall_total:.2f}")
    if obs.error is not None:
        print(f"observer: could not connect ({obs.error}); logger figures only")
    sources = [("logger (MCAP publish_time)", from_mcap(f.out))]
    if obs.error is None:
        sources.append(("observer client", from_observer(obs)))
    n_direct = direct_count(run_dir)
    print(f"-- deliveries: {f.delivered} accounted by the shim, {n_direct} of them on direct "
          "edges: those take the path 'direct' below (sender -> router -> receiver, the "
          "receiver a client of the router like the observer), the shim adds nothing to it")
    figures: dict[str, Any] = {"vehicles": n, "speed": speed, "via_shim": via_shim,
                               "delivered": f.delivered, "direct_deliveries": n_direct}
    for label, rx in sources:
        lat = latencies(rx)
        # every delivery: through the inbox (measured) or on a direct edge (0 added)
        added = np.concatenate([lat.added_ms, np.zeros(n_direct)])
        print(f"-- receive times from the {label}: {len(rx.chi)} chi, "
              f"{len(rx.deliveries)} inbox deliveries ({lat.unmatched} without their chi)")
        direct_ms = np.array([(recv - wall) / 1e6 for (_t, wall, recv) in rx.chi.values()])
        print(f"   direct (vehicle -> router -> client):      {fmt_dist(direct_ms)}")
        print(f"   via shim (-> shim -> inbox -> client):     {fmt_dist(lat.via_ms)}")
        print(f"   added by the shim (via - direct), inbox:   {fmt_dist(lat.added_ms)}")
        if lat.added_by_rank_p50_ms:
            print("   added p50 by the rank of the chi's send among those of its instant t_k: "
                  + ", ".join(f"#{k + 1} {v:.2f}"
                              for k, v in enumerate(lat.added_by_rank_p50_ms)) + " ms")
        print(f"   added by the shim, every delivery:         {fmt_dist(added)}")
        a50, a99 = pct(added, 50), pct(added, 99)
        figures[label.split()[0]] = {
            "direct_p50_ms": pct(direct_ms, 50), "direct_p99_ms": pct(direct_ms, 99),
            "added_p50_ms": a50, "added_p99_ms": a99,
            "inbox_added_p50_ms": pct(lat.added_ms, 50) if lat.added_ms.size else None,
            "inbox_added_p99_ms": pct(lat.added_ms, 99) if lat.added_ms.size else None}
        print(f"   added p50 {a50:.3f} ms: {'meets' if a50 <= TARGET_ADDED_P50_MS else 'MISSES'}"
              f" <= {TARGET_ADDED_P50_MS} (ratio {a50 / TARGET_ADDED_P50_MS:.2f}); added p99 "
              f"{a99:.3f} ms: {'meets' if a99 <= TARGET_ADDED_P99_MS else 'MISSES'} <= "
              f"{TARGET_ADDED_P99_MS} (ratio {a99 / TARGET_ADDED_P99_MS:.2f})")
    jit = jitter(sources[0][1])
    j99 = pct(jit.all_ms, 99)
    figures["jitter_p50_ms"], figures["jitter_p99_ms"] = pct(jit.all_ms, 50), j99
    print(f"-- jitter wall_ns - (wall0 + (t_k - t0)/speed): {fmt_dist(jit.all_ms)}")
    print(f"   p99 {j99:.3f} ms: {'meets' if j99 <= TARGET_JITTER_P99_MS else 'MISSES'} <= "
          f"{TARGET_JITTER_P99_MS} (ratio {j99 / TARGET_JITTER_P99_MS:.2f})")
    print("   by rank of the sender among the vehicles transmitting at the same t_k "
          "(p50 / p99, ms): " + ", ".join(
              f"#{k + 1} {a:.2f}/{b:.2f}"
              for k, (a, b) in enumerate(zip(jit.by_rank_p50_ms, jit.by_rank_p99_ms,
                                             strict=True))))
    return figures


def bench_floor(n: int, duration: float, speed: float, fleet_p99_ms: float | None
                ) -> dict[str, Any]:
    """E: the jitter floor of the same shape, measured after the fleet run: n bare
    senders (``bench_jitter_floor.py``) at the fleet's instants (h = 1 s at ``speed``,
    first wake one step dt of ``line_fleet_toml`` before each), with the fleet's traffic
    (``callback``) and with the wakes alone (``wake``).  A floor run that fails is
    recorded as its error (the fleet's figures are kept)."""
    from benchmarks.bench_jitter_floor import FloorError, Rx, describe, run_floor

    period, instants = 1.0 / speed, max(1, round(duration))
    prewake = LINE_DT / speed  # a vehicle's first wake: one step dt before
    print(f"== E. the jitter floor: {n} bare senders (no cpf at the instant), {instants} "
          f"instants {period * 1e3:.1f} ms apart, the same traffic (bench_jitter_floor.py)")
    out: dict[str, Any] = {}
    for rx in (Rx.CALLBACK, Rx.WAKE):
        try:
            fig = run_floor(n, instants, period, rx, prewake).figures(period)
        except FloorError as exc:
            print(f"   rx {rx.value}: FAILED: {exc}")
            out[rx.value] = {"error": str(exc)}
            continue
        out[rx.value] = fig
        ratio = ("" if fleet_p99_ms is None else
                 f"; the fleet's p99 / this p99 = {fleet_p99_ms / fig['p99_ms']:.2f}")
        print(f"   {describe(rx, fig)}{ratio}")
    return out


def bench_keep_up(work: Path, n: int, duration: float, speed: float, repeats: int
                  ) -> list[dict[str, Any]]:
    """D. Does the fleet keep up: ``line_fleet_toml(n)``, complete graph, h = 1 s, at
    ``speed``, run ``repeats`` times with direct edges and with ``--via-shim``, alternating
    (side by side in one invocation).  Late = the shim's count of messages more than h
    late (its keep-up watchdog), summed over who was late."""
    print(f"== D. keeping up: line_fleet_toml({n}), complete, h = 1 s, {duration:g} s at "
          f"speed {speed:g}, {repeats} x (direct edges, --via-shim) alternating")
    scn = work / f"keep{n}.toml"
    scn.write_text(line_fleet_toml(n, duration=duration, h=1.0, topology="complete",
                                   mode="realtime", fleet=f"keep{n}"))
    rows: list[dict[str, Any]] = []
    for k in range(repeats):
        for via in (False, True):
            rd = work / f"keep-{k}-{'via' if via else 'direct'}"
            f = run_fleet(scn, rd, work / f"{rd.name}.mcap", mode="realtime", speed=speed,
                          label=f"keep-up {n}", sample=False, allow_failure=True,
                          extra=("--via-shim",) if via else ())
            text = (rd / "logs" / "shim.log").read_text()
            late = sum(int(x) for x in re.findall(r"(\d+) message\(s\) more than h", text))
            worst = max((float(x) for x in re.findall(r"the worst by ([\d.]+) s", text)),
                        default=0.0)
            row = {"via_shim": via, "late": late, "worst_s": worst, "rc": f.rc,
                   "cores": f.cpu_total / f.wall_total, "wall_s": f.wall_total}
            rows.append(row)
            print(f"   {'via shim' if via else 'direct  '} #{k + 1}: {late:4d} messages more "
                  f"than h late (worst {worst:.2f} s), exit {f.rc}, the run used "
                  f"{row['cores']:.2f} cores over {f.wall_total:.1f} s")
    for via in (False, True):
        lates = sorted(r["late"] for r in rows if r["via_shim"] is via)
        print(f"   {'via shim' if via else 'direct'}: late messages per run {lates} "
              f"(median {lates[len(lates) // 2]}); keeps up in "
              f"{sum(1 for x in lates if x == 0)} of {len(lates)}")
    return rows


# --------------------------------------------------------------------------- micro-benchmarks
def _publisher(session: Any, key: str) -> Any:
    """A publisher with the fleet's QoS (reliable, congestion control BLOCK)."""
    import zenoh

    return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK,
                                     reliability=zenoh.Reliability.RELIABLE)


class Variant:
    DIRECT = "direct: A -> router -> B"
    INLINE = "forwarded inline in the router-side callback"
    THREAD = "forwarded via queue + thread (the shim's structure)"
    SHIM = "queue + thread + Shim.on_sample (accept/route/net event/dispatch)"


VARIANTS = (Variant.DIRECT, Variant.INLINE, Variant.THREAD, Variant.SHIM)


class Order:
    SHIM = ("the shim's (Shim.on_sample per chi, then one message per receiver, then the "
            "net events in one message)")
    OLD_SHIM = ("the shim's before the refactor: drain all, route each (net events), then "
                "all deliveries")
    DELIVERIES_FIRST = "per tx: its deliveries, then its net events"
    EVENTS_LAST = "all deliveries of the batch, then all net events"
    ENCODE_ONCE = "as above, each tx's delivery JSON encoded once for all receivers"


ORDERS = (Order.SHIM, Order.OLD_SHIM, Order.DELIVERIES_FIRST, Order.EVENTS_LAST,
          Order.ENCODE_ONCE)


def _variant_keys(k: int) -> tuple[str, str]:
    """(key A puts on, key B receives on) of variant number k."""
    return (f"bench/v{k}", f"bench/v{k}") if k == 0 else (f"bench/src/v{k}", f"bench/dst/v{k}")


def _burst_fleet(order_index: int) -> str:
    return f"burst{order_index}"


#: The shim's clock in the micro-benchmarks, s: after every chi (see the module docstring).
SHIM_NOW = 1e9


class _Clock:
    """The shim's wall clock: 0 when it starts, then ``SHIM_NOW`` (speed 1)."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


class ShimPorts:
    """The shim's ports over the router session's publishers, by key."""

    def __init__(self, pubs: dict[str, Any]) -> None:
        self.pubs = pubs

    def put(self, key: str, data: bytes) -> None:
        pub = self.pubs.get(key)
        if pub is None:  # a reject record: the payload is a benchmark bug
            print(f"router side: unexpected put on {key}: {data[:300]!r}", file=sys.stderr,
                  flush=True)
            return
        pub.put(data)

    def grant(self, vid: int, n: int, data: bytes) -> None:
        raise BenchError("no grants in realtime")

    def probe(self, vid: int) -> None:
        raise BenchError("no inbox probes in the micro-benchmarks (the shim is not started)")


def bench_fleet_of(n: int, topology: str, name: str) -> Any:
    """A realtime fleet of n vehicles (h = 1 s) for the micro-benchmarks."""
    from cpf.fleet import build_fleet
    from cpf.scenario import parse_scenario

    return build_fleet(parse_scenario(line_fleet_toml(n, duration=60.0, h=1.0,
                                                      topology=topology, mode="realtime",
                                                      fleet=name)))


def make_shim(fleet: Any, name: str, pubs: dict[str, Any]) -> Any:
    """The real :class:`cpf.network.shim.Shim` of ``fleet`` under fleet name ``name``,
    running until stopped, its ports ``pubs`` (key -> publisher), its clock at SHIM_NOW."""
    from cpf.network.shim import Inbound, Shim
    from cpf.rundir import Mode, RunInfo

    run = RunInfo(run_id=f"bench-{name}", fleet=name, scenario_path="", mode=Mode.REALTIME,
                  speed=1.0, forever=True, router_port=7447, out="", run_dir="")
    clock = _Clock()
    shim = Shim(run, fleet, ShimPorts(pubs), Inbound(), threading.Event(),
                lambda line: print(line, file=sys.stderr, flush=True), clock=clock)
    clock.now = SHIM_NOW
    return shim


class RouterSide:
    """The router session and the forwarding of both micro-benchmarks (the shim's side).

    Variant pings (benchmark B): ``bench/src/v<k>`` is forwarded to ``bench/dst/v<k>``
    inline in the callback (INLINE) or through a queue and a forwarding thread (THREAD,
    SHIM: ``Shim.on_sample`` of a 2-vehicle fleet ``benchb``, its inbox of vehicle 2
    published on ``bench/dst/v3``).  Bursts (benchmark C): ``cpf/burst<o>/vehicle/<i>/chi``
    is routed over the complete graph of ``n`` vehicles to the inboxes
    ``cpf/burst<o>/vehicle/<dst>/inbox`` plus one ``cpf/burst<o>/net/event`` per edge, in
    the order ``ORDERS[o]``, batch by batch as ``Shim.run_realtime`` drains its queue.
    """

    def __init__(self, port: int, n: int) -> None:
        import zenoh

        from cpf.network.zenoh_config import router_config

        self.session = zenoh.open(router_config(port, credentials_file=None, acl=None))
        rs = self.session
        self.fwd = {k: _publisher(rs, _variant_keys(k)[1]) for k in range(1, len(VARIANTS))}
        self.pub_ev = _publisher(rs, "bench/event")
        self.inbox = {(o, i): _publisher(rs, Keys(_burst_fleet(o)).inbox(i))
                      for o in range(len(ORDERS)) for i in range(1, n + 1)}
        self.burst_ev = {o: _publisher(rs, Keys(_burst_fleet(o)).net_event)
                         for o in range(len(ORDERS))}
        kb = Keys("benchb")
        self.shim_b = make_shim(bench_fleet_of(2, "ring", "benchb"), "benchb",
                                {kb.inbox(2): self.fwd[len(VARIANTS) - 1],
                                 kb.net_event: self.pub_ev})
        self.key_b = kb.chi(1)
        complete = bench_fleet_of(n, "complete", "burst")
        self.shims = {}
        for o in range(len(ORDERS)):
            ko = Keys(_burst_fleet(o))
            pubs = {ko.inbox(i): self.inbox[(o, i)] for i in range(1, n + 1)}
            pubs[ko.net_event] = self.burst_ev[o]
            self.shims[o] = make_shim(complete, _burst_fleet(o), pubs)
        self.n = n
        self.q: queue.Queue[tuple[str, bytes] | None] = queue.Queue()
        self.busy: list[tuple[int, int, float, float]] = []  # (order, txs, ms to last dl, ms)
        inline = self.fwd[1]
        self.subs = [
            rs.declare_subscriber(_variant_keys(1)[0],
                                  lambda s: inline.put(s.payload.to_bytes())),
            rs.declare_subscriber("bench/src/**", self._enqueue),
            rs.declare_subscriber("cpf/*/vehicle/*/chi", self._enqueue),
        ]
        self.thread = threading.Thread(target=self._forwarder, daemon=True)
        self.thread.start()

    def _enqueue(self, sample: Any) -> None:
        key = str(sample.key_expr)
        if key != _variant_keys(1)[0]:
            self.q.put((key, sample.payload.to_bytes()))

    def _forwarder(self) -> None:
        from cpf.messages import encode_inbox, encode_net_event
        from cpf.network.shim import Sample

        while True:
            item = self.q.get()
            if item is None:
                return
            t_start = time.perf_counter_ns()
            items = [item]
            while True:
                try:
                    nxt = self.q.get_nowait()
                except queue.Empty:
                    break
                if nxt is None:
                    return
                items.append(nxt)
            by_order: dict[int, list[tuple[str, bytes]]] = {}
            for key, raw in items:
                if key.startswith("bench/src/v"):
                    k = int(key.rsplit("v", 1)[1])
                    if k == 2:
                        self.fwd[2].put(raw)
                        continue
                    self.shim_b.on_sample(Sample(self.key_b, raw, len(raw)))
                    self.shim_b.send_due()
                else:
                    o = int(key.split("/")[1].removeprefix("burst"))
                    by_order.setdefault(o, []).append((key, raw))
            for o, batch in by_order.items():
                shim = self.shims[o]
                order = ORDERS[o]
                pub_ev = self.burst_ev[o]
                if order == Order.SHIM:
                    for key, raw in batch:
                        shim.on_sample(Sample(key, raw, len(raw)))
                    shim.dispatch(shim.now_sim())  # one message per receiver
                    t_dl = time.perf_counter_ns()  # its last put is a delivery
                    shim.flush_events()  # then the net events (the main loop's order)
                    self.busy.append((o, len(batch), (t_dl - t_start) / 1e6,
                                      (t_dl - t_start) / 1e6))
                    continue
                core = shim.core
                txs = [tx for key, raw in batch
                       if (tx := shim.ingress.accept(key, raw, SHIM_NOW)) is not None]
                events: list[Any] = []
                if order == Order.OLD_SHIM:
                    for tx in txs:
                        for _dst, _dl, ev in core.route(tx):
                            pub_ev.put(encode_net_event(ev))
                    for dst, dl in core.due(SHIM_NOW):
                        self.inbox[(o, dst)].put(encode_inbox(dl))
                elif order == Order.DELIVERIES_FIRST:
                    for tx in txs:
                        routed = core.route(tx)
                        for dst, dl in core.due(SHIM_NOW):
                            self.inbox[(o, dst)].put(encode_inbox(dl))
                        for _dst, _dl, ev in routed:
                            pub_ev.put(encode_net_event(ev))
                else:
                    for tx in txs:
                        events += [ev for _dst, _dl, ev in core.route(tx)]
                    cache: dict[tuple[int, int], bytes] = {}
                    for dst, dl in core.due(SHIM_NOW):
                        if order == Order.ENCODE_ONCE:
                            data = cache.get((dl.src, dl.seq))
                            if data is None:
                                data = cache[(dl.src, dl.seq)] = encode_inbox(dl)
                        else:
                            data = encode_inbox(dl)
                        self.inbox[(o, dst)].put(data)
                t_dl = time.perf_counter_ns()
                for ev in events:
                    pub_ev.put(encode_net_event(ev))
                self.busy.append((o, len(batch), (t_dl - t_start) / 1e6,
                                  (time.perf_counter_ns() - t_start) / 1e6))

    def close(self) -> list[tuple[int, int, float, float]]:
        self.q.put(None)
        self.thread.join()
        for s in self.subs:
            s.undeclare()
        self.session.close()
        return self.busy


def router_side_child(port: int, n: int) -> int:
    """``--router-side PORT``: run RouterSide until stdin closes, then print its batch times."""
    side = RouterSide(port, n)
    print("ready", flush=True)
    sys.stdin.read()
    print(json.dumps(side.close()), flush=True)
    return 0


class RouterHandle:
    """The router side of the micro-benchmarks, in this process or in a child process."""

    def __init__(self, n: int, *, in_process: bool) -> None:
        import subprocess

        from cpf.network.zenoh_config import free_tcp_port

        self.port = free_tcp_port()
        self.side: RouterSide | None = None
        self.proc: subprocess.Popen[str] | None = None
        if in_process:
            self.side = RouterSide(self.port, n)
        else:
            self.proc = subprocess.Popen(
                [sys.executable, str(Path(__file__).resolve()), "--router-side",
                 str(self.port), "--vehicles", str(n)],
                cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
            assert self.proc.stdout is not None
            if self.proc.stdout.readline().strip() != "ready":
                raise BenchError("the router-side process did not start")

    def close(self) -> list[tuple[int, int, float, float]]:
        if self.side is not None:
            return self.side.close()
        assert self.proc is not None and self.proc.stdin is not None
        out, _ = self.proc.communicate("")
        rows = json.loads(out.strip().splitlines()[-1])
        return [(int(o), int(m), float(d), float(t)) for o, m, d, t in rows]


def _ping(got: threading.Event, t_recv: list[int], pub: Any, payload: bytes,
          timeout: float) -> float | None:
    got.clear()
    t_send = time.perf_counter_ns()
    pub.put(payload)
    if not got.wait(timeout):
        return None
    return (t_recv[0] - t_send) / 1e6


def bench_micro(count: int, paced: int, gap: float, *, in_process: bool) -> None:
    """Benchmark B: sequential pings through the four variants, back to back and paced."""
    import zenoh

    from cpf.agent import Transmission
    from cpf.messages import ChiMessage, encode_chi
    from cpf.network.zenoh_config import client_config

    where = "one process" if in_process else "router side in its own process (as the shim)"
    print(f"== B. micro-benchmark ({where}): router session + clients A and B on loopback; "
          f"{count} pings per variant back to back, then {paced} paced {1e3 * gap:g} ms apart; "
          f"variants interleaved")
    side = RouterHandle(2, in_process=in_process)
    a = zenoh.open(client_config(side.port, user=None, password=None))
    b = zenoh.open(client_config(side.port, user=None, password=None))
    pubs = [_publisher(a, _variant_keys(k)[0]) for k in range(len(VARIANTS))]
    got = threading.Event()
    t_recv = [0]

    def on_b(sample: Any) -> None:
        t_recv[0] = time.perf_counter_ns()
        got.set()

    subs = [b.declare_subscriber(_variant_keys(k)[1], on_b) for k in range(len(VARIANTS))]
    sink = b.declare_subscriber("bench/event", lambda s: None)

    seqs = [0] * len(VARIANTS)  # one sequence per variant: the shim's checks them per key

    def payload(k: int) -> bytes:
        seqs[k] += 1
        seq = seqs[k]
        tx = Transmission(src=1, seq=seq, t=float(seq), chi=0.1 * seq)  # h = 1 s, t0 = 0
        return encode_chi(ChiMessage(tx, wall_ns=time.time_ns()))

    # Declarations propagate asynchronously: ping each path until it answers.
    for k, pub in enumerate(pubs):
        for _ in range(200):
            if _ping(got, t_recv, pub, payload(k), 0.05) is not None:
                break
        else:
            raise BenchError(f"micro-benchmark: variant {VARIANTS[k]!r} never answered")
    results: dict[str, dict[str, list[float]]] = {}
    for label, reps, pause in (("back to back", count, 0.0), (f"paced {1e3 * gap:g} ms", paced,
                                                              gap)):
        lat: dict[str, list[float]] = {v: [] for v in VARIANTS}
        for _ in range(reps):
            for k, pub in enumerate(pubs):
                x = _ping(got, t_recv, pub, payload(k), 2.0)
                if x is None:
                    raise BenchError(f"micro-benchmark: no receipt for {VARIANTS[k]!r}")
                lat[VARIANTS[k]].append(x)
                if pause:
                    time.sleep(pause)  # pacing of the load, not synchronisation
        results[label] = lat
    for s in (*subs, sink):
        s.undeclare()
    a.close()
    b.close()
    side.close()
    for label, lat in results.items():
        base = np.array(lat[Variant.DIRECT])
        print(f"   -- {label}")
        for v in VARIANTS:
            xs = np.array(lat[v])
            extra = "" if v == Variant.DIRECT else (
                f"   added p50 {pct(xs, 50) - pct(base, 50):+.3f} p99 "
                f"{pct(xs, 99) - pct(base, 99):+.3f} ms")
            print(f"   {v:68s} p50 {pct(xs, 50):6.3f}  p99 {pct(xs, 99):6.3f} ms{extra}")


def _srcs(msg: Any) -> list[int]:
    """The senders of the deliveries of an inbox message (one, or a batch)."""
    from cpf.agent import Delivery
    from cpf.messages import InboxBatch

    items = msg.items if isinstance(msg, InboxBatch) else (msg,)
    deliveries = [d for d in items if isinstance(d, Delivery)]
    if len(deliveries) != len(items):
        raise BenchError(f"burst: not a delivery on an inbox: {msg!r}")
    return [d.src for d in deliveries]


def bench_burst(n: int, bursts: int, gap: float, *, in_process: bool) -> None:
    """Benchmark C: bursts like one realtime instant t_k through the shim's loop structure.

    Client A puts n transmissions (src 1..n) back to back; the router side's forwarding
    thread does what ``Shim.run_realtime`` does per loop (drain the queue, then per chi
    ``Shim.on_sample``: accept, route over the complete graph, one net event per edge,
    dispatch one delivery per edge to ``.../vehicle/<dst>/inbox``), and the same pure
    parts in four other orders of the puts; client B stamps every delivery.  Latency of a
    delivery = its receipt - the put of its chi.
    """
    import zenoh

    from cpf.agent import Transmission
    from cpf.messages import ChiMessage, decode_inbox, encode_chi
    from cpf.network.zenoh_config import client_config

    where = "one process" if in_process else "router side in its own process"
    print(f"== C. burst micro-benchmark ({where}): {n} chi at once over the complete graph "
          f"({n * (n - 1)} deliveries), {bursts} bursts per order, {1e3 * gap:g} ms apart")
    side = RouterHandle(n, in_process=in_process)
    a = zenoh.open(client_config(side.port, user=None, password=None))
    b = zenoh.open(client_config(side.port, user=None, password=None))
    ids = tuple(range(1, n + 1))
    pubs = {(o, i): _publisher(a, Keys(_burst_fleet(o)).chi(i))
            for o in range(len(ORDERS)) for i in ids}
    expect = n * (n - 1)
    done = threading.Event()
    recv: list[tuple[bytes, int]] = []  # (payload, receive ns); decoded after the burst
    got = [0]  # deliveries (a batch holds several)

    def on_b(sample: Any) -> None:
        now = time.perf_counter_ns()
        data = sample.payload.to_bytes()
        recv.append((data, now))
        got[0] += data.count(b'"kind":"delivery"')
        if got[0] >= expect:
            done.set()

    subs = [b.declare_subscriber(Keys(_burst_fleet(o)).all_vehicles(KeyKind.INBOX), on_b)
            for o in range(len(ORDERS))]
    subs += [b.declare_subscriber(Keys(_burst_fleet(o)).net_event, lambda s: None)
             for o in range(len(ORDERS))]
    res: dict[int, tuple[list[float], list[float]]] = {o: ([], []) for o in range(len(ORDERS))}
    warm = 5
    for k in range(bursts + warm):
        for o in range(len(ORDERS)):
            recv.clear()
            got[0] = 0
            done.clear()
            sent: dict[int, int] = {}
            for i in ids:
                payload = encode_chi(ChiMessage(
                    Transmission(src=i, seq=k, t=float(k), chi=0.5 * i + k)))
                sent[i] = time.perf_counter_ns()
                pubs[(o, i)].put(payload)
            if not done.wait(5.0):
                if k < warm:  # declarations still propagating
                    continue
                raise BenchError(f"burst {k}: {got[0]} of {expect} deliveries arrived")
            if k >= warm:
                lat = [(t - sent[src]) / 1e6 for p, t in recv for src in _srcs(decode_inbox(p))]
                res[o][0].extend(lat)
                res[o][1].append(max(t for _, t in recv) / 1e6 - min(sent.values()) / 1e6)
            if gap:
                time.sleep(gap)  # pacing of the load, not synchronisation
    for s in subs:
        s.undeclare()
    a.close()
    b.close()
    busy = side.close()
    for o, (lat, span) in res.items():
        full = [x for x in busy if x[0] == o and x[1] == n]
        print(f"   {ORDERS[o]}")
        print(f"     per delivery: {fmt_dist(lat)}")
        line = (f"     first chi put -> last delivery of the burst: p50 {pct(span, 50):.2f} ms, "
                f"p99 {pct(span, 99):.2f} ms")
        if full:
            line += (f"; forwarding thread on a whole burst: to its last delivery put p50 "
                     f"{pct([x[2] for x in full], 50):.2f} ms, all puts p50 "
                     f"{pct([x[3] for x in full], 50):.2f} ms ({len(full)} bursts in one batch)")
        print(line)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--vehicles", type=int, default=10)
    ap.add_argument("--topology", default="complete", help="topology family (default complete)")
    ap.add_argument("--duration", type=float, default=60.0, help="simulated s (default 60)")
    ap.add_argument("--speed", type=float, default=1.0, help="realtime pacing (default 1)")
    ap.add_argument("--micro", type=int, default=2000, help="back-to-back pings per variant (B)")
    ap.add_argument("--paced", type=int, default=150, help="paced pings per variant (B)")
    ap.add_argument("--gap", type=float, default=0.05,
                    help="wall s between paced pings and between bursts (default 0.05)")
    ap.add_argument("--nice", action="append", default=[], metavar="ROLE=N",
                    help="experiment: renice the threads of every process of ROLE (shim, "
                         "logger, vehicle) to N once the fleet is alive (repeatable)")
    ap.add_argument("--tdma-slot", type=float, default=None, metavar="S",
                    help="experiment: spread the transmissions with a TDMA frame of slot S")
    ap.add_argument("--bursts", type=int, default=100, help="bursts per order (C)")
    ap.add_argument("--in-process", action="store_true",
                    help="B and C with the router side in this process (default: own process)")
    ap.add_argument("--router-side", type=int, default=None, metavar="PORT",
                    help=argparse.SUPPRESS)
    ap.add_argument("--skip-fleet", action="store_true")
    ap.add_argument("--skip-micro", action="store_true")
    ap.add_argument("--keep", type=Path, default=None, help="keep the run under this directory")
    ap.add_argument("--via-shim", action="store_true",
                    help="A with 'cpf run --via-shim' only (the shim forwards every delivery)")
    ap.add_argument("--compare-via-shim", action="store_true",
                    help="A twice, side by side: direct edges, then --via-shim")
    ap.add_argument("--json", type=Path, default=None, metavar="FILE",
                    help="also write the figures of A (with E's under 'floor') and D as "
                         "JSON to FILE")
    ap.add_argument("--floor", action="store_true",
                    help="E: after A's run with direct edges, the jitter floor of the "
                         "same shape (bench_jitter_floor.py), side by side; complete "
                         "topology, no TDMA")
    ap.add_argument("--keep-up", type=int, default=0, metavar="R",
                    help="D: R runs each of direct edges and --via-shim, alternating, at "
                         "--speed for --duration (e.g. --speed 60 --duration 600 --keep-up 3)")
    args = ap.parse_args(argv)
    if args.floor:
        # the floor is the complete graph's all-at-one-instant pattern, paced as A
        if args.topology != "complete" or args.tdma_slot is not None:
            ap.error("--floor needs --topology complete and no --tdma-slot")
        if not 0.1 <= args.speed <= 200.0:
            ap.error(f"--floor needs --speed in [0.1, 200] (h / speed at least 5 ms), not "
                     f"{args.speed}")
        if args.keep_up or args.skip_fleet or args.via_shim:
            ap.error("--floor runs after A with direct edges: not with --keep-up, "
                     "--skip-fleet or --via-shim (--compare-via-shim: after the first)")
    if args.router_side is not None:
        return router_side_child(args.router_side, args.vehicles)
    print(f"bench_realtime: {time.strftime('%Y-%m-%d %H:%M')}, {os.cpu_count()} cores, "
          f"python {sys.version.split()[0]}, load average {os.getloadavg()[0]:.2f}")
    t0 = time.perf_counter()
    if not args.skip_micro:
        bench_micro(args.micro, args.paced, args.gap, in_process=args.in_process)
        bench_burst(args.vehicles, args.bursts, args.gap, in_process=args.in_process)
    if args.keep_up:
        work = Path(tempfile.mkdtemp(prefix="cpf-bench-keep-"))
        try:
            rows = bench_keep_up(work, args.vehicles, args.duration, args.speed, args.keep_up)
        finally:
            shutil.rmtree(work, ignore_errors=True)
        if args.json is not None:
            args.json.write_text(json.dumps(rows, indent=2) + "\n")
    elif not args.skip_fleet:
        variants = ([False, True] if args.compare_via_shim else [args.via_shim])
        if args.keep is not None:
            args.keep.mkdir(parents=True, exist_ok=True)
            work = args.keep.resolve()
        else:
            work = Path(tempfile.mkdtemp(prefix="cpf-bench-rt-"))
        try:
            results = []
            failed = 0
            for v in variants:
                fig = bench_fleet_realtime(work, args.vehicles, args.duration, args.speed,
                                           args.topology, parse_nice(args.nice),
                                           args.tdma_slot, via_shim=v)
                if args.floor and not v:  # (after the direct edges' run: the fleet's own)
                    fig["floor"] = bench_floor(args.vehicles, args.duration, args.speed,
                                               fig["jitter_p99_ms"])
                    failed += sum("error" in f for f in fig["floor"].values())
                results.append(fig)
        finally:
            if args.keep is None:
                shutil.rmtree(work, ignore_errors=True)
        if args.json is not None:
            args.json.write_text(json.dumps(results, indent=2) + "\n")
        if failed:
            print(f"bench_realtime: {failed} floor run(s) failed (see E above)",
                  file=sys.stderr)
            return 1
    print(f"bench_realtime: done in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except BenchError as exc:
        print(f"bench_realtime: error: {exc}", file=sys.stderr)
        sys.exit(1)
