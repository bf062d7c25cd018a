"""The floor of the transmission jitter: the fleet's wake-and-put without the fleet.

Usage::

    python benchmarks/bench_jitter_floor.py [--vehicles 10] [--instants 60] [--period 1]
                                            [--rx callback|fifo|none] [--repeats 1]
                                            [--json FILE]

``bench_realtime.py`` measures the jitter of a real fleet's transmissions (``cpf run``,
10 vehicles on a complete graph, h = 1 s): wall_ns of a chi minus its instant.  This
script measures what no change to ``cpf`` can go below on the same machine: ``n`` bare
processes (the interpreter, ``zenoh`` and nothing of ``cpf`` at the instant) that do
only what a vehicle must do at its instant, with the fleet's traffic around them:

* a router session in this process (as the shim's), whose own subscriber on every chi
  and every telemetry key only takes the time (the shim's and its router's receipt);
* a client process subscribed to all of them (the logger's receipt, nothing written);
* ``n`` client processes ("senders"), each with a BLOCK/RELIABLE publisher on its chi
  key and one on its telemetry key (as :class:`cpf.agents.process.Outputs`), subscribed
  to the chi of the ``n - 1`` others (the complete graph's direct edges).  Each waits for
  its instants ``wall0 + k * period`` the way a vehicle does (``SimpleQueue.get`` with a
  timeout, the timer slack cut to 1 us; a first wake ``--prewake`` before, where it may
  use ``--work`` of CPU as a vehicle integrates its last step then), then stamps
  ``time.time_ns()`` into a chi-sized payload, puts it, and puts a telemetry-sized
  payload.

Jitter = stamp - (wall0 + k * period), the definition of ``bench_realtime.py``.  The
receivers' callbacks are chosen by ``--rx``: ``callback`` (a Python callback that copies
the payload and takes the time, as a vehicle's direct edge does), ``fifo`` (Zenoh's own
FIFO channel, drained by nobody until the end: no Python at receipt), ``none`` (no
subscriptions between senders: the puts alone), ``wake`` (not even the puts: the
wakes alone).

Synchronisation is on readiness: every sender declares a liveliness token once its
subscriptions are declared; this process starts the run (puts ``wall0``) once it sees
all of them, and each sender answers its result on a query.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

#: Payload sizes (bytes) of a 10-vehicle complete graph's chi (with its wall stamp) and
#: telemetry, as measured on a trace of ``bench_realtime.py`` (see BENCHMARKS.md).
CHI_BYTES = 330
STATE_BYTES = 640
PREFIX = "floor"
#: The first instant comes this long after the start message (s): every sender has it.
LEAD_S = 0.5
#: How long a process waits for messages still on their way, or for the end (s).
RECEIPT_WAIT_S = 30.0


def _scouting_off() -> dict[str, Any]:
    return {"delay": 0, "multicast": {"enabled": False}, "gossip": {"enabled": False}}


def router_cfg(port: int) -> Any:
    import zenoh

    return zenoh.Config.from_json5(json.dumps({
        "mode": "router", "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
        "connect": {"endpoints": []}, "scouting": _scouting_off(),
        "transport": {"shared_memory": {"enabled": False}}}))


def client_cfg(port: int) -> Any:
    import zenoh

    return zenoh.Config.from_json5(json.dumps({
        "mode": "client", "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
        "listen": {"endpoints": []}, "scouting": _scouting_off(),
        "transport": {"shared_memory": {"enabled": False}}}))


def cut_timer_slack() -> bool:
    """As the vehicle does (cpf.agents.process.cut_timer_slack): 1 us of slack."""
    if not sys.platform.startswith("linux"):
        return False
    import ctypes

    return ctypes.CDLL(None, use_errno=True).prctl(29, 1_000, 0, 0, 0) == 0  # PR_SET_TIMERSLACK


# ----------------------------------------------------------------------------- children
def burn(cpu_s: float) -> None:
    """Use ``cpu_s`` of this thread's CPU (s): the work a vehicle does off its instant."""
    end = time.thread_time() + cpu_s
    while time.thread_time() < end:
        pass


def sender(port: int, vid: int, n: int, instants: int, period: float, rx: str,
           prewake: float, work: float) -> int:
    """One sender: wait for the start, then ``instants`` wake-stamp-put rounds, each
    with a first wake ``prewake`` s before the instant (as a vehicle's, which integrates
    its last step dt then), where it uses ``work`` s of CPU."""
    import zenoh

    cut_timer_slack()
    starts: queue.SimpleQueue[float] = queue.SimpleQueue()
    wake: queue.SimpleQueue[None] = queue.SimpleQueue()  # never filled: the timed wait
    got: list[tuple[str, bytes, float]] = []
    expected = 0 if rx in ("none", "wake") else (n - 1) * instants
    all_in = threading.Event()  # every chi of the others received (callback)
    jitter_ns: list[int] = []

    def on_chi(sample: Any) -> None:
        got.append((str(sample.key_expr), sample.payload.to_bytes(), time.time()))
        if len(got) >= expected:
            all_in.set()

    drained = [0]
    with zenoh.open(client_cfg(port)) as s:
        chi_pub, state_pub = (
            s.declare_publisher(f"{PREFIX}/{vid}/{kind}",
                                congestion_control=zenoh.CongestionControl.BLOCK,
                                reliability=zenoh.Reliability.RELIABLE)
            for kind in ("chi", "state"))
        subs: list[Any] = []
        for j in range(n):
            if j == vid or rx in ("none", "wake"):
                continue
            if rx == "callback":
                subs.append(s.declare_subscriber(f"{PREFIX}/{j}/chi", on_chi))
            else:
                subs.append(s.declare_subscriber(
                    f"{PREFIX}/{j}/chi", zenoh.handlers.FifoChannel(4 * instants + 16)))
        start_sub = s.declare_subscriber(
            f"{PREFIX}/start", lambda smp: starts.put(float(smp.payload.to_string())))
        token = s.liveliness().declare_token(f"{PREFIX}/alive/{vid}")
        wall0 = starts.get(timeout=60.0)
        cpu0 = time.process_time()
        chi_pad = b"x" * (CHI_BYTES - 40)
        state = b"y" * STATE_BYTES
        for k in range(1, instants + 1):
            at = wall0 + LEAD_S + (k - 1) * period
            for until in (at - prewake, at):
                while (left := until - time.time()) > 0:
                    try:
                        wake.get(timeout=left)
                    except queue.Empty:
                        pass
                if work and until < at:
                    burn(work)
            stamp = time.time_ns()
            if rx != "wake":
                chi_pub.put(b'{"pad":"%b","wall_ns":%d}' % (chi_pad, stamp))
                state_pub.put(state)
            jitter_ns.append(stamp - round(at * 1e9))
        # what the others sent last may still be on its way: wait for all of it (a
        # loss shows as a short count; the parent's own deadline bounds the fifo's wait)
        if rx == "callback" and expected:
            all_in.wait(timeout=RECEIPT_WAIT_S)
        elif rx == "fifo":
            for sub in subs:
                for _ in range(instants):
                    sub.recv()
                    drained[0] += 1
        result = json.dumps({"vid": vid, "jitter_ns": jitter_ns,
                             "received": len(got) + drained[0],
                             "cpu_s": time.process_time() - cpu0})
        result_q = s.declare_queryable(f"{PREFIX}/{vid}/result",
                                       lambda query: query.reply(query.key_expr, result))
        finished = threading.Event()
        end_sub = s.declare_subscriber(f"{PREFIX}/end", lambda _smp: finished.set())
        token2 = s.liveliness().declare_token(f"{PREFIX}/finished/{vid}")
        finished.wait(timeout=120.0)
        decl: list[Any] = [token2, end_sub, token, result_q, start_sub, *subs, chi_pub,
                           state_pub]
        for d in decl:
            d.undeclare()
    return 0


def listener(port: int, expected: int) -> int:
    """The logger's receipt: a subscriber on everything, its callback takes the time;
    it says it is finished once it has ``expected`` messages (or after RECEIPT_WAIT_S
    without them: the parent then finds the count short)."""
    import zenoh

    count = [0]
    finished = threading.Event()
    all_in = threading.Event()

    def on_any(sample: Any) -> None:
        _ = sample.payload.to_bytes(), time.time()
        count[0] += 1
        if count[0] >= expected:
            all_in.set()

    with zenoh.open(client_cfg(port)) as s:
        sub = s.declare_subscriber(f"{PREFIX}/*/chi", on_any)
        sub2 = s.declare_subscriber(f"{PREFIX}/*/state", on_any)
        end_sub = s.declare_subscriber(f"{PREFIX}/end", lambda _smp: finished.set())
        token = s.liveliness().declare_token(f"{PREFIX}/alive/listener")
        cpu0 = time.process_time()  # (idle until the start)
        if expected:
            all_in.wait()  # (the parent's deadline bounds this: it kills what is late)
        cpu = time.process_time() - cpu0
        token2 = s.liveliness().declare_token(f"{PREFIX}/finished/listener")
        finished.wait(timeout=RECEIPT_WAIT_S)
        for d in (token2, token, end_sub, sub, sub2):
            d.undeclare()
    print(json.dumps({"listener": count[0], "cpu_s": cpu}), flush=True)
    return 0


# ------------------------------------------------------------------------------- parent
class FloorError(Exception):
    """The floor's run could not complete (a process not ready, failed or silent)."""


@dataclass(frozen=True)
class FloorRun:
    jitter_ms: list[float]
    by_rank_p50_ms: list[float]  # p50 of the k-th sender to stamp at the same instant
    by_rank_p99_ms: list[float]
    received: int  # chi the senders received from each other (callback and fifo)
    cpu_s: float  # CPU of all its processes from the start to the last receipt, s
    span_s: float  # wall time of the instants (their number times the period), s

    def figures(self, period: float) -> dict[str, Any]:
        """Its figures for ``--json`` (ms); ``late_over_period``: stamps more than one
        period after their instant."""
        return {"p50_ms": pct(self.jitter_ms, 50), "p90_ms": pct(self.jitter_ms, 90),
                "p99_ms": pct(self.jitter_ms, 99), "max_ms": max(self.jitter_ms),
                "late_over_period": sum(1 for j in self.jitter_ms if j > period * 1e3),
                "by_rank_p50_ms": self.by_rank_p50_ms,
                "by_rank_p99_ms": self.by_rank_p99_ms, "received": self.received,
                "cpu_s": self.cpu_s, "cores": self.cpu_s / self.span_s}


def free_port() -> int:
    import socket

    with socket.socket() as sk:
        sk.bind(("127.0.0.1", 0))
        return int(sk.getsockname()[1])


def pct(xs: Sequence[float], q: float) -> float:
    import numpy as np

    return float(np.percentile(np.asarray(xs, dtype=float), q))


def run_floor(n: int, instants: int, period: float, rx: str, prewake: float,
              work: float = 0.0) -> FloorRun:
    import zenoh

    port = free_port()
    alive: set[str] = set()
    finished: set[str] = set()
    cond = threading.Condition()

    def on_token(sample: Any) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            key = str(sample.key_expr)
            with cond:
                (finished if "/finished/" in key else alive).add(key)
                cond.notify_all()

    receipts = [0]
    puts = 0 if rx == "wake" else 2 * n * instants

    def on_any(sample: Any) -> None:  # the shim's receipt (in the router's process)
        _ = sample.payload.to_bytes(), time.time()
        with cond:
            receipts[0] += 1
            if receipts[0] >= puts:
                cond.notify_all()

    me = [sys.executable, "-S", str(Path(__file__).resolve())]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
    procs: list[subprocess.Popen[bytes]] = []
    with zenoh.open(router_cfg(port)) as s:
        watch = s.liveliness().declare_subscriber(f"{PREFIX}/**", on_token, history=True)
        subs = [s.declare_subscriber(f"{PREFIX}/*/chi", on_any),
                s.declare_subscriber(f"{PREFIX}/*/state", on_any)]
        try:
            procs.append(subprocess.Popen([*me, "--listener", str(port), str(puts)],
                                          env=env, stdout=subprocess.PIPE))
            for vid in range(n):
                procs.append(subprocess.Popen(
                    [*me, "--sender", str(port), str(vid), str(n), str(instants),
                     repr(period), rx, repr(prewake), repr(work)], env=env))
            with cond:
                if not cond.wait_for(lambda: len(alive) == n + 1, timeout=60.0):
                    raise FloorError(f"only {len(alive)} of {n + 1} "
                                     "processes ready within 60 s")
            own0 = time.process_time()
            s.put(f"{PREFIX}/start", repr(time.time()))
            with cond:
                if not cond.wait_for(lambda: len(finished) == n + 1 and receipts[0] >= puts,
                                     timeout=LEAD_S + instants * period + 60.0):
                    raise FloorError(f"only {len(finished)} of {n + 1} processes finished "
                                     f"and the router's subscriber got {receipts[0]} of "
                                     f"{puts} messages in time")
            own = time.process_time() - own0
            results = []
            for vid in range(n):
                replies = list(s.get(f"{PREFIX}/{vid}/result", timeout=10.0))
                if not replies or replies[0].ok is None:
                    raise FloorError(f"sender {vid} gave no result")
                results.append(json.loads(replies[0].ok.payload.to_string()))
            s.put(f"{PREFIX}/end", b"")
            out, _ = procs[0].communicate(timeout=30.0)
            said = json.loads(out.decode().strip().splitlines()[-1])
            heard = said["listener"]
            for p in procs[1:]:
                if p.wait(timeout=30.0) != 0:
                    raise FloorError(f"a sender exited {p.returncode}")
        finally:
            for p in procs:
                if p.poll() is None:
                    p.kill()
                    p.wait()
            for d in (*subs, watch):
                d.undeclare()
    # nothing lost: every put reached the router's subscriber and the listener, and with
    # subscriptions between senders, every other sender
    received = sum(int(r["received"]) for r in results)
    between = n * (n - 1) * instants if rx in ("callback", "fifo") else 0
    if (receipts[0], heard, received) != (puts, puts, between):
        raise FloorError(f"lost messages: the router's subscriber got {receipts[0]}, the "
                         f"listener {heard} of {puts}; the senders {received} of {between}")
    jit = [j / 1e6 for r in results for j in r["jitter_ns"]]
    per_k = list(zip(*(r["jitter_ns"] for r in results), strict=True))
    ranks: list[list[float]] = [[] for _ in range(n)]
    for js in per_k:
        for rank, j in enumerate(sorted(js)):
            ranks[rank].append(j / 1e6)
    cpu = own + float(said["cpu_s"]) + sum(float(r["cpu_s"]) for r in results)
    return FloorRun(jit, [pct(r, 50) for r in ranks], [pct(r, 99) for r in ranks], received,
                    cpu, instants * period)


def describe(rx: str, fig: dict[str, Any]) -> str:
    """One line of a floor run's figures."""
    return (f"rx {rx:8s} jitter p50 {fig['p50_ms']:6.3f}  p90 {fig['p90_ms']:6.3f}  p99 "
            f"{fig['p99_ms']:6.3f}  max {fig['max_ms']:7.3f} ms; over one period: "
            f"{fig['late_over_period']}; {fig['cores']:.2f} cores; p99 by rank: "
            + " ".join(f"{x:.2f}" for x in fig["by_rank_p99_ms"]))


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=__doc__.split("\n\n", 1)[1])
    ap.add_argument("--vehicles", type=int, default=10, help="senders (default 10)")
    ap.add_argument("--instants", type=int, default=60, help="instants (default 60)")
    ap.add_argument("--period", type=float, default=1.0,
                    help="wall s between instants (default 1: h = 1 s at speed 1)")
    ap.add_argument("--rx", choices=("callback", "fifo", "none", "wake"), action="append",
                    default=None, help="receivers' handling; repeat to compare "
                    "(default: callback)")
    ap.add_argument("--prewake", type=float, default=0.05, metavar="S",
                    help="first wake this long before each instant (default 0.05 s: a "
                    "vehicle's last step dt in bench_realtime's scenario)")
    ap.add_argument("--work", type=float, default=0.0, metavar="S",
                    help="CPU each sender uses at its first wake, per instant (default 0; "
                    "a vehicle's step and outputs: see BENCHMARKS.md)")
    ap.add_argument("--repeats", type=int, default=1, help="runs per --rx (alternating)")
    ap.add_argument("--json", type=Path, default=None, metavar="FILE")
    args = ap.parse_args(argv)
    if not 2 <= args.vehicles <= 100:
        ap.error(f"--vehicles {args.vehicles} must lie in [2, 100]")
    if not 1 <= args.instants <= 100_000:
        ap.error(f"--instants {args.instants} must lie in [1, 100000]")
    if not 0.005 <= args.period <= 10.0:
        ap.error(f"--period {args.period} must lie in [0.005, 10] s")
    if not 0.0 <= args.prewake < args.period:
        ap.error(f"--prewake {args.prewake} must lie in [0, --period)")
    if not 0.0 <= args.work < args.prewake or (args.work and not args.prewake):
        ap.error(f"--work {args.work} must lie in [0, --prewake)")
    if not 1 <= args.repeats <= 100:
        ap.error(f"--repeats {args.repeats} must lie in [1, 100]")
    variants = args.rx or ["callback"]
    print(f"bench_jitter_floor: {time.strftime('%Y-%m-%d %H:%M')}, {os.cpu_count()} cores, "
          f"load average {os.getloadavg()[0]:.2f}; {args.vehicles} senders, "
          f"{args.instants} instants {args.period:g} s apart", flush=True)
    figures: dict[str, list[dict[str, Any]]] = {v: [] for v in variants}
    for rep in range(args.repeats):
        for rx in variants:
            fig = run_floor(args.vehicles, args.instants, args.period, rx, args.prewake,
                            args.work).figures(args.period)
            figures[rx].append(fig)
            print(f"  [{rep + 1}] {describe(rx, fig)}", flush=True)
    if args.json is not None:
        args.json.write_text(json.dumps({"vehicles": args.vehicles, "instants": args.instants,
                                         "period": args.period, "runs": figures}, indent=1))
    return 0


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--sender":
        p, v, nn, k, per, mode, pre, wk = sys.argv[2:10]
        sys.exit(sender(int(p), int(v), int(nn), int(k), float(per), mode, float(pre),
                        float(wk)))
    if len(sys.argv) > 1 and sys.argv[1] == "--listener":
        sys.exit(listener(int(sys.argv[2]), int(sys.argv[3])))
    try:
        sys.exit(main())
    except FloorError as exc:
        print(f"bench_jitter_floor: error: {exc}", file=sys.stderr)
        sys.exit(1)
