"""Regenerate the golden MCAP traces and their expected summaries (run from anywhere).

    python tests/cpf/analysis/golden/make_golden.py

Traces (all produced by the reference simulator, ``cpf.sim.run_lockstep``, on the
scenarios next to this file; chunks of 16 KiB so that damage hits one chunk of many):

* ``ring3.mcap``: ``ring3.toml`` over the ideal network, written like ``cpf simulate``
  (metadata and scenario attachment first).  Topology changes come from the scenario's
  ``[[events]]``, the network from ``cpf.sim.NetworkCore`` (``Fleet.make_core``).
* ``ring3_truncated.mcap``: its first 60 % of bytes (a writer killed inside a chunk).
* ``ring3_corrupt.mcap``: bytes flipped inside the compressed data of its 4th chunk (CRC).
* ``ring3_badlength.mcap``: the length field of its 4th chunk overwritten (the reader
  must resynchronise on the 5th).
* ``lossy4.mcap``: ``lossy4.toml`` (its topology event switches star -> chain at
  t = 45 s) through :class:`LossyLink` (deterministic losses, an outage of edge 1->2
  on [30, 40) s, delays), with an end-of-run ``net/status`` and the metadata written
  at the end as the fleet logger does.
* ``lossy4_truncated.mcap``: its first 55 % of bytes (no metadata, no end status).
* ``realtime3.mcap``: ``ring3.toml`` with wall-clock publish times of a realtime run at
  speed 2: ``publish = wall0 + t / 2 + jitter``, jitter ~ N(0, (2 ms)^2) drawn from
  ``numpy.random.default_rng(REALTIME_SEED)`` per message in write order.

``<name>.expected.json`` is ``cpf analyze --json`` of each trace with the file path
reduced to its name.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
from mcap.reader import make_reader

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[3]))

from cpf.agent import Transmission  # noqa: E402
from cpf.analysis.run import load_run  # noqa: E402
from cpf.analysis.summary import analyze  # noqa: E402
from cpf.commands import record_to_wire, run_metadata  # noqa: E402
from cpf.fleet import build_fleet  # noqa: E402
from cpf.links import LinkContext, LinkDecision  # noqa: E402
from cpf.messages import Keys  # noqa: E402
from cpf.scenario import load_scenario  # noqa: E402
from cpf.trace import METADATA_RUN, TraceWriter, seconds_to_ns  # noqa: E402

CHUNK = 16 * 1024
REALTIME_SEED = 20240611
REALTIME_SPEED = 2.0
REALTIME_JITTER = 0.002  # s
WALL0_NS = 1_700_000_000_000_000_000
LOSS_SEED = 7
P_LOSS = 0.15
OUTAGE = (1, 2, 30.0, 40.0)  # edge 1->2 is down for t in [30, 40) s
DELAY = (0.2, 1.5)  # s, uniform
PROCESSES = [{"role": "make_golden", "id": 0, "pid": 0, "host": "golden"}]


def lossy_decision(src: int, dst: int, seq: int, t: float) -> tuple[bool, float, str | None]:
    """(delivered, delay s, drop reason) of transmission ``seq`` (sent at t) on src -> dst.

    A pure function of (LOSS_SEED, edge, sequence number): "outage" on the edge and window
    ``OUTAGE``, else "loss" with probability ``P_LOSS``, else delivered after a delay
    uniform on ``DELAY``.
    """
    j, i, a, b = OUTAGE
    if (src, dst) == (j, i) and a <= t < b:
        return False, 0.0, "outage"
    u = np.random.default_rng([LOSS_SEED, src, dst, seq]).random(2)
    if u[0] < P_LOSS:
        return False, 0.0, "loss"
    return True, DELAY[0] + (DELAY[1] - DELAY[0]) * float(u[1]), None


class LossyLink:
    """:func:`lossy_decision` as a ``cpf.sim.LinkModel``."""

    def decide(self, src: int, dst: int, tx: Transmission,
               ctx: LinkContext | None = None) -> tuple[LinkDecision, ...]:
        ok, delay, reason = lossy_decision(src, dst, tx.seq, tx.t)
        return (LinkDecision(delivered=ok, delay=delay, reason=reason),)


def simulate(
    scenario: Path,
    out: Path,
    *,
    lossy: bool = False,
    metadata_at_end: bool = False,
    mode: str = "simulate",
    publish: Any = None,
    end_status: bool = False,
) -> None:
    """Run ``scenario`` with cpf.sim.run_lockstep and write the fleet's topics to ``out``.

    Args:
        publish: callable t (s) -> publish time (ns) for every message, or None (= log time).
    """
    from cpf.sim import run_lockstep

    scn = load_scenario(scenario)
    fleet = build_fleet(scn)
    agents = fleet.make_agents()
    core = fleet.make_core(link=LossyLink() if lossy else None)
    w = TraceWriter(out, chunk_size=CHUNK, flush_interval=1e9)
    meta = run_metadata(fleet, mode, PROCESSES)
    if not metadata_at_end:
        w.add_metadata(METADATA_RUN, meta)
        w.add_attachment("scenario.toml", scn.source_text.encode(), "application/toml")

    keys = Keys(scn.fleet)

    def sink(rec: Any) -> None:
        topic, data = record_to_wire(keys, rec)
        log = seconds_to_ns(rec.t)
        w.write(topic, log, data, None if publish is None else publish(rec.t))

    run_lockstep(agents, core, sink)
    if end_status:
        expected: dict[str, int] = {}
        for vid, agent in sorted(agents.items()):
            expected[keys.state(vid)] = agent.last_telemetry_seq
            expected[keys.chi(vid)] = agent.last_transmission_seq
        expected[keys.net_event] = core.last_event_seq
        status = {"v": 1, "state": "ended", "t": fleet.t_end, "expected": expected}
        w.write_obj(f"cpf/{scn.fleet}/net/status", fleet.t_end, status)
    if metadata_at_end:
        w.add_metadata(METADATA_RUN, meta)
        w.add_attachment("scenario.toml", scn.source_text.encode(), "application/toml")
    w.finish()


def chunk_offsets(path: Path) -> list[int]:
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    return sorted(ci.chunk_start_offset for ci in summary.chunk_indexes)


def damaged_copies(src: Path) -> None:
    data = src.read_bytes()
    chunks = chunk_offsets(src)
    stem = src.with_suffix("")
    Path(f"{stem}_truncated.mcap").write_bytes(data[: int(0.6 * len(data))])
    c4 = chunks[3]
    bad = bytearray(data)
    mid = c4 + 200
    for k in range(16):
        bad[mid + k] ^= 0xA5
    Path(f"{stem}_corrupt.mcap").write_bytes(bytes(bad))
    bad = bytearray(data)
    bad[c4 + 1 : c4 + 9] = (2**62).to_bytes(8, "little")
    Path(f"{stem}_badlength.mcap").write_bytes(bytes(bad))


def expected(path: Path) -> None:
    summary = analyze(load_run(path))
    summary["file"]["path"] = path.name
    text = json.dumps(summary, indent=1, sort_keys=True, allow_nan=False)
    Path(str(path) + ".expected.json").write_text(text + "\n")


def main() -> None:
    ring = HERE / "ring3.mcap"
    simulate(HERE / "ring3.toml", ring)
    damaged_copies(ring)
    lossy = HERE / "lossy4.mcap"
    simulate(
        HERE / "lossy4.toml",
        lossy,
        lossy=True,
        metadata_at_end=True,
        mode="lockstep",
        end_status=True,
    )
    data = lossy.read_bytes()
    (HERE / "lossy4_truncated.mcap").write_bytes(data[: int(0.55 * len(data))])
    rng = np.random.default_rng(REALTIME_SEED)

    def publish(t: float) -> int:
        return WALL0_NS + round((t / REALTIME_SPEED + rng.normal(0.0, REALTIME_JITTER)) * 1e9)

    simulate(
        HERE / "ring3.toml",
        HERE / "realtime3.mcap",
        mode="realtime",
        publish=publish,
        end_status=True,
    )
    for name in (
        "ring3",
        "ring3_truncated",
        "ring3_corrupt",
        "ring3_badlength",
        "lossy4",
        "lossy4_truncated",
        "realtime3",
    ):
        p = HERE / f"{name}.mcap"
        expected(p)
        print(f"{p.name}: {p.stat().st_size} bytes")


if __name__ == "__main__":
    main()
