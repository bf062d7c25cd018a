"""Benchmark: analysis throughput (messages per second) of ``cpf analyze`` on a large trace.

    python benchmarks/bench_analysis.py [--vehicles 100] [--duration 300] [--repeat 5]

Synthesises the trace honestly: writes a scenario with N paper vessels on parallel
straight lines (directed ring, h = 10 s, telemetry every 1 s, a formation change at
half time) and runs ``cpf simulate`` on it (about 15 s for 100 x 300 s).  Then, in
this one process and on the same file, it times

* the plain path: ``mcap.reader.make_reader(f).iter_messages()`` and ``json.loads`` of
  every message, one at a time (decoding only, no metrics), and
* the analysis: ``load_run`` + ``analyze`` (everything ``cpf analyze --json``
  computes: reading, decoding, path following, along-path, formation settling,
  coordination with rho recomputed and the theory bound, per-edge network statistics),

each ``--repeat`` times, and reports the best and the median in messages per second.
The target is at least 200,000 messages per second for the analysis.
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

TARGET = 200_000.0
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # this checkout, whatever the installed cpf points at


def scenario_text(n: int, duration: float) -> str:
    """N paper vessels on the lines y = 20 k, ring topology, restricted gains k_c = ln 2."""
    phi0 = ", ".join("0.0" for _ in range(n))
    phi1 = ", ".join(str(float(k % 3)) for k in range(n))
    out = [
        f"""schema = 1
fleet = "bench{n}"
seed = 7
description = "benchmark: {n} vessels on parallel lines, directed ring"

[time]
t0 = 0.0
duration = {duration}
dt = 0.05
h = 10.0
telemetry_period = 1.0
mode = "lockstep"

[coordination]
v_L = 1.0
gains = "restricted"
kc = 0.6931471805599453
compensation = "none"

[controller]
K1 = [0.15, 0.15, 0.15]
K2 = [200.0, 200.0, 200.0]

[topology]
family = "ring"

[formation]
initial = [{phi0}]
[[formation.changes]]
t = {duration / 2}
phi = [{phi1}]
duration = 20.0
"""
    ]
    length = 2 * duration + 100.0
    for k in range(1, n + 1):
        out.append(
            f'[paths.p{k}]\ngamma_start = -50.0\nsegments = [{{ type = "line", '
            f"start = [-50.0, {20.0 * k}], heading_deg = 0.0, length = {length}, R = 1.0 }}]\n"
        )
    for k in range(1, n + 1):
        out.append(
            f'[[vehicles]]\nid = {k}\npreset = "paper-vessel"\npath = "p{k}"\n'
            f"position = [{-5.0 + (k % 7)}, {20.0 * k + 3}]\nheading_deg = 10.0\n"
            'nu0 = [0.0, 0.0, 0.0]\ngamma0 = "closest"\n'
        )
    return "\n".join(out)


def plain_path(path: Path) -> int:
    from mcap.reader import make_reader

    n = 0
    with open(path, "rb") as f:
        for _schema, _channel, message in make_reader(f).iter_messages():
            json.loads(message.data)
            n += 1
    return n


def analysis_path(path: Path) -> int:
    from cpf.analysis.run import load_run
    from cpf.analysis.summary import analyze

    run = load_run(path)
    summary = analyze(run)
    return int(summary["file"]["messages"]["total"])


def breakdown(path: Path, repeat: int) -> tuple[float, float, float]:
    """Best times (s) of the three stages: scanning the file, decoding the tables, metrics."""
    from cpf.analysis.reader import scan_mcap
    from cpf.analysis.run import Run
    from cpf.analysis.summary import analyze

    best = [float("inf")] * 3
    for _ in range(repeat):
        t0 = time.perf_counter()
        raw = scan_mcap(path)
        t1 = time.perf_counter()
        run = Run(raw)
        run.states(), run.chi(), run.net(), run.topologies()
        t2 = time.perf_counter()
        analyze(run)
        t3 = time.perf_counter()
        best = [min(b, x) for b, x in zip(best, (t1 - t0, t2 - t1, t3 - t2), strict=True)]
    return best[0], best[1], best[2]


def timed(fn: object, path: Path, repeat: int) -> tuple[int, list[float]]:
    times = []
    n = 0
    for _ in range(repeat):
        t = time.perf_counter()
        n = fn(path)  # type: ignore[operator]
        times.append(time.perf_counter() - t)
    return n, times


def main(argv: list[str] | None = None) -> int:
    # One BLAS thread, set before numpy loads (nothing above imports it): the analysis
    # calls LAPACK on n x n matrices (n = 100: coordination_rho's rank SVD and eigenvalues);
    # threading them only adds synchronisation, and on a loaded 2-core machine OpenBLAS's
    # spinning threads make each call ~50x slower.  The plain path does not use BLAS.
    assert "numpy" not in sys.modules
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", type=int, default=100)
    ap.add_argument("--duration", type=float, default=300.0, help="s")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--trace", help="use this trace instead of simulating one")
    ap.add_argument("--keep", help="directory to keep the generated scenario and trace in")
    args = ap.parse_args(argv)

    with tempfile.TemporaryDirectory() as tmp:
        work = Path(args.keep or tmp)
        work.mkdir(parents=True, exist_ok=True)
        if args.trace:
            trace = Path(args.trace)
        else:
            scn = work / f"bench{args.vehicles}.toml"
            scn.write_text(scenario_text(args.vehicles, args.duration))
            trace = work / f"bench{args.vehicles}.mcap"
            t = time.perf_counter()
            subprocess.run(
                [sys.executable, "-m", "cpf.cli", "simulate", str(scn), "-o", str(trace), "-q"],
                check=True,
                stdout=subprocess.DEVNULL,
                cwd=ROOT,
                env={**os.environ, "PYTHONPATH": str(ROOT)},
            )
            print(
                f"simulated {args.vehicles} vehicles x {args.duration:g} s in "
                f"{time.perf_counter() - t:.1f} s: {trace.stat().st_size / 1e6:.1f} MB"
            )
        # import everything once so neither path pays import time
        from cpf.analysis import run as _run  # noqa: F401
        from cpf.analysis import summary as _summary  # noqa: F401

        n_plain, t_plain = timed(plain_path, trace, args.repeat)
        n_ana, t_ana = timed(analysis_path, trace, args.repeat)
        assert n_plain == n_ana, (n_plain, n_ana)
        best_p, med_p = n_plain / min(t_plain), n_plain / statistics.median(t_plain)
        best_a, med_a = n_ana / min(t_ana), n_ana / statistics.median(t_ana)
        print(f"messages: {n_plain}")
        print(
            f"plain path (make_reader + json.loads per message): best {best_p:,.0f} msg/s, "
            f"median {med_p:,.0f} msg/s ({min(t_plain) * 1e3:.0f} ms best)"
        )
        print(
            f"cpf analysis (load_run + analyze):                 best {best_a:,.0f} msg/s, "
            f"median {med_a:,.0f} msg/s ({min(t_ana) * 1e3:.0f} ms best)"
        )
        scan, dec, met = breakdown(trace, args.repeat)
        print(
            f"analysis breakdown (best of {args.repeat}): read/scan {scan * 1e3:.0f} ms, "
            f"decode columns {dec * 1e3:.0f} ms, metrics {met * 1e3:.0f} ms"
        )
        print(
            f"speed-up (best): {best_a / best_p:.1f}x; target {TARGET:,.0f} msg/s: "
            f"{'met' if best_a >= TARGET else 'NOT met'}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
