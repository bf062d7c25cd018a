"""Reference-simulator throughput: simulated vehicle-seconds per CPU-second at dt = 0.05 s.

Usage: python benchmarks/bench_simulate.py [--repeats 5]

Runs the paper's scenario (3 vehicles, 300 s) and a 30-vehicle line fleet (100 s),
each ``--repeats`` times, with and without writing the MCAP trace, and prints the
median throughput (target from the issue: >= 1,500 vehicle-s per CPU-s).  CPU time is
``time.process_time`` of the run only (scenario loading and gain design excluded).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.scenarios import line_fleet_toml
from cpf.commands import Summary, simulate
from cpf.fleet import build_fleet
from cpf.scenario import load_scenario, parse_scenario

TARGET = 1500.0


def measure(fleet, out: Path | None) -> tuple[float, float]:  # type: ignore[no-untyped-def]
    c0, w0 = time.process_time(), time.perf_counter()
    simulate(fleet, out, progress=None, summary=Summary())
    return time.process_time() - c0, time.perf_counter() - w0


def main(repeats: int) -> int:
    root = Path(__file__).resolve().parents[1]
    cases = [
        ("paper (3 vehicles, 300 s)", load_scenario(root / "scenarios" / "paper.toml")),
        ("line fleet (30 vehicles, 100 s)", parse_scenario(line_fleet_toml(30, duration=100.0))),
    ]
    print(f"{'case':34s} {'trace':>6s} {'veh-s/CPU-s':>12s} {'wall s':>8s}  (median of {repeats})")
    worst = float("inf")
    with tempfile.TemporaryDirectory() as tmp:
        for label, scn in cases:
            fleet = build_fleet(scn)
            veh_s = len(fleet.configs) * scn.time.duration
            for write in (False, True):
                cpu, wall = [], []
                for r in range(repeats):
                    out = Path(tmp) / f"run{r}.mcap" if write else None
                    c, w = measure(fleet, out)
                    cpu.append(c)
                    wall.append(w)
                thr = veh_s / statistics.median(cpu)
                worst = min(worst, thr)
                print(f"{label:34s} {'mcap' if write else 'none':>6s} {thr:12.0f} "
                      f"{statistics.median(wall):8.3f}")
    verdict = "meets" if worst >= TARGET else "MISSES"
    print(f"lowest throughput {worst:.0f} veh-s/CPU-s: {verdict} the target of {TARGET:.0f} "
          f"(ratio {worst / TARGET:.2f})")
    return 0


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    sys.exit(main(ap.parse_args().repeats))
