"""CLI subcommands built on the core: ``cpf simulate``, ``cpf gains`` and ``cpf check``.

:mod:`cpf.gains` (the SOCP and the per-vehicle search) is imported only when ``cpf gains``
runs: importing this module (the recorder does, for :func:`run_metadata`) loads neither
scipy nor cvxpy.
"""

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
import tomllib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from cpf.agent import Telemetry, Transmission
from cpf.errors import (
    CoordinationParameterError,
    CpfError,
    GainDesignError,
    GraphError,
    NoGloballyReachableVertex,
    ScenarioError,
    UnknownPresetError,
)
from cpf.fleet import Fleet, build_fleet, scenario_graph
from cpf.foxglove import sample_of
from cpf.graphs import Digraph, Family
from cpf.messages import (
    ChiMessage,
    Keys,
    NetEvent,
    TopologyAnnouncement,
    encode_chi,
    encode_net_event,
    encode_telemetry,
    encode_topology,
)
from cpf.scenario import Scenario, load_scenario, scenario_to_dict
from cpf.sim import Record, RecordKind, RunStats, run_lockstep
from cpf.trace import METADATA_RUN, TraceWriter, seconds_to_ns


def package_versions() -> dict[str, str]:
    """Versions of this package and its main dependencies (for MCAP metadata)."""
    out = {"python": platform.python_version()}
    for name in ("cpf-fleet", "numpy", "scipy", "cvxpy", "mcap", "eclipse-zenoh", "supervisor"):
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def record_to_wire(keys: Keys, rec: Record) -> tuple[str, bytes]:
    """The (key expression, payload) of one run record: exactly what the fleet's
    processes publish on that key (see :mod:`cpf.messages`)."""
    p = rec.payload
    if rec.kind is RecordKind.STATE:
        assert isinstance(p, Telemetry)
        return keys.state(p.vehicle_id), encode_telemetry(p)
    if rec.kind is RecordKind.CHI:
        assert isinstance(p, Transmission)
        return keys.chi(p.src), encode_chi(ChiMessage(p))
    if rec.kind is RecordKind.NET_EVENT:
        assert isinstance(p, NetEvent)
        return keys.net_event, encode_net_event(p)
    assert isinstance(p, TopologyAnnouncement)
    return keys.topology, encode_topology(p)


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


#: Vectors and per-vehicle lines longer than this are summarised in the text output.
MAX_ROWS = 10


def summarise_vector(values: Sequence[float], ids: Sequence[int], *,
                     max_items: int = MAX_ROWS, fmt: str = ".6g") -> str:
    """``"1: 0.0693, 2: 0.0693, ..."`` for at most ``max_items`` entries; a longer vector
    shows its first entries, then its length, min and max (``--json`` prints all)."""
    items = [f"{i}: {format(v, fmt)}" for i, v in zip(ids, values, strict=True)]
    if len(items) <= max_items:
        return ", ".join(items)
    head = ", ".join(items[: max_items // 2])
    return (f"{head}, ... ({len(items)} values, min {format(min(values), fmt)}, max "
            f"{format(max(values), fmt)}; --json for all)")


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

    def lines(self, fleet: Fleet, *, max_rows: int = MAX_ROWS) -> list[str]:
        out = [
            f"gains: {fleet.gains.mode.value}  kc={fleet.gains.kc}  "
            f"Kc={summarise_vector(fleet.gains.Kc, fleet.graph.ids)}  "
            f"rho(E11)={fleet.gains.rho:.6f}"
        ]
        ids = sorted(self.last)
        for n, vid in enumerate(ids):
            if n == max_rows:
                out.append(f"... {len(ids) - max_rows} more vehicles (cpf analyze TRACE for all)")
                break
            tm = self.last[vid]
            pf = "virtual" if tm.pf_error is None else f"{tm.pf_error:.3e} m"
            mx = self.pf_max_after.get(vid)
            mxs = "" if mx is None else f"  max after t={self.settle_t:g}s: {mx:.3e} m"
            out.append(f"vehicle {vid}: t={tm.t:g}s  pf_error={pf}{mxs}  xi={tm.xi:.4f}")
        for n, (a, b) in enumerate(itertools.pairwise(ids)):
            if n == max_rows:
                out.append(f"... {len(ids) - 1 - max_rows} more pairs")
                break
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
    fleet: Fleet, out: Path | None, *, progress: Callable[[float], None] | None, summary: Summary,
    foxglove: bool = True,
) -> RunStats:
    """Run ``fleet`` in one process, writing the MCAP trace to ``out`` (if given), with
    the derived Foxglove channels (:mod:`cpf.foxglove`) unless ``foxglove`` is false."""
    scn = fleet.scenario
    agents = fleet.make_agents()
    core = fleet.make_core()
    writer = None
    if out is not None:
        if foxglove:
            from cpf.foxglove import channels_for

            writer = TraceWriter(out, foxglove=channels_for(scn))
        else:
            writer = TraceWriter(out)
    try:
        if writer is not None:
            procs = [
                {"role": "simulator", "id": 0, "pid": os.getpid(), "host": socket.gethostname()}
            ]
            writer.add_metadata(METADATA_RUN, run_metadata(fleet, "simulate", procs))
            writer.add_attachment("scenario.toml", scn.source_text.encode(), "application/toml")

        keys = Keys(scn.fleet)

        def sink(rec: Record) -> None:
            sample = None
            if rec.kind is RecordKind.STATE:
                tm = rec.payload
                assert isinstance(tm, Telemetry)
                summary.observe(tm)
                if writer is not None:
                    sample = sample_of(tm)
            if writer is not None:
                topic, data = record_to_wire(keys, rec)
                writer.write(topic, seconds_to_ns(rec.t), data, sample=sample)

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
    if out is not None and out.exists() and not args.force:
        print(f"cpf simulate: error: --out {out}: exists (give --force to overwrite it)",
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
        stats = simulate(fleet, out, progress=prog, summary=summary,
                         foxglove=not args.no_foxglove)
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
            "as the agent processes, over the scenario's network: its [network] table (delays, "
            "losses, TDMA, acoustic channel, windows; the same draws as the fleet's shim), or "
            "the paper's ideal network (instantaneous, lossless updates every h seconds) when "
            "there is none. Writes the fleet's topics (docs/protocol.md) to an MCAP file and "
            "prints a summary."
        ),
    )
    p.add_argument("scenario", help="scenario TOML file (see scenarios/paper.toml)")
    p.add_argument("--out", "-o", metavar="FILE.mcap", help="MCAP trace to write")
    p.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    p.add_argument(
        "--no-foxglove",
        action="store_true",
        help="leave out the channels derived for Foxglove (/foxglove/scene, "
        "/foxglove/vehicle/ID/pose and /location); the fleet's topics are unchanged",
    )
    p.add_argument(
        "--settle",
        type=float,
        default=200.0,
        metavar="T",
        help="report the max path error after this time, s (default 200)",
    )
    p.add_argument("--quiet", "-q", action="store_true", help="no progress output")
    p.set_defaults(func=cmd_simulate, exit_at_once=True)


# --------------------------------------------------------------------------- cpf gains
EXIT_OK = 0
EXIT_SOLVER = 1
EXIT_BAD_INPUT = 2
EXIT_NO_GLOBALLY_REACHABLE = 3


def gains_from_graph(
    graph: Digraph,
    h: float,
    k_max: float,
    per_vehicle: bool,
    rng: np.random.Generator | None,
) -> dict[str, Any]:
    """The ``cpf gains`` result as a JSON-ready dict (seam for ``--scenario``).

    Keys of :meth:`GainDesign.to_json_dict`, plus ``"per_vehicle"``
    (:meth:`PerVehicleResult.to_json_dict`) when ``per_vehicle`` is true (then ``rng`` is
    required).
    """
    from cpf.gains import design_gains, per_vehicle_search

    out = design_gains(graph, h, k_max).to_json_dict()
    if per_vehicle:
        if rng is None:
            raise CoordinationParameterError("rng", "the per-vehicle search needs a generator")
        out["per_vehicle"] = per_vehicle_search(graph, h, rng, k_max=k_max).to_json_dict()
    return out


#: ``cpf.gains.DEFAULT_K_MAX`` as the help text says it (a test checks they agree).
K_MAX_HELP = "5"


def add_gains_parser(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register the ``gains`` subcommand (sets ``func=run_gains``).  Nothing of
    :mod:`cpf.gains` (scipy) is imported here: every ``cpf`` command builds this parser."""
    parser = subparsers.add_parser(
        "gains",
        help="coordination gains by the SOCP (15) of the paper",
        description=(
            "Restricted optimal coordination gains K_c = k_c h^-1 D^+ (paper Sec. VI-C) for a "
            "communication graph, with rho(E11) and sigma(E11). Exit codes: 0 ok, 1 solver "
            "failure, 2 bad input, 3 graph without a globally reachable vertex."
        ),
    )
    graph = parser.add_mutually_exclusive_group()
    graph.add_argument(
        "--topology",
        metavar="FAMILY",
        help="graph family: " + ", ".join(f.value for f in Family) + " (needs --vehicles)",
    )
    graph.add_argument(
        "--edges",
        metavar="EDGES",
        help='edges "j->i,..." (i receives from j), e.g. "2->1,3->2,1->3"',
    )
    graph.add_argument(
        "--scenario",
        metavar="FILE",
        help="take the graph, h and k_max from a scenario TOML (--period overrides h)",
    )
    parser.add_argument("--vehicles", type=int, metavar="N", help="number of vehicles (ids 1..N)")
    parser.add_argument("--leader", type=int, help="leader id for --topology star")
    parser.add_argument("--period", type=float, metavar="H", help="update period h, s")
    parser.add_argument(
        "--k-max", type=float, default=None,
        help=f"cap on k_c (default: the scenario's k_max with --scenario, else {K_MAX_HELP})"
    )
    parser.add_argument(
        "--per-vehicle", action="store_true", help="also search per-vehicle gains for (13)"
    )
    parser.add_argument(
        "--seed", type=int, default=0, help="seed for --topology random and --per-vehicle"
    )
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")
    parser.set_defaults(func=run_gains)


def graph_from_args(args: argparse.Namespace, rng: np.random.Generator) -> Digraph:
    """The graph named by ``--topology/--vehicles/--leader`` or ``--edges [--vehicles]``.

    Raises:
        GraphError: missing or inconsistent options, bad edge text, unknown family.
    """
    vehicles: int | None = args.vehicles
    if vehicles is not None and vehicles < 1:
        raise GraphError(f"--vehicles must be >= 1, got {vehicles}")
    if args.edges is not None:
        ids = None if vehicles is None else range(1, vehicles + 1)
        return Digraph.from_text(ids, args.edges)
    if args.topology is None:
        raise GraphError("give a graph: --topology FAMILY --vehicles N, or --edges")
    family = Family.parse(args.topology)
    if vehicles is None:
        raise GraphError("--topology needs --vehicles N")
    return Digraph.family(family, range(1, vehicles + 1), leader=args.leader, rng=rng)


def _format_table(result: dict[str, Any]) -> str:
    def eig(pair: Sequence[float]) -> str:
        return f"{pair[0]:.6f}{pair[1]:+.6f}i"

    ev = result["eigenvalues"]
    eigs = ", ".join(eig(p) for p in ev[:MAX_ROWS])
    if len(ev) > MAX_ROWS:
        eigs = (", ".join(eig(p) for p in ev[: MAX_ROWS // 2]) + f", ... ({len(ev)} "
                f"eigenvalues, largest modulus {max(math.hypot(*p) for p in ev):.6f})")
    edges = result["edges"] or "(no edges)"
    n_edges = len(result["edges"].split(",")) if result["edges"] else 0
    if n_edges > MAX_ROWS:
        edges = ",".join(result["edges"].split(",")[:MAX_ROWS // 2]) + f",... ({n_edges} edges)"
    ids = result["ids"]
    id_text = str(ids) if len(ids) <= MAX_ROWS else f"{len(ids)} vehicles {ids[0]}..{ids[-1]}"
    lines = [
        f"graph        {edges}   (ids {id_text})",
        f"period h     {result['h']:g} s",
        f"k_c*         {result['kc']:.6f}   (y* = {result['y']:.6f}, k_max = {result['k_max']:g})",
        f"rho(E11*)    {result['rho']:.6f}",
        f"sigma(E11*)  {eigs}",
        "K_c*         " + summarise_vector(result["Kc"], result["ids"]) + "  (1/s)",
    ]
    pv = result.get("per_vehicle")
    if pv is not None:
        lines += [
            f"per-vehicle  rho = {pv['rho_per_vehicle']:.6f}"
            f" (restricted {pv['rho_restricted']:.6f},"
            f" improved: {'yes' if pv['improved'] else 'no'})",
            "  k_ci       " + summarise_vector(pv["kc"], pv["ids"]) + "  (1/s)",
        ]
    return "\n".join(lines)


def run_gains(args: argparse.Namespace) -> int:
    """Run ``cpf gains``: print JSON (``--json``) or a table; return the exit code.

    Errors print one line ``cpf gains: error: ...`` on stderr and return 2 (bad input),
    3 (no globally reachable vertex) or 1 (solver failure).
    """
    from cpf.gains import DEFAULT_K_MAX

    try:
        rng = np.random.default_rng(args.seed)
        if getattr(args, "scenario", None) is not None:
            scn = load_scenario(args.scenario)
            graph = scenario_graph(scn)
            if args.period is None:
                args.period = scn.time.h
            if args.k_max is None:
                args.k_max = scn.coordination.k_max
        else:
            graph = graph_from_args(args, rng)
        if args.k_max is None:
            args.k_max = DEFAULT_K_MAX
        if args.period is None:
            raise CoordinationParameterError("--period", "the update period h (s) is required")
        result = gains_from_graph(graph, args.period, args.k_max, args.per_vehicle, rng)
    except NoGloballyReachableVertex as exc:
        print(f"cpf gains: error: {exc}", file=sys.stderr)
        return EXIT_NO_GLOBALLY_REACHABLE
    except GainDesignError as exc:
        print(f"cpf gains: error: {exc}", file=sys.stderr)
        return EXIT_SOLVER
    except CpfError as exc:
        print(f"cpf gains: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    print(json.dumps(result, indent=2) if args.json else _format_table(result))
    return EXIT_OK


# --------------------------------------------------------------------------- cpf check
EXIT_CHECK_OK = 0
EXIT_CHECK_REFUSED = 2


def _vehicle_entry(scn: Scenario, vid: int) -> str:
    """The field of vehicle ``vid`` in the file (``vehicles[k]``, file order)."""
    try:
        doc = tomllib.loads(scn.source_text)
        for k, raw in enumerate(doc["vehicles"]):
            if raw.get("id") == vid:
                return f"vehicles[{k}]"
    except (ValueError, RecursionError, KeyError, TypeError, AttributeError):
        pass  # pragma: no cover - the text was validated by load_scenario
    return f"vehicle {vid}"


def check_scenario(path: str | Path, *, design: bool = True) -> None:
    """Validate one scenario file the way ``cpf simulate`` does before it runs.

    Loads it (:func:`cpf.scenario.load_scenario`) and, with ``design``, builds the fleet
    (:func:`cpf.fleet.build_fleet`: vehicle models, gains of every topology, RK4 step).

    Raises:
        ScenarioError: the first refusal, ``field`` naming the entry.
    """
    scn = load_scenario(path)
    if not design:
        return
    for v in scn.vehicles:
        if not v.is_virtual:
            from cpf.vehicle import preset

            try:
                preset(v.preset)
            except UnknownPresetError as exc:
                raise ScenarioError(f"{_vehicle_entry(scn, v.id)}.preset", str(exc)) from None
    try:
        build_fleet(scn)
    except ScenarioError:
        raise
    except NoGloballyReachableVertex as exc:  # pragma: no cover - refused by the loader
        raise ScenarioError("topology", str(exc)) from None
    except GainDesignError as exc:
        raise ScenarioError("coordination.gains", str(exc)) from None
    except CpfError as exc:
        raise ScenarioError("<scenario>", str(exc)) from None


def cmd_check(args: argparse.Namespace, out: TextIO | None = None,
              err: TextIO | None = None) -> int:
    """Run ``cpf check FILE...``: one line per file; exit 2 if any was refused, else 0."""
    out = sys.stdout if out is None else out
    err = sys.stderr if err is None else err
    refused = 0
    for name in args.files:
        try:
            check_scenario(name, design=not args.no_design)
        except ScenarioError as exc:
            refused += 1
            print(f"cpf check: {name}: {exc}", file=err, flush=True)
        else:
            if not args.quiet:
                print(f"{name}: ok", file=out, flush=True)
    return EXIT_CHECK_REFUSED if refused else EXIT_CHECK_OK


def add_check_parser(sub: Any) -> None:
    """Register the ``check`` subcommand (sets ``func=cmd_check``)."""
    p = sub.add_parser(
        "check",
        help="validate scenario files (without running them)",
        description=(
            "Validate any number of scenario TOML files in one process, as 'cpf simulate' "
            "and 'cpf run' do before they start: the schema and every value (types, ranges, "
            "references, path continuity, the topology's globally reachable vertex), then "
            "the vehicle models and the coordination gains of every topology (SOCP (15)) "
            "and the RK4 step. Prints 'FILE: ok' on stdout for a valid file and one line "
            "'cpf check: FILE: FIELD: what was expected, what was found' on stderr for a "
            "refused one, e.g. 'cpf check: bad.toml: time.dt: expected a number > 0, found "
            "-0.05'. Exit codes: 0 every file is valid, 2 at least one was refused."
        ),
    )
    p.add_argument("files", nargs="+", metavar="FILE", help="scenario TOML files")
    p.add_argument(
        "--no-design",
        action="store_true",
        help="only load and validate the files (no vehicle models, gains or RK4 check; "
        "faster, needs no SOCP solver)",
    )
    p.add_argument("--quiet", "-q", action="store_true", help="print only the refused files")
    p.set_defaults(func=cmd_check)
