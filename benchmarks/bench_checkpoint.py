"""A vehicle's checkpoint write: two slots in place against write-then-rename (issue 10).

Usage: python benchmarks/bench_checkpoint.py [--writers 6] [--writes 100] [--dir DIR]
    [--json FILE]

A lockstep vehicle checkpoints after every grant, before it acknowledges it, so the write
is on the critical path of every round.  ``--writers`` processes at once (as vehicles of
one fleet) each write ``--writes`` checkpoints of a real paper vehicle, 5 ms apart, in
their own directory under ``--dir`` (default: the runs directory's file system), first
with :class:`cpf.agents.process.Checkpoint` (two slots written in place), then as the
tree before it did (a temporary file renamed over the checkpoint).  Prints the median and
p90 per write of each way and their ratio.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

ROOT = Path(__file__).resolve().parents[1]


def _writer(way: str, directory: str, writes: int, out: mp.Queue) -> None:  # type: ignore[type-arg]
    import pickle

    from cpf.agents.process import Checkpoint
    from cpf.fleet import build_fleet
    from cpf.scenario import load_scenario

    core = build_fleet(load_scenario(ROOT / "scenarios" / "paper.toml")).make_agents()[1]
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    ck = Checkpoint(d, 1)
    times = []
    for n in range(writes):
        t = time.perf_counter()
        if way == "slots":
            ck.save(n, core, b"ack")
        else:  # the tree before: a temporary file, then rename over the checkpoint
            data = pickle.dumps({"v": 1, "vid": 1, "n": n, "core": core, "ack": b"ack"},
                                protocol=pickle.HIGHEST_PROTOCOL)
            tmp = d / "checkpoint.tmp"
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            with os.fdopen(fd, "wb") as f:
                f.write(data)
            os.replace(tmp, d / "checkpoint.pkl")
        times.append(time.perf_counter() - t)
        time.sleep(0.005)  # the pacing of grants, not synchronisation
    out.put(times)


def measure(way: str, base: Path, writers: int, writes: int) -> list[float]:
    ctx = mp.get_context("spawn")
    q: mp.Queue = ctx.Queue()  # type: ignore[type-arg]
    procs = [ctx.Process(target=_writer, args=(way, str(base / f"{way}-{i}"), writes, q))
             for i in range(writers)]
    for p in procs:
        p.start()
    times = [t for _ in procs for t in q.get(timeout=300)]
    for p in procs:
        p.join()
    return times


def main(writers: int, writes: int, where: Path | None, json_out: Path | None) -> int:
    if writers < 1 or writes < 10:
        raise SystemExit("bench_checkpoint: --writers must be >= 1 and --writes >= 10")
    if where is None:
        from cpf.rundir import runs_root

        where = runs_root(None, os.environ)
    where.mkdir(parents=True, exist_ok=True)
    print(f"bench_checkpoint: {writers} writers x {writes} checkpoints of a paper vehicle "
          f"in {where}, load average {os.getloadavg()[0]:.2f}")
    res = {}
    with tempfile.TemporaryDirectory(dir=where) as tmp:
        for way in ("slots", "rename"):
            ts = sorted(measure(way, Path(tmp), writers, writes))
            res[way] = {"median_ms": 1e3 * statistics.median(ts),
                        "p90_ms": 1e3 * ts[int(0.9 * len(ts))]}
            print(f"   {way:7s} median {res[way]['median_ms']:7.3f} ms  "
                  f"p90 {res[way]['p90_ms']:7.3f} ms")
    ratio = res["rename"]["median_ms"] / res["slots"]["median_ms"]
    print(f"rename / slots (medians): {ratio:.1f}")
    if json_out is not None:
        json_out.write_text(json.dumps({**res, "ratio": ratio, "writers": writers}, indent=1))
    return 0


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--writers", type=int, default=6)
    ap.add_argument("--writes", type=int, default=100)
    ap.add_argument("--dir", type=Path, default=None, help="where to write (default: the "
                    "runs directory's file system)")
    ap.add_argument("--json", type=Path, default=None, metavar="FILE")
    a = ap.parse_args()
    sys.exit(main(a.writers, a.writes, a.dir, a.json))
