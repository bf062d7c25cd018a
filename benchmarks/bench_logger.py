"""The logger's cost per message: the stream of a run replayed into the logger's sink
(:class:`cpf.recorder.logger.LogSink`: validation with the run's bounds, sequence
accounting, the MCAP writer with the derived Foxglove channels), in one process.

Usage::

    python benchmarks/bench_logger.py [--vehicles 10] [--duration 600] [--repeats 5]
    python benchmarks/bench_logger.py --trace run.mcap --scenario run.toml

The stream is that of a trace: by default ``cpf simulate`` of ``line_fleet_toml(n)``
(complete graph, h = 1 s, telemetry every 1 s: the realtime keep-up benchmark's
scenario); with ``--trace``, a fleet run's own trace (a realtime run's inbox messages
included).  The net events are put back into batches as the shim sends them
(:func:`cpf.messages.encode_net_events`, split at 256, a lone event alone): here
consecutive events of one send instant, which approximates the shim's batches (one per
pass of its loop) closely in lockstep and at a high speed, where a pass takes what one
instant brought.

Side by side in one run, each ``--repeats`` times (median and best, us per record):

* ``sink``: what the logger does with each message;
* ``sink, no Foxglove``: the same without the derived channels;
* ``writer only``: the MCAP writer's ``add_message`` for every record, nothing else
  (the floor of the Python MCAP writer);
* ``validate only``: :func:`cpf.recorder.logger.validate` of every record.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # this checkout, whatever the installed cpf points at

from benchmarks.scenarios import line_fleet_toml  # noqa: E402

Item = tuple[str, bytes, int]


def stream_of(trace: Path) -> list[Item]:
    """(key, payload, wall ns) of every data message of ``trace`` in the order it was
    written (the order the logger took them), with the net events of one send instant
    joined into batches as the shim sends them."""
    from mcap.reader import make_reader

    from cpf.messages import NET_EVENT_BATCH_MAX, encode_net_events

    out: list[Item] = []
    pending: list[bytes] = []
    pending_t: float | None = None
    event_key = ""

    def flush_events() -> None:
        for k in range(0, len(pending), NET_EVENT_BATCH_MAX):
            chunk = pending[k:k + NET_EVENT_BATCH_MAX]
            out.append((event_key, chunk[0] if len(chunk) == 1 else encode_net_events(chunk),
                         0))
        pending.clear()

    with open(trace, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            topic = channel.topic
            if topic.startswith("/foxglove") or topic.endswith("/reject"):
                continue
            if topic.endswith("/net/event"):
                t = json.loads(message.data)["t_send"]
                if pending and t != pending_t:
                    flush_events()
                event_key, pending_t = topic, t
                pending.append(bytes(message.data))
                continue
            if pending:
                flush_events()
            out.append((topic, bytes(message.data), message.publish_time))
    if pending:
        flush_events()
    return out


def make_sink(scenario_text: str, out: Path, *, foxglove: bool, fleet_name: str) -> Any:
    """The logger's own sink (:func:`cpf.recorder.logger.build_sink`) for this scenario,
    on the key space of ``fleet_name`` (a fleet run's is the scenario's with a suffix)."""
    from cpf.fleet import build_fleet
    from cpf.recorder.logger import build_sink
    from cpf.scenario import parse_scenario

    fleet = build_fleet(parse_scenario(scenario_text))
    return build_sink(fleet, fleet_name, out, t_end=fleet.t_end, foxglove=foxglove)


def fleet_of(stream: Sequence[tuple[Any, ...]]) -> str:
    """The key space's fleet name F of a stream of (key, ...) (keys are ``cpf/F/...``)."""
    return str(stream[0][0]).split("/")[1]


def time_sink(items: list[Item], scenario_text: str, work: Path, foxglove: bool) -> float:
    """CPU s of one replay into a fresh sink."""
    sink = make_sink(scenario_text, work / "replay.mcap", foxglove=foxglove,
                     fleet_name=fleet_of(items))
    t0 = time.process_time()
    for key, payload, wall in items:
        sink.feed(key, payload, wall)
    sink.writer.finish()
    dt = time.process_time() - t0
    if sink.rejected_total:
        raise SystemExit(f"bench_logger: the sink rejected {sink.rejected} of the replay")
    return dt


def time_writer(records: list[tuple[str, bytes]], work: Path) -> float:
    """CPU s of the MCAP writer alone for these records."""
    from cpf.trace import TraceWriter

    w = TraceWriter(work / "writer.mcap")
    t0 = time.process_time()
    for k, (topic, data) in enumerate(records):
        w.write(topic, k, data, k)
    w.finish()
    return time.process_time() - t0


def time_validate(records: list[tuple[str, bytes]], scenario_text: str, work: Path) -> float:
    """CPU s of :func:`validate` of every record (each net event decoded alone)."""
    from cpf.recorder.logger import validate

    sink = make_sink(scenario_text, work / "v.mcap", foxglove=False,
                     fleet_name=fleet_of(records))
    t0 = time.process_time()
    for topic, data in records:
        validate(sink.keys, topic, data, sink.ingress)
    dt = time.process_time() - t0
    sink.writer.finish()
    return dt


def records_of(items: list[Item]) -> list[tuple[str, bytes]]:
    """The records the sink writes: each net event of a batch on its own."""
    from cpf.messages import is_net_event_batch, split_net_events

    out: list[tuple[str, bytes]] = []
    for key, payload, _w in items:
        if key.endswith("/net/event") and is_net_event_batch(payload):
            out += [(key, ev) for ev in split_net_events(payload)]
        else:
            out.append((key, payload))
    return out


def simulated_span(records: list[tuple[str, bytes]]) -> float:
    """The simulated time (s) the records cover, from their telemetry's t."""
    ts = [json.loads(d)["t"] for topic, d in records if topic.endswith("/state")]
    return max(ts) - min(ts) if len(ts) > 1 else math.nan


def main(vehicles: int, duration: float, repeats: int, trace: Path | None,
         scenario: Path | None, json_out: Path | None, speed: float) -> int:
    with tempfile.TemporaryDirectory(prefix="bench-logger-") as tmp:
        work = Path(tmp)
        if trace is None:
            text = line_fleet_toml(vehicles, duration=duration, h=1.0, topology="complete",
                                   mode="realtime", fleet=f"keep{vehicles}")
            scn = work / "scn.toml"
            scn.write_text(text)
            trace = work / "sim.mcap"
            print(f"== the stream: cpf simulate of line_fleet_toml({vehicles}), complete, "
                  f"h = 1 s, {duration:g} s")
            subprocess.run([sys.executable, "-m", "cpf.cli", "simulate", str(scn), "-o",
                            str(trace), "-q"], check=True, cwd=ROOT,
                           stdout=subprocess.DEVNULL)
        else:
            if scenario is None:
                raise SystemExit("bench_logger: --trace needs --scenario (the run's TOML)")
            text = scenario.read_text()
            print(f"== the stream: {trace}")
        items = stream_of(trace)
        records = records_of(items)
        kinds: dict[str, int] = {}
        for topic, _d in records:
            kind = topic.rsplit("/", 1)[-1]
            kinds[kind] = kinds.get(kind, 0) + 1
        print(f"   {len(items)} messages, {len(records)} records "
              f"({', '.join(f'{v} {k}' for k, v in sorted(kinds.items()))})")
        cases: dict[str, Callable[[], float]] = {
            "sink": lambda: time_sink(items, text, work, True),
            "sink, no Foxglove": lambda: time_sink(items, text, work, False),
            "writer only": lambda: time_writer(records, work),
            "validate only": lambda: time_validate(records, text, work),
        }
        times: dict[str, list[float]] = {name: [] for name in cases}
        for r in range(repeats):
            for name, fn in cases.items():  # interleaved: the machine's drift hits all
                times[name].append(fn())
            print(f"   repeat {r + 1}/{repeats} done", flush=True)
        n = len(records)
        result: dict[str, Any] = {"records": n, "messages": len(items), "cases": {}}
        print(f"== us of CPU per record ({repeats} repeats; median, best)")
        for name, ts in times.items():
            med, best = statistics.median(ts) / n * 1e6, min(ts) / n * 1e6
            result["cases"][name] = {"median_us": med, "best_us": best}
            print(f"   {name:20s} {med:7.2f} {best:7.2f}")
        sink_med = result["cases"]["sink"]["median_us"]
        rate = n / simulated_span(records) * speed  # records a wall second at `speed`
        result["cores_at_speed"] = {"speed": speed, "records_per_s": rate,
                                    "cores": sink_med * rate / 1e6}
        print(f"   this stream at speed {speed:g} ({rate:,.0f} records a wall second): the "
              f"sink takes {sink_med * rate / 1e6:.2f} cores")
        if json_out is not None:
            json_out.write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--vehicles", type=int, default=10)
    ap.add_argument("--duration", type=float, default=600.0, help="simulated s (default 600)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--trace", type=Path, help="replay this trace (default: cpf simulate)")
    ap.add_argument("--scenario", type=Path, help="the scenario of --trace")
    ap.add_argument("--speed", type=float, default=60.0,
                    help="the realtime speed the cores figure is for (default 60)")
    ap.add_argument("--json", type=Path, dest="json_out", help="also write the figures here")
    a = ap.parse_args()
    if not (a.speed > 0 and math.isfinite(a.speed)):
        ap.error(f"--speed must be finite and > 0, not {a.speed}")
    sys.exit(main(a.vehicles, a.duration, a.repeats, a.trace, a.scenario, a.json_out,
                  a.speed))
