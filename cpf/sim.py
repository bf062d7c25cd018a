"""The network's logic (pure) and the reference simulator built on it.

:class:`NetworkCore` is what the network shim does, without any I/O: it holds the
topology versions (each with its gains and the update instant from which it holds),
routes every transmission along the edges of the topology active at its send
instant through a link model, keeps the deliveries and topology switches due to each
vehicle until its next grant, and in lockstep mode computes the grants: "advance to
T" with T the earliest pending transmission instant of any vehicle (or the end of
the run), so a run costs O(duration / h) rounds.

:func:`run_lockstep` drives :class:`cpf.agent.AgentCore` objects in one process with
it (``cpf simulate``); ``cpf.network.shim`` drives agent processes over Zenoh with the
very same core, in the same order (by vehicle id, then time), so both produce the
same trace.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Protocol

from cpf.agent import TIME_TOL, AgentCore, Delivery, Telemetry, TopologySwitch, Transmission
from cpf.errors import CpfError
from cpf.links import LinkContext, LinkDecision
from cpf.messages import NetEvent, Outcome, TopologyAnnouncement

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


class IdealLink:
    """The paper's network: instantaneous and lossless (delay 0)."""

    def decide(
        self, src: int, dst: int, tx: Transmission, ctx: LinkContext | None = None
    ) -> Sequence[LinkDecision]:
        return (LinkDecision(delivered=True, delay=0.0, chi=tx.chi),)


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


@dataclass
class NetworkCore:
    """The shim's logic, pure: topology versions, routing, per-vehicle queues, grants.

    Args:
        ids: vehicle ids.
        t0: initial time, s.  t_end: end of the run, s (inf: run until stopped).
        h: communication period, s.
        topology: the initial topology (version 1, effective at t0).
        link: the link model.
        first_sends: each vehicle's first transmission instant, s.
    """

    ids: tuple[int, ...]
    t0: float
    t_end: float
    h: float
    topology: TopologyAnnouncement
    link: LinkModel
    first_sends: Mapping[int, float]
    versions: list[TopologyAnnouncement] = field(default_factory=list)
    next_send: dict[int, float] = field(default_factory=dict)
    pending: dict[int, list[Delivery | TopologySwitch]] = field(default_factory=dict)
    positions: dict[int, Position] = field(default_factory=dict)
    frontier: float = -math.inf
    event_seq: int = 0
    delivered: int = 0
    dropped: int = 0
    dropped_by_reason: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.versions = [self.topology]
        self.next_send = {i: float(self.first_sends[i]) for i in self.ids}
        self.pending = {i: [] for i in self.ids}
        self.positions = {i: None for i in self.ids}
        self.frontier = self.t0

    # ------------------------------------------------------------------ topology
    def active_topology(self, t: float) -> TopologyAnnouncement:
        """The topology version holding at instant t (s)."""
        cur = self.versions[0]
        for v in self.versions:
            if v.t_effective <= t + TIME_TOL:
                cur = v
        return cur

    @property
    def latest(self) -> TopologyAnnouncement:
        return self.versions[-1]

    def next_update_instant(self, t: float) -> float:
        """The first update instant t_k = t0 + k h strictly after t (s)."""
        k = math.floor((t - self.t0) / self.h + TIME_TOL) + 1
        return self.t0 + max(k, 0) * self.h

    def schedule(self, ann: TopologyAnnouncement) -> None:
        """Adopt a new topology version from ``ann.t_effective`` on.

        Raises:
            TopologyRejected: the version or instant is inconsistent (not increasing,
                in the past of what was already granted, not an update instant).
        """
        if ann.version != self.latest.version + 1:
            raise TopologyRejected(f"version {ann.version} does not follow {self.latest.version}")
        if ann.t_effective <= self.frontier + TIME_TOL or ann.t_effective < self.latest.t_effective:
            raise TopologyRejected(
                f"effective instant {ann.t_effective:g} s is not after the current time "
                f"{self.frontier:g} s"
            )
        k = (ann.t_effective - self.t0) / self.h
        if abs(k - round(k)) > 1e-9 * max(1.0, abs(k)):
            raise TopologyRejected(f"effective instant {ann.t_effective:g} s is not an update "
                                   "instant t0 + k h")
        if tuple(ann.ids) != tuple(self.ids):
            raise TopologyRejected("the vehicle set cannot change")
        self.versions.append(ann)
        for i in self.ids:
            self.pending[i].append(ann.switch_for(i))

    # ------------------------------------------------------------------ lockstep
    def next_grant(self) -> float:
        """The next grant T: the earliest pending transmission instant, capped at t_end."""
        return min(min(self.next_send.values(), default=self.t_end), self.t_end)

    def is_final(self, T: float) -> bool:
        return T >= self.t_end - TIME_TOL

    def take(self, vid: int) -> list[Delivery | TopologySwitch]:
        """Deliveries and switches to hand to ``vid`` with its next grant."""
        out = self.pending[vid]
        self.pending[vid] = []
        return out

    def granted(self, T: float) -> None:
        """Record that every vehicle has been granted up to T (s)."""
        self.frontier = max(self.frontier, T)

    def report(self, vid: int, next_send: float, position: Position) -> None:
        """A vehicle's acknowledgement: its next transmission instant and position."""
        if not math.isfinite(next_send) or next_send < self.frontier - TIME_TOL:
            raise CpfError(f"vehicle {vid}: next send instant {next_send!r} is in the past")
        self.next_send[vid] = next_send
        if position is not None:
            self.positions[vid] = position

    # ------------------------------------------------------------------ routing
    def receivers(self, src: int, t: float) -> tuple[int, ...]:
        return tuple(sorted(i for j, i in self.active_topology(t).edges if j == src))

    def route(
        self, tx: Transmission, src_pos: Position = None
    ) -> list[tuple[int, Delivery | None, NetEvent]]:
        """Each edge src -> dst of the topology active at tx.t: deliveries and net events.

        Deliveries are also queued for their receivers (see :meth:`take`).
        """
        if src_pos is not None:
            self.positions[tx.src] = src_pos
        out: list[tuple[int, Delivery | None, NetEvent]] = []
        for dst in self.receivers(tx.src, tx.t):
            ctx = LinkContext(src_xy=self.positions.get(tx.src), dst_xy=self.positions.get(dst))
            decisions = self.link.decide(tx.src, dst, tx, ctx)
            if not decisions:
                raise CpfError(f"link model returned no decision for {tx.src}->{dst}")
            for dec in decisions:
                out.append(self._one(tx, dst, dec))
        return out

    def _one(
        self, tx: Transmission, dst: int, dec: LinkDecision
    ) -> tuple[int, Delivery | None, NetEvent]:
        seq = self.event_seq
        self.event_seq += 1
        if not dec.delivered:
            reason = dec.reason or "loss"
            self.dropped += 1
            self.dropped_by_reason[reason] = self.dropped_by_reason.get(reason, 0) + 1
            ev = NetEvent(seq=seq, src=tx.src, dst=dst, tx_seq=tx.seq, t_send=tx.t,
                          outcome=Outcome.DROPPED, reason=reason)
            return dst, None, ev
        if not (math.isfinite(dec.delay) and dec.delay >= 0.0):
            raise CpfError(f"link model returned bad delay {dec.delay!r}")
        t_d = tx.t + dec.delay
        chi = tx.chi if dec.chi is None else dec.chi
        dl = Delivery(t_deliver=t_d, src=tx.src, chi=chi, t_send=tx.t, seq=tx.seq)
        self.pending[dst].append(dl)
        self.delivered += 1
        ev = NetEvent(seq=seq, src=tx.src, dst=dst, tx_seq=tx.seq, t_send=tx.t,
                      outcome=Outcome.DELIVERED, t_deliver=t_d, delay=dec.delay)
        return dst, dl, ev


@dataclass(frozen=True)
class RunStats:
    grants: int
    transmissions: int
    delivered: int
    dropped: int
    telemetry: int
    topology_versions: int


def run_lockstep(
    agents: Mapping[int, AgentCore],
    core: NetworkCore,
    sink: Sink,
    progress: Callable[[float], None] | None = None,
) -> RunStats:
    """Run all agents in one process with ``core`` as the network, until core.t_end.

    Order inside one grant is deterministic: agents by id, outputs in time order,
    then routing of the transmissions in that order -- exactly what the shim does.
    """
    ids = sorted(agents)
    announced = 0
    grants = n_tx = n_tm = 0
    while True:
        while announced < len(core.versions):
            ann = core.versions[announced]
            sink(Record(RecordKind.TOPOLOGY, ann.t_effective, ann))
            announced += 1
        T = core.next_grant()
        final = core.is_final(T)
        grants += 1
        txs: list[tuple[Transmission, Position]] = []
        for i in ids:
            agent = agents[i]
            for ev in core.take(i):
                agent.queue(ev)
            for out in agent.advance(T):
                if isinstance(out, Telemetry):
                    n_tm += 1
                    sink(Record(RecordKind.STATE, out.t, out))
                else:
                    n_tx += 1
                    txs.append((out, agent.position_at_last_send()))
                    sink(Record(RecordKind.CHI, out.t, out))
        core.granted(T)
        for i in ids:
            core.report(i, agents[i].next_send_time(), agents[i].position())
        for tx, pos in txs:
            for _dst, _dl, net_ev in core.route(tx, pos):
                sink(Record(RecordKind.NET_EVENT, net_ev.t_send, net_ev))
        if progress is not None:
            progress(T)
        if final:
            break
    return RunStats(
        grants=grants, transmissions=n_tx, delivered=core.delivered, dropped=core.dropped,
        telemetry=n_tm, topology_versions=len(core.versions),
    )
