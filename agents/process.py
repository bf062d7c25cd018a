"""The vehicle process: one OS process per vehicle, a Zenoh adapter around ``AgentCore``.

``python -m cpf.agents.process --run-dir DIR --vehicle I``

The process builds the very same :class:`cpf.agent.AgentCore` as ``cpf simulate``
from the run's scenario and gains, connects to the shim's router as Zenoh user
``vehicle-I`` and from then on talks only through it:

* publishes telemetry on ``cpf/F/vehicle/I/state`` and each transmission of chi_I on
  ``cpf/F/vehicle/I/chi`` (reliable, congestion control BLOCK: nothing is dropped);
* learns its neighbours' chi_j only from its inbox ``cpf/F/vehicle/I/inbox``.

Time modes (one code path, two clocks):

* lockstep: the inbox is a queryable; each query is a grant "advance to T" carrying the
  deliveries due up to T.  The agent applies them, integrates, publishes its outputs
  and replies with an acknowledgement listing its transmissions and its next send
  instant.  A grant marked ``final`` ends the run.
* realtime: the inbox is a subscription; after the shim's ``start`` message the agent
  integrates up to t0 + (wall - wall0) * speed, waking at its own event instants or
  when a delivery arrives (applied at its delivery time, or now if that has passed).

Every inbox message is validated; bad ones are counted and reported on stderr,
never fatal.
"""

from __future__ import annotations

import argparse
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

from cpf.agent import AgentCore, Delivery, Telemetry, TopologySwitch, Transmission
from cpf.errors import CpfError, MessageError
from cpf.messages import (
    SCHEMA_VERSION,
    Reason,
    delivery_from_wire,
    dumps,
    key_alive,
    key_chi,
    key_inbox,
    key_state,
    loads,
    switch_from_wire,
    telemetry_to_wire,
    transmission_to_wire,
)
from cpf.rundir import Mode, Role, RunInfo, load_run_fleet, read_secret, user_name
from cpf.scenario import load_scenario

#: How often a blocked main loop wakes to check for SIGTERM, s (wall).
POLL_S = 0.2


class StopRequested(Exception):
    """SIGTERM/SIGINT arrived: leave the loop and close the session."""


@dataclass
class Counters:
    rejected: dict[str, int] = field(default_factory=dict)
    grants: int = 0
    deliveries: int = 0
    published: int = 0

    def reject(self, reason: str, detail: str) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1
        print(f"agent: rejected inbox message ({reason}): {detail}", file=sys.stderr, flush=True)


def load_core(run: RunInfo, vehicle: int) -> AgentCore:
    """The agent core of ``vehicle`` from the run's scenario and shared gains."""
    fleet = load_run_fleet(run)
    if vehicle not in fleet.configs:
        raise CpfError(f"vehicle {vehicle} is not in scenario {run.scenario_path}")
    return AgentCore(fleet.configs[vehicle])


class Outputs:
    """Publishes telemetry and transmissions of one vehicle."""

    def __init__(self, session: Any, fleet: str, vid: int, counters: Counters,
                 wall_stamp: bool) -> None:
        import zenoh

        kw = {
            "congestion_control": zenoh.CongestionControl.BLOCK,
            "reliability": zenoh.Reliability.RELIABLE,
        }
        self._state = session.declare_publisher(key_state(fleet, vid), **kw)
        self._chi = session.declare_publisher(key_chi(fleet, vid), **kw)
        self._counters = counters
        self._wall = wall_stamp

    def publish(self, outs: list[Telemetry | Transmission]) -> list[Transmission]:
        """Publish outputs; at one instant the transmission goes before the telemetry
        (it is what the other vehicles wait for)."""
        txs: list[Transmission] = []
        outs = sorted(outs, key=lambda o: (o.t, isinstance(o, Telemetry)))
        for out in outs:
            if isinstance(out, Telemetry):
                self._state.put(dumps(telemetry_to_wire(out)))
            else:
                obj = transmission_to_wire(out)
                if self._wall:
                    obj["wall_ns"] = time.time_ns()
                self._chi.put(dumps(obj))
                txs.append(out)
            self._counters.published += 1
        return txs


def parse_grant(
    obj: dict[str, Any],
) -> tuple[int, float, bool, list[Delivery | TopologySwitch]]:
    """(n, T, final, events) of a lockstep grant; MessageError when malformed."""
    if obj.get("kind") != "grant":
        raise MessageError(Reason.TYPE.value, f"expected a grant, got kind {obj.get('kind')!r}")
    n = obj.get("n")
    T = obj.get("T")
    final = obj.get("final")
    raw = obj.get("deliveries")
    if not isinstance(n, int) or isinstance(n, bool) or n < 0:
        raise MessageError(Reason.TYPE.value, "grant field 'n' is not a non-negative integer")
    if isinstance(T, bool) or not isinstance(T, int | float) or T != T or T in (
        float("inf"), float("-inf")
    ):
        raise MessageError(Reason.TYPE.value, "grant field 'T' is not a finite number")
    if not isinstance(final, bool):
        raise MessageError(Reason.TYPE.value, "grant field 'final' is not a boolean")
    if not isinstance(raw, list):
        raise MessageError(Reason.TYPE.value, "grant field 'deliveries' is not a list")
    events: list[Delivery | TopologySwitch] = []
    for d in raw:
        if not isinstance(d, dict):
            raise MessageError(Reason.TYPE.value, "a delivery is not an object")
        events.append(delivery_from_wire(d))
    switches = obj.get("switches", [])
    if not isinstance(switches, list):
        raise MessageError(Reason.TYPE.value, "grant field 'switches' is not a list")
    for sw in switches:
        if not isinstance(sw, dict):
            raise MessageError(Reason.TYPE.value, "a switch is not an object")
        events.append(switch_from_wire(sw))
    return n, float(T), final, events


def run_lockstep(core: AgentCore, session: Any, run: RunInfo, stop: threading.Event,
                 counters: Counters) -> int:
    vid = core.vehicle_id
    outputs = Outputs(session, run.fleet, vid, counters, wall_stamp=False)
    inbox: queue.Queue[Any] = queue.Queue()
    qable = session.declare_queryable(key_inbox(run.fleet, vid), inbox.put)
    token = session.liveliness().declare_token(key_alive(run.fleet, "vehicle", vid))
    try:
        last_n = -1
        while True:
            try:
                query = inbox.get(timeout=POLL_S)
            except queue.Empty:
                if stop.is_set():
                    raise StopRequested() from None
                continue
            try:
                payload = query.payload
                obj = loads(payload.to_bytes() if payload is not None else b"")
                n, T, final, dels = parse_grant(obj)
                if n <= last_n:
                    raise MessageError(Reason.SEQUENCE.value,
                                       f"grant {n} not above previous {last_n}")
                for d in dels:
                    core.queue(d)
            except (MessageError, CpfError) as exc:
                counters.reject(getattr(exc, "reason", "invalid"), str(exc))
                query.reply_err(dumps({"v": SCHEMA_VERSION, "error": str(exc)}))
                continue
            last_n = n
            counters.grants += 1
            counters.deliveries += len(dels)
            txs = outputs.publish(core.advance(T))
            pos = core.position()
            p_send = core.position_at_last_send()
            ack = {
                "v": SCHEMA_VERSION,
                "kind": "ack",
                "id": vid,
                "n": n,
                "t": core.t,
                "p": None if pos is None else list(pos),
                "p_send": None if p_send is None else list(p_send),
                "next_send": core.next_send_time(),
                "state_seq": core.last_telemetry_seq,
                "ignored": {"non_neighbour": core.rejected_events,
                            "stale": core.stale_deliveries},
                "chi_seq": core.last_transmission_seq,
                "transmissions": [transmission_to_wire(tx) for tx in txs],
            }
            query.reply(query.key_expr, dumps(ack))
            del query
            if final:
                return 0
    finally:
        token.undeclare()
        qable.undeclare()


def run_realtime(core: AgentCore, session: Any, run: RunInfo, stop: threading.Event,
                 counters: Counters, t_end: float | None) -> int:
    vid = core.vehicle_id
    outputs = Outputs(session, run.fleet, vid, counters, wall_stamp=True)
    inbox: queue.Queue[Any] = queue.Queue()
    sub = session.declare_subscriber(
        key_inbox(run.fleet, vid), lambda s: inbox.put(s.payload.to_bytes())
    )
    token = session.liveliness().declare_token(key_alive(run.fleet, "vehicle", vid))
    t0 = core.t
    speed = run.speed
    wall0: float | None = None
    try:
        while True:
            if wall0 is None:
                timeout = POLL_S
            else:
                now_sim = t0 + (time.time() - wall0) * speed
                target = now_sim if t_end is None else min(now_sim, t_end)
                outputs.publish(core.advance(target))
                if t_end is not None and target >= t_end:
                    return 0
                nxt = core.next_wake_time()
                if t_end is not None:
                    nxt = min(nxt, t_end)
                timeout = min(POLL_S, max(0.0, (nxt - t0) / speed + wall0 - time.time()))
            try:
                raw = inbox.get(timeout=timeout)
            except queue.Empty:
                if stop.is_set():
                    raise StopRequested() from None
                continue
            try:
                obj = loads(raw)
                kind = obj.get("kind")
                if kind == "start":
                    w = obj.get("wall0")
                    if isinstance(w, bool) or not isinstance(w, int | float):
                        raise MessageError(Reason.TYPE.value, "start field 'wall0' is not a number")
                    if wall0 is None:
                        wall0 = float(w)
                    continue
                if kind == "switch":
                    sw = switch_from_wire(obj)
                    if wall0 is not None:
                        outputs.publish(core.advance(t0 + (time.time() - wall0) * speed))
                    core.queue(sw, at=max(sw.t_effective, core.t))
                    continue
                d = delivery_from_wire(obj)
                if wall0 is None:
                    raise MessageError(Reason.SEQUENCE.value, "delivery before the start message")
                now_sim = t0 + (time.time() - wall0) * speed
                outputs.publish(core.advance(now_sim))
                core.queue(d, at=max(d.t_deliver, core.t))
                counters.deliveries += 1
            except (MessageError, CpfError) as exc:
                counters.reject(getattr(exc, "reason", "invalid"), str(exc))
    finally:
        token.undeclare()
        sub.undeclare()


def install_stop_handlers(stop: threading.Event) -> None:
    def handler(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)


def main(run_dir: Path, vehicle: int, *, log: Callable[[str], None] | None = None) -> int:
    """Run vehicle ``vehicle`` of the run in ``run_dir`` until the run ends."""
    import zenoh

    from cpf.network.zenoh_config import client_config

    say = log or (lambda s: print(s, file=sys.stderr, flush=True))
    run = RunInfo.load(run_dir)
    core = load_core(run, vehicle)
    stop = threading.Event()
    install_stop_handlers(stop)
    counters = Counters()
    user = user_name(Role.VEHICLE, vehicle)
    cfg = client_config(run.router_port, user=user, password=read_secret(run, user))
    scn_end = core.config.t0 + load_scenario(run.scenario_path).time.duration
    with zenoh.open(cfg) as session:
        say(f"vehicle {vehicle}: connected to {run.router_endpoint} as {user} ({run.mode.value})")
        try:
            if run.mode is Mode.LOCKSTEP:
                rc = run_lockstep(core, session, run, stop, counters)
            else:
                rc = run_realtime(core, session, run, stop, counters,
                                  None if run.forever else scn_end)
        except StopRequested:
            say(f"vehicle {vehicle}: stop requested at t = {core.t:.3f} s")
            rc = 0
    say(
        f"vehicle {vehicle}: done at t = {core.t:.3f} s; grants {counters.grants}, "
        f"deliveries {counters.deliveries}, published {counters.published}, "
        f"rejected {sum(counters.rejected.values())} {counters.rejected or ''}, "
        f"deliveries ignored: {core.rejected_events} from non-neighbours, "
        f"{core.stale_deliveries} stale or duplicate"
    )
    return rc


def _cli(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m cpf.agents.process",
        description="One vehicle of a fleet run (started by 'cpf run'/'cpf up').",
    )
    p.add_argument("--run-dir", required=True, type=Path, help="the run directory")
    p.add_argument("--vehicle", required=True, type=int, help="vehicle id")
    args = p.parse_args(argv)
    import zenoh

    try:
        return main(args.run_dir, args.vehicle)
    except CpfError as exc:
        print(f"agent {args.vehicle}: error: {exc}", file=sys.stderr)
        return 2
    except zenoh.ZError as exc:
        print(f"agent {args.vehicle}: error: Zenoh: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(_cli())
