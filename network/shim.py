"""The network shim: the fleet's only route between vehicles.

``python -m cpf.network.shim --run-dir DIR``

Opens the Zenoh session in router mode (every other process connects to it as a
client, with per-run credentials and an ACL that confines each vehicle to its own
keys), forwards each transmission of chi_j along the edges j->i of the current
topology only, publishes one ``cpf/F/net/event`` per transmission per edge, and in
lockstep mode is the time authority.

All decisions are taken by :class:`cpf.sim.NetworkCore`, the same pure object that
``cpf simulate`` uses; this module only moves its inputs and outputs over Zenoh.

Lockstep: each grant is a Zenoh query to every vehicle's inbox carrying "advance to
T", the deliveries and topology switches due to it; T is the earliest pending
transmission instant of any vehicle, so a run costs O(duration / h) rounds.  Routing
happens in the simulator's order (by vehicle id, then time), so the trace equals
the simulator's.

Realtime: transmissions are routed as they arrive; each delivery is put to the
receiver's inbox when its sampled delay has passed (a timer heap; at once with the
ideal link).

Control plane: ``cpf/F/control/topology`` (queries from ``cpf topology set``) asks
for a new topology; the shim validates it (known vehicles, a globally reachable
vertex), designs its gains (SOCP (15)), answers accept (with the version and the
update instant from which it holds) or reject (with the reason), and every agent
switches at that instant.  ``cpf/F/control/status`` answers the shim's status.
When a vehicle's liveliness token disappears mid-run the shim reports it on
``cpf/F/net/status`` and says whether the remaining graph still has a globally
reachable vertex.
"""

from __future__ import annotations

import argparse
import heapq
import math
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any

from cpf.agent import TIME_TOL, Delivery, TopologySwitch, Transmission
from cpf.errors import CpfError, MessageError
from cpf.fleet import Fleet, build_fleet
from cpf.messages import (
    SCHEMA_VERSION,
    SequenceTracker,
    TopologyAnnouncement,
    delivery_to_wire,
    dumps,
    key_alive,
    key_chi,
    key_control,
    key_inbox,
    key_net_event,
    key_net_reject,
    key_net_status,
    key_state,
    key_topology,
    loads,
    net_event_to_wire,
    switch_to_wire,
    telemetry_from_wire,
    topology_to_wire,
    transmission_from_wire,
    vehicle_id_from_key,
)
from cpf.rundir import (
    DESIGN_FILE,
    Mode,
    Role,
    RunInfo,
    load_run_fleet,
    user_name,
    write_run_design,
)
from cpf.scenario import load_scenario
from cpf.sim import NetworkCore, TopologyRejected

#: Wall seconds a vehicle may take to answer one grant before the run is failed.
GRANT_TIMEOUT_S = 30.0
#: Wall seconds to wait for every process to come alive.
READY_TIMEOUT_S = 60.0
#: Wall seconds to wait for the logger to leave after the end of the run.
LOGGER_EXIT_TIMEOUT_S = 30.0


class ShimError(CpfError):
    """The run cannot continue (a vehicle stopped answering, ...)."""


class StopRequested(Exception):
    pass


@dataclass
class Liveness:
    """Which roles/ids hold a liveliness token, fed by a liveliness subscriber."""

    fleet: str
    alive: set[str] = field(default_factory=set)
    cond: threading.Condition = field(default_factory=threading.Condition)
    departed: list[str] = field(default_factory=list)
    ever: set[str] = field(default_factory=set)

    def on_sample(self, sample: Any) -> None:
        import zenoh

        key = str(sample.key_expr)
        with self.cond:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(key)
                self.ever.add(key)
            else:
                self.alive.discard(key)
                self.departed.append(key)
            self.cond.notify_all()

    def wait(self, pred: Callable[[set[str]], bool], timeout: float,
             stop: threading.Event) -> bool:
        deadline = time.monotonic() + timeout
        with self.cond:
            while not pred(self.alive):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                if stop.is_set():
                    raise StopRequested()
                self.cond.wait(min(left, 0.2))
            return True


@dataclass
class Accounts:
    """Last sequence numbers seen per key (for the end-of-run status) and rejects."""

    tracker: SequenceTracker = field(default_factory=SequenceTracker)
    last: dict[str, int] = field(default_factory=dict)
    rejected: dict[str, int] = field(default_factory=dict)

    def seen(self, key: str, seq: int) -> None:
        self.last[key] = max(seq, self.last.get(key, -1))


class Shim:
    """Zenoh adapter around :class:`cpf.sim.NetworkCore`."""

    def __init__(self, run: RunInfo, fleet: Fleet, session: Any, stop: threading.Event,
                 log: Callable[[str], None]) -> None:
        import zenoh

        self.run = run
        self.fleet = fleet
        self.session = session
        self.stop = stop
        self.log = log
        self.F = run.fleet
        self.ids = fleet.graph.ids
        self.core: NetworkCore = fleet.make_core(
            link=fleet.link_model(), t_end=math.inf if run.forever else fleet.t_end
        )
        self._announced = 0
        self._control: queue.Queue[Any] = queue.Queue()
        self._lost_reported: set[int] = set()
        self.ending = False
        # realtime: the chi fast path (Zenoh callback thread) and the main loop share the
        # core, the timers and the accounts under this lock
        self._lock = threading.Lock()
        self._fast = False
        self._timers: list[tuple[float, int, int, Delivery]] = []
        self._order = 0
        self._t0 = fleet.scenario.time.t0
        self._wall0 = time.time()
        self.accounts = Accounts()
        kw = {
            "congestion_control": zenoh.CongestionControl.BLOCK,
            "reliability": zenoh.Reliability.RELIABLE,
        }
        self._pub_event = session.declare_publisher(key_net_event(self.F), **kw)
        self._pub_topology = session.declare_publisher(key_topology(self.F), **kw)
        self._pub_status = session.declare_publisher(key_net_status(self.F), **kw)
        self._pub_reject = session.declare_publisher(key_net_reject(self.F), **kw)
        self._inbox = {i: session.declare_publisher(key_inbox(self.F, i), **kw) for i in self.ids}
        self.liveness = Liveness(self.F)
        self._live_sub = session.liveliness().declare_subscriber(
            f"cpf/{self.F}/alive/**", self.liveness.on_sample, history=True
        )
        # Telemetry/transmission sequence accounting (for the end-of-run status).
        self._rx: queue.Queue[tuple[str, bytes]] = queue.Queue()
        self._sub_vehicle = session.declare_subscriber(
            f"cpf/{self.F}/vehicle/*/*", self._on_vehicle_sample
        )
        self._status_q = session.declare_queryable(
            key_control(self.F, "status"), self._on_status_query
        )
        self._topology_q = session.declare_queryable(
            key_control(self.F, "topology"), self._control.put
        )
        self.t = fleet.scenario.time.t0
        self.grants = 0
        self.token = session.liveliness().declare_token(key_alive(self.F, "shim", 0))

    # ------------------------------------------------------------------ callbacks
    def _on_vehicle_sample(self, sample: Any) -> None:
        key = str(sample.key_expr)
        if key.endswith("/inbox"):
            return
        raw = sample.payload.to_bytes()
        if self._fast and key.endswith("/chi"):
            # realtime fast path: route in Zenoh's callback thread, so a zero-delay
            # delivery leaves without a hop through the main loop
            with self._lock:
                for tx in self.drain_vehicle_samples((key, raw), only_this=True):
                    self._route_and_dispatch(tx)
            return
        self._rx.put((key, raw))

    def _now_sim(self) -> float:
        return self._t0 + (time.time() - self._wall0) * self.run.speed

    def _route_and_dispatch(self, tx: Transmission) -> None:
        """Route one transmission and send what is due at once (lock held)."""
        events = self.core.route(tx, self.core.positions.get(tx.src))
        self._dispatch(self._now_sim())
        for _dst, _dl, ev in events:
            self._pub_event.put(dumps(net_event_to_wire(ev)))

    def _dispatch(self, now_sim: float) -> None:
        """Deliveries due by now and topology switches out; later ones to the timers
        (lock held).  Identical deliveries are encoded once for all their receivers."""
        cache: dict[tuple[int, int, float, float], bytes] = {}
        for i in self.ids:
            for ev in self.core.take(i):
                if isinstance(ev, Delivery):
                    self._order += 1
                    heapq.heappush(self._timers, (ev.t_deliver, self._order, i, ev))
                else:
                    self._inbox[i].put(dumps(switch_to_wire(ev)))
        while self._timers and self._timers[0][0] <= now_sim + TIME_TOL:
            _, _, dst, dl = heapq.heappop(self._timers)
            k = (dl.src, dl.seq, dl.t_deliver, dl.chi)
            payload = cache.get(k)
            if payload is None:
                payload = cache[k] = dumps(delivery_to_wire(dl))
            self._inbox[dst].put(payload)

    def _on_status_query(self, query: Any) -> None:
        status = self.status("running")
        query.reply(query.key_expr, dumps(status))

    def status(self, state: str) -> dict[str, Any]:
        return {
            "v": SCHEMA_VERSION,
            "state": state,
            "t": self.t,
            "mode": self.run.mode.value,
            "fleet": self.F,
            "grants": self.grants,
            "delivered": self.core.delivered,
            "dropped": self.core.dropped,
            "dropped_by_reason": dict(self.core.dropped_by_reason),
            "topology_version": self.core.active_topology(self.t).version,
            "versions": [topology_to_wire(v) for v in self.core.versions],
            "alive": sorted(self.liveness.alive),
            "rejected": dict(self.accounts.rejected),
            **self.lost_report(),
        }

    def lost_report(self) -> dict[str, Any]:
        """Vehicles that left before the end of the run, and what that leaves of the graph."""
        with self.liveness.cond:
            gone = set(self.liveness.ever) - set(self.liveness.alive)
        lost = sorted(int(k.rsplit("/", 1)[1]) for k in gone if "/alive/vehicle/" in k)
        if self.ending:
            lost = sorted(self._lost_reported)  # vehicles leave at the end: not lost
        if not lost:
            return {"lost": [], "remaining_globally_reachable": True}
        ok, detail = remaining_graph_report(self.core, set(lost), self.t)
        return {"lost": lost, "remaining_globally_reachable": ok, "remaining_detail": detail}

    # ------------------------------------------------------------------ validation
    def reject(self, key: str, reason: str, detail: str) -> None:
        self.accounts.rejected[reason] = self.accounts.rejected.get(reason, 0) + 1
        self.log(f"shim: rejected message on {key} ({reason}): {detail}")
        self._pub_reject.put(dumps({"v": SCHEMA_VERSION, "t": self.t, "key": key,
                                    "reason": reason, "detail": detail}))

    def drain_vehicle_samples(
        self, first: tuple[str, bytes] | None = None, only_this: bool = False
    ) -> list[Transmission]:
        """Validate what vehicles published; return the chi transmissions in arrival order."""
        txs: list[Transmission] = []
        while True:
            if first is not None:
                key, raw = first
                first = None
            elif only_this:
                return txs
            else:
                try:
                    key, raw = self._rx.get_nowait()
                except queue.Empty:
                    return txs
            try:
                obj = loads(raw)
                vid = vehicle_id_from_key(key)
                # Validate the whole message before its sequence number is believed, so a
                # malformed message cannot poison the sender's sequence account.
                if key.endswith("/chi"):
                    tx = transmission_from_wire(obj, key_id=vid)
                    self.accounts.tracker.check(key, tx.seq)
                    self.accounts.seen(key, tx.seq)
                    txs.append(tx)
                elif key.endswith("/state"):
                    tm = telemetry_from_wire(obj, key_id=vid)
                    self.accounts.tracker.check(key, tm.seq)
                    self.accounts.seen(key, tm.seq)
                    if tm.eta is not None:
                        self.core.positions[vid] = (tm.eta[0], tm.eta[1])
                else:
                    raise MessageError("type", f"unexpected key {key}")
            except MessageError as exc:
                self.reject(key, exc.reason, exc.detail)

    # ------------------------------------------------------------------ common
    def expected_roles(self) -> set[str]:
        keys = {key_alive(self.F, "vehicle", i) for i in self.ids}
        keys.add(key_alive(self.F, "logger", 0))
        return keys

    def wait_for_fleet(self) -> None:
        want = self.expected_roles()
        self.log(f"shim: waiting for {len(want)} processes to come alive")
        if not self.liveness.wait(lambda alive: want <= alive, READY_TIMEOUT_S, self.stop):
            missing = sorted(want - self.liveness.alive)
            raise ShimError(f"not alive after {READY_TIMEOUT_S:g} s: {', '.join(missing)}")
        self.log("shim: every process is alive")

    def publish_route(self, tx: Transmission, pos: tuple[float, float] | None = None) -> None:
        """Route one transmission; deliveries wait in the core's per-vehicle queues."""
        for _dst, _dl, ev in self.core.route(tx, pos):
            self._pub_event.put(dumps(net_event_to_wire(ev)))

    def announce(self) -> None:
        """Publish the topology versions not yet announced."""
        while self._announced < len(self.core.versions):
            ann = self.core.versions[self._announced]
            self._pub_topology.put(dumps(topology_to_wire(ann)))
            edges = ",".join(f"{j}->{i}" for j, i in ann.edges)
            self.log(f"shim: topology version {ann.version} ({edges}) holds from "
                     f"t = {ann.t_effective:g} s, rho = {ann.rho:.4f}")
            self._announced += 1

    def handle_control(self, now: float) -> None:
        """Answer queued topology requests (main thread only)."""
        while True:
            try:
                query = self._control.get_nowait()
            except queue.Empty:
                return
            try:
                payload = query.payload
                req = loads(payload.to_bytes() if payload is not None else b"")
                ann = topology_request(self.fleet, self.core, req, now)
                self.core.schedule(ann)
            except (MessageError, TopologyRejected, CpfError) as exc:
                why = str(exc)
                self.log(f"shim: topology request rejected: {why}")
                query.reply(query.key_expr, dumps({"v": SCHEMA_VERSION, "accepted": False,
                                                   "reason": why}))
                continue
            self.announce()
            query.reply(query.key_expr, dumps({
                "v": SCHEMA_VERSION, "accepted": True, "version": ann.version,
                "t_effective": ann.t_effective, "rho": ann.rho, "Kc": list(ann.Kc),
                "edges": ",".join(f"{j}->{i}" for j, i in ann.edges),
            }))

    def check_departures(self) -> None:
        """Report vehicles whose liveliness token disappeared (once each)."""
        with self.liveness.cond:
            departed = list(self.liveness.departed)
            self.liveness.departed.clear()
        for key in departed:
            parts = key.split("/")
            if len(parts) != 5 or parts[3] != "vehicle":
                continue
            vid = int(parts[4])
            if vid in self._lost_reported or self.core.is_final(self.t):
                continue
            self._lost_reported.add(vid)
            ok, detail = remaining_graph_report(self.core, self._lost_reported, self.t)
            self.log(f"shim: vehicle {vid} left at t = {self.t:.3f} s; {detail}")
            self._pub_status.put(dumps({
                "v": SCHEMA_VERSION, "state": "vehicle-lost", "t": self.t, "vehicle": vid,
                "lost": sorted(self._lost_reported), "remaining_globally_reachable": ok,
                "detail": detail,
            }))

    def final_chi_seq(self, vid: int) -> int:
        """Sequence number of vehicle ``vid``'s last transmission at or before t_end
        (its own schedule: TDMA offset, clock offset and drift included)."""
        return len(self.fleet.configs[vid].send_instants(self.fleet.t_end)) - 1

    def finish(self) -> None:
        """Wait for the vehicles to leave, announce the end, wait for the logger.

        Raises ShimError when a bounded wait runs out (the trace would be incomplete).
        """
        self.ending = True
        vehicles = {key_alive(self.F, "vehicle", i) for i in self.ids}
        if not self.liveness.wait(lambda alive: not (vehicles & alive), GRANT_TIMEOUT_S,
                                  self.stop):
            still = sorted(vehicles & self.liveness.alive)
            raise ShimError(f"vehicles still alive {GRANT_TIMEOUT_S:g} s after the end: "
                            + ", ".join(still))
        # Tokens and samples reach us through different callback threads: make sure the
        # last transmissions are in before closing the books (bounded).  In lockstep they
        # were routed from the acknowledgements already; only account them here.
        realtime = self.run.mode is Mode.REALTIME
        want = {key_chi(self.F, i): self.final_chi_seq(i) for i in self.ids
                if i not in self._lost_reported}
        deadline = time.monotonic() + 5.0
        item: tuple[str, bytes] | None = None
        while True:
            with self._lock:
                for tx in self.drain_vehicle_samples(item):
                    if realtime:
                        self._route_and_dispatch(tx)
            item = None
            if all(self.accounts.last.get(k, -1) >= v for k, v in want.items()):
                break
            if time.monotonic() > deadline:
                short = [k for k, v in want.items() if self.accounts.last.get(k, -1) < v]
                raise ShimError(f"final transmissions missing from {', '.join(short)}")
            try:
                item = self._rx.get(timeout=0.1)
            except queue.Empty:
                continue
        expected = dict(self.accounts.last)
        expected[key_net_event(self.F)] = self.core.event_seq - 1
        status = self.status("ended")
        status["expected"] = expected
        self._pub_status.put(dumps(status))
        self.log(f"shim: run ended at t = {self.t:.3f} s; waiting for the logger to finish")
        logger = key_alive(self.F, "logger", 0)
        if not self.liveness.wait(lambda alive: logger not in alive, LOGGER_EXIT_TIMEOUT_S,
                                  self.stop):
            raise ShimError(f"logger did not finish within {LOGGER_EXIT_TIMEOUT_S:g} s")

    # ------------------------------------------------------------------ lockstep
    def run_lockstep(self) -> None:
        core = self.core
        n = 0
        while True:
            if self.stop.is_set():
                raise StopRequested()
            self.handle_control(core.frontier)
            self.announce()
            self.check_departures()
            T = core.next_grant()
            final = core.is_final(T)
            handlers = {}
            for i in self.ids:
                events = core.take(i)
                grant = {
                    "v": SCHEMA_VERSION, "kind": "grant", "n": n, "T": T, "final": final,
                    "deliveries": [delivery_to_wire(d) for d in events
                                   if isinstance(d, Delivery)],
                    "switches": [switch_to_wire(d) for d in events
                                 if isinstance(d, TopologySwitch)],
                }
                handlers[i] = self.session.get(
                    key_inbox(self.F, i), payload=dumps(grant), timeout=GRANT_TIMEOUT_S
                )
            # account the telemetry of the previous grant while the vehicles integrate
            self.drain_vehicle_samples()
            txs: list[tuple[Transmission, tuple[float, float] | None]] = []
            reports = {}
            for i in self.ids:
                ack = self._one_ack(i, handlers[i], n)
                for key, field_name in ((key_state(self.F, i), "state_seq"),
                                        (key_chi(self.F, i), "chi_seq")):
                    seq = ack.get(field_name)
                    if isinstance(seq, int) and not isinstance(seq, bool) and seq >= 0:
                        self.accounts.seen(key, seq)
                p_send = _position(ack.get("p_send"))
                for raw in ack["transmissions"]:
                    txs.append((transmission_from_wire(raw, key_id=i), p_send))
                reports[i] = (float(ack["next_send"]), _position(ack.get("p")))
            core.granted(T)
            for i, (ns, p) in reports.items():
                core.report(i, ns, p)
            for tx, pos in txs:
                self.publish_route(tx, pos)
            self.t = T
            self.grants += 1
            n += 1
            if final:
                return

    def _one_ack(self, vid: int, handler: Any, n: int) -> dict[str, Any]:
        replies = list(handler)
        oks = [r.ok for r in replies if r.ok is not None]
        if not oks:
            errs = [r.err.payload.to_bytes().decode(errors="replace") for r in replies
                    if r.err is not None]
            why = f"error reply {errs[0]}" if errs else "no reply (process gone or timed out)"
            raise ShimError(f"vehicle {vid} did not acknowledge grant {n}: {why}")
        try:
            ack = loads(oks[0].payload.to_bytes())
            if ack.get("kind") != "ack" or ack.get("n") != n or ack.get("id") != vid:
                raise MessageError("type", f"not the ack of grant {n} from {vid}: {ack!r:.200}")
            if not isinstance(ack.get("transmissions"), list):
                raise MessageError("type", "ack field 'transmissions' is not a list")
            ns = ack.get("next_send")
            if isinstance(ns, bool) or not isinstance(ns, int | float):
                raise MessageError("type", "ack field 'next_send' is not a number")
        except MessageError as exc:
            raise ShimError(f"vehicle {vid}: bad acknowledgement: {exc}") from None
        return ack

    # ------------------------------------------------------------------ realtime
    def run_realtime(self) -> None:
        core = self.core
        t0 = self.fleet.scenario.time.t0
        t_end = None if self.run.forever else self.fleet.t_end
        speed = self.run.speed
        self.announce()
        self._t0 = t0
        self._wall0 = time.time()
        start = dumps({"v": SCHEMA_VERSION, "kind": "start", "wall0": self._wall0, "t0": t0,
                       "speed": speed})
        for i in self.ids:
            self._inbox[i].put(start)
        self._fast = True
        vehicles = {key_alive(self.F, "vehicle", i) for i in self.ids}
        first: tuple[str, bytes] | None = None
        while True:
            if self.stop.is_set():
                raise StopRequested()
            with self._lock:
                # telemetry (positions, accounting); chi took the fast path
                for tx in self.drain_vehicle_samples(first):
                    self._route_and_dispatch(tx)
                now_sim = self._now_sim()
                self.t = now_sim
                core.granted(now_sim)
                self.handle_control(now_sim)
                self.check_departures()
                self._dispatch(now_sim)
                next_timer = self._timers[0][0] if self._timers else None
            if t_end is not None and now_sim >= t_end and not (vehicles & self.liveness.alive):
                return
            # Block until a vehicle publishes or the next delivery timer is due (or a
            # short poll, to notice SIGTERM, control requests and departures).
            wait = 0.1 if next_timer is None else max(0.0, (next_timer - now_sim) / speed)
            try:
                first = self._rx.get(timeout=min(wait, 0.1))
            except queue.Empty:
                first = None

    def close(self) -> None:
        self.token.undeclare()


def _position(raw: object) -> tuple[float, float] | None:
    """(x, y) from a JSON [x, y] (None if absent or malformed)."""
    if (isinstance(raw, list) and len(raw) == 2
            and all(isinstance(v, int | float) and not isinstance(v, bool) for v in raw)
            and all(math.isfinite(v) for v in raw)):
        return (float(raw[0]), float(raw[1]))
    return None


def topology_request(
    fleet: Fleet, core: NetworkCore, req: dict[str, Any], now: float
) -> TopologyAnnouncement:
    """Validate a topology request and build its announcement (gains by the scenario's rule).

    ``req``: {"edges": "j->i,..."} or {"family": NAME, "leader": ID, "p": P, "seed": S}.
    The change holds from the first update instant after now + h/2 (so every agent
    hears of it before it takes effect).

    Raises:
        TopologyRejected: unknown vehicle, bad syntax, no globally reachable vertex, ...
    """
    import numpy as np

    from cpf.errors import GraphError, NoGloballyReachableVertex
    from cpf.fleet import announcement, compute_gains
    from cpf.graphs import Digraph, Family

    ids = fleet.graph.ids
    try:
        if "edges" in req:
            if not isinstance(req["edges"], str):
                raise TopologyRejected("'edges' must be a string like \"2->1,3->2\"")
            graph = Digraph.from_text(ids, req["edges"])
        elif "family" in req:
            if not isinstance(req["family"], str):
                raise TopologyRejected("'family' must be a string")
            seed = req.get("seed", fleet.scenario.seed)
            if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
                raise TopologyRejected("'seed' must be a non-negative integer")
            leader = req.get("leader")
            if leader is not None and (not isinstance(leader, int) or isinstance(leader, bool)):
                raise TopologyRejected("'leader' must be a vehicle id")
            p = req.get("p", 0.3)
            if isinstance(p, bool) or not isinstance(p, int | float) or not 0 <= p <= 1:
                raise TopologyRejected("'p' must be a probability")
            graph = Digraph.family(Family.parse(req["family"]), ids, leader=leader,
                                   rng=np.random.default_rng(seed), p=float(p))
        else:
            raise TopologyRejected("give 'edges' or 'family'")
        for spec in fleet.scenario.vehicles:
            if spec.is_virtual and graph.neighbors(spec.id):
                raise TopologyRejected(f"virtual vehicle {spec.id} cannot receive")
        graph.require_globally_reachable()
    except NoGloballyReachableVertex as exc:
        raise TopologyRejected(str(exc)) from None
    except GraphError as exc:
        raise TopologyRejected(str(exc)) from None
    t_eff = core.next_update_instant(now + 0.5 * fleet.scenario.time.h)
    if t_eff >= core.t_end:
        raise TopologyRejected(f"the run ends at {core.t_end:g} s, before the next update "
                               f"instant {t_eff:g} s")
    gains = compute_gains(fleet.scenario, graph)
    return announcement(fleet.scenario, graph, gains, core.latest.version + 1, t_eff)


def remaining_graph_report(core: NetworkCore, lost: set[int], t: float) -> tuple[bool, str]:
    """Whether the graph without the ``lost`` vehicles still has a globally reachable vertex."""
    from cpf.graphs import Digraph

    top = core.active_topology(t)
    keep = tuple(i for i in top.ids if i not in lost)
    if not keep:
        return False, "no vehicle remains"
    g = Digraph(ids=keep, edges=frozenset((j, i) for j, i in top.edges
                                          if j in keep and i in keep))
    roots = g.globally_reachable_vertices()
    if roots:
        return True, (f"the remaining graph still has a globally reachable vertex "
                      f"({', '.join(map(str, roots))})")
    return False, "the remaining graph has NO globally reachable vertex: coordination is lost"


def router_config_for_run(run: RunInfo, vehicle_ids: tuple[int, ...]) -> Any:
    """The router of a run: loopback port, the run's credentials, the fleet ACL.

    Vehicles additionally answer the lockstep grants: a queryable on their own inbox
    (ingress declare_queryable and reply, egress query on that key only).
    """
    from cpf.network.zenoh_config import AclFlow, AclMessage, AclRule, fleet_acl, router_config

    extra = []
    for i in vehicle_ids:
        u = user_name(Role.VEHICLE, i)
        inbox = (key_inbox(run.fleet, i),)
        extra += [
            AclRule(u, (AclMessage.DECLARE_QUERYABLE, AclMessage.REPLY), inbox,
                    (AclFlow.INGRESS,)),
            AclRule(u, (AclMessage.QUERY,), inbox, (AclFlow.EGRESS,)),
        ]
    acl = fleet_acl(run.fleet, vehicle_ids, extra_rules=extra)
    return router_config(run.router_port, credentials_file=run.credentials_file, acl=acl)


def main(run_dir: Path, *, log: Callable[[str], None] | None = None) -> int:
    import zenoh

    say = log or (lambda s: print(s, file=sys.stderr, flush=True))
    run = RunInfo.load(run_dir)
    # the launcher designs the gains while supervisord starts; design them here otherwise
    if (run.path / DESIGN_FILE).exists():
        fleet = load_run_fleet(run)
    else:
        fleet = build_fleet(load_scenario(run.scenario_path))
        write_run_design(run, fleet.design_json())
    stop = threading.Event()

    def handler(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    cfg = router_config_for_run(run, fleet.graph.ids)
    with zenoh.open(cfg) as session:
        shim = Shim(run, fleet, session, stop, say)
        say(f"shim: router listening on {run.router_endpoint}, fleet {run.fleet}, "
            f"mode {run.mode.value}")
        try:
            shim.wait_for_fleet()
            t_wall = time.perf_counter()
            if run.mode is Mode.LOCKSTEP:
                shim.run_lockstep()
            else:
                shim.run_realtime()
            say(f"shim: {shim.grants} grants, {shim.core.delivered} delivered, "
                f"{shim.core.dropped} dropped in {time.perf_counter() - t_wall:.2f} s wall")
            shim.finish()
        except StopRequested:
            say(f"shim: stop requested at t = {shim.t:.3f} s")
        except ShimError as exc:
            say(f"shim: error: {exc}")
            return 1
        finally:
            shim.close()
    return 0


def _cli(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m cpf.network.shim",
        description="The network shim of a fleet run (started by 'cpf run'/'cpf up').",
    )
    p.add_argument("--run-dir", required=True, type=Path, help="the run directory")
    args = p.parse_args(argv)
    import zenoh

    try:
        return main(args.run_dir)
    except CpfError as exc:
        print(f"shim: error: {exc}", file=sys.stderr)
        return 2
    except zenoh.ZError as exc:
        print(f"shim: error: Zenoh: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(_cli())
