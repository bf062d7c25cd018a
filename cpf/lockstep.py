"""What a vehicle does with a lockstep grant, shared by the simulator and the vehicle
process (:mod:`cpf.sim` re-exports both).  Kept apart from :mod:`cpf.sim` so that a
vehicle process imports neither the link models nor numpy."""

from __future__ import annotations

from collections.abc import Sequence

from cpf.agent import AgentCore, Telemetry, Transmission
from cpf.messages import Ack, Grant

__all__ = ["ack_of", "apply_grant"]


def apply_grant(agent: AgentCore, grant: Grant) -> list[Telemetry | Transmission]:
    """What a vehicle does with a grant: queue its events (all or nothing), integrate to
    T; returns the outputs in time order (the vehicle process and the simulator both
    call this)."""
    agent.queue_all([*grant.deliveries, *grant.switches])
    return agent.advance(grant.T)


def ack_of(agent: AgentCore, n: int, txs: Sequence[Transmission]) -> Ack:
    """The acknowledgement of grant ``n`` by ``agent`` after it applied it."""
    return Ack(vid=agent.vehicle_id, n=n, t=agent.t, next_send=agent.next_send_time(),
               state_seq=agent.last_telemetry_seq, chi_seq=agent.last_transmission_seq,
               transmissions=tuple(txs), p=agent.position(),
               p_send=agent.position_at_last_send(),
               non_neighbour=agent.non_neighbour_deliveries, stale=agent.stale_deliveries,
               unapplied=agent.causality_rejects)
