"""The floor of the transmission jitter: the fleet's wake-and-put without the fleet.

Usage::

    python benchmarks/bench_jitter_floor.py [--vehicles 10] [--instants 60] [--period 1]
                                            [--rx callback|fifo|none|wake ...]
                                            [--prewake 0.05] [--work 0] [--poll 0.1]
                                            [--heartbeat 0.5] [--repeats 1] [--json FILE]

``bench_realtime.py`` measures the jitter of a real fleet's transmissions (``cpf run``,
10 vehicles on a complete graph, h = 1 s): wall_ns of a chi minus its instant.  This
script measures the same for ``n`` bare processes (the interpreter with ``-S`` and
``zenoh``; nothing of ``cpf``) that only do what a vehicle must do around its instant,
with the fleet's traffic around them.  Their sessions take the fleet's own
configurations (:mod:`cpf.network.zenoh_config`, without credentials and ACL), built
in this process and passed to the children as JSON:

* a router session in this process (as the shim's), whose own subscriber on every chi,
  telemetry and heartbeat key only takes the time (the shim's and its router's receipt);
* a client process subscribed to every chi and telemetry key (the logger's receipt,
  nothing written);
* ``n`` client processes ("senders"), each with a BLOCK/RELIABLE publisher on its chi
  key and one on its telemetry key (as :class:`cpf.agents.process.Outputs`), a thread
  that puts a heartbeat every ``--heartbeat`` s (DROP, express: as the vehicle's), and
  subscribed to the chi of the ``n - 1`` others (the complete graph's direct edges).
  Each waits for its instants ``wall0 + k * period`` as a vehicle's loop does: timed
  ``SimpleQueue.get`` waits of at most ``--poll`` s each (a vehicle's POLL_S), the
  timer slack cut to 1 us, and a first wake ``--prewake`` s before the instant, where it
  may use ``--work`` s of CPU (as a vehicle integrates and prepares its outputs then).
  At the instant it stamps ``time.time_ns()`` into a chi-sized payload, puts it, and
  puts a telemetry-sized payload.

Jitter = stamp - (wall0 + k * period), the definition of ``bench_realtime.py``.  What
the senders do with the others' chi is chosen by ``--rx``:

* ``callback``: a Python callback copies the payload and takes the time, as a
  vehicle's direct edge does;
* ``fifo``: Zenoh's own FIFO channel, drained after the last instant (no Python at
  receipt);
* ``none``: no subscriptions between senders (the puts alone);
* ``wake``: no subscriptions and no puts (the wakes alone, with the heartbeats).

Every message is accounted: a run in which any chi or telemetry did not reach the
router's subscriber, the listener and (``callback``, ``fifo``) every other sender
exactly once fails.  Synchronisation is on readiness: every process declares a
liveliness token once its subscriptions are declared, the start (``wall0``) is put once
all tokens are seen, and each process says it is finished with another token.  A
process that exits early ends the run at once with its name and exit status.
"""

from __future__ import annotations

import argparse
import enum
import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

#: Payload sizes (bytes) of a 10-vehicle complete graph's chi (with its wall stamp) and
#: telemetry, as measured on a trace of ``bench_realtime.py``.
CHI_BYTES = 330
STATE_BYTES = 640
HEARTBEAT_BYTES = 90
PREFIX = "floor"
#: The first instant comes this long after the start message (s).  A sender that gets
#: the start later is late at its first instant, and that shows in the jitter.
LEAD_S = 0.5
#: How long a process waits for the start, for messages still on their way after the
#: last instant, or for the end (s); the parent's own waits are bounded likewise.
START_WAIT_S = 60.0
RECEIPT_WAIT_S = 30.0
#: A vehicle's defaults (cpf.agents.process.POLL_S, cpf.messages.HEARTBEAT_PERIOD_S,
#: cpf.agents.process.TIMER_SLACK_NS), written here so that the children import nothing
#: of cpf; a test checks they agree.
POLL_S = 0.1
HEARTBEAT_S = 0.5
TIMER_SLACK_NS = 1_000


class Rx(enum.Enum):
    """What a sender does with the other senders' chi (see the module's docstring)."""

    CALLBACK = "callback"
    FIFO = "fifo"
    NONE = "none"
    WAKE = "wake"

    @property
    def subscribes(self) -> bool:
        return self in (Rx.CALLBACK, Rx.FIFO)


class FloorError(Exception):
    """The floor's run could not complete (a process not ready, failed, silent, or a
    message lost)."""


@dataclass(frozen=True)
class SenderSpec:
    """What one sender does (passed to its process as JSON)."""

    config: str  # its Zenoh session's JSON5 (the fleet's client configuration)
    vid: int
    n: int
    instants: int
    period: float  # wall s between instants
    rx: str  # an Rx value
    prewake: float  # wall s before each instant of the first wake (0: none)
    work: float  # CPU s used at the first wake
    poll: float  # longest single wait, s
    heartbeat: float  # wall s between heartbeats (0: none)
    receipt_wait: float  # wall s to wait for the last receipts, and for the end (x3)


def _prctl(option: int, arg: int) -> bool:
    if not sys.platform.startswith("linux"):
        return False
    import ctypes

    return bool(ctypes.CDLL(None, use_errno=True).prctl(option, arg, 0, 0, 0) == 0)


def child_setup() -> bool:
    """A child's first step: it dies with its parent (PR_SET_PDEATHSIG, SIGKILL), and its
    timer slack is cut to 1 us as a vehicle's (cpf.agents.process.cut_timer_slack);
    whether the slack was cut."""
    _prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    return _prctl(29, TIMER_SLACK_NS)  # PR_SET_TIMERSLACK


class Counter:
    """A count that Zenoh callbacks raise (possibly from several threads) and that sets
    ``full`` once it reaches ``target``."""

    def __init__(self, target: int) -> None:
        self._lock = threading.Lock()
        self.value = 0
        self.target = target
        self.full = threading.Event()
        if target <= 0:
            self.full.set()

    def add(self, k: int = 1) -> None:
        with self._lock:  # (no put under it: only the count)
            self.value += k
            if self.value >= self.target:
                self.full.set()


# ----------------------------------------------------------------------------- children
def burn(cpu_s: float) -> None:
    """Use ``cpu_s`` of this thread's CPU (s): the work a vehicle does off its instant."""
    end = time.thread_time() + cpu_s
    while time.thread_time() < end:
        pass


def wait_until(wall: float, wake: queue.SimpleQueue[None], poll: float) -> None:
    """Wait until the wall clock reads ``wall`` (s) as a vehicle's loop does: timed waits
    on a queue nobody fills, none longer than ``poll``."""
    while (left := wall - time.time()) > 0:
        try:
            wake.get(timeout=min(poll, left))
        except queue.Empty:
            pass


def sender(spec: SenderSpec) -> int:
    """One sender: wait for the start, then ``instants`` wake-stamp-put rounds."""
    import zenoh

    slack_cut = child_setup()
    rx = Rx(spec.rx)
    starts: queue.SimpleQueue[float] = queue.SimpleQueue()
    wake: queue.SimpleQueue[None] = queue.SimpleQueue()  # never filled: the timed waits
    expected = (spec.n - 1) * spec.instants if rx.subscribes else 0
    got = Counter(expected)
    jitter_ns: list[int] = []
    done = threading.Event()

    def on_chi(sample: Any) -> None:  # a vehicle's direct edge: copy, time, count
        _ = sample.payload.to_bytes(), time.time()
        got.add()

    with zenoh.open(zenoh.Config.from_json5(spec.config)) as s:
        chi_pub, state_pub = (
            s.declare_publisher(f"{PREFIX}/{spec.vid}/{kind}",
                                congestion_control=zenoh.CongestionControl.BLOCK,
                                reliability=zenoh.Reliability.RELIABLE)
            for kind in ("chi", "state"))
        hb_pub = s.declare_publisher(f"{PREFIX}/{spec.vid}/hb",
                                     congestion_control=zenoh.CongestionControl.DROP,
                                     express=True)
        subs: list[Any] = []
        for j in range(spec.n):
            if j == spec.vid or not rx.subscribes:
                continue
            subs.append(s.declare_subscriber(
                f"{PREFIX}/{j}/chi",
                on_chi if rx is Rx.CALLBACK else zenoh.handlers.FifoChannel(
                    spec.instants + 16)))
        start_sub = s.declare_subscriber(
            f"{PREFIX}/start", lambda smp: starts.put(float(smp.payload.to_string())))

        def heartbeats() -> None:
            pad = b"h" * HEARTBEAT_BYTES
            while not done.wait(spec.heartbeat):  # a period, not a synchronisation
                hb_pub.put(pad)

        beat = threading.Thread(target=heartbeats, daemon=True)
        if spec.heartbeat > 0:
            beat.start()
        token = s.liveliness().declare_token(f"{PREFIX}/alive/{spec.vid}")
        wall0 = starts.get(timeout=START_WAIT_S)
        cpu0 = time.process_time()
        chi_pad = b"x" * (CHI_BYTES - 40)
        state = b"y" * STATE_BYTES
        for k in range(spec.instants):
            at = wall0 + LEAD_S + k * spec.period
            if spec.prewake > 0:
                wait_until(at - spec.prewake, wake, spec.poll)
                burn(spec.work)
            wait_until(at, wake, spec.poll)
            stamp = time.time_ns()
            if rx is not Rx.WAKE:
                chi_pub.put(b'{"pad":"%b","wall_ns":%d}' % (chi_pad, stamp))
                state_pub.put(state)
            jitter_ns.append(stamp - round(at * 1e9))
        # what the others sent last may still be on its way: wait for all of it, a
        # bounded time (a loss then shows as a short count)
        if rx is Rx.FIFO:
            def drain() -> None:
                for sub in subs:
                    for _ in range(spec.instants):
                        sub.recv()
                        got.add()

            threading.Thread(target=drain, daemon=True).start()
        got.full.wait(timeout=spec.receipt_wait)
        extra = 0
        if rx is Rx.FIFO and got.full.is_set():  # anything beyond the expected count
            extra = sum(1 for sub in subs for _ in iter(sub.try_recv, None))
        result = json.dumps({"vid": spec.vid, "jitter_ns": jitter_ns,
                             "received": got.value + extra, "slack_cut": slack_cut,
                             "cpu_s": time.process_time() - cpu0})
        result_q = s.declare_queryable(f"{PREFIX}/{spec.vid}/result",
                                       lambda query: query.reply(query.key_expr, result))
        finished = threading.Event()
        end_sub = s.declare_subscriber(f"{PREFIX}/end", lambda _smp: finished.set())
        token2 = s.liveliness().declare_token(f"{PREFIX}/finished/{spec.vid}")
        # (the others may each wait spec.receipt_wait for their last receipts first)
        finished.wait(timeout=3 * spec.receipt_wait)
        done.set()
        if beat.is_alive():
            beat.join()
        decl: list[Any] = [token2, end_sub, token, result_q, start_sub, *subs, chi_pub,
                           state_pub, hb_pub]
        for d in decl:
            d.undeclare()
    return 0


def listener(config: str, expected: int, give_up_s: float, receipt_wait: float) -> int:
    """The logger's receipt: a subscriber on every chi and telemetry key, its callback
    takes the time; finished once it has ``expected`` messages or ``give_up_s`` after
    the start could have come (the parent then finds the count short); it ends at the
    parent's end, or that long again without it.  Prints its count and CPU."""
    import zenoh

    child_setup()
    count = Counter(expected)
    finished = threading.Event()

    def on_any(sample: Any) -> None:
        _ = sample.payload.to_bytes(), time.time()
        count.add()

    with zenoh.open(zenoh.Config.from_json5(config)) as s:
        subs = [s.declare_subscriber(f"{PREFIX}/*/{kind}", on_any)
                for kind in ("chi", "state")]
        end_sub = s.declare_subscriber(f"{PREFIX}/end", lambda _smp: finished.set())
        token = s.liveliness().declare_token(f"{PREFIX}/alive/listener")
        cpu0 = time.process_time()  # (idle until the start)
        count.full.wait(timeout=START_WAIT_S + give_up_s)
        cpu = time.process_time() - cpu0
        token2 = s.liveliness().declare_token(f"{PREFIX}/finished/listener")
        # (with nothing to hear, finished before the run: the end comes after it)
        finished.wait(timeout=START_WAIT_S + give_up_s + 3 * receipt_wait)
        decl: list[Any] = [token2, token, end_sub, *subs]
        for d in decl:
            d.undeclare()
    print(json.dumps({"listener": count.value, "cpu_s": cpu}), flush=True)
    return 0


# ------------------------------------------------------------------------------- parent
@dataclass(frozen=True)
class FloorRun:
    jitter_ms: list[float]
    by_rank_p50_ms: list[float]  # p50 of the k-th sender to stamp at the same instant
    by_rank_p99_ms: list[float]
    received: int  # chi the senders received from each other (callback and fifo)
    cpu_s: float  # CPU of all its processes from the start to the last receipt, s
    span_s: float  # wall time of the instants (their number times the period), s
    slack_cut: bool  # every sender's timer slack was cut to 1 us

    def figures(self, period: float) -> dict[str, Any]:
        """Its figures for ``--json`` (ms); ``late_over_period``: stamps more than one
        period after their instant; ``cores``: CPU over the instants' wall time."""
        return {"p50_ms": pct(self.jitter_ms, 50), "p90_ms": pct(self.jitter_ms, 90),
                "p99_ms": pct(self.jitter_ms, 99), "max_ms": max(self.jitter_ms),
                "late_over_period": sum(1 for j in self.jitter_ms if j > period * 1e3),
                "by_rank_p50_ms": self.by_rank_p50_ms,
                "by_rank_p99_ms": self.by_rank_p99_ms, "received": self.received,
                "cpu_s": self.cpu_s, "cores": self.cpu_s / self.span_s,
                "slack_cut": self.slack_cut}


def pct(xs: Sequence[float], q: float) -> float:
    import numpy as np

    return float(np.percentile(np.asarray(xs, dtype=float), q))


def run_floor(n: int, instants: int, period: float, rx: Rx, prewake: float,
              work: float = 0.0, *, poll: float = POLL_S, heartbeat: float = HEARTBEAT_S,
              python: str = sys.executable, receipt_wait: float = RECEIPT_WAIT_S
              ) -> FloorRun:
    """One floor run of ``n`` senders (see the module's docstring); ``python``: the
    interpreter of its processes; ``receipt_wait``: how long each waits for messages
    still on their way after the last instant (s)."""
    import zenoh

    from cpf.network.zenoh_config import (
        client_config_dict,
        free_tcp_port,
        router_config_dict,
    )

    # the fleet's own configurations (no ACL, no credentials); the children get the JSON
    port = free_tcp_port()
    client = json.dumps(client_config_dict(port, user=None, password=None))
    alive: set[str] = set()
    finished: set[str] = set()
    exited: dict[str, int] = {}
    cond = threading.Condition()
    puts = 0 if rx is Rx.WAKE else 2 * n * instants
    receipts = Counter(puts)
    give_up_s = LEAD_S + instants * period + receipt_wait

    def on_token(sample: Any) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            key = str(sample.key_expr)
            with cond:
                (finished if "/finished/" in key else alive).add(key)
                cond.notify_all()

    def on_any(sample: Any) -> None:  # the shim's receipt (in the router's process)
        _ = sample.payload.to_bytes(), time.time()
        if not str(sample.key_expr).endswith("/hb"):  # (heartbeats may be dropped)
            receipts.add()

    def reap(name: str, p: subprocess.Popen[bytes]) -> None:
        rc = p.wait()
        with cond:
            exited[name] = rc
            cond.notify_all()

    def wait_for(what: str, ready: Any, timeout: float) -> None:
        """Wait until ``ready()``; FloorError when a process exits first or on timeout."""
        with cond:
            if not cond.wait_for(lambda: ready() or bool(exited), timeout=timeout):
                raise FloorError(f"{what}: not within {timeout:g} s")
            if exited:
                name, rc = next(iter(exited.items()))
                raise FloorError(f"{what}: {name} exited with status {rc} first")

    me = [python, "-S", str(Path(__file__).resolve())]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
    procs: dict[str, subprocess.Popen[bytes]] = {}
    router = router_config_dict(port, credentials_file=None, acl=None)
    with zenoh.open(zenoh.Config.from_json5(json.dumps(router))) as s:
        watch = s.liveliness().declare_subscriber(f"{PREFIX}/**", on_token, history=True)
        subs = [s.declare_subscriber(f"{PREFIX}/*/{kind}", on_any)
                for kind in ("chi", "state", "hb")]
        try:
            procs["listener"] = subprocess.Popen(
                [*me, "--listener", client, str(puts), repr(give_up_s),
                 repr(receipt_wait)], env=env,
                stdout=subprocess.PIPE)
            for vid in range(n):
                spec = SenderSpec(client, vid, n, instants, period, rx.value, prewake, work,
                                  poll, heartbeat, receipt_wait)
                procs[f"sender {vid}"] = subprocess.Popen(
                    [*me, "--sender", json.dumps(asdict(spec))], env=env)
            for name, p in procs.items():
                threading.Thread(target=reap, args=(name, p), daemon=True).start()
            wait_for(f"{n + 1} processes ready", lambda: len(alive) == n + 1, START_WAIT_S)
            own0 = time.process_time()
            s.put(f"{PREFIX}/start", repr(time.time()))
            wait_for(f"{n + 1} processes finished and {puts} messages at the router",
                     lambda: len(finished) == n + 1 and receipts.full.is_set(),
                     give_up_s + receipt_wait)
            own = time.process_time() - own0
            results = []
            for vid in range(n):
                replies = list(s.get(f"{PREFIX}/{vid}/result", timeout=RECEIPT_WAIT_S))
                if not replies or replies[0].ok is None:
                    raise FloorError(f"sender {vid} gave no result")
                results.append(json.loads(replies[0].ok.payload.to_string()))
            s.put(f"{PREFIX}/end", b"")
            with cond:
                if not cond.wait_for(lambda: len(exited) == len(procs),
                                     timeout=RECEIPT_WAIT_S):
                    raise FloorError("not every process ended after the end: "
                                     f"{sorted(set(procs) - set(exited))} still running")
            failed = {name: rc for name, rc in exited.items() if rc != 0}
            if failed:
                raise FloorError(f"processes failed: {failed}")
            out = procs["listener"].stdout.read() if procs["listener"].stdout else b""
            lines = out.decode(errors="replace").strip().splitlines()
            if not lines:
                raise FloorError("the listener printed no count")
            said = json.loads(lines[-1])
        finally:
            for p in procs.values():
                if p.poll() is None:
                    p.kill()
                    p.wait()
            for d in (*subs, watch):
                d.undeclare()
    # nothing lost: every put reached the router's subscriber and the listener exactly
    # once, and with subscriptions between senders, every other sender
    received = sum(int(r["received"]) for r in results)
    between = n * (n - 1) * instants if rx.subscribes else 0
    heard = int(said["listener"])
    if (receipts.value, heard, received) != (puts, puts, between):
        raise FloorError(f"messages lost or repeated: the router's subscriber got "
                         f"{receipts.value}, the listener {heard} of {puts}; the senders "
                         f"{received} of {between}")
    jit = [j / 1e6 for r in results for j in r["jitter_ns"]]
    per_k = list(zip(*(r["jitter_ns"] for r in results), strict=True))
    ranks: list[list[float]] = [[] for _ in range(n)]
    for js in per_k:
        for rank, j in enumerate(sorted(js)):
            ranks[rank].append(j / 1e6)
    cpu = own + float(said["cpu_s"]) + sum(float(r["cpu_s"]) for r in results)
    return FloorRun(jit, [pct(r, 50) for r in ranks], [pct(r, 99) for r in ranks], received,
                    cpu, instants * period, all(bool(r["slack_cut"]) for r in results))


def describe(rx: Rx, fig: dict[str, Any]) -> str:
    """One line of a floor run's figures."""
    return (f"rx {rx.value:8s} jitter p50 {fig['p50_ms']:6.3f}  p90 {fig['p90_ms']:6.3f}  "
            f"p99 {fig['p99_ms']:6.3f}  max {fig['max_ms']:7.3f} ms; over one period: "
            f"{fig['late_over_period']}; {fig['cores']:.2f} cores"
            f"{'' if fig['slack_cut'] else ' (timer slack NOT cut)'}; p99 by rank: "
            + " ".join(f"{x:.2f}" for x in fig["by_rank_p99_ms"]))


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """The command line, checked (argparse's exit 2 with the bad option named)."""
    doc = __doc__ or ""
    ap = argparse.ArgumentParser(description=doc.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=doc.split("\n\n", 1)[1])
    ap.add_argument("--vehicles", type=int, default=10, help="senders (default 10)")
    ap.add_argument("--instants", type=int, default=60, help="instants (default 60)")
    ap.add_argument("--period", type=float, default=1.0,
                    help="wall s between instants (default 1: h = 1 s at speed 1)")
    ap.add_argument("--rx", choices=[r.value for r in Rx], action="append", default=None,
                    help="what senders do with each other's chi; repeat to compare, "
                         "alternating (default: callback)")
    ap.add_argument("--prewake", type=float, default=0.05, metavar="S",
                    help="first wake this long before each instant, 0 for none (default "
                         "0.05 s: a vehicle's last step dt in bench_realtime's scenario)")
    ap.add_argument("--work", type=float, default=0.0, metavar="S",
                    help="CPU each sender uses at its first wake, per instant (default 0; "
                         "a vehicle's integration and outputs: see BENCHMARKS.md)")
    ap.add_argument("--poll", type=float, default=POLL_S, metavar="S",
                    help=f"longest single wait, as a vehicle's loop (default {POLL_S:g} s)")
    ap.add_argument("--heartbeat", type=float, default=HEARTBEAT_S, metavar="S",
                    help=f"a heartbeat put every S s, 0 for none (default {HEARTBEAT_S:g})")
    ap.add_argument("--repeats", type=int, default=1, help="runs per --rx (default 1)")
    ap.add_argument("--json", type=Path, default=None, metavar="FILE",
                    help="write the figures of every run here (rewritten after each run)")
    args = ap.parse_args(argv)
    if not 2 <= args.vehicles <= 100:
        ap.error(f"--vehicles {args.vehicles} must lie in [2, 100]")
    if not 1 <= args.instants <= 100_000:
        ap.error(f"--instants {args.instants} must lie in [1, 100000]")
    if not 0.005 <= args.period <= 10.0:
        ap.error(f"--period {args.period} must lie in [0.005, 10] s")
    if not 0.0 <= args.prewake < args.period:
        ap.error(f"--prewake {args.prewake} must lie in [0, --period)")
    if args.work < 0.0 or (args.work > 0.0 and args.work >= args.prewake):
        ap.error(f"--work {args.work} must be 0, or lie in (0, --prewake)")
    if not 0.001 <= args.poll <= 10.0:
        ap.error(f"--poll {args.poll} must lie in [0.001, 10] s")
    if not (args.heartbeat == 0.0 or 0.01 <= args.heartbeat <= 10.0):
        ap.error(f"--heartbeat {args.heartbeat} must be 0 or lie in [0.01, 10] s")
    if not 1 <= args.repeats <= 100:
        ap.error(f"--repeats {args.repeats} must lie in [1, 100]")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    variants = [Rx(v) for v in (args.rx or [Rx.CALLBACK.value])]
    print(f"bench_jitter_floor: {time.strftime('%Y-%m-%d %H:%M')}, {os.cpu_count()} cores, "
          f"load average {os.getloadavg()[0]:.2f}; {args.vehicles} senders, "
          f"{args.instants} instants {args.period:g} s apart", flush=True)
    figures: dict[str, list[dict[str, Any]]] = {v.value: [] for v in variants}
    for rep in range(args.repeats):
        for rx in variants:
            fig = run_floor(args.vehicles, args.instants, args.period, rx, args.prewake,
                            args.work, poll=args.poll,
                            heartbeat=args.heartbeat).figures(args.period)
            figures[rx.value].append(fig)
            print(f"  [{rep + 1}] {describe(rx, fig)}", flush=True)
            if args.json is not None:
                args.json.write_text(json.dumps(
                    {"vehicles": args.vehicles, "instants": args.instants,
                     "period": args.period, "prewake": args.prewake, "work": args.work,
                     "runs": figures}, indent=1))
    return 0


if __name__ == "__main__":
    if len(sys.argv) > 2 and sys.argv[1] == "--sender":
        sys.exit(sender(SenderSpec(**json.loads(sys.argv[2]))))
    if len(sys.argv) > 5 and sys.argv[1] == "--listener":
        sys.exit(listener(sys.argv[2], int(sys.argv[3]), float(sys.argv[4]),
                          float(sys.argv[5])))
    try:
        sys.exit(main())
    except FloorError as exc:
        print(f"bench_jitter_floor: error: {exc}", file=sys.stderr)
        sys.exit(1)
