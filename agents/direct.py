"""The receiver's side of the realtime direct edges (docs/protocol.md, "Direct edges").

On an edge j -> i whose link always delivers at once and unchanged (an ideal link, no
outage window, no acoustic channel), Zenoh carries chi_j from the sender to the receiver
itself: vehicle i subscribes to ``vehicle/{j}/chi`` (the fleet's ACL allows exactly
these subscriptions), and the shim, which still receives, routes and accounts every
transmission, sends no delivery on that edge.  The receiver therefore does what the
shim does before it routes:

1. the shim's own checks (:class:`cpf.network.ingress.Ingress` with the shim's bounds
   restricted to these senders, written by the launcher into the vehicle's setup): size,
   strict decoding, the sender's schedule, the clock, the end of the run, |chi|, the
   sequence (an exact replay is dropped, a forged jump refused);
2. the topology: the edge j -> i must belong to the version holding at the chi's
   instant t, as the receiver knows it from the switches the shim sends ahead of their
   instant (:meth:`DirectIn.switch`).

An accepted chi becomes the :class:`~cpf.agent.Delivery` the shim's network core makes
for that edge (delivered at t, chi unchanged).  A switch that reaches the receiver after
chi it governs were judged (the shim sends switches at least max(h/2, a wall margin)
ahead, so only a starved machine does this) re-judges them: a chi it now admits is
queued at its instant (or at once, and counted late by the agent); one it now excludes
that the agent had already applied is counted in :attr:`DirectIn.misjudged`, which the
vehicle adds to its late deliveries (a fault of the run, see cpf.analysis.faults); one
the agent had not reached yet it drops itself, after the switch.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable

from cpf.agent import TIME_TOL, Delivery, TopologySwitch, Transmission
from cpf.messages import LIMITS, Keys, Reason, RejectRecord
from cpf.network.ingress import Bounds, Ingress, RejectLog

#: Judgments a receiver keeps per direct sender for re-judging after a late switch
#: (one chi per period h per sender: this many periods).
RECENT_PERIODS = 8


class DirectIn:
    """Checks what vehicle ``vid``'s direct edges bring.

    Args:
        keys: the fleet's key space.
        vid: the receiver i.
        bounds: the shim's ingress bounds restricted to the direct senders of ``vid``
            (``bounds.configs``: their agent configurations).
        neighbors: N_i of the version the agent holds now (``version``: 1 at the start,
            a restarted vehicle's from its checkpoint).
        log: where a rejection summary goes (at most one line per second per key and
            reason, with its count).
        version: that version's number.
    """

    def __init__(self, keys: Keys, vid: int, bounds: Bounds, neighbors: tuple[int, ...],
                 log: Callable[[str], None], version: int = 1) -> None:
        self.sources = tuple(sorted(bounds.configs))
        self._log = log
        self.rejects = RejectLog(self._emit)
        self.ingress = Ingress(keys, bounds, self.rejects)
        #: version -> (t_effective s, N_i); the one the agent holds now (``version``,
        #: ``neighbors``: version 1 at the start, a restarted vehicle's from its
        #: checkpoint) from -inf, later ones from the switches
        self._versions: dict[int, tuple[float, frozenset[int]]] = {
            version: (-math.inf, frozenset(neighbors))}
        self._views: list[tuple[float, int, frozenset[int]]] = [(-math.inf, version,
                                                                   frozenset(neighbors))]
        #: recent judgments: (the delivery, whether it was accepted, the instant the agent
        #: queued it at, s)
        self._recent: deque[tuple[Delivery, bool, float]] = deque(
            maxlen=RECENT_PERIODS * max(1, len(self.sources)))
        #: senders whose chi this receiver no longer takes from Zenoh (see give_up)
        self.given_up: set[int] = set()
        self.accepted = 0
        self.not_neighbour = 0
        self.misjudged = 0

    def _emit(self, rec: RejectRecord) -> None:
        self._log(f"agent: refused direct chi on {rec.key} ({rec.reason}, {rec.count} since "
                  f"the last report): {rec.detail}")

    def oversize(self, key: str, size: int, now: float) -> None:
        """A chi of ``size`` bytes, more than the limit, arrived on ``key`` (not copied)."""
        self.rejects.reject(now, key[:256], Reason.SIZE.value,
                            f"{size} bytes, more than {LIMITS.chi}", size)

    def give_up(self, src: int) -> None:
        """``src``'s subscriber cut a flood and takes nothing more from it (what it took
        before the cut, the whole stream up to there, is judged as usual: these checks
        never miss a message they judge after).  The shim, whose allowance for the same
        stream is a tenth of this one, forwards its deliveries already."""
        if src not in self.given_up:
            self.given_up.add(src)
            self._log(f"agent: vehicle {src} sent chi beyond the direct allowance: they are "
                      "taken from the shim's deliveries from now on")

    def neighbors_at(self, t: float) -> frozenset[int]:
        """N_i of the version holding at t (s), as far as the switches received say."""
        cur = self._views[0][2]
        for t_eff, _v, nb in self._views:
            if t_eff <= t + TIME_TOL:
                cur = nb
        return cur

    def before_start(self, key: str, size: int, t: float) -> None:
        """A chi that came before a restarted receiver had the run's clock back: refused,
        as a delivery in its inbox would be (the shim may have routed it while it counted
        the receiver as down)."""
        self.rejects.reject(t, key[:256], Reason.SEQUENCE.value,
                            "a direct chi before the start message of the rejoin", size)

    def accept(self, key: str, raw: bytes, now: float, agent_t: float = -math.inf
               ) -> Delivery | None:
        """The delivery of the chi ``raw`` received on ``key`` when the receiver's clock
        reads ``now`` (s), the agent's state being at ``agent_t`` (s: the caller queues
        the delivery at max(t_deliver, agent_t)); None when refused (counted in
        :attr:`rejects`), an exact replay, or from a sender that is not a neighbour at
        its instant (counted in :attr:`not_neighbour`: the shim sent no delivery
        either)."""
        tx = self.ingress.accept(key, raw, now)
        if not isinstance(tx, Transmission):  # refused, a replay (a chi key gives no other)
            return None
        # the network core's delivery on an edge that always delivers (cpf.sim._one)
        dl = Delivery(t_deliver=tx.t, src=tx.src, chi=tx.chi, t_send=tx.t, seq=tx.seq)
        ok = dl.src in self.neighbors_at(dl.t_send)
        self._recent.append((dl, ok, max(dl.t_deliver, agent_t)))
        if not ok:
            self.not_neighbour += 1
            return None
        self.accepted += 1
        return dl

    def switch(self, sw: TopologySwitch, agent_t: float) -> list[Delivery]:
        """Record a topology switch (each version once), the agent's state being at
        ``agent_t`` (s).  Returns the deliveries that chi judged before it, at or after
        its instant, now make due (to queue, at their instant or at once); counts in
        :attr:`misjudged` those it excludes that the agent has applied already (one it
        has not reached yet is dropped by the agent itself, after the switch)."""
        if sw.version in self._versions:
            return []
        self._versions[sw.version] = (sw.t_effective, frozenset(sw.neighbors))
        self._views = sorted((t, v, nb) for v, (t, nb) in self._versions.items())
        due: list[Delivery] = []
        recent = list(self._recent)
        self._recent.clear()
        for dl, was, at in recent:
            now_ok = dl.src in self.neighbors_at(dl.t_send)
            if dl.t_send >= sw.t_effective - TIME_TOL and now_ok != was:
                if now_ok:
                    due.append(dl)
                    self.not_neighbour -= 1
                    self.accepted += 1
                elif agent_t <= at + TIME_TOL:  # not applied yet: the agent drops it itself
                    self.accepted -= 1
                    self.not_neighbour += 1
                else:
                    self.misjudged += 1
                    self._log(f"agent: topology version {sw.version} (from t = "
                              f"{sw.t_effective:g} s) arrived after the direct chi of vehicle "
                              f"{dl.src} at t = {dl.t_send:g} s was applied; that edge is not "
                              "in it (counted as a late delivery)")
            self._recent.append((dl, now_ok, at))
        return due
