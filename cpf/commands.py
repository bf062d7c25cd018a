"""CLI subcommands built on the core: ``cpf simulate`` (and the seams for later ones)."""

from __future__ import annotations

import argparse
import importlib.metadata
import itertools
import json
import math
import os
import platform
import socket
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from cpf.agent import Telemetry, Transmission
from cpf.errors import CpfError, ScenarioError
from cpf.fleet import Fleet, build_fleet
from cpf.messages import (
    NetEvent,
    TopologyAnnouncement,
    key_chi,
    key_net_event,
    key_state,
    key_topology,
    net_event_to_wire,
    telemetry_to_wire,
    topology_to_wire,
    transmission_to_wire,
)
from cpf.scenario import load_scenario, scenario_to_dict
from cpf.sim import Record, RecordKind, RunStats, run_lockstep
from cpf.trace import METADATA_RUN, TraceWriter


def package_versions() -> dict[str, str]:
    """Versions of this package and its main dependencies (for MCAP metadata)."""
    out = {"python": platform.python_version()}
    for name in ("cpf-fleet", "numpy", "scipy", "cvxpy", "mcap", "eclipse-zenoh", "supervisor"):
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def record_to_wire(fleet_name: str, rec: Record) -> tuple[str, dict[str, Any]]:
    """The (key expression, JSON object) of one run record (DESIGN.md key space)."""
    p = rec.payload
    if rec.kind is RecordKind.STATE:
        assert isinstance(p, Telemetry)
        return key_state(fleet_name, p.vehicle_id), telemetry_to_wire(p)
    if rec.kind is RecordKind.CHI:
        assert isinstance(p, Transmission)
        return key_chi(fleet_name, p.src), transmission_to_wire(p)
    if rec.kind is RecordKind.NET_EVENT:
        assert isinstance(p, NetEvent)
        return key_net_event(fleet_name), net_event_to_wire(p)
    assert isinstance(p, TopologyAnnouncement)
    return key_topology(fleet_name), topology_to_wire(p)


def run_metadata(fleet: Fleet, mode: str, processes: list[dict[str, Any]]) -> dict[str, str]:
    scn = fleet.scenario
    return {
        "fleet": scn.fleet,
        "mode": mode,
        "seed": str(scn.seed),
        "scenario_path": str(scn.source_path or ""),
        "scenario": json.dumps(scenario_to_dict(scn), sort_keys=True),
        "gains": json.dumps(
            {
                "mode": fleet.gains.mode.value,
                "kc": fleet.gains.kc,
                "Kc": list(fleet.gains.Kc),
                "ids": list(fleet.graph.ids),
                "rho": fleet.gains.rho,
                "edges": fleet.graph.to_text(),
                "h": scn.time.h,
                "design": fleet.gains.design,
            },
            sort_keys=True,
        ),
        "versions": json.dumps(package_versions(), sort_keys=True),
        "processes": json.dumps(processes, sort_keys=True),
    }


@dataclass
class Summary:
    """Final values a reader checks first, gathered while the run streams by."""

    last: dict[int, Telemetry] = field(default_factory=dict)
    pf_max_after: dict[int, float] = field(default_factory=dict)
    settle_t: float = 0.0

    def observe(self, tm: Telemetry) -> None:
        self.last[tm.vehicle_id] = tm
        if tm.pf_error is not None and tm.t >= self.settle_t:
            self.pf_max_after[tm.vehicle_id] = max(
                self.pf_max_after.get(tm.vehicle_id, 0.0), tm.pf_error
            )

    def lines(self, fleet: Fleet) -> list[str]:
        out = [
            f"gains: {fleet.gains.mode.value}  kc={fleet.gains.kc}  "
            f"Kc={[round(k, 6) for k in fleet.gains.Kc]}  rho(E11)={fleet.gains.rho:.6f}"
        ]
        ids = sorted(self.last)
        for vid in ids:
            tm = self.last[vid]
            pf = "virtual" if tm.pf_error is None else f"{tm.pf_error:.3e} m"
            mx = self.pf_max_after.get(vid)
            mxs = "" if mx is None else f"  max after t={self.settle_t:g}s: {mx:.3e} m"
            out.append(f"vehicle {vid}: t={tm.t:g}s  pf_error={pf}{mxs}  xi={tm.xi:.4f}")
        for a, b in itertools.pairwise(ids):
            ta, tb = self.last[a], self.last[b]
            out.append(f"xi_{a} - xi_{b} = {ta.xi - tb.xi:+.4f}  (desired {ta.phi - tb.phi:+.4f})")
        return out


def progress_printer(
    t0: float, t_end: float, label: str, stream: TextIO
) -> Callable[[float], None]:
    state = {"next": 0.0, "wall": time.monotonic()}
    span = max(t_end - t0, 1e-12)

    def report(t: float) -> None:
        frac = (t - t0) / span
        if frac + 1e-12 >= state["next"]:
            el = time.monotonic() - state["wall"]
            print(
                f"{label}: t = {t:8.2f} s  ({100 * frac:5.1f} %)  wall {el:6.2f} s",
                file=stream,
                flush=True,
            )
            state["next"] = min(1.0, state["next"] + 0.1)

    return report


def simulate(
    fleet: Fleet, out: Path | None, *, progress: Callable[[float], None] | None, summary: Summary
) -> RunStats:
    """Run ``fleet`` in one process, writing the MCAP trace to ``out`` (if given)."""
    scn = fleet.scenario
    agents = fleet.make_agents()
    core = fleet.make_core()
    writer = TraceWriter(out) if out is not None else None
    try:
        if writer is not None:
            procs = [
                {"role": "simulator", "id": 0, "pid": os.getpid(), "host": socket.gethostname()}
            ]
            writer.add_metadata(METADATA_RUN, run_metadata(fleet, "simulate", procs))
            writer.add_attachment("scenario.toml", scn.source_text.encode(), "application/toml")

        def sink(rec: Record) -> None:
            if rec.kind is RecordKind.STATE:
                assert isinstance(rec.payload, Telemetry)
                summary.observe(rec.payload)
            if writer is not None:
                topic, obj = record_to_wire(scn.fleet, rec)
                writer.write_obj(topic, rec.t, obj)

        stats = run_lockstep(agents, core, sink, progress=progress)
    finally:
        if writer is not None:
            writer.finish()
    return stats


def cmd_simulate(args: argparse.Namespace) -> int:
    try:
        scn = load_scenario(args.scenario)
        fleet = build_fleet(scn)
    except (ScenarioError, CpfError, OSError) as exc:
        print(f"cpf simulate: error: {args.scenario}: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else None
    if out is not None and (out.is_dir() or not out.parent.is_dir()):
        print(f"cpf simulate: error: --out {out}: not a file in an existing directory",
              file=sys.stderr)
        return 2
    if not math.isfinite(args.settle) or args.settle < 0:
        print(f"cpf simulate: error: --settle {args.settle}: expected a time >= 0 s",
              file=sys.stderr)
        return 2
    summary = Summary(settle_t=args.settle)
    prog = (
        None if args.quiet else progress_printer(scn.time.t0, fleet.t_end, "simulate", sys.stderr)
    )
    wall = time.perf_counter()
    try:
        stats = simulate(fleet, out, progress=prog, summary=summary)
    except (CpfError, OSError) as exc:
        print(f"cpf simulate: error: {exc}", file=sys.stderr)
        return 1
    wall = time.perf_counter() - wall
    print(
        f"simulated {scn.fleet}: {len(fleet.configs)} vehicles, {scn.time.duration:g} s in "
        f"{wall:.2f} s wall, {stats.grants} grants, {stats.transmissions} transmissions"
    )
    for line in summary.lines(fleet):
        print(line)
    if out is not None:
        print(f"trace: {out}")
    return 0


def add_simulate_parser(sub: Any) -> None:
    p = sub.add_parser(
        "simulate",
        help="run a scenario in one process (the reference simulator) and write an MCAP trace",
        description=(
            "Run the whole fleet of SCENARIO in one process with the same per-vehicle step code "
            "as the agent processes, over the paper's ideal network (instantaneous, lossless "
            "updates every h seconds). Writes the DESIGN.md topics to an MCAP file and prints a "
            "summary."
        ),
    )
    p.add_argument("scenario", help="scenario TOML file (see scenarios/paper.toml)")
    p.add_argument("--out", "-o", metavar="FILE.mcap", help="MCAP trace to write")
    p.add_argument(
        "--settle",
        type=float,
        default=200.0,
        metavar="T",
        help="report the max path error after this time, s (default 200)",
    )
    p.add_argument("--quiet", "-q", action="store_true", help="no progress output")
    p.set_defaults(func=cmd_simulate)
