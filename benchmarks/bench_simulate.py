"""Reference-simulator throughput: vehicle-seconds per CPU-second of the whole ``cpf simulate``.

Usage: python benchmarks/bench_simulate.py [--repeats 3] [--compare OLD_TREE] [--json FILE]
       [--duration 1000]

The issue's target (issue 10): at least 2,500 vehicle-s per CPU-s for 30 vessels over
1,000 s (``benchmarks/scenarios.py``: ``line_fleet_toml(30, duration=1000.0)``, dt =
0.05 s, one telemetry sample per second), whole process: scenario loading, gain design
and MCAP writing included.  Measured as the user + sys CPU time of a child process
``python -m cpf.cli simulate SCENARIO --out x.mcap -q`` (``os.wait4``).

Rows, each the median of ``--repeats`` runs, for this tree and (``--compare``) another
source tree run with the same interpreter (``PYTHONPATH=TREE``, from a neutral cwd):

* ``whole``: the process as the target states it, with warm bytecode (a short warm-up
  run writes it into a private ``PYTHONPYCACHEPREFIX``, then read-only: a normal
  install has its bytecode);
* ``whole, cold``: the same on this machine as it is (``PYTHONDONTWRITEBYTECODE=1``, no
  ``__pycache__`` in the tree: every start compiles every cpf module it imports);
* ``whole, --no-foxglove``: without the derived Foxglove channels (trees that have it);
* the breakdown, in one child process (``time.process_time``): start-up (interpreter
  and ``import cpf.commands``), scenario loading, ``build_fleet`` (gain design: the
  SOCP, cvxpy's import included), the run without a trace, with the MCAP trace, and
  with the trace without the Foxglove channels.

Prints the ratio of the ``whole`` throughput to the target.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.scenarios import line_fleet_toml

TARGET = 2500.0
N_VEHICLES = 30
DURATION = 1000.0

#: Run in a child process with PYTHONPATH=TREE: prints the breakdown as JSON.
_BREAKDOWN = r"""
import inspect, json, sys, time
from pathlib import Path
from cpf.commands import Summary, simulate
from cpf.fleet import build_fleet
from cpf.scenario import load_scenario
out = {"startup": time.process_time()}
scen, work = sys.argv[1], Path(sys.argv[2])
c = time.process_time(); scn = load_scenario(scen); out["load"] = time.process_time() - c
c = time.process_time(); fleet = build_fleet(scn); out["gains"] = time.process_time() - c
def run(path, **kw):
    c = time.process_time()
    simulate(fleet, path, progress=None, summary=Summary(), **kw)
    return time.process_time() - c
out["run, no trace"] = run(None)
out["run, MCAP"] = run(work / "b.mcap")
if "foxglove" in inspect.signature(simulate).parameters:
    out["run, MCAP --no-foxglove"] = run(work / "c.mcap", foxglove=False)
print(json.dumps(out))
"""


def child_cpu(cmd: list[str], env: dict[str, str]) -> tuple[float, float]:
    """(user + sys CPU s, wall s) of one child process; raises on a non-zero exit."""
    w = time.perf_counter()
    proc = subprocess.Popen(cmd, env=env, cwd=tempfile.gettempdir(),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    assert proc.stderr is not None
    err = proc.stderr.read()
    _pid, status, ru = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise SystemExit(f"bench_simulate: {' '.join(cmd)} failed ({proc.returncode}): "
                         f"{err.decode(errors='replace')[-500:]}")
    return ru.ru_utime + ru.ru_stime, time.perf_counter() - w


def tree_env(tree: Path, pycache: Path | None) -> dict[str, str]:
    env = dict(os.environ, PYTHONPATH=str(tree), PYTHONDONTWRITEBYTECODE="1")
    env.pop("PYTHONPYCACHEPREFIX", None)
    if pycache is not None:
        env["PYTHONPYCACHEPREFIX"] = str(pycache)
    return env


def has_no_foxglove(tree: Path) -> bool:
    return "--no-foxglove" in (tree / "cpf" / "commands.py").read_text()


def bench_tree(tree: Path, scen: Path, work: Path, repeats: int, tag: int,
               duration: float) -> dict[str, Any]:
    """Every row for one source tree (medians of ``repeats``)."""
    pycache = work / f"pycache-{tag}"
    # warm-up: one short run that may write bytecode, into the private prefix only (a
    # prefix holds the bytecode of every module: stdlib and site-packages too)
    warm = tree_env(tree, pycache)
    del warm["PYTHONDONTWRITEBYTECODE"]
    short = work / "warmup.toml"
    short.write_text(line_fleet_toml(3, duration=20.0))
    subprocess.run([sys.executable, "-c", _BREAKDOWN, str(short), str(work)], env=warm,
                   cwd=tempfile.gettempdir(), check=True, stdout=subprocess.DEVNULL)
    out_file = work / "a.mcap"
    base = [sys.executable, "-m", "cpf.cli", "simulate", str(scen), "--out", str(out_file),
            "-q", "--force"]
    cases = {"whole": (base, pycache), "whole, cold": (base, None)}
    if has_no_foxglove(tree):
        cases["whole, --no-foxglove"] = ([*base, "--no-foxglove"], pycache)
    rows: dict[str, dict[str, float | None]] = {}
    samples: dict[str, list[tuple[float, float]]] = {k: [] for k in cases}
    parts: list[dict[str, float]] = []
    for _ in range(repeats):  # interleaved, so a change of load hits every row alike
        for name, (cmd, pc) in cases.items():
            samples[name].append(child_cpu(cmd, tree_env(tree, pc)))
        proc = subprocess.run([sys.executable, "-c", _BREAKDOWN, str(scen), str(work)],
                              env=tree_env(tree, pycache), cwd=tempfile.gettempdir(),
                              check=True, capture_output=True, text=True)
        parts.append(json.loads(proc.stdout.strip().splitlines()[-1]))
    veh_s = N_VEHICLES * duration
    for name, ss in samples.items():
        cpu = statistics.median(s[0] for s in ss)
        rows[name] = {"cpu_s": cpu, "wall_s": statistics.median(s[1] for s in ss),
                      "veh_s_per_cpu_s": veh_s / cpu}
    for key in parts[0]:
        cpu = statistics.median(p[key] for p in parts)
        rows[key] = {"cpu_s": cpu,
                     "veh_s_per_cpu_s": veh_s / cpu if key.startswith("run") else None}
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3, help="runs per row (default 3)")
    ap.add_argument("--compare", type=Path, action="append", default=[], metavar="TREE",
                    help="also measure the cpf source tree TREE (e.g. a git worktree of "
                         "main), with the same interpreter")
    ap.add_argument("--json", type=Path, default=None, metavar="FILE",
                    help="also write the figures as JSON to FILE")
    ap.add_argument("--duration", type=float, default=DURATION, metavar="S",
                    help=f"simulated seconds (default {DURATION:g}, the target's; >= 10 s)")
    args = ap.parse_args(argv)
    if args.repeats < 1:
        ap.error(f"--repeats {args.repeats}: expected at least 1")
    if not args.duration >= 10.0 or args.duration == float("inf"):
        ap.error(f"--duration {args.duration}: expected a finite time >= 10 s (h = 10 s)")
    here = Path(__file__).resolve().parents[1]
    trees = [here, *(t.resolve() for t in args.compare)]
    for t in trees:
        if not (t / "cpf" / "commands.py").is_file():
            ap.error(f"--compare {t}: not a cpf source tree (no cpf/commands.py)")
    print(f"bench_simulate: {time.strftime('%Y-%m-%d %H:%M')}, {os.cpu_count()} cores, "
          f"python {sys.version.split()[0]}, load average {os.getloadavg()[0]:.2f}; "
          f"{N_VEHICLES} vessels, {args.duration:g} s, medians of {args.repeats}")
    result: dict[str, Any] = {"target_veh_s_per_cpu_s": TARGET, "vehicles": N_VEHICLES,
                              "duration_s": args.duration, "repeats": args.repeats,
                              "trees": {}}
    with tempfile.TemporaryDirectory(prefix="cpf-bench-sim-") as tmp:
        work = Path(tmp)
        scen = work / "line30.toml"
        scen.write_text(line_fleet_toml(N_VEHICLES, duration=args.duration))
        for k, t in enumerate(trees):
            result["trees"][str(t)] = bench_tree(t, scen, work, args.repeats, k, args.duration)
    names = list(dict.fromkeys(k for rows in result["trees"].values() for k in rows))
    head = "".join(f" {Path(t).name[:22]:>22s}" for t in result["trees"])
    print(f"{'row (CPU s | veh-s/CPU-s)':30s}{head}")
    for name in names:
        cells = []
        for rows in result["trees"].values():
            r = rows.get(name)
            if r is None:
                cells.append(f" {'-':>22s}")
            elif r["veh_s_per_cpu_s"] is not None:
                cells.append(f" {r['cpu_s']:9.2f} | {r['veh_s_per_cpu_s']:10.0f}")
            else:
                cells.append(f" {r['cpu_s']:9.2f} | {'':>10s}")
        print(f"{name:30s}{''.join(cells)}")
    for t, rows in result["trees"].items():
        thr = rows["whole"]["veh_s_per_cpu_s"]
        verdict = "meets" if thr >= TARGET else "MISSES"
        print(f"{Path(t).name}: whole process {thr:.0f} veh-s/CPU-s, ratio to the target "
              f"{thr / TARGET:.2f}: {verdict} {TARGET:.0f}")
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2, allow_nan=False))
    return 0


if __name__ == "__main__":
    sys.exit(main())
