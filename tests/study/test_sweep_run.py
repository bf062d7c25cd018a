"""Sweeps on Dask: results.parquet, gains designed once per (graph, h), resume equal to an
uninterrupted sweep, and the same sweep through a `dask scheduler` + two `dask worker`
processes."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pandas as pd
import pytest

from cpf.study.execute import RESULTS, ROWS_DIR, RunOutcome, make_plan, run_sweep
from cpf.study.sweepfile import load_sweep

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "scenarios" / "paper.toml"

SWEEP = f"""
schema = 1
base = "{PAPER}"
replicates = 2
[set]
"time.duration" = 40.0
"time.dt" = 0.1
"time.telemetry_period" = 5.0
"network.loss.model" = "bernoulli"
[[axes]]
field = "network.loss.p"
values = [0.0, 0.3]
[[axes]]
field = "time.h"
values = [5.0, 10.0]
"""


@pytest.fixture(scope="module")
def sweep_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    p = tmp_path_factory.mktemp("sweep") / "s.toml"
    p.write_text(SWEEP)
    return p


@pytest.fixture(scope="module")
def reference(sweep_file: Path, tmp_path_factory: pytest.TempPathFactory) -> pd.DataFrame:
    """The uninterrupted sweep on the embedded LocalCluster (2 workers)."""
    out = tmp_path_factory.mktemp("ref")
    rep = run_sweep(make_plan(load_sweep(sweep_file)), out, workers=2, progress=False)
    assert (rep.runs, rep.ran, rep.kept, rep.lost, rep.failed) == (8, 8, 0, 0, 0)
    return pd.read_parquet(out / RESULTS)


def comparable(df: pd.DataFrame) -> pd.DataFrame:
    """Everything but the wall time."""
    return df.drop(columns=["wall_s"])


def test_results_have_the_specified_columns(reference: pd.DataFrame) -> None:
    df = reference
    assert list(df.columns[:5]) == ["network.loss.p", "time.h", "point", "replicate", "seed"]
    for col in ("transmissions_per_vehicle", "deliveries_per_vehicle", "drops_per_vehicle",
                "wall_s", "coordination.rho_measured", "coordination.rho_predicted",
                "network.totals.sent", "vehicles.1.pf_error_final"):
        assert col in df.columns, col
    assert len(df) == 8 and df["error"].isna().all()
    assert list(df["seed"]) == [1, 2] * 4  # paper.toml's seed 1 + replicate
    # h = 5 s over 40 s: transmissions at t = 0, 5, ..., 40 -> 9 per vehicle (10 s: 5)
    assert list(df["transmissions_per_vehicle"]) == [9.0, 9.0, 5.0, 5.0] * 2
    # ring of 3: every transmission goes to one receiver, so sent = delivered + dropped
    assert (df["deliveries_per_vehicle"] + df["drops_per_vehicle"]
            == df["transmissions_per_vehicle"]).all()
    assert (df.loc[df["network.loss.p"] == 0.0, "drops_per_vehicle"] == 0.0).all()
    assert (df.loc[df["network.loss.p"] == 0.3, "drops_per_vehicle"] > 0.0).all()
    # the paper's gains: rho(E11*) = 0.5 for the directed ring at every h (Sec. VII)
    assert df["coordination.rho_predicted"].tolist() == pytest.approx([0.5] * 8, abs=1e-6)


def test_gains_designed_once_per_graph_and_h(sweep_file: Path) -> None:
    plan = make_plan(load_sweep(sweep_file))
    assert len(plan.runs) == 8
    assert len(plan.designs) == 2  # h = 5 and h = 10; loss and seed do not change the design


def test_interrupted_sweep_resumed_equals_uninterrupted(
        sweep_file: Path, reference: pd.DataFrame, tmp_path: Path) -> None:
    plan = make_plan(load_sweep(sweep_file))
    seen: list[str] = []

    def interrupt_after_three(outcome: RunOutcome) -> None:
        seen.append(outcome.row["run_id"])
        if len(seen) == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_sweep(plan, tmp_path, workers=2, progress=False, on_row=interrupt_after_three)
    assert not (tmp_path / RESULTS).exists()
    kept = sorted(p.stem for p in (tmp_path / ROWS_DIR).glob("*.json"))
    assert kept == sorted(seen)
    rep = run_sweep(plan, tmp_path, workers=2, progress=False)
    assert (rep.kept, rep.ran) == (3, 5)
    resumed = pd.read_parquet(tmp_path / RESULTS)
    pd.testing.assert_frame_equal(comparable(resumed), comparable(reference))
    # a third invocation runs nothing and rewrites the same table
    rep = run_sweep(plan, tmp_path, workers=2, progress=False)
    assert (rep.kept, rep.ran) == (8, 0)
    pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / RESULTS), resumed)


def _wait_for_file(path: Path, procs: list[subprocess.Popen[bytes]], timeout: float) -> None:
    """Until ``path`` holds a JSON document (the scheduler writes it once it listens)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for p in procs:
            if p.poll() is not None:
                raise AssertionError(f"{p.args!r} exited with {p.returncode}")
        try:
            json.loads(path.read_text())
            return
        except (OSError, ValueError):
            time.sleep(0.05)  # polling for readiness, not a synchronisation by delay
    raise AssertionError(f"{path} not written within {timeout} s")


@pytest.fixture
def dask_cluster(tmp_path: Path) -> Iterator[str]:
    """`dask scheduler` and two `dask worker` processes on localhost; yields the address."""
    dask = str(Path(sys.executable).parent / "dask")
    sfile = tmp_path / "scheduler.json"
    procs: list[subprocess.Popen[bytes]] = []
    log = (tmp_path / "dask.log").open("wb")
    try:
        procs.append(subprocess.Popen(
            [dask, "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
             "--scheduler-file", str(sfile)], stdout=log, stderr=log))
        _wait_for_file(sfile, procs, 60.0)
        address = json.loads(sfile.read_text())["address"]
        for k in range(2):
            procs.append(subprocess.Popen(
                [dask, "worker", address, "--nworkers", "1", "--nthreads", "1",
                 "--no-dashboard", "--memory-limit", "0", "--name", f"w{k}"],
                stdout=log, stderr=log))
        from dask.distributed import Client

        with Client(address, timeout="60s") as client:
            client.wait_for_workers(2, timeout=120)
            assert len(client.scheduler_info()["workers"]) == 2
        yield address
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in reversed(procs):
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        log.close()


def test_existing_scheduler_gives_identical_results(
        sweep_file: Path, reference: pd.DataFrame, tmp_path: Path, dask_cluster: str) -> None:
    from cpf.cli import main

    out = tmp_path / "out"
    rc = main(["sweep", str(sweep_file), "--out", str(out), "--scheduler", dask_cluster,
               "--no-progress"])
    assert rc == 0
    pd.testing.assert_frame_equal(comparable(pd.read_parquet(out / RESULTS)),
                                  comparable(reference))


def test_cli_refuses_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from cpf.cli import main

    bad = tmp_path / "bad.toml"
    bad.write_text(f'schema = 1\nbase = "{PAPER}"\n[[axes]]\nfield = "time.h"\n'
                   'values = [10.0, 0.0]\n')
    assert main(["sweep", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "point 1 (time.h = 0.0) replicate 0: time.h" in err
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()  # nothing ran
    assert main(["sweep", str(bad)]) == 2
    assert "--out" in capsys.readouterr().err
    assert main(["sweep", str(bad), "--out", "o", "--scheduler", "localhost:1"]) == 2
    assert "tcp://" in capsys.readouterr().err


def test_unreachable_scheduler_is_a_one_line_error() -> None:
    from cpf.errors import CpfError
    from cpf.network.zenoh_config import free_tcp_port
    from cpf.study.execute import dask_client

    addr = f"tcp://127.0.0.1:{free_tcp_port()}"  # nothing listens there
    with pytest.raises(CpfError) as ei, dask_client(addr, 1, connect_s=2.0):
        pass
    msg = str(ei.value)
    assert msg.startswith(f"--scheduler {addr}: cannot connect within 2 s") and "\n" not in msg


def test_shipped_studies_are_valid() -> None:
    """Every point of the three studies of studies/ validates and gets its design."""
    counts = {}
    for name in ("loss-h", "topology-size", "laws"):
        plan = make_plan(load_sweep(ROOT / "studies" / f"{name}.toml"))
        counts[name] = (len(plan.runs), len(plan.designs))
    # designs: one per h; one per (family, n) but biring(3) = complete(3); one per h
    assert counts == {"loss-h": (45, 3), "topology-size": (15, 14), "laws": (14, 4)}
