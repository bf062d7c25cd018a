"""A realtime vehicle applies a delivery that arrives shortly after its instant at the
instant itself (issue 10): its state may lag the clock by LAG_FRACTION h between its
output instants.  One real vehicle loop (``run_realtime``) on a real Zenoh router
session that plays the shim: it replays, each a little after its delivery instant, what
``cpf simulate`` delivered to that vehicle, and the vehicle's telemetry is then the
simulator's, record for record.  Without the lag the same late deliveries change it.
"""

from __future__ import annotations

import json
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from cpf.agent import AgentCore, Delivery
from cpf.commands import Summary, simulate
from cpf.fleet import build_fleet
from cpf.messages import End, Keys, Start, encode_inbox
from cpf.rundir import Mode, RunInfo
from cpf.scenario import parse_scenario
from cpf.trace import iter_messages

ROOT = Path(__file__).resolve().parents[2]
VID = 2  # the paper's vehicle 2: one in-neighbour (vehicle 3), h = 10 s, dt = 0.05 s
SPEED = 4.0  # h is 2.5 s of wall time, the lag 0.05 h 125 ms, a step dt 12.5 ms
LATE_WALL_S = 0.025  # each delivery arrives 25 ms after its instant: two steps dt


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _isolated(cfg: dict[str, Any]) -> Any:
    import zenoh

    cfg["scouting"] = {"multicast": {"enabled": False}, "gossip": {"enabled": False}}
    return zenoh.Config.from_json5(json.dumps(cfg))


@pytest.fixture(scope="module", params=[0.05, 1.25], ids=["dt=0.05", "dt=1.25"])
def reference(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
              ) -> tuple[Any, list[Delivery], list[dict[str, Any]]]:
    """The paper's example over 20 s: its fleet, what simulate delivered to VID, and
    VID's telemetry.  With dt = 1.25 s (more than 0.1 h) the vehicle computes no output
    ahead of its instant."""
    text = (ROOT / "scenarios" / "paper.toml").read_text().replace(
        "duration = 300.0", "duration = 20.0").replace(
        "dt = 0.05 ", f"dt = {request.param} ")
    assert "duration = 20.0" in text and f"dt = {request.param} " in text
    fleet = build_fleet(parse_scenario(text))
    ref = tmp_path_factory.mktemp("ref") / "sim.mcap"
    simulate(fleet, ref, progress=None, summary=Summary())
    chi: dict[tuple[int, int], float] = {}
    events, states = [], []
    for m in iter_messages(ref):
        rel = m.topic.split("/", 2)[2]
        if rel.endswith("/chi"):
            chi[(m.data["id"], m.data["seq"])] = m.data["chi"]
        elif rel == "net/event" and m.data["dst"] == VID and m.data["outcome"] == "delivered":
            events.append(m.data)
        elif rel == f"vehicle/{VID}/state":
            states.append(m.data)
    deliveries = [Delivery(t_deliver=e["t_deliver"], src=e["src"],
                           chi=chi[(e["src"], e["tx_seq"])], t_send=e["t_send"],
                           seq=e["tx_seq"]) for e in events]
    assert len(deliveries) == 3  # t = 0, 10, 20 s from vehicle 3 (edge 3->2)
    return fleet, sorted(deliveries, key=lambda d: d.t_deliver), states


@pytest.fixture()
def router() -> Iterator[tuple[Any, int]]:
    import zenoh

    port = _free_port()
    with zenoh.open(_isolated({"mode": "router", "listen": {
            "endpoints": [f"tcp/127.0.0.1:{port}"]}})) as session:
        yield session, port


def _run_vehicle(fleet: Any, deliveries: list[Delivery], session: Any, port: int,
                 tmp_path: Path) -> list[dict[str, Any]]:
    """Run VID's realtime loop against ``session`` playing the shim; its telemetry."""
    import zenoh

    import cpf.agents.process as process
    from cpf.agents.process import Checkpoint, Counters, run_realtime

    spins = [0]  # waits with no time left: the loop found nothing to do yet did not sleep
    take = process.Inbox.take

    def counting_take(self: Any, stop: threading.Event, timeout: float) -> Any:
        spins[0] += timeout <= 0.0
        return take(self, stop, timeout)

    keys = Keys(fleet.scenario.fleet)
    got: list[dict[str, Any]] = []
    sub = session.declare_subscriber(keys.state(VID),
                                     lambda s: got.append(json.loads(s.payload.to_bytes())))
    run = RunInfo(run_id="t-lag", fleet=fleet.scenario.fleet, scenario_path="",
                  mode=Mode.REALTIME, speed=SPEED, forever=False, router_port=port,
                  out="", run_dir=str(tmp_path))
    core = AgentCore(fleet.configs[VID])
    stop = threading.Event()
    rc: list[int] = []
    t0 = fleet.scenario.time.t0
    t_end = fleet.t_end
    with zenoh.open(_isolated({"mode": "client", "connect": {
            "endpoints": [f"tcp/127.0.0.1:{port}"]}})) as vs:
        ready = threading.Event()
        alive = session.liveliness().declare_subscriber(keys.alive_of(),
                                                        lambda s: ready.set(), history=True)
        vehicle = threading.Thread(target=lambda: rc.append(run_realtime(
            core, vs, run, stop, Counters(), t_end, Checkpoint(tmp_path, VID))))
        process.Inbox.take = counting_take  # type: ignore[method-assign]
        vehicle.start()
        try:
            assert ready.wait(10), "the vehicle never declared its token"
            # the probe of the inbox, as the shim does before the start (again until
            # answered: the token can reach the router before the queryable does)
            timer = threading.Event()  # the network's latency, not a synchronisation
            answers: list[bytes] = []
            deadline = time.monotonic() + 10
            while not answers and time.monotonic() < deadline:
                answers = [r.ok.payload.to_bytes() for r in session.get(keys.inbox(VID))
                           if r.ok is not None]
                timer.wait(0.0 if answers else 0.05)
            assert answers == [b'{"v":1,"kind":"ready"}']
            wall0 = time.time() + 0.3
            inbox = keys.inbox(VID)
            session.put(inbox, encode_inbox(Start(wall0=wall0, t0=t0, speed=SPEED)))
            for d in deliveries:
                at = wall0 + (d.t_deliver - t0) / SPEED + LATE_WALL_S
                timer.wait(max(0.0, at - time.time()))
                session.put(inbox, encode_inbox(d))
            deadline = time.monotonic() + 30
            while not got or got[-1]["t"] < t_end - 1e-9:  # its last sample has come
                assert time.monotonic() < deadline and vehicle.is_alive()
                timer.wait(0.05)
            session.put(inbox, encode_inbox(End(t=t_end)))
            vehicle.join(15)
            assert not vehicle.is_alive() and rc == [0]
        finally:
            stop.set()
            vehicle.join(15)
            process.Inbox.take = take  # type: ignore[method-assign]
            alive.undeclare()
            sub.undeclare()
    # the loop sleeps until it has something to do (it once spun through the lag after
    # every delivery, or before every instant: thousands of waits with no time left)
    assert spins[0] < 50, spins[0]
    return sorted(got, key=lambda d: d["seq"])


@pytest.mark.integration
@pytest.mark.timeout(120)
def test_deliveries_within_the_lag_are_applied_at_their_instant(
        reference: tuple[Any, list[Delivery], list[dict[str, Any]]],
        router: tuple[Any, int], tmp_path: Path) -> None:
    fleet, deliveries, want = reference
    got = _run_vehicle(fleet, deliveries, *router, tmp_path)
    assert len(got) == len(want) == 21  # one sample a second (the transmissions among them)
    # every record, every field, as cpf simulate (the same arithmetic: bit-identical)
    assert got == want


@pytest.mark.integration
@pytest.mark.timeout(120)
def test_without_the_lag_the_same_late_deliveries_change_the_trajectory(
        reference: tuple[Any, list[Delivery], list[dict[str, Any]]],
        router: tuple[Any, int], tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import cpf.agents.process as process

    monkeypatch.setattr(process, "LAG_FRACTION", 0.0)
    fleet, deliveries, want = reference
    if fleet.scenario.time.dt > SPEED * LATE_WALL_S:
        pytest.skip("a delivery 25 ms late is within one step dt: without the lag it is "
                    "applied at the same grid point too")
    got = _run_vehicle(fleet, deliveries, *router, tmp_path)
    assert len(got) == len(want)
    # the first delivery (t = 0) is applied at least one step dt late: from then on the
    # vehicle's coordination state differs from the simulator's
    differ = [g["t"] for g, w in zip(got, want, strict=True) if g["xi"] != w["xi"]]
    assert differ and differ[0] <= 10.0
