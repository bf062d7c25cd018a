"""The shim's control plane: topology requests and the lost-vehicle report (pure).

``cpf topology set`` sends a :class:`cpf.messages.TopologyRequest` on
``control/topology``; :class:`ControlPlane` validates it (known vehicles, virtual
vehicles do not receive, a globally reachable vertex), designs its gains by the
scenario's rule, schedules it on the :class:`cpf.sim.NetworkCore` from the first
update instant after now + h/2 (so every agent hears of it in time) and answers a
:class:`cpf.messages.TopologyReply`.  No I/O: the shim hands it bytes and publishes
what it returns.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from cpf.errors import CpfError, MessageError
from cpf.fleet import Fleet
from cpf.messages import (
    TopologyAnnouncement,
    TopologyReply,
    decode_topology_request,
    encode_topology_reply,
)
from cpf.sim import NetworkCore, TopologyRejected


class ControlPlane:
    """Answers topology requests for one run (owned by the shim's main thread)."""

    def __init__(self, fleet: Fleet, core: NetworkCore) -> None:
        self.fleet = fleet
        self.core = core
        self.accepted = 0
        self.rejected = 0

    def topology(self, raw: bytes, now: float, role: str = "operator"
                 ) -> tuple[bytes, TopologyAnnouncement | None]:
        """The reply to one request received at ``now`` (s), and the scheduled version
        (None when refused).  Never raises: a bad request is a refusal with a reason."""
        try:
            req = decode_topology_request(raw)
            ann = topology_request(self.fleet, self.core, req.as_spec(), now,
                                   requested_by=role)
            self.core.schedule(ann)
        except (MessageError, TopologyRejected) as exc:
            self.rejected += 1
            return encode_topology_reply(TopologyReply(accepted=False, reason=str(exc))), None
        except CpfError as exc:  # gain design failed, ...
            self.rejected += 1
            return encode_topology_reply(TopologyReply(
                accepted=False, reason=f"cannot design gains: {exc}")), None
        self.accepted += 1
        reply = TopologyReply(accepted=True, version=ann.version, t_effective=ann.t_effective,
                              rho=ann.rho, Kc=ann.Kc,
                              edges=",".join(f"{j}->{i}" for j, i in ann.edges))
        return encode_topology_reply(reply), ann


def topology_request(
    fleet: Fleet, core: NetworkCore, req: Mapping[str, Any], now: float, *,
    requested_by: str | None = None,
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
    ann = announcement(fleet.scenario, graph, gains, core.latest.version + 1, t_eff)
    return dataclasses.replace(ann, requested_by=requested_by)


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


