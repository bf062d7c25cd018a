"""Sweep wall time: the paper's example, 4 loss values x 3 h x 3 replicates = 36 runs.

Usage: python benchmarks/bench_sweep.py [--workers 2] [--json]

Runs ``cpf sweep`` (:func:`cpf.study.execute.run_sweep`) on an embedded LocalCluster of
``--workers`` single-threaded worker processes and measures the wall time from the
sweep file to ``results.parquet``, cluster start and stop included (target from the
issue: <= 60 s on 2 cores), split into planning (validation of the 36 points and the
gain designs, one per h) and the cluster part.  Side by side: the sum of the runs' own
wall times (what one process would spend running them one after the other) and the
resulting speed-up.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cpf.study.execute import RESULTS, make_plan, run_sweep
from cpf.study.sweepfile import load_sweep

TARGET_S = 60.0


def sweep_text(base: Path) -> str:
    return f"""schema = 1
base = "{base}"
replicates = 3
[set]
"network.loss.model" = "bernoulli"
[[axes]]
field = "network.loss.p"
values = [0.0, 0.1, 0.2, 0.3]
[[axes]]
field = "time.h"
values = [5.0, 10.0, 20.0]
"""


def main(workers: int, as_json: bool) -> int:
    import pandas as pd

    root = Path(__file__).resolve().parents[1]
    with tempfile.TemporaryDirectory() as tmp:
        sfile = Path(tmp) / "bench.toml"
        sfile.write_text(sweep_text(root / "scenarios" / "paper.toml"))
        w0 = time.perf_counter()
        plan = make_plan(load_sweep(sfile))
        w1 = time.perf_counter()
        rep = run_sweep(plan, Path(tmp) / "out", workers=workers, progress=False)
        w2 = time.perf_counter()
        df = pd.read_parquet(Path(tmp) / "out" / RESULTS)
    total = w2 - w0
    serial = float(df["wall_s"].sum())
    res = {
        "runs": rep.runs,
        "workers": workers,
        "designs": rep.designs,
        "failed": rep.failed + rep.lost,
        "wall_s": total,
        "plan_s": w1 - w0,
        "cluster_and_runs_s": w2 - w1,
        "runs_serial_s": serial,
        "run_s_median": float(df["wall_s"].median()),
        "speedup_vs_serial": serial / total,
        "target_s": TARGET_S,
        "ratio_target_over_wall": TARGET_S / total,
    }
    if as_json:
        print(json.dumps(res, indent=2))
    else:
        print(f"{rep.runs} runs on {workers} workers ({rep.designs} gain designs): wall "
              f"{total:.1f} s (plan {w1 - w0:.1f} s, cluster + runs {w2 - w1:.1f} s); target "
              f"<= {TARGET_S:g} s (ratio {TARGET_S / total:.2f})")
        print(f"runs one after the other would take {serial:.1f} s (median run "
              f"{res['run_s_median']:.2f} s): speed-up {serial / total:.2f}x including start-up")
    return 0 if total <= TARGET_S and res["failed"] == 0 else 1


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    sys.exit(main(a.workers, a.json))
