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
from collections.abc import Callable, Mapping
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

    def topology(self, raw: bytes, now: float | Callable[[], float], role: str = "operator",
                 lead: float | None = None) -> tuple[bytes, TopologyAnnouncement | None]:
        """The reply to one request received at ``now`` (s, or a clock read after the
        gain design), and the scheduled version (None when refused).  Never raises: a
        bad request is a refusal with a reason."""
        try:
            req = decode_topology_request(raw)
            ann = topology_request(self.fleet, self.core, req.as_spec(), now,
                                   requested_by=role, lead=lead)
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
    fleet: Fleet, core: NetworkCore, req: Mapping[str, Any], now: float | Callable[[], float],
    *, requested_by: str | None = None, lead: float | None = None,
) -> TopologyAnnouncement:
    """Validate a topology request and build its announcement (gains by the scenario's rule).

    ``req``: {"edges": "j->i,..."} or {"family": NAME, "leader": ID, "p": P, "seed": S},
    checked by exactly the rules of a scenario's ``[topology]``
    (:func:`cpf.fleet.graph_for_request`).  The change holds from the first update
    instant after now + ``lead`` (default h/2), so every agent hears of it before it
    takes effect.  ``now`` (s) may be a clock: it is then read after the gain design,
    which takes a noticeable wall time (realtime runs go on meanwhile).

    Raises:
        TopologyRejected: unknown vehicle, bad syntax, no globally reachable vertex, the
            run ends first, gains too fast for the integration step, ...
    """
    from cpf.errors import GraphError, ScenarioError
    from cpf.fleet import announcement, check_integration_step, compute_gains, graph_for_request

    scn = fleet.scenario
    try:
        graph = graph_for_request(fleet, req)
    except GraphError as exc:
        raise TopologyRejected(str(exc)) from None

    def first_instant() -> float:
        t = now() if callable(now) else now
        return core.next_update_instant(t + (0.5 * scn.time.h if lead is None else lead))

    if first_instant() >= core.t_end:  # before designing anything
        raise TopologyRejected(f"the run ends at {core.t_end:g} s, before the next update "
                               f"instant {first_instant():g} s")
    try:
        gains = compute_gains(scn, graph)
        check_integration_step(scn, graph, gains.Kc)
    except ScenarioError as exc:
        raise TopologyRejected(f"gains of this topology: {exc.message}") from None
    t_eff = first_instant()
    if t_eff >= core.t_end:
        raise TopologyRejected(f"the run ends at {core.t_end:g} s, before the next update "
                               f"instant {t_eff:g} s")
    ann = announcement(scn, graph, gains, core.latest.version + 1, t_eff)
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


