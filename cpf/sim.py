"""The reference simulator: the lockstep scheduler in one process.

The scheduler is the time authority of DESIGN.md's lockstep mode: it grants every
agent "advance to T" where T is the next transmission instant of any vehicle (or
the end of the run), routes each transmission along the edges of the current
topology through a link model, and hands the deliveries to the receivers before
the next grant.  Between transmissions agents run open loop, so a run costs
O(duration / h) grants.  The network shim runs the same scheduler over Zenoh.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Protocol

from cpf.agent import TIME_TOL, AgentCore, Delivery, Telemetry, Transmission
from cpf.messages import NetEvent, Outcome, TopologyAnnouncement


@dataclass(frozen=True)
class LinkDecision:
    """What the network does with one transmission on one edge."""

    delivered: bool
    delay: float = 0.0
    reason: str | None = None


class LinkModel(Protocol):
    """Decides delivery and delay of a transmission ``tx`` along edge src -> dst.

    Must be a pure function of its arguments (seeded by edge and instant, never by
    arrival order) so that lockstep runs are reproducible.
    """

    def decide(self, src: int, dst: int, tx: Transmission) -> LinkDecision: ...


class IdealLink:
    """The paper's network: instantaneous and lossless (delay 0)."""

    def decide(self, src: int, dst: int, tx: Transmission) -> LinkDecision:
        return LinkDecision(delivered=True, delay=0.0)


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
class Router:
    """Forwards transmissions along the current topology; the shim's core logic."""

    topology: TopologyAnnouncement
    link: LinkModel
    event_seq: int = 0
    delivered: int = 0
    dropped: int = 0

    def receivers(self, src: int) -> tuple[int, ...]:
        return tuple(sorted(i for j, i in self.topology.edges if j == src))

    def route(self, tx: Transmission) -> list[tuple[int, Delivery | None, NetEvent]]:
        """For each edge src -> dst: the delivery (None if dropped) and its net event."""
        out: list[tuple[int, Delivery | None, NetEvent]] = []
        for dst in self.receivers(tx.src):
            dec = self.link.decide(tx.src, dst, tx)
            if dec.delivered:
                if not (math.isfinite(dec.delay) and dec.delay >= 0.0):
                    raise ValueError(f"link model returned bad delay {dec.delay!r}")
                t_d = tx.t + dec.delay
                dl: Delivery | None = Delivery(
                    t_deliver=t_d, src=tx.src, chi=tx.chi, t_send=tx.t, seq=tx.seq
                )
                ev = NetEvent(
                    seq=self.event_seq,
                    src=tx.src,
                    dst=dst,
                    tx_seq=tx.seq,
                    t_send=tx.t,
                    outcome=Outcome.DELIVERED,
                    t_deliver=t_d,
                    delay=dec.delay,
                )
                self.delivered += 1
            else:
                dl = None
                ev = NetEvent(
                    seq=self.event_seq,
                    src=tx.src,
                    dst=dst,
                    tx_seq=tx.seq,
                    t_send=tx.t,
                    outcome=Outcome.DROPPED,
                    reason=dec.reason or "loss",
                )
                self.dropped += 1
            self.event_seq += 1
            out.append((dst, dl, ev))
        return out


def grant_times(next_sends: Iterable[float], t_end: float) -> float:
    """The next grant: the earliest pending transmission instant, capped at t_end."""
    return min(min(next_sends, default=t_end), t_end)


@dataclass(frozen=True)
class RunStats:
    grants: int
    transmissions: int
    delivered: int
    dropped: int
    telemetry: int


def run_lockstep(
    agents: Mapping[int, AgentCore],
    router: Router,
    t_end: float,
    sink: Sink,
    progress: Callable[[float], None] | None = None,
) -> RunStats:
    """Run all agents in one process until ``t_end`` (s), feeding every output to ``sink``.

    Order inside one grant is deterministic: agents by id, outputs in time order.
    """
    ids = sorted(agents)
    sink(Record(RecordKind.TOPOLOGY, router.topology.t_effective, router.topology))
    grants = n_tx = n_tm = 0
    while True:
        T = grant_times((agents[i].next_send_time() for i in ids), t_end)
        grants += 1
        txs: list[Transmission] = []
        for i in ids:
            for out in agents[i].advance(T):
                if isinstance(out, Telemetry):
                    n_tm += 1
                    sink(Record(RecordKind.STATE, out.t, out))
                else:
                    n_tx += 1
                    txs.append(out)
                    sink(Record(RecordKind.CHI, out.t, out))
        for tx in txs:
            for dst, dl, ev in router.route(tx):
                sink(Record(RecordKind.NET_EVENT, ev.t_send, ev))
                if dl is not None:
                    agents[dst].queue(dl)
        if progress is not None:
            progress(T)
        if T >= t_end - TIME_TOL:
            break
    return RunStats(
        grants=grants,
        transmissions=n_tx,
        delivered=router.delivered,
        dropped=router.dropped,
        telemetry=n_tm,
    )
