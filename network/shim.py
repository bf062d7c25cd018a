"""The network shim: the fleet's only route between vehicles.

``python -m cpf.network.shim --run-dir DIR``

Opens the Zenoh session in router mode (every other process connects to it as a
client, with per-run credentials and an ACL that confines each vehicle to its own
keys), forwards each transmission of chi_j along the edges j->i of the current
topology only, publishes one ``cpf/F/net/event`` per transmission per edge, and in
lockstep mode is the time authority.

Decisions are taken by pure objects: :class:`cpf.sim.NetworkCore` (routing, link
models, grants, realtime delivery timers -- the very object ``cpf simulate``
uses), :class:`cpf.network.ingress.Ingress` (what a vehicle may say) and
:class:`cpf.network.control.ControlPlane` (topology requests).  This module only
moves their inputs and outputs.

Concurrency: Zenoh callbacks do one thing, a non-blocking ``put_nowait`` of an
event into one bounded :class:`Inbound` queue (an overflow is counted and fails the
run); they never take a lock across a put and never publish.  The main thread owns
every object above and is the only one that publishes.  The shim subscribes only to
what it consumes (``vehicle/*/chi``, ``vehicle/*/state``, liveliness, its control
queryables), never to its own outputs.  Status queries are answered by the main
thread from its own state.

Lockstep: :func:`cpf.sim.drive_lockstep` over :class:`ZenohTransport` -- each grant
is a Zenoh query to a vehicle's inbox whose replies come back as events; while
waiting for the acknowledgements the main loop keeps accounting telemetry and
answering status queries.  A vehicle that has not acknowledged within
:data:`ACK_DEADLINE_S` wall seconds, or whose query ends without a reply, fails the
run with a message naming it (the watchdog): ``cpf run`` never waits forever.

Realtime: transmissions are routed as they arrive; each delivery is put to the
receiver's inbox when its sampled delay has passed (:meth:`NetworkCore.due`).
"""

from __future__ import annotations

import argparse
import math
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any, Protocol

from cpf.agent import CoordinationLaw, Delivery, Telemetry, Transmission
from cpf.errors import CpfError, MessageError
from cpf.fleet import Fleet, build_fleet
from cpf.messages import (
    INBOX_BATCH_MAX,
    LIMITS,
    NET_EVENT_BATCH_MAX,
    Ack,
    End,
    Grant,
    Heartbeat,
    KeyKind,
    Keys,
    LoggerDone,
    NetEvent,
    RejectRecord,
    Role,
    RunState,
    RunStatus,
    Start,
    TopologyAnnouncement,
    decode_ack,
    decode_logger_done,
    decode_ready,
    encode_batch,
    encode_grant,
    encode_inbox,
    encode_inbox_item,
    encode_net_event,
    encode_net_events,
    encode_reject,
    encode_status,
    encode_topology,
)
from cpf.network.control import ControlPlane, remaining_graph_report
from cpf.network.ingress import (
    DIRECT_RATE_FACTOR,
    SHIM_DIRECT_BURST,
    Bounds,
    Ingress,
    RateBudget,
    RejectLog,
)
from cpf.network.liveness import Liveness
from cpf.rundir import (
    DESIGN_FILE,
    Mode,
    RunDirError,
    RunInfo,
    await_design,
    exit_process,
    load_run_fleet,
    run_profiled,
    write_run_design,
)
from cpf.scenario import load_scenario
from cpf.sim import NetworkCore, Record, RecordKind, drive_lockstep

#: Wall seconds a shim started during the launcher's gain design waits for it (the
#: launcher ends the wait at once when the design fails).
DESIGN_WAIT_S = 600.0
#: Wall seconds a vehicle may take to acknowledge one grant before the run fails.
ACK_DEADLINE_S = 30.0
#: Wall seconds to wait for every process to come alive.
READY_TIMEOUT_S = 60.0
#: Wall seconds between two probes of a realtime vehicle's inbox that has not answered.
PROBE_RETRY_S = 0.05
#: Wall seconds a lockstep run waits for a vehicle that died to be restarted.
REJOIN_S = 30.0
#: Wall seconds to wait for the vehicles, then the logger, to leave after the end.
END_TIMEOUT_S = 30.0
#: Events the inbound queue holds before further ones are dropped (and counted).
INBOUND_MAX = 200_000
#: Wall seconds the main loop blocks before it checks its flags.
POLL_S = 0.1
#: Realtime: inbound events handled at most before the deliveries they made are sent
#: (the chi that arrived together go out together, one message per receiver).
DRAIN_MAX = 256
#: Least wall seconds without a heartbeat before a vehicle counts as frozen (the bound
#: is max(2 h / speed, this); lockstep: this).
FREEZE_MIN_S = 2.0
#: Realtime: least wall seconds between the announcement of a live topology change and
#: the instant it holds from (the inbox switch must reach every vehicle before that).
SWITCH_LEAD_WALL_S = 1.0
#: Exit status: the run failed (a vehicle stopped answering, the logger left, ...).
EXIT_FAULT = 1
#: Realtime: wall seconds from the start message to t0 (the vehicles' first instant).
START_LEAD_S = 0.2
#: Realtime: a transmission that reaches the shim, or a delivery that leaves it, more
#: than this many periods h after its instant means that the fleet does not keep up with
#: its speed (a fault of the run: status ``behind``).
BEHIND_PERIODS = 1.0
#: Exit status: the run completed but faults happened (a vehicle froze, was lost or
#: restarted); each is in the trace (``net/status``) and in the shim's log.
EXIT_FAULTS = 5
#: Exit status: the run completed, but messages were rejected (a broken or hostile
#: vehicle); each is recorded on ``net/reject``.
EXIT_REJECTED = 4


class ShimError(CpfError):
    """The run cannot continue (a vehicle stopped answering, the logger left, ...)."""


class StopRequested(Exception):
    pass


# =========================================================================== events
@dataclass(frozen=True)
class Sample:
    """A vehicle's publication (``raw`` is empty when it was over its size limit);
    ``at``: the wall clock when it arrived (s since the epoch; 0: when it is handled)."""

    key: str
    raw: bytes
    size: int
    at: float = 0.0


@dataclass(frozen=True)
class Reply:
    """A reply to grant ``n`` of vehicle ``vid`` (``ok``: the payload of an ok reply)."""

    vid: int
    n: int
    ok: bytes | None
    error: str | None


@dataclass(frozen=True)
class ReplyDone:
    """The query of grant ``n`` to vehicle ``vid`` has ended (all replies are in)."""

    vid: int
    n: int


@dataclass(frozen=True)
class Ready:
    """Realtime: vehicle ``vid`` answered the probe of its inbox (its subscription is
    routable from the shim); ``direct``: the senders whose chi it subscribed to itself
    (its direct edges)."""

    vid: int
    direct: tuple[int, ...] = ()


@dataclass(frozen=True)
class Request:
    """An operator query on ``control/topology`` or ``control/status``."""

    kind: KeyKind
    query: Any


@dataclass(frozen=True)
class LoggerStatus:
    """The logger's end-of-trace message (raw)."""

    raw: bytes


@dataclass(frozen=True)
class AliveChange:
    key: str
    alive: bool


Event = Sample | Reply | ReplyDone | Ready | Request | AliveChange | LoggerStatus


class Inbound:
    """The one queue from Zenoh callbacks to the main thread.

    ``put`` never blocks: when the queue is full the event is dropped and counted
    (:attr:`overflow`), and the run fails at its next check.
    """

    def __init__(self, maxsize: int = INBOUND_MAX) -> None:
        self._q: queue.Queue[Event] = queue.Queue(maxsize)
        self._lock = threading.Lock()
        self.overflow = 0
        #: when a heartbeat last arrived, by key (monotonic s), stamped in the callback:
        #: the freeze watchdog must not mistake the main loop's backlog for a frozen
        #: vehicle.  (One dict item set per heartbeat; only vehicle i can publish on
        #: its heartbeat key, so a forged stamp can only hide its own freeze.)
        self.beats: dict[str, float] = {}

    def put(self, ev: Event) -> None:
        try:
            self._q.put_nowait(ev)
        except queue.Full:
            with self._lock:  # only the counter, never across a put
                self.overflow += 1

    def get(self, timeout: float) -> Event | None:
        try:
            return self._q.get(timeout=max(0.0, timeout))
        except queue.Empty:
            return None


class Ports(Protocol):
    """Where the shim's outputs go (Zenoh publishers; a list in tests)."""

    def put(self, key: str, data: bytes) -> None: ...

    def probe(self, vid: int) -> None:
        """Realtime: query vehicle ``vid``'s inbox; an answer becomes :class:`Ready`."""
        ...

    def grant(self, vid: int, n: int, data: bytes) -> None: ...


# =========================================================================== the shim
class Shim:
    """The shim's logic over injected ports, fed by an :class:`Inbound` queue.

    Args:
        run: the run.  fleet: its fleet.  ports: the outputs.  inbound: the events.
        stop: set by SIGTERM/SIGINT.  log: one-line reports.
        clock: wall clock, s (time.time).
    """

    def __init__(self, run: RunInfo, fleet: Fleet, ports: Ports, inbound: Inbound,
                 stop: threading.Event, log: Callable[[str], None],
                 clock: Callable[[], float] = time.time) -> None:
        self.run = run
        self.fleet = fleet
        self.ports = ports
        self.inbound = inbound
        self.stop = stop
        self.log = log
        self.clock = clock
        self.keys = Keys(run.fleet)
        self.ids = fleet.graph.ids
        self.core: NetworkCore = fleet.make_core(
            link=fleet.link_model(), t_end=math.inf if run.forever else fleet.t_end
        )
        self.control = ControlPlane(fleet, self.core)
        self.rejects = RejectLog(self._record_reject)
        self.ingress = Ingress(self.keys, Bounds.of(fleet.configs, self.core.t_end),
                               self.rejects)
        self.liveness = Liveness(self.keys)
        self.t = fleet.scenario.time.t0
        self.grants = 0
        self.ending = False
        self.faults: list[str] = []
        #: realtime lateness beyond BEHIND_PERIODS h, by who was late: (count, worst s)
        self._behind: dict[str, tuple[int, float]] = {}
        self.behind_bound = BEHIND_PERIODS * fleet.scenario.time.h
        #: realtime: vehicles back from a recorded outage (rejoined, resumed), whose
        #: transmissions are late because of it until one is within the bound again
        self._catching_up: set[int] = set()
        self._pass_begun: float | None = None  # realtime: wall clock of the pass's start
        #: realtime: inboxes probed and not answered yet (monotonic s of the last probe),
        #: and the restarted vehicles to hand the clock to once theirs answers
        self._unready: dict[int, float] = {}
        self._rejoining: set[int] = set()
        #: realtime direct edges (docs/protocol.md, "Direct edges"): receiver -> the
        #: senders whose chi Zenoh may carry to it (the ACL allows these subscriptions),
        #: and -> those it said it subscribed to (its probe's answer): the shim sends no
        #: delivery on these edges, it still routes and accounts each one
        self._direct_allowed: dict[int, tuple[int, ...]] = (
            fleet.direct_sources(run.speed) if run.mode is Mode.REALTIME and run.direct
            else {})
        self._direct: dict[int, frozenset[int]] = {}
        self.direct_deliveries = 0
        #: per direct sender's chi key: (sender, its budget); a sender over it (a flood,
        #: valid or not) has its edges taken back: the shim forwards them from then on
        speed_h = run.speed / fleet.scenario.time.h
        self._direct_budgets: dict[str, tuple[int, RateBudget]] = {
            self.keys.chi(j): (j, RateBudget(DIRECT_RATE_FACTOR * speed_h, SHIM_DIRECT_BURST,
                                             clock=clock))
            for j in sorted({j for js in self._direct_allowed.values() for j in js})}
        self._demoted: set[int] = set()
        self._started = False  # realtime: the start message went out
        #: the logger's end-of-trace message, once it came
        self.logger_done: LoggerDone | None = None
        self._ended: bytes | None = None
        self._lost: set[int] = set()
        self._pending_control: list[Request] = []
        #: realtime net events not yet published (see flush_events)
        self._events_out: list[NetEvent] = []
        self._inbox_keys = {i: self.keys.inbox(i) for i in self.ids}
        self._acks: dict[tuple[int, int], Reply] = {}
        # lockstep: the grant each vehicle has not acknowledged yet (n, payload, tokens
        # seen from it when it was sent) and the tokens seen per vehicle; when a vehicle
        # left (simulated time), until it comes back
        self._grants: dict[int, tuple[int, bytes, int]] = {}
        #: lockstep: the vehicles the shim is waiting for (the freeze watchdog watches
        #: these only: a vehicle nobody waits for may be descheduled on a busy machine)
        self._awaiting: set[int] = set()
        self._joins: dict[int, int] = {}
        self._left_at: dict[int, float] = {}
        self._done: set[tuple[int, int]] = set()
        self._ack_seqs: dict[str, int] = {}
        self._announced = 0
        # freeze watchdog: the last heartbeat of each vehicle (monotonic s) and, for a
        # frozen one, the simulated time at which it froze
        self._beat: dict[int, float] = {}
        self._frozen: dict[int, float] = {}
        self._next_watch = 0.0
        speed = run.speed if run.mode is Mode.REALTIME else math.inf
        self.freeze_bound_s = max(2.0 * fleet.scenario.time.h / speed, FREEZE_MIN_S)
        self._t0 = fleet.scenario.time.t0
        self._wall0 = clock()

    # ------------------------------------------------------------------ outputs
    def _record_reject(self, rec: RejectRecord) -> None:
        more = f" ({rec.count} since the last report)" if rec.count > 1 else ""
        self.log(f"shim: rejected message on {rec.key} ({rec.reason}): {rec.detail}{more}")
        self.ports.put(self.keys.net_reject, encode_reject(rec))

    def sink(self, rec: Record) -> None:
        """Net events and topology announcements of :func:`drive_lockstep`."""
        if rec.kind is RecordKind.NET_EVENT:
            assert isinstance(rec.payload, NetEvent)
            self._events_out.append(rec.payload)  # sent in one batch after the round
        elif rec.kind is RecordKind.TOPOLOGY:
            assert isinstance(rec.payload, TopologyAnnouncement)
            self.flush_events()
            self._announce(rec.payload)

    def _announce(self, ann: TopologyAnnouncement) -> None:
        """Publish a version once (the lockstep driver and the control plane may both
        offer it)."""
        if ann.version <= self._announced:
            return
        self.ports.put(self.keys.topology, encode_topology(ann))
        edges = ",".join(f"{j}->{i}" for j, i in ann.edges)
        by = f", asked by {ann.requested_by}" if ann.requested_by else ""
        self.log(f"shim: topology version {ann.version} ({edges}) holds from "
                 f"t = {ann.t_effective:g} s, rho = {ann.rho:.4f}{by}")
        self._announced = max(self._announced, ann.version)

    def announce_new(self) -> None:
        for ann in self.core.versions:
            if ann.version > self._announced:
                self._announce(ann)

    # ------------------------------------------------------------------ status
    def status(self, state: RunState, **extra: Any) -> RunStatus:
        snap = self.core.snapshot()
        lost = tuple(sorted(self._lost))
        ok, detail = (True, "") if not lost else remaining_graph_report(
            self.core, set(lost), self.t)
        return RunStatus(
            state=state, t=self.t, mode=self.run.mode.value, fleet=self.run.fleet,
            grants=self.grants, delivered=snap.delivered, dropped=snap.dropped,
            dropped_by_reason=snap.dropped_by_reason,
            topology_version=self.core.active_topology(self.t).version,
            versions=snap.versions, alive=tuple(sorted(self.liveness.alive)),
            rejected=dict(self.rejects.by_reason), lost=lost,
            remaining_globally_reachable=ok, remaining_detail=detail,
            faults=tuple(self.faults), **extra,
        )

    # ------------------------------------------------------------------ events
    def now_sim(self) -> float:
        """Realtime: now on the simulated clock, s (t0 until t0's wall time has come)."""
        return self._t0 + max(0.0, self.clock() - self._wall0) * self.run.speed

    def pump(self, timeout: float) -> Event | None:
        """Handle one event (waiting at most ``timeout`` s); raise on stop or overflow."""
        if self.stop.is_set():
            raise StopRequested()
        if self.inbound.overflow:
            raise ShimError(f"{self.inbound.overflow} inbound messages dropped: the shim "
                            "cannot keep up (a vehicle floods it, or the fleet is too fast)")
        ev = self.inbound.get(timeout)
        if ev is not None:
            self.handle(ev)
        self.watch_heartbeats()
        self.reprobe()
        return ev

    # ------------------------------------------------------------------ freezes
    def on_heartbeat(self, hb: Heartbeat) -> None:
        self._beat[hb.vid] = time.monotonic()
        since = self._frozen.pop(hb.vid, None)
        if since is not None:
            self._catching_up.add(hb.vid)  # what it sends of the frozen interval is late
            self.faults.append(f"vehicle {hb.vid} frozen from t = {since:.3f} s to "
                               f"t = {self.t:.3f} s")
            self.log(f"shim: vehicle {hb.vid} resumed at t = {self.t:.3f} s (frozen since "
                     f"t = {since:.3f} s)")
            self.ports.put(self.keys.net_status, encode_status(
                self.status(RunState.VEHICLE_RESUMED, vehicle=hb.vid, since=since)))

    def close_faults(self) -> None:
        """At the end: a vehicle still frozen is a fault too; how late the fleet was."""
        for vid, since in sorted(self._frozen.items()):
            self.faults.append(f"vehicle {vid} frozen since t = {since:.3f} s, at the end")
        self._frozen.clear()
        for who, (n, worst) in self._behind.items():
            self.faults.append(f"{who}: {n} message(s) more than h = "
                               f"{self.behind_bound:g} s late, the worst by {worst:.3f} s")
        self._behind.clear()

    def fell_behind(self, who: str, vid: int | None, what: str, t: float, lag: float) -> None:
        """Realtime: ``who`` was ``lag`` s (simulated, more than the bound) late with
        ``what`` at instant t.  The first time for ``who``: a fault line, a log line and
        a ``behind`` status; then counted (see :meth:`close_faults`)."""
        n, worst = self._behind.get(who, (0, 0.0))
        self._behind[who] = (n + 1, max(worst, lag))
        if n:
            return
        msg = (f"the fleet does not keep up with speed {self.run.speed:g}: {who} was "
               f"{lag:.3f} s late (simulated) with {what} of t = {t:.3f} s, more than "
               f"h = {self.behind_bound:g} s")
        self.faults.append(msg)
        self.log(f"shim: {msg}")
        self.ports.put(self.keys.net_status, encode_status(
            self.status(RunState.BEHIND, vehicle=vid, since=t)))

    def watch_heartbeats(self) -> None:
        """Report each vehicle whose heartbeats stopped for longer than the freeze
        bound (checked at most ten times a wall second); in lockstep only the vehicles
        the shim is waiting for."""
        now = time.monotonic()
        if now < self._next_watch or not self._beat:
            return
        self._next_watch = now + 0.1
        alive = self.liveness.alive
        lockstep = self.run.mode is Mode.LOCKSTEP
        for vid, seen in self._beat.items():
            if vid in self._frozen or vid in self._lost or now - seen <= self.freeze_bound_s:
                continue
            if lockstep and vid not in self._awaiting:
                continue  # nobody waits for it: a scheduling gap of a busy machine
            last = max(seen, self.inbound.beats.get(self.keys.heartbeat(vid), seen))
            if (now - last <= self.freeze_bound_s
                    or self.keys.alive(Role.VEHICLE, vid) not in alive):
                continue
            self._frozen[vid] = self.t
            self.log(f"shim: vehicle {vid} frozen: no heartbeat for {now - last:.1f} s "
                     f"(bound {self.freeze_bound_s:.1f} s) at t = {self.t:.3f} s")
            self.ports.put(self.keys.net_status, encode_status(
                self.status(RunState.VEHICLE_FROZEN, vehicle=vid)))

    def handle(self, ev: Event) -> None:
        if isinstance(ev, Sample):
            self.on_sample(ev)
        elif isinstance(ev, Reply):
            if ev.ok is not None or (ev.vid, ev.n) not in self._acks:
                self._acks[(ev.vid, ev.n)] = ev
        elif isinstance(ev, ReplyDone):
            self._done.add((ev.vid, ev.n))
        elif isinstance(ev, Ready):
            self.on_direct(ev.vid, ev.direct)
            if self._unready.pop(ev.vid, None) is not None and ev.vid in self._rejoining:
                self._rejoining.discard(ev.vid)
                self.rejoin_realtime(ev.vid)
        elif isinstance(ev, LoggerStatus):
            try:
                self.logger_done = decode_logger_done(ev.raw)
            except MessageError as exc:
                self.log(f"shim: a bad logger status was ignored: {exc}")
        elif isinstance(ev, AliveChange):
            # the tracker is fed here, by the thread that owns the shim, so the shim's view
            # of who is alive changes only between its own steps
            self.liveness.update(ev.key, ev.alive)
            for dep in self.liveness.departures():
                self.on_departure(dep.key)
            if ev.alive:
                self.on_arrival(ev.key)
        elif ev.kind is KeyKind.CONTROL_STATUS:
            ev.query.reply(ev.query.key_expr, encode_status(self.status(RunState.RUNNING)))
        else:
            self._pending_control.append(ev)

    def on_sample(self, ev: Sample) -> Transmission | None:
        """Validate one vehicle publication; realtime routes a chi at once."""
        # lockstep: this round's grant T (no honest message is later)
        now = self.core.next_grant() if self.run.mode is Mode.LOCKSTEP else self.now_sim()
        budget = self._direct_budgets.get(ev.key)
        # charged at arrival, as the receivers' budgets are (the same stream, in order)
        if budget is not None and not budget[1].take(ev.at or None):
            self.demote(budget[0], now)
        if not ev.raw and ev.size:
            limit = (LIMITS.state if ev.key.endswith("/state") else
                     LIMITS.heartbeat if ev.key.endswith("/heartbeat") else LIMITS.chi)
            self.rejects.reject(now, ev.key, "size", f"{ev.size} bytes, more than {limit}",
                                ev.size)
            return None
        out = self.ingress.accept(ev.key, ev.raw, now)
        if isinstance(out, Heartbeat):
            self.on_heartbeat(out)
            return None
        if isinstance(out, Telemetry):
            if out.eta is not None:
                self.core.set_position(out.vehicle_id, (out.eta[0], out.eta[1]))
            return None
        if out is not None and self.run.mode is Mode.REALTIME:
            # how late it arrived (a busy shim is not the sender's lag: see run_realtime)
            arrived = now if not ev.at else self._t0 + max(
                0.0, ev.at - self._wall0) * self.run.speed
            lag = arrived - out.t
            if out.src in self._catching_up:  # late because of its recorded outage
                if lag <= self.behind_bound:
                    self._catching_up.discard(out.src)
            elif lag > self.behind_bound and out.src not in self._frozen:
                self.fell_behind(f"vehicle {out.src}", out.src, "its transmission", out.t,
                                 lag)
            # routed now; the deliveries go out once the inbound queue is drained (one
            # message per receiver for all the chi that came together: dispatch), then
            # the net events (flush_events: what only the trace needs)
            self._events_out.extend(nev for _dst, _dl, nev in self.core.route(
                out, self.core.position(out.src), down=self._lost))
        return out

    def send_due(self) -> None:
        """Realtime, once the inbound queue is drained: the deliveries due by now (one
        message per receiver), then the net events."""
        self.dispatch(self.now_sim())
        self.flush_events()

    def flush_events(self) -> None:
        """Publish the realtime net events held back by :meth:`on_sample` and
        :meth:`dispatch`, in their order (seq)."""
        events, self._events_out = self._events_out, []
        for i in range(0, len(events), NET_EVENT_BATCH_MAX):
            chunk = [encode_net_event(nev) for nev in events[i:i + NET_EVENT_BATCH_MAX]]
            self.ports.put(self.keys.net_event,
                           chunk[0] if len(chunk) == 1 else encode_net_events(chunk))

    def on_departure(self, key: str) -> None:
        try:
            info = self.keys.parse(key)
        except MessageError:
            return
        if info.role is Role.LOGGER and self.logger_done is None and (
                not self.ending or self._ended is None):
            raise ShimError("the logger left before the end of the run: the trace is "
                            "incomplete")
        if info.role is Role.VEHICLE and info.ident is not None:
            self._rejoining.discard(info.ident)
            if self.run.mode is Mode.REALTIME and not self._started and info.ident in self.ids:
                # gone before the start: its inbox is probed again until it is back
                self._unready.setdefault(info.ident, 0.0)
            else:
                self._unready.pop(info.ident, None)
        if info.role is not Role.VEHICLE or info.ident is None or self.ending:
            return
        vid = info.ident
        if vid in self._lost or vid not in self.ids or self._near_end():
            return
        self._lost.add(vid)
        self._left_at[vid] = self.t
        st = self.status(RunState.VEHICLE_LOST, vehicle=vid)
        self.faults.append(f"vehicle {vid} left at t = {self.t:.3f} s")
        self.log(f"shim: vehicle {vid} left at t = {self.t:.3f} s; {st.remaining_detail}")
        self.ports.put(self.keys.net_status, encode_status(st))

    def on_arrival(self, key: str) -> None:
        """A token appeared: a restarted vehicle that left earlier is back."""
        try:
            info = self.keys.parse(key)
        except MessageError:
            return
        if info.role is Role.LOGGER and self._ended is not None and self.logger_done is None:
            # the logger came back (it was frozen and lost its link) after the end was
            # announced: tell it again (what it missed meanwhile, it will report missing)
            self.log("shim: the logger reconnected after the end; announcing it again")
            self.ports.put(self.keys.net_status, self._ended)
            return
        if info.role is not Role.VEHICLE or info.ident not in self.ids:
            return
        vid = info.ident
        self._joins[vid] = self._joins.get(vid, 0) + 1
        left_at = self._left_at.pop(vid, None)
        if left_at is None:
            return
        self._lost.discard(vid)
        self._beat[vid] = time.monotonic()
        self.faults.append(f"vehicle {vid} restarted: out from t = {left_at:.3f} s to "
                           f"t = {self.t:.3f} s")
        self.log(f"shim: vehicle {vid} is back at t = {self.t:.3f} s (left at "
                 f"t = {left_at:.3f} s)")
        self.ports.put(self.keys.net_status, encode_status(
            self.status(RunState.VEHICLE_REJOINED, vehicle=vid, since=left_at)))
        if self.run.mode is Mode.REALTIME:
            if self._started:  # its clock and topology once its inbox is reachable
                self._rejoining.add(vid)
            self.probe(vid)  # (before the start: the common start follows the probes)

    def on_direct(self, vid: int, subscribed: tuple[int, ...]) -> None:
        """Vehicle ``vid`` subscribed to the chi of ``subscribed`` (its probe's answer):
        the edges the ACL allows and it subscribed to are direct; any other delivery to
        it goes through its inbox (a vehicle that did not subscribe loses nothing)."""
        allowed = set(self._direct_allowed.get(vid, ())) - self._demoted
        got = set(subscribed)
        if got != allowed:
            self.log(f"shim: vehicle {vid} subscribed to the chi of {sorted(got)} itself, "
                     f"direct edges allow {sorted(allowed)}: the shim forwards the others")
        self._direct[vid] = frozenset(allowed & got)

    def demote(self, src: int, now: float) -> None:
        """Sender ``src`` published chi beyond its direct-edge budget (a flood, valid or
        not): from now on the shim forwards its deliveries to every receiver.  Its
        receivers, whose allowance is ten times larger, have cut nothing of it yet; what
        still reaches them directly is a duplicate their agent drops."""
        del self._direct_budgets[self.keys.chi(src)]
        self._demoted.add(src)
        self._direct = {i: js - {src} for i, js in self._direct.items()}
        self.log(f"shim: vehicle {src} published chi beyond {SHIM_DIRECT_BURST} at once or "
                 f"{DIRECT_RATE_FACTOR:g} x its rate at t = {now:.3f} s: its direct edges go "
                 "through the shim from now on")

    def probe(self, vid: int) -> None:
        """Realtime: probe vehicle ``vid``'s inbox (again every PROBE_RETRY_S until it
        answers, see :meth:`reprobe`).  A put to a subscription the shim's router does
        not know yet is lost: across hosts a vehicle's liveliness token can reach the
        shim before the route to its inbox does."""
        self._unready[vid] = time.monotonic()
        self.ports.probe(vid)

    def reprobe(self) -> None:
        """Probe again the inboxes that have not answered for PROBE_RETRY_S."""
        if not self._unready:
            return
        now = time.monotonic()
        for vid in [v for v, t in self._unready.items() if now - t >= PROBE_RETRY_S]:
            self.probe(vid)

    def await_ready(self) -> None:
        """Realtime, before the start: probe every vehicle's inbox until all answered;
        ShimError naming those that did not within READY_TIMEOUT_S."""
        for vid in self.ids:
            self.probe(vid)
        deadline = time.monotonic() + READY_TIMEOUT_S
        while self._unready:
            left = deadline - time.monotonic()
            if left <= 0:
                raise ShimError(
                    "no answer to the probe of the inbox of vehicle(s) "
                    f"{', '.join(str(v) for v in sorted(self._unready))} within "
                    f"{READY_TIMEOUT_S:g} s: the shim cannot reach them")
            self.pump(min(left, PROBE_RETRY_S))

    def rejoin_realtime(self, vid: int) -> None:
        """Hand a restarted realtime vehicle the run's clock, what the shim already has
        from it, and the topology (the version holding now and any scheduled one)."""
        start = Start(wall0=self._wall0, t0=self._t0, speed=self.run.speed,
                      chi_seq=self.ingress.last.get(self.keys.chi(vid), -1),
                      state_seq=self.ingress.last.get(self.keys.state(vid), -1))
        inbox = self.keys.inbox(vid)
        self.ports.put(inbox, encode_inbox(start))
        # what it publishes of the instants it missed is late by the outage (recorded as
        # such), not because the fleet cannot keep up
        self._catching_up.add(vid)
        now = self.core.active_topology(self.t)
        for ann in self.core.versions:
            if ann.version >= now.version:
                self.ports.put(inbox, encode_inbox(ann.switch_for(vid)))

    def _near_end(self) -> bool:
        """Whether a vehicle leaving now has simply finished: lockstep after the final
        grant; realtime within a period (or a wall second) of the end, since each
        vehicle ends on its own clock."""
        if self.run.mode is Mode.LOCKSTEP:
            return self.core.is_final(self.t)
        slack = max(self.fleet.scenario.time.h, self.run.speed * 1.0)
        return self.t >= self.core.t_end - slack

    def handle_control(self, now: float) -> None:
        """Answer the topology requests received so far (main thread, round boundary).

        Lockstep: a change holds from the first update instant after the frontier
        ``now`` + h/2 (deterministic).  Realtime: from the first after the clock, read
        once the gains are designed, plus max(h/2, SWITCH_LEAD_WALL_S of wall time), so
        every vehicle hears of it in time on a busy machine."""
        pending, self._pending_control = self._pending_control, []
        realtime = self.run.mode is Mode.REALTIME
        lead = (max(0.5 * self.fleet.scenario.time.h, SWITCH_LEAD_WALL_S * self.run.speed)
                if realtime else None)
        for req in pending:
            payload = req.query.payload
            raw = payload.to_bytes() if payload is not None else b""
            reply, ann = self.control.topology(raw, self.now_sim if realtime else now,
                                               role=Role.OPERATOR.value, lead=lead)
            if ann is None:
                self.log("shim: topology request rejected")
            req.query.reply(req.query.key_expr, reply)
        self.announce_new()

    # ------------------------------------------------------------------ start
    def expected_roles(self) -> set[str]:
        want = {self.keys.alive(Role.VEHICLE, i) for i in self.ids}
        want.add(self.keys.alive(Role.LOGGER, 0))
        return want

    def wait_for_fleet(self) -> None:
        want = self.expected_roles()
        self.log(f"shim: waiting for {len(want)} processes to come alive")
        deadline = time.monotonic() + READY_TIMEOUT_S
        while not want <= self.liveness.alive:
            left = deadline - time.monotonic()
            if left <= 0:
                missing = sorted(want - self.liveness.alive)
                raise ShimError(f"not alive after {READY_TIMEOUT_S:g} s: {', '.join(missing)}")
            self.pump(min(left, POLL_S))
        self.liveness.departures()  # a token that came and went before the start
        now = time.monotonic()
        self._beat = {vid: now for vid in self.ids}
        self.log("shim: every process is alive")

    # ------------------------------------------------------------------ lockstep
    def run_lockstep(self) -> None:
        def before(frontier: float) -> None:
            while True:  # what is already queued (telemetry, requests)
                if self.pump(0.0) is None:
                    break
            self.handle_control(frontier)
            self.rejects.tick()

        def after(T: float, acks: Mapping[int, Ack]) -> None:
            self.flush_events()
            self.t = T
            self.grants += 1
            for i, a in acks.items():
                for kind, seq in ((KeyKind.STATE, a.state_seq), (KeyKind.CHI, a.chi_seq)):
                    if seq >= 0:
                        k = self.keys.vehicle(i, kind)
                        self._ack_seqs[k] = max(seq, self._ack_seqs.get(k, -1))

        drive_lockstep(self.core, ZenohTransport(self), self.sink, before_round=before,
                       after_round=after)

    def send_grant(self, vid: int, n: int, data: bytes) -> None:
        """Send grant ``n`` (encoded) to ``vid``; kept until acknowledged, to be sent again
        to a restarted vehicle."""
        self._grants[vid] = (n, data, self._joins.get(vid, 0))
        self._awaiting.add(vid)
        self.ports.grant(vid, n, data)

    def await_ack(self, vid: int, n: int) -> Ack:
        """Wait for vehicle ``vid``'s acknowledgement of grant ``n`` (the watchdog).

        A vehicle whose query ends without any reply died: when supervisord restarts
        it (a new liveliness token within REJOIN_S), it resumes from its checkpoint and
        the same grant is sent again; otherwise the run fails naming it.
        """
        deadline = time.monotonic() + ACK_DEADLINE_S
        while (vid, n) not in self._acks or self._acks[(vid, n)].ok is None:
            if (vid, n) in self._done:
                rep = self._acks.get((vid, n))
                if rep is not None and rep.error:
                    raise ShimError(f"vehicle {vid} did not acknowledge grant {n}: error "
                                    f"reply {rep.error}")
                self._done.discard((vid, n))
                self._acks.pop((vid, n), None)
                self._await_rejoin(vid, n)
                _n, data, _j = self._grants[vid]
                self.send_grant(vid, n, data)
                deadline = time.monotonic() + ACK_DEADLINE_S
                continue
            left = deadline - time.monotonic()
            if left <= 0:
                raise ShimError(f"vehicle {vid} did not acknowledge grant {n} within "
                                f"{ACK_DEADLINE_S:g} s (frozen or overloaded)")
            self.pump(min(left, POLL_S))
        rep = self._acks.pop((vid, n))
        self._done.discard((vid, n))
        self._awaiting.discard(vid)
        assert rep.ok is not None
        try:
            ack = decode_ack(rep.ok, vid, n)
            for tx in ack.transmissions:
                self.ingress.check_transmission(tx, self.core.next_grant())
        except MessageError as exc:
            raise ShimError(f"vehicle {vid}: bad acknowledgement of grant {n}: {exc}") from None
        return ack

    def _await_rejoin(self, vid: int, n: int) -> None:
        """Wait (at most REJOIN_S wall) for a new instance of ``vid``: a liveliness token
        declared after grant ``n`` was sent."""
        _n, _data, joins_at_grant = self._grants[vid]
        self.log(f"shim: vehicle {vid} gave no reply to grant {n}; waiting up to "
                 f"{REJOIN_S:g} s for it to be restarted")
        deadline = time.monotonic() + REJOIN_S
        while self._joins.get(vid, 0) <= joins_at_grant:
            left = deadline - time.monotonic()
            if left <= 0:
                raise ShimError(f"vehicle {vid} did not acknowledge grant {n} and was not "
                                f"restarted within {REJOIN_S:g} s")
            self.pump(min(left, POLL_S))

    # ------------------------------------------------------------------ realtime
    def dispatch(self, now: float) -> None:
        """Deliveries due by now (s) and topology switches to the inboxes; identical
        deliveries are encoded once for all their receivers.  First the frames on air
        (sonar model) whose reception has ended are judged and their net events sent."""
        self._events_out.extend(nev for _dst, _dl, nev in self.core.settle(now))
        cache: dict[tuple[int, int, float, float], bytes] = {}
        batches: dict[int, list[bytes]] = {}
        direct = self._direct
        for dst, ev in self.core.due(now):
            if isinstance(ev, Delivery):
                if ev.src in direct.get(dst, ()):
                    self.direct_deliveries += 1  # Zenoh carried the chi to dst itself
                    continue
                k = (ev.src, ev.seq, ev.t_deliver, ev.chi)
                data = cache.get(k)
                if data is None:
                    data = cache[k] = encode_inbox_item(ev)
            else:
                data = encode_inbox_item(ev)
            batches.setdefault(dst, []).append(data)
        for dst, items in batches.items():
            key = self._inbox_keys[dst]
            for i in range(0, len(items), INBOX_BATCH_MAX):
                chunk = items[i:i + INBOX_BATCH_MAX]
                self.ports.put(key, chunk[0] if len(chunk) == 1 else encode_batch(chunk))

    def run_realtime(self) -> None:
        core = self.core
        t_end = None if self.run.forever else self.fleet.t_end
        speed = self.run.speed
        self.announce_new()
        self.await_ready()  # every inbox reachable: nothing sent to one can be lost
        if self._direct_allowed:
            n = sum(len(v) for v in self._direct.values())
            self.log(f"shim: {n} direct edges (Zenoh carries their chi to the receiver; the "
                     "shim routes and accounts them)")
        # t0 a little ahead: every vehicle has the start message before its first instant
        self._wall0 = self.clock() + START_LEAD_S
        start = encode_inbox(Start(wall0=self._wall0, t0=self._t0, speed=speed))
        for i in self.ids:
            self.ports.put(self.keys.inbox(i), start)
        self._started = True
        while True:
            now = self.now_sim()
            self.t = now
            self.realtime_pass(now)
            self.rejects.tick()
            if t_end is not None and now >= t_end:
                return
            nxt = core.next_due()
            wait = POLL_S if nxt is None else min(POLL_S, max(0.0, (nxt - now) / speed))
            if self.pump(wait) is not None:
                self._pass_begun = self.clock()
                for _ in range(DRAIN_MAX):  # what arrived meanwhile, then dispatch it all
                    if self.pump(0.0) is None:
                        break

    def realtime_pass(self, now: float) -> None:
        """Realtime, at simulated time ``now`` (s): topology requests, then what is due
        (one message per receiver), then the net events; a pass over what arrived
        together (begun when the first of it was taken from the queue) that took longer
        than the bound, in simulated time, is the shim falling behind."""
        c0 = self.clock()
        self.handle_control(now)
        if self._pass_begun is not None:
            # a gain design for a topology request takes seconds and is not lag of the
            # loop (deliveries it holds up are counted late by their receivers)
            self._pass_begun += self.clock() - c0
        self.dispatch(now)
        self.flush_events()
        if self._pass_begun is not None:
            # the shim's own lag: how long a pass over what came together took
            lag = (self.clock() - self._pass_begun) * self.run.speed
            self._pass_begun = None
            if lag > self.behind_bound:
                self.fell_behind("the shim", None, "a pass over its queue", now, lag)

    # ------------------------------------------------------------------ end
    def final_seqs(self, vid: int) -> dict[str, int]:
        """The sequence numbers of vehicle ``vid``'s last transmission and last telemetry
        sample at or before t_end (its own schedule: TDMA offset, clock offset and drift
        included), by key."""
        cfg = self.fleet.configs[vid]
        t_end = self.fleet.t_end
        if cfg.law is CoordinationLaw.EVENT:
            # no schedule: the vehicle's final lockstep acknowledgement says what it sent
            # (the launcher refuses the event law in realtime)
            keys = (self.keys.chi(vid), self.keys.state(vid))
            return {k: self._ack_seqs.get(k, -1) for k in keys}
        return {self.keys.chi(vid): len(cfg.send_instants(t_end)) - 1,
                self.keys.state(vid): len(cfg.telemetry_instants(t_end)) - 1}

    def _wait(self, done: Callable[[], bool], what: Callable[[], str]) -> None:
        deadline = time.monotonic() + END_TIMEOUT_S
        while not done():
            left = deadline - time.monotonic()
            if left <= 0:
                raise ShimError(f"{what()} after {END_TIMEOUT_S:g} s")
            if self.pump(min(left, POLL_S)) is not None and self.run.mode is Mode.REALTIME:
                self.dispatch(self.now_sim())  # what the last transmissions made due

    def finish(self) -> None:
        """Close the books: wait for every vehicle's last transmission and telemetry
        sample, tell each vehicle it may leave (:class:`End`), wait for them to leave,
        announce the end with the expected sequence numbers, wait for the logger.

        Raises ShimError when a bounded wait runs out.
        """
        self.ending = True
        self.flush_events()
        want = {vid: self.final_seqs(vid) for vid in self.ids if vid not in self._lost}
        told: set[int] = set()

        def have(vid: int) -> bool:  # the samples themselves, not only their acks
            return all(self.ingress.last.get(k, -1) >= v for k, v in want[vid].items())

        self._awaiting = set(want)

        def tell() -> bool:
            for vid in want:
                if vid not in told and have(vid):
                    self.ports.put(self.keys.inbox(vid), encode_inbox(End(t=self.t)))
                    told.add(vid)
                    self._awaiting.discard(vid)
            return len(told) == len(want)

        self._wait(tell, lambda: "last messages missing from " + ", ".join(
            f"{k} (have {self._seen(k)}, want {v})" for vid in want if vid not in told
            for k, v in want[vid].items() if self._seen(k) < v))
        vehicles = {self.keys.alive(Role.VEHICLE, i) for i in self.ids}
        self._wait(lambda: not (vehicles & self.liveness.alive),
                   lambda: "vehicles still alive after the end: "
                   + ", ".join(sorted(vehicles & self.liveness.alive)))
        self.rejects.flush()
        # frames still on air (sonar model): every transmission has arrived, so nothing
        # unseen can overlap them any more -- judge them all, their events go in the trace
        self._events_out.extend(nev for _dst, _dl, nev in self.core.settle(math.inf))
        self.flush_events()  # with any routed while the vehicles finished, in seq order
        # what the trace must hold (heartbeats are liveness, not part of the trace)
        expected = {k: self._seen(k) for k in {*self.ingress.last, *self._ack_seqs}
                    if self.keys.parse(k).kind is not KeyKind.HEARTBEAT}
        expected[self.keys.net_event] = self.core.last_event_seq
        self._ended = encode_status(self.status(RunState.ENDED, expected=expected))
        self.ports.put(self.keys.net_status, self._ended)
        self.log(f"shim: run ended at t = {self.t:.3f} s; waiting for the logger to finish")
        # the logger is finished when it says so: its token also goes when it freezes
        self._wait(lambda: self.logger_done is not None,
                   lambda: "the logger did not say it finished the trace")
        done = self.logger_done
        assert done is not None
        if done.end != "ended":
            self.faults.append(f"the trace is incomplete: {done.missing} keys miss messages")
        self.log(f"shim: the logger finished ({done.end}): received {done.received}, "
                 f"written {done.written}, rejected {done.rejected}")

    def _seen(self, key: str) -> int:
        """The last sequence number received on ``key`` (-1: none)."""
        return max(self.ingress.last.get(key, -1), self._ack_seqs.get(key, -1))


class ZenohTransport:
    """:class:`cpf.sim.LockstepTransport` over Zenoh: grants are queries, acks replies."""

    def __init__(self, shim: Shim) -> None:
        self.shim = shim

    def grant(self, vid: int, grant: Grant) -> None:
        self.shim.send_grant(vid, grant.n, encode_grant(grant))

    def collect(self, vid: int, n: int) -> Ack:
        return self.shim.await_ack(vid, n)


class ZenohPorts:
    """The shim's Zenoh publishers (reliable, congestion control BLOCK: nothing is
    dropped) and its grant queries, whose replies become :class:`Inbound` events."""

    def __init__(self, session: Any, keys: Keys, ids: tuple[int, ...], inbound: Inbound
                 ) -> None:
        import zenoh

        self._zenoh = zenoh
        self.session = session
        self.keys = keys
        self.inbound = inbound
        kw = {"congestion_control": zenoh.CongestionControl.BLOCK,
              "reliability": zenoh.Reliability.RELIABLE}
        fleet_keys = (keys.net_event, keys.net_status, keys.net_reject, keys.topology)
        self._pubs = {k: session.declare_publisher(k, **kw) for k in fleet_keys}
        self._pubs.update({keys.inbox(i): session.declare_publisher(keys.inbox(i), **kw)
                           for i in ids})

    def put(self, key: str, data: bytes) -> None:
        self._pubs[key].put(data)

    def probe(self, vid: int) -> None:
        inbound = self.inbound

        def on_reply(reply: Any) -> None:
            ok = reply.ok
            if ok is None or len(ok.payload) > LIMITS.inbox:
                return
            try:
                direct = decode_ready(ok.payload.to_bytes())
            except MessageError:  # not an answer to the probe: as no answer
                return
            inbound.put(Ready(vid, direct))

        self.session.get(self.keys.inbox(vid),
                         self._zenoh.handlers.Callback(on_reply, indirect=False),
                         timeout=ACK_DEADLINE_S)

    def grant(self, vid: int, n: int, data: bytes) -> None:
        inbound = self.inbound

        def on_reply(reply: Any) -> None:
            ok = reply.ok
            if ok is not None:
                # an oversized ack is not copied: it becomes an empty (bad) one
                big = len(ok.payload) > LIMITS.ack
                inbound.put(Reply(vid, n, b"" if big else ok.payload.to_bytes(), None))
            else:
                err = reply.err.payload.to_bytes()[:512].decode(errors="replace")
                inbound.put(Reply(vid, n, None, err))

        def on_done() -> None:
            inbound.put(ReplyDone(vid, n))

        # indirect=False: the reply callback (one non-blocking put) runs on Zenoh's own
        # thread; the default starts a Python thread per query, and Thread.start waits
        # for it to run: 2-5 ms per grant on 2 busy cores, 100 grants per round in
        # sequence (BENCHMARKS.md, issue 10)
        self.session.get(self.keys.inbox(vid),
                         self._zenoh.handlers.Callback(on_reply, on_done, indirect=False),
                         payload=data, timeout=ACK_DEADLINE_S)


def declare_inputs(session: Any, keys: Keys, inbound: Inbound) -> list[Any]:
    """The shim's subscriptions and queryables; every callback only enqueues."""
    import zenoh

    def on_vehicle(sample: Any) -> None:
        payload = sample.payload
        size = len(payload)
        key = str(sample.key_expr)
        limit = (LIMITS.state if key.endswith("/state") else
                 LIMITS.heartbeat if key.endswith("/heartbeat") else LIMITS.chi)
        raw = payload.to_bytes() if size <= limit else b""
        if limit == LIMITS.heartbeat:
            inbound.beats[key] = time.monotonic()
        inbound.put(Sample(key, raw, size, time.time()))

    def on_alive(sample: Any) -> None:
        inbound.put(AliveChange(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT))

    return [
        session.declare_subscriber(keys.all_vehicles(KeyKind.CHI), on_vehicle),
        session.declare_subscriber(keys.all_vehicles(KeyKind.STATE), on_vehicle),
        session.declare_subscriber(keys.all_vehicles(KeyKind.HEARTBEAT), on_vehicle),
        session.declare_subscriber(
            keys.logger_status,
            lambda s: inbound.put(LoggerStatus(s.payload.to_bytes() if len(s.payload) <= 4096
                                               else b""))),
        session.liveliness().declare_subscriber(keys.alive_of(), on_alive, history=True),
        session.declare_queryable(keys.control_status,
                                  lambda q: inbound.put(Request(KeyKind.CONTROL_STATUS, q))),
        session.declare_queryable(keys.control_topology,
                                  lambda q: inbound.put(Request(KeyKind.CONTROL_TOPOLOGY, q))),
    ]


#: A host bundle's router configuration (:mod:`cpf.deploy.bundle`): when the run directory
#: has one, the shim's session is that host's router of a fleet across several hosts.
HOST_ROUTER_FILE = "router.json5"


def router_config_for_run(run: RunInfo, vehicle_ids: tuple[int, ...],
                          direct: Mapping[int, Sequence[int]] | None = None) -> Any:
    """The router of a run: loopback port, the run's credentials, the fleet ACL; in a
    host bundle, the bundle's ``router.json5`` (also listening for the other hosts'
    routers, its ACL covering their links too)."""
    import zenoh

    from cpf.network.zenoh_config import fleet_acl, router_config

    host_cfg = run.path / HOST_ROUTER_FILE
    if host_cfg.exists():
        try:
            return zenoh.Config.from_json5(host_cfg.read_text())
        except (OSError, zenoh.ZError) as exc:
            raise ShimError(f"{host_cfg}: cannot load the router's configuration: {exc}") \
                from None
    acl = fleet_acl(run.fleet, vehicle_ids, direct=direct)
    return router_config(run.router_port, credentials_file=run.credentials_file, acl=acl)


def main(run_dir: Path, *, log: Callable[[str], None] | None = None) -> int:
    import zenoh

    say = log or (lambda s: print(s, file=sys.stderr, flush=True))
    run = RunInfo.load(run_dir)
    stop = threading.Event()

    def handler(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    # The launcher designs the gains while the fleet starts (this process imported its
    # code meanwhile): wait for the design it is writing; design them here otherwise.
    try:
        await_design(run, stop.is_set, DESIGN_WAIT_S)
    except RunDirError as exc:
        say(f"shim: error: {exc}")
        return EXIT_FAULT
    if stop.is_set():
        say("shim: stop requested before the design was written")
        return 0
    if (run.path / DESIGN_FILE).exists():
        fleet = load_run_fleet(run)
    else:
        fleet = build_fleet(load_scenario(run.scenario_path))
        try:
            write_run_design(run, fleet.design_json())
        except OSError as exc:  # a shim started by hand, as a user who cannot write RUN
            say(f"shim: the design stays in memory (cannot write it: {exc.strerror})")
        if stop.is_set():
            say("shim: stop requested during the gain design")
            return 0
    cfg = router_config_for_run(
        run, fleet.graph.ids,
        direct=fleet.direct_sources(run.speed) if run.mode is Mode.REALTIME and run.direct
        else None)
    keys = Keys(run.fleet)
    inbound = Inbound()
    with zenoh.open(cfg) as session:
        ports = ZenohPorts(session, keys, fleet.graph.ids, inbound)
        shim = Shim(run, fleet, ports, inbound, stop, say)
        inputs = declare_inputs(session, keys, inbound)
        token = session.liveliness().declare_token(keys.alive(Role.SHIM, 0))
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
                f"{shim.core.dropped} dropped in {time.perf_counter() - t_wall:.2f} s wall; "
                f"rejected {shim.rejects.total} {shim.rejects.by_reason or ''}")
            if shim.direct_deliveries:
                say(f"shim: {shim.direct_deliveries} of the deliveries were on direct edges "
                    "(carried by Zenoh, accounted here)")
            shim.finish()
            shim.close_faults()
            if shim.faults:
                say("shim: the run completed with faults: " + "; ".join(shim.faults))
                return EXIT_FAULTS
            if shim.rejects.total:
                say(f"shim: {shim.rejects.total} vehicle messages were rejected "
                    f"{shim.rejects.by_reason} (recorded on {keys.net_reject})")
                return EXIT_REJECTED
        except StopRequested:
            say(f"shim: stop requested at t = {shim.t:.3f} s")
        except ShimError as exc:
            say(f"shim: error: {exc}")
            shim.faults.append(str(exc))
            try:
                shim.flush_events()
                shim.rejects.flush()
                ports.put(keys.net_status, encode_status(shim.status(RunState.FAULT)))
            except (CpfError, zenoh.ZError) as pub_exc:  # best effort on the way out
                say(f"shim: could not publish the fault status: {pub_exc}")
            return EXIT_FAULT
        finally:
            token.undeclare()
            for ent in inputs:
                ent.undeclare()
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
    exit_process(run_profiled(_cli, "shim"))
