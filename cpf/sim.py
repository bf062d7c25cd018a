"""The network's logic (pure) and the reference simulator built on it.

:class:`NetworkCore` is what the network shim does, without any I/O: it holds the
topology versions (each with its gains and the update instant from which it holds),
routes every transmission along the edges of the topology active at its send
instant through a link model, keeps the deliveries and topology switches due to each
vehicle until its next grant, and in lockstep mode computes the grants: "advance to
T" with T the earliest pending transmission instant of any vehicle (or the end of
the run), so a run costs O(duration / h) rounds.

:func:`drive_lockstep` is the lockstep sequence, written once, over a small
:class:`LockstepTransport` interface: :func:`run_lockstep` (``cpf simulate``) runs it
over :class:`InProcessTransport` (agents in this process) and ``cpf.network.shim``
over Zenoh (agent processes), so both produce the same trace.  In realtime the
core keeps the deliveries in a timer heap (:meth:`NetworkCore.due`).
"""

from __future__ import annotations

import dataclasses
import enum
import heapq
import math
from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Protocol

from cpf.agent import (
    TIME_TOL,
    AgentCore,
    Delivery,
    Telemetry,
    TopologySwitch,
    Transmission,
    is_update_instant,
    next_update_instant,
)
from cpf.errors import CpfError
from cpf.links import LinkContext, LinkDecision, NetworkModel
from cpf.lockstep import ack_of, apply_grant
from cpf.messages import Ack, Grant, NetEvent, Outcome, TopologyAnnouncement

Position = tuple[float, float] | None


class LinkModel(Protocol):
    """Decides the fate of a transmission ``tx`` along edge src -> dst.

    Returns one decision per copy delivered (several with duplication) or a single
    dropped decision.  Must be a pure function of its arguments and of the edge's
    earlier transmissions (seeded by edge and instant, never by arrival order), so
    lockstep runs are reproducible.
    """

    def decide(
        self, src: int, dst: int, tx: Transmission, ctx: LinkContext | None = None
    ) -> Sequence[LinkDecision]: ...


#: Drop reason of a delivery to a vehicle whose process is gone.
RECEIVER_DOWN = "receiver-down"


class TopologyRejected(CpfError):
    """A topology change request was refused; the message says why."""


class RecordKind(enum.Enum):
    STATE = "state"
    CHI = "chi"
    NET_EVENT = "net_event"
    TOPOLOGY = "topology"


@dataclass(frozen=True)
class Record:
    """One output of a run, in the order it was produced."""

    kind: RecordKind
    t: float
    payload: Telemetry | Transmission | NetEvent | TopologyAnnouncement


Sink = Callable[[Record], None]


@dataclass(frozen=True)
class CoreSnapshot:
    """An immutable view of a :class:`NetworkCore` (taken by the thread that owns it)."""

    frontier: float
    delivered: int
    dropped: int
    dropped_by_reason: Mapping[str, int]
    events: int
    versions: tuple[TopologyAnnouncement, ...]
    pending_timers: int


class NetworkCore:
    """The shim's logic, pure: topology versions, routing, per-vehicle queues, grants.

    Its state is private; one thread owns it (the simulator's, or the shim's main
    loop) and others see it through :meth:`snapshot`.

    Args:
        ids: vehicle ids.
        t0: initial time, s.  t_end: end of the run, s (inf: run until stopped).
        h: communication period, s.
        topology: the initial topology (version 1, effective at t0).
        link: the link model.
        first_sends: each vehicle's first transmission instant, s.
    """

    def __init__(self, *, ids: tuple[int, ...], t0: float, t_end: float, h: float,
                 topology: TopologyAnnouncement, link: LinkModel,
                 first_sends: Mapping[int, float]) -> None:
        self.ids = tuple(ids)
        self.t0 = t0
        self.t_end = t_end
        self.h = h
        self._link = link
        self._versions: list[TopologyAnnouncement] = [topology]
        #: out-neighbours of each sender, by topology version (see receivers)
        self._receivers: dict[int, dict[int, tuple[int, ...]]] = {}
        self._next_send = {i: float(first_sends[i]) for i in self.ids}
        self._pending: dict[int, list[Delivery | TopologySwitch]] = {i: [] for i in self.ids}
        self._positions: dict[int, Position] = {i: None for i in self.ids}
        self._frontier = t0
        self._event_seq = 0
        self._delivered = 0
        self._dropped = 0
        self._dropped_by_reason: dict[str, int] = {}
        # realtime: deliveries waiting for their delivery instant (t_deliver, order, dst)
        self._timers: list[tuple[float, int, int, Delivery]] = []
        self._order = 0
        # sonar model: frames on air, held until no unseen frame can overlap them
        self._medium = link if isinstance(link, NetworkModel) and link.shares_medium else None
        self._on_air: list[tuple[Transmission, int, LinkDecision]] = []

    # ------------------------------------------------------------------ queries
    @property
    def frontier(self) -> float:
        """Time up to which every vehicle has been granted (lockstep) or now (realtime), s."""
        return self._frontier

    @property
    def versions(self) -> tuple[TopologyAnnouncement, ...]:
        return tuple(self._versions)

    @property
    def latest(self) -> TopologyAnnouncement:
        return self._versions[-1]

    @property
    def last_event_seq(self) -> int:
        """Sequence number of the last net event (-1: none yet)."""
        return self._event_seq - 1

    @property
    def delivered(self) -> int:
        return self._delivered

    @property
    def dropped(self) -> int:
        return self._dropped

    def position(self, vid: int) -> Position:
        return self._positions.get(vid)

    def snapshot(self) -> CoreSnapshot:
        return CoreSnapshot(frontier=self._frontier, delivered=self._delivered,
                            dropped=self._dropped,
                            dropped_by_reason=dict(self._dropped_by_reason),
                            events=self._event_seq, versions=tuple(self._versions),
                            pending_timers=len(self._timers))

    # ------------------------------------------------------------------ topology
    def active_topology(self, t: float) -> TopologyAnnouncement:
        """The topology version holding at instant t (s)."""
        cur = self._versions[0]
        for v in self._versions:
            if v.t_effective <= t + TIME_TOL:
                cur = v
        return cur

    def next_update_instant(self, t: float) -> float:
        """The first update instant t_k = t0 + k h strictly after t (s)."""
        return next_update_instant(self.t0, self.h, t, strict=True)

    def schedule(self, ann: TopologyAnnouncement) -> None:
        """Adopt a new topology version from ``ann.t_effective`` on.

        Raises:
            TopologyRejected: the version or instant is inconsistent (not increasing,
                in the past of what was already granted, not an update instant).
        """
        if ann.version != self.latest.version + 1:
            raise TopologyRejected(f"version {ann.version} does not follow {self.latest.version}")
        if (ann.t_effective <= self._frontier + TIME_TOL
                or ann.t_effective < self.latest.t_effective):
            raise TopologyRejected(
                f"effective instant {ann.t_effective:g} s is not after the current time "
                f"{self._frontier:g} s"
            )
        if not is_update_instant(self.t0, self.h, ann.t_effective):
            raise TopologyRejected(f"effective instant {ann.t_effective:g} s is not an update "
                                   "instant t0 + k h")
        if tuple(ann.ids) != tuple(self.ids):
            raise TopologyRejected("the vehicle set cannot change")
        self._versions.append(ann)
        for i in self.ids:
            self._pending[i].append(ann.switch_for(i))

    # ------------------------------------------------------------------ lockstep
    def next_grant(self) -> float:
        """The next grant T: the earliest pending transmission instant, capped at t_end."""
        return min(min(self._next_send.values(), default=self.t_end), self.t_end)

    def is_final(self, T: float) -> bool:
        return T >= self.t_end - TIME_TOL

    def take(self, vid: int) -> list[Delivery | TopologySwitch]:
        """Deliveries and switches to hand to ``vid`` with its next grant."""
        out = self._pending[vid]
        self._pending[vid] = []
        return out

    def granted(self, T: float) -> None:
        """Record that every vehicle has been granted up to T (s)."""
        self._frontier = max(self._frontier, T)

    def report(self, vid: int, next_send: float, position: Position) -> None:
        """A vehicle's acknowledgement: its next transmission instant and position."""
        if not math.isfinite(next_send) or next_send < self._frontier - TIME_TOL:
            raise CpfError(f"vehicle {vid}: next send instant {next_send!r} is in the past")
        self._next_send[vid] = next_send
        if position is not None:
            self._positions[vid] = position

    def set_position(self, vid: int, position: Position) -> None:
        """The latest known position (x, y) of ``vid``, m (telemetry in realtime)."""
        if vid in self._positions and position is not None:
            self._positions[vid] = position

    # ------------------------------------------------------------------ realtime
    def due(self, now: float) -> list[tuple[int, Delivery | TopologySwitch]]:
        """Realtime: what is to be sent now, as (receiver, event) in order.

        Topology switches go out at once (each agent applies them at their instant);
        deliveries wait in a timer heap until their delivery instant t_deliver <= now
        (s); the heap is ordered by (t_deliver, routing order), so equal instants leave
        in the order they were routed.
        """
        out: list[tuple[int, Delivery | TopologySwitch]] = []
        for i in self.ids:
            for ev in self.take(i):
                if isinstance(ev, Delivery):
                    self._order += 1
                    heapq.heappush(self._timers, (ev.t_deliver, self._order, i, ev))
                else:
                    out.append((i, ev))
        while self._timers and self._timers[0][0] <= now + TIME_TOL:
            _, _, dst, dl = heapq.heappop(self._timers)
            out.append((dst, dl))
        self._frontier = max(self._frontier, now)
        return out

    def next_due(self) -> float | None:
        """Realtime: the earliest delivery instant still waiting, or reception end of a
        frame on air (sonar model, see :meth:`settle`), s; None: nothing."""
        nxt = self._timers[0][0] if self._timers else None
        for _tx, _dst, dec in self._on_air:
            assert dec.rx_end is not None
            if nxt is None or dec.rx_end < nxt:
                nxt = dec.rx_end
        return nxt

    # ------------------------------------------------------------------ routing
    def receivers(self, src: int, t: float) -> tuple[int, ...]:
        """The out-neighbours of ``src`` in the version holding at t (s), in id order."""
        ann = self.active_topology(t)
        out = self._receivers.get(ann.version)
        if out is None:  # once per version: a scan of its edges for every sender
            by_src: dict[int, list[int]] = {}
            for j, i in ann.edges:
                by_src.setdefault(j, []).append(i)
            out = self._receivers[ann.version] = {j: tuple(sorted(v))
                                                  for j, v in by_src.items()}
        return out.get(src, ())

    def route(
        self, tx: Transmission, src_pos: Position = None, down: Collection[int] = ()
    ) -> list[tuple[int, Delivery | None, NetEvent]]:
        """Each edge src -> dst of the topology active at tx.t: deliveries and net events.

        Deliveries are also queued for their receivers (see :meth:`take`).  A receiver
        in ``down`` (its process is gone, realtime) gets a dropped event with reason
        ``receiver-down``; the link model still decides, so its random draws do not
        depend on the outage.

        With a shared acoustic medium (sonar model) the frame first goes on the air
        (heard by every vehicle with a position, whatever the topology), and a delivered
        frame is held, not returned: :meth:`settle` returns it once no frame still
        unseen can overlap its reception.
        """
        if src_pos is not None:
            self._positions[tx.src] = src_pos
        medium = self._medium
        if medium is not None:
            medium.transmit(tx, self._positions)
        out: list[tuple[int, Delivery | None, NetEvent]] = []
        for dst in self.receivers(tx.src, tx.t):
            ctx = LinkContext(src_xy=self._positions.get(tx.src),
                              dst_xy=self._positions.get(dst))
            decisions = self._link.decide(tx.src, dst, tx, ctx)
            if not decisions:
                raise CpfError(f"link model returned no decision for {tx.src}->{dst}")
            if dst in down:
                decisions = (dataclasses.replace(
                    decisions[0], delivered=False, delay=0.0, chi=None, reason=RECEIVER_DOWN,
                    rx_start=None, rx_end=None),)
            for dec in decisions:
                if medium is not None and dec.delivered and dec.rx_end is not None:
                    self._on_air.append((tx, dst, dec))
                else:
                    out.append(self._one(tx, dst, dec))
        return out

    def settle(self, horizon: float) -> list[tuple[int, Delivery | None, NetEvent]]:
        """Judge the frames on air whose reception ends by ``horizon`` (s), in routing order.

        ``horizon``: no transmission still to be routed starts before it (lockstep: the
        next grant, inf at the end; realtime: now).  Such a frame cannot overlap a
        reception that ends by then, so half-duplex and collisions are decided exactly.
        Returns their deliveries (also queued, see :meth:`take`) or drops, as
        :meth:`route` does; nothing without a shared medium.
        """
        medium = self._medium
        if medium is None:
            return []
        if not self._on_air:
            medium.forget(horizon)  # frames dropped before the medium still occupied it
            return []
        out: list[tuple[int, Delivery | None, NetEvent]] = []
        keep: list[tuple[Transmission, int, LinkDecision]] = []
        for tx, dst, dec in self._on_air:
            assert dec.rx_end is not None and dec.rx_start is not None
            if dec.rx_end > horizon + TIME_TOL:
                keep.append((tx, dst, dec))
                continue
            why = medium.verdict(tx.src, dst, tx.seq)
            if why is not None:
                dec = dataclasses.replace(dec, delivered=False, delay=0.0, chi=None,
                                          reason=why.value)
            out.append(self._one(tx, dst, dec))
        self._on_air = keep
        oldest = min((d.rx_start for _t, _d, d in keep if d.rx_start is not None),
                     default=horizon)
        medium.forget(min(horizon, oldest))
        return out

    def _one(
        self, tx: Transmission, dst: int, dec: LinkDecision
    ) -> tuple[int, Delivery | None, NetEvent]:
        seq = self._event_seq
        self._event_seq += 1
        if not dec.delivered:
            reason = dec.reason or "loss"
            self._dropped += 1
            self._dropped_by_reason[reason] = self._dropped_by_reason.get(reason, 0) + 1
            ev = NetEvent(seq=seq, src=tx.src, dst=dst, tx_seq=tx.seq, t_send=tx.t,
                          outcome=Outcome.DROPPED, reason=reason, range_m=dec.range_m,
                          snr_db=dec.snr_db, p_loss=dec.p_loss)
            return dst, None, ev
        if not (math.isfinite(dec.delay) and dec.delay >= 0.0):
            raise CpfError(f"link model returned bad delay {dec.delay!r}")
        t_d = tx.t + dec.delay
        chi = tx.chi if dec.chi is None else dec.chi
        dl = Delivery(t_deliver=t_d, src=tx.src, chi=chi, t_send=tx.t, seq=tx.seq)
        self._pending[dst].append(dl)
        self._delivered += 1
        ev = NetEvent(seq=seq, src=tx.src, dst=dst, tx_seq=tx.seq, t_send=tx.t,
                      outcome=Outcome.DELIVERED, t_deliver=t_d, delay=dec.delay,
                      range_m=dec.range_m, snr_db=dec.snr_db, p_loss=dec.p_loss)
        return dst, dl, ev


# =========================================================================== lockstep
class LockstepTransport(Protocol):
    """How the lockstep driver reaches the vehicles.

    ``grant`` hands vehicle ``grant``'s receiver its grant (deliveries and switches
    due, advance to T); ``collect`` returns its acknowledgement once it has
    integrated.  The driver sends every grant of a round before collecting any ack,
    so vehicle processes integrate in parallel.
    """

    def grant(self, vid: int, grant: Grant) -> None: ...

    def collect(self, vid: int, n: int) -> Ack: ...


def make_grant(n: int, T: float, final: bool, events: Sequence[Delivery | TopologySwitch]
               ) -> Grant:
    """Grant ``n``: advance to T (s) with the events due (deliveries, then switches)."""
    return Grant(n=n, T=T, final=final,
                 deliveries=tuple(e for e in events if isinstance(e, Delivery)),
                 switches=tuple(e for e in events if isinstance(e, TopologySwitch)))


@dataclass
class InProcessTransport:
    """The simulator's transport: the agents live in this process; their telemetry and
    transmissions go to ``sink`` as they are produced (agent by agent, by id)."""

    agents: Mapping[int, AgentCore]
    sink: Sink
    _grants: dict[int, Grant] = field(default_factory=dict)
    telemetry: int = 0
    transmissions: int = 0

    def grant(self, vid: int, grant: Grant) -> None:
        self._grants[vid] = grant

    def collect(self, vid: int, n: int) -> Ack:
        agent = self.agents[vid]
        txs: list[Transmission] = []
        for out in apply_grant(agent, self._grants.pop(vid)):
            if isinstance(out, Telemetry):
                self.telemetry += 1
                self.sink(Record(RecordKind.STATE, out.t, out))
            else:
                self.transmissions += 1
                txs.append(out)
                self.sink(Record(RecordKind.CHI, out.t, out))
        return ack_of(agent, n, txs)


@dataclass(frozen=True)
class RunStats:
    grants: int
    transmissions: int
    delivered: int
    dropped: int
    telemetry: int
    topology_versions: int


def drive_lockstep(
    core: NetworkCore,
    transport: LockstepTransport,
    sink: Sink,
    *,
    before_round: Callable[[float], None] | None = None,
    after_round: Callable[[float, Mapping[int, Ack]], None] | None = None,
) -> int:
    """The lockstep sequence, the one copy of it (simulator and shim).

    Each round: announce new topology versions to ``sink``; ``before_round(frontier)``
    (the shim answers control requests there); T = the next grant; grant every
    vehicle (by id) its deliveries and switches; collect every ack; the core records
    the grant, each vehicle's next send instant and position; the transmissions of
    the round are routed in the order vehicle id, then time, and their net events go
    to ``sink``, then those of the frames on air that the core can now settle
    (:meth:`NetworkCore.settle`); ``after_round(T, acks)``.  Returns the number of rounds.
    """
    ids = sorted(core.ids)
    announced = 0
    n = 0
    while True:
        if before_round is not None:
            before_round(core.frontier)
        versions = core.versions
        while announced < len(versions):
            ann = versions[announced]
            sink(Record(RecordKind.TOPOLOGY, ann.t_effective, ann))
            announced += 1
        T = core.next_grant()
        final = core.is_final(T)
        for i in ids:
            transport.grant(i, make_grant(n, T, final, core.take(i)))
        acks = {i: transport.collect(i, n) for i in ids}
        core.granted(T)
        for i in ids:
            core.report(i, acks[i].next_send, acks[i].p)
        for i in ids:
            for tx in acks[i].transmissions:
                for _dst, _dl, net_ev in core.route(tx, acks[i].p_send):
                    sink(Record(RecordKind.NET_EVENT, net_ev.t_send, net_ev))
        # frames on air (sonar model) that nothing sent from the next grant on can touch
        for _dst, _dl, net_ev in core.settle(math.inf if final else core.next_grant()):
            sink(Record(RecordKind.NET_EVENT, net_ev.t_send, net_ev))
        n += 1
        if after_round is not None:
            after_round(T, acks)
        if final:
            return n


def run_lockstep(
    agents: Mapping[int, AgentCore],
    core: NetworkCore,
    sink: Sink,
    progress: Callable[[float], None] | None = None,
) -> RunStats:
    """Run all agents in one process with ``core`` as the network, until core.t_end
    (the reference simulator: :func:`drive_lockstep` over :class:`InProcessTransport`)."""
    transport = InProcessTransport(agents, sink)
    after = None if progress is None else (lambda T, _acks: progress(T))
    rounds = drive_lockstep(core, transport, sink, after_round=after)
    return RunStats(
        grants=rounds, transmissions=transport.transmissions, delivered=core.delivered,
        dropped=core.dropped, telemetry=transport.telemetry,
        topology_versions=len(core.versions),
    )
