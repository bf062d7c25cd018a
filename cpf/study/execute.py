"""Running a sweep: designs, runs on Dask, the results table and resuming.

A sweep runs in three steps.

1. :func:`make_plan`: every (point, replicate) is validated (:func:`plan_points`), and
   the coordination gains are designed once per distinct design key -- the graph
   (ids and edges), h, t0, the gain rule and the scheduled topology events --, by
   :func:`cpf.fleet.build_fleet` exactly as ``cpf simulate`` does; every run then
   rebuilds its fleet from the shared design (:func:`cpf.fleet.build_fleet_from_design`,
   what the fleet's processes do), which also checks the RK4 step against the gains.
2. :func:`run_sweep`: the runs not yet in ``DIR/runs/`` are submitted to a
   ``dask.distributed`` client; each worker runs :func:`run_task`: the reference
   simulator (``cpf.commands.simulate``, the ``AgentCore`` code path of ``cpf
   simulate``) writes the trace to a temporary MCAP file, the analysis of ``cpf
   analyze --json`` reads it back and its numeric leaves are flattened with dots.
   Every finished run is written at once to ``DIR/runs/<run_id>.json``
   (write-then-rename), so an interrupted sweep keeps what it finished.
3. :func:`write_results`: ``DIR/results.parquet`` is assembled from the rows of the
   plan, in plan order, columns in a fixed order: re-running the same command runs
   only the missing rows, and the table equals that of an uninterrupted sweep (every
   column but ``wall_s``, the run's wall time).

A run that fails with a :class:`cpf.errors.CpfError` (a diverged integration, for
example an unstable point of a stability map) is a result: its row has ``error`` set
and no metrics.  Anything else (a worker lost, a bug) leaves no row, so resuming
runs it again, and the command exits 1.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import tempfile
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cpf.errors import CpfError, ScenarioError
from cpf.scenario import Scenario, parse_scenario
from cpf.study.sweepfile import RunPoint, SweepError, SweepSpec, plan_points

RESULTS = "results.parquet"
ROWS_DIR = "runs"
TRACES_DIR = "traces"
SWEEP_JSON = "sweep.json"

#: The first columns of results.parquet after the axes, in order.
FIXED_COLUMNS = (
    "point",
    "replicate",
    "seed",
    "run_id",
    "error",
    "wall_s",
    "transmissions_per_vehicle",
    "deliveries_per_vehicle",
    "drops_per_vehicle",
    "coordination_error_final",
    "coordination_error_max_after_settle",
    "lag_final",
)


@dataclass(frozen=True)
class RunTask:
    """What a worker needs for one run (pickled to it): the run's scenario TOML, the
    shared design JSON (:meth:`cpf.fleet.Fleet.design_json`) and the row's identity."""

    run_id: str
    index: int
    point: int
    replicate: int
    seed: int
    values: tuple[tuple[str, Any], ...]
    text: str
    source: str
    design: Mapping[str, Any]
    keep_trace: bool


@dataclass(frozen=True)
class RunOutcome:
    """A finished run: its row and, with ``--keep-traces``, its MCAP bytes."""

    row: dict[str, Any]
    trace: bytes | None


@dataclass(frozen=True)
class Plan:
    """The validated runs of a sweep and the designs they share.

    Attributes:
        spec: the sweep file.  runs: every run, in results order.
        designs: design JSON by design key (one gain design per distinct key).
        design_of: the design key of each run (by run_id).
    """

    spec: SweepSpec
    runs: tuple[RunPoint, ...]
    designs: Mapping[str, Mapping[str, Any]]
    design_of: Mapping[str, str]


def design_key(scn: Scenario) -> str:
    """What the gain design and the scheduled announcements depend on: the graph, h, t0,
    the gain rule and the topology events (a JSON text)."""
    c = scn.coordination
    return json.dumps({
        "ids": list(scn.topology.ids),
        "edges": [list(e) for e in scn.topology.edges],
        "h": scn.time.h,
        "t0": scn.time.t0,
        "dt": scn.time.dt,
        "gains": c.gains.value,
        "kc": c.kc,
        "Kc": None if c.Kc is None else list(c.Kc),
        "k_max": c.k_max,
        "events": [[ev.t, list(ev.topology.ids), [list(e) for e in ev.topology.edges]]
                   for ev in scn.events],
    }, sort_keys=True)


def make_plan(spec: SweepSpec) -> Plan:
    """Validate every run and design the gains once per design key.

    Raises:
        SweepError: an invalid point (its field named), or gains that cannot be designed
            or integrated for it.
    """
    from cpf.fleet import build_fleet, build_fleet_from_design

    runs = plan_points(spec)
    designs: dict[str, Mapping[str, Any]] = {}
    design_of: dict[str, str] = {}
    for run in runs:
        key = design_key(run.scenario)
        try:
            if key not in designs:
                designs[key] = build_fleet(run.scenario).design_json()
            build_fleet_from_design(run.scenario, dict(designs[key]))
        except ScenarioError as exc:
            raise SweepError(f"{run.label()}: {exc.field}", exc.message) from None
        except CpfError as exc:
            raise SweepError(run.label(), str(exc)) from None
        design_of[run.run_id] = key
    return Plan(spec=spec, runs=tuple(runs), designs=designs, design_of=design_of)


def tasks_of(plan: Plan, *, keep_traces: bool) -> list[RunTask]:
    """One task per run, in plan order."""
    return [
        RunTask(run_id=r.run_id, index=r.index, point=r.point, replicate=r.replicate,
                seed=r.seed, values=r.values, text=r.text,
                source=f"{plan.spec.source} {r.label()}",
                design=plan.designs[plan.design_of[r.run_id]], keep_trace=keep_traces)
        for r in plan.runs
    ]


# --------------------------------------------------------------------------- one run


def derived_metrics(flat: Mapping[str, float], n_vehicles: int, v_L: float,
                    chi0: Mapping[int, float], t0: float) -> dict[str, float]:
    """The study's own columns from the flattened ``cpf analyze --json`` summary.

    * ``transmissions_per_vehicle``, ``deliveries_per_vehicle``, ``drops_per_vehicle``:
      totals over the vehicles divided by their number;
    * ``coordination_error_final``, ``coordination_error_max_after_settle``: the largest
      ``|along_path.i-j.error_final|`` (and ``error_max_after_settle``) over the vehicle
      pairs, m of xi: how far the fleet is from the desired formation;
    * ``lag_final``: mean over the vehicles of ``v_L (t_final - t0) - (chi_i(t_final) -
      chi_i(t0))``, m of xi: how far the fleet fell behind the reference xi_L = v_L t
      (bounded for the predictor laws, growing for the zero-order hold).
    """
    nan = math.nan
    tx = sum(v for k, v in flat.items() if k.startswith("vehicles.")
             and k.endswith(".transmissions"))
    n = max(n_vehicles, 1)
    errs = [abs(v) for k, v in flat.items() if k.startswith("along_path.")
            and k.endswith(".error_final")]
    errs_settle = [abs(v) for k, v in flat.items() if k.startswith("along_path.")
                   and k.endswith(".error_max_after_settle")]
    lags = []
    for vid, c0 in chi0.items():
        tf = flat.get(f"vehicles.{vid}.t_final")
        cf = flat.get(f"vehicles.{vid}.chi_final")
        if tf is not None and cf is not None:
            lags.append(v_L * (tf - t0) - (cf - c0))
    return {
        "transmissions_per_vehicle": tx / n,
        "deliveries_per_vehicle": flat.get("network.totals.delivered", nan) / n,
        "drops_per_vehicle": flat.get("network.totals.dropped_total", nan) / n,
        "coordination_error_final": max(errs) if errs else nan,
        "coordination_error_max_after_settle": max(errs_settle) if errs_settle else nan,
        "lag_final": math.fsum(lags) / len(lags) if lags else nan,
    }


def run_task(task: RunTask) -> RunOutcome:
    """One run on a worker: simulate (the ``cpf simulate`` code path) to a temporary
    MCAP trace, analyse it (``cpf analyze --json``), flatten; a CpfError is the row's
    ``error``."""
    from cpf.analysis.run import load_run
    from cpf.analysis.summary import analyze, flatten
    from cpf.commands import Summary, simulate
    from cpf.fleet import build_fleet_from_design

    start = time.perf_counter()
    row: dict[str, Any] = {f: v for f, v in task.values}
    row.update(point=task.point, replicate=task.replicate, seed=task.seed, run_id=task.run_id,
               error=None)
    trace: bytes | None = None
    try:
        scn = parse_scenario(task.text, source=task.source)
        fleet = build_fleet_from_design(scn, dict(task.design))
        chi0 = {vid: a.chi for vid, a in fleet.make_agents().items()}
        with tempfile.TemporaryDirectory(prefix="cpf-sweep-") as tmp:
            path = Path(tmp) / "run.mcap"
            simulate(fleet, path, progress=None, summary=Summary())
            flat = flatten(analyze(load_run(path)))
            if task.keep_trace:
                trace = path.read_bytes()
        row.update(derived_metrics(flat, len(scn.vehicles), scn.coordination.v_L, chi0,
                                   scn.time.t0))
        row.update(flat)
    except CpfError as exc:
        row["error"] = f"{type(exc).__name__}: {exc}"
    row["wall_s"] = time.perf_counter() - start
    return RunOutcome(row=row, trace=trace)


# --------------------------------------------------------------------------- storage


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def save_row(out: Path, outcome: RunOutcome) -> None:
    """Write a finished run's row (and trace) into the sweep directory."""
    run_id = outcome.row["run_id"]
    if outcome.trace is not None:
        traces = out / TRACES_DIR
        traces.mkdir(exist_ok=True)
        r = outcome.row
        _atomic_write(traces / f"p{r['point']:04d}-r{r['replicate']:03d}-{run_id}.mcap",
                      outcome.trace)
    _atomic_write(out / ROWS_DIR / f"{run_id}.json",
                  json.dumps(outcome.row, sort_keys=True).encode())


def load_rows(out: Path, run_ids: Sequence[str]) -> dict[str, dict[str, Any]]:
    """The rows already finished among ``run_ids`` (unreadable row files are ignored:
    their runs run again)."""
    rows: dict[str, dict[str, Any]] = {}
    d = out / ROWS_DIR
    for rid in run_ids:
        p = d / f"{rid}.json"
        try:
            row = json.loads(p.read_text())
        except (OSError, ValueError):
            continue
        if isinstance(row, dict) and row.get("run_id") == rid:
            rows[rid] = row
    return rows


def _jsonable_cell(v: Any) -> Any:
    return json.dumps(v, sort_keys=True) if isinstance(v, list | dict) else v


def results_frame(plan: Plan, rows: Mapping[str, Mapping[str, Any]]) -> Any:
    """The results table (pandas DataFrame): the plan's rows in plan order; columns the
    axes (array or table values as JSON text), :data:`FIXED_COLUMNS`, then the
    flattened metrics sorted by name."""
    import pandas as pd

    axes = list(plan.spec.axis_fields)
    ordered = [rows[r.run_id] for r in plan.runs if r.run_id in rows]
    metric_cols = sorted({k for row in ordered for k in row} - set(axes) - set(FIXED_COLUMNS))
    cols = [*axes, *FIXED_COLUMNS, *metric_cols]
    data: dict[str, list[Any]] = {c: [] for c in cols}
    for row in ordered:
        for c in cols:
            v = row.get(c)
            if c in axes:
                v = _jsonable_cell(v)
            elif c not in ("run_id", "error") and v is None:
                v = math.nan
            data[c].append(v)
    df = pd.DataFrame(data, columns=cols)
    for c in ("point", "replicate", "seed"):
        df[c] = df[c].astype("int64")
    for c in ("error", "run_id"):
        df[c] = df[c].astype(object)
    for c in cols:
        if c not in axes and c not in ("point", "replicate", "seed", "error", "run_id"):
            df[c] = df[c].astype("float64")
    return df


def write_results(out: Path, plan: Plan, rows: Mapping[str, Mapping[str, Any]]) -> Path:
    """Write ``results.parquet`` (write-then-rename) and ``sweep.json`` (the axes and the
    base, for ``cpf sweep plot``)."""
    df = results_frame(plan, rows)
    path = out / RESULTS
    tmp = out / f".{RESULTS}.tmp-{os.getpid()}"
    df.to_parquet(tmp, index=False)
    os.replace(tmp, path)
    meta = {
        "schema": 1,
        "source": plan.spec.source,
        "base": plan.spec.base_path,
        "replicates": plan.spec.replicates,
        "axes": [{"fields": list(ax.fields), "values": [list(v) for v in ax.values]}
                 for ax in plan.spec.axes],
        "set": [[p, v] for p, v in plan.spec.overrides],
        "runs": len(plan.runs),
        "finished": len(df),
        "designs": len(plan.designs),
    }
    _atomic_write(out / SWEEP_JSON, json.dumps(meta, indent=2, sort_keys=True).encode())
    return path


# --------------------------------------------------------------------------- execution


def default_workers() -> int:
    """One worker per core this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


@contextlib.contextmanager
def dask_client(scheduler: str | None, workers: int, *, connect_s: float = 20.0,
                wait_s: float = 120.0) -> Iterator[Any]:
    """A ``dask.distributed`` client: on the existing cluster at ``scheduler``
    (``tcp://HOST:PORT``), or on a LocalCluster of ``workers`` single-threaded worker
    processes started here and stopped on exit.

    Raises:
        CpfError: the scheduler cannot be reached within ``connect_s``, or no worker joins
            within ``wait_s``.
    """
    from dask.distributed import Client, LocalCluster

    if scheduler is None:
        with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                          dashboard_address=None, memory_limit=0) as cluster, \
                Client(cluster) as client:
            yield client
        return
    try:
        client = Client(scheduler, timeout=f"{connect_s}s")
    except (OSError, TimeoutError) as exc:
        why = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise CpfError(f"--scheduler {scheduler}: cannot connect within {connect_s:g} s: "
                       f"{why}") from None
    with client:
        try:
            client.wait_for_workers(1, timeout=wait_s)
        except TimeoutError:
            raise CpfError(f"--scheduler {scheduler}: no worker joined within "
                           f"{wait_s:g} s") from None
        yield client


@dataclass(frozen=True)
class SweepReport:
    """What a sweep did: runs in the plan, kept from an earlier attempt, run now, failed
    (a CpfError in the run: a row with ``error``), lost (no row: resume to retry)."""

    runs: int
    kept: int
    ran: int
    failed: int
    lost: int
    designs: int
    results: Path


def run_sweep(
    plan: Plan,
    out: Path,
    *,
    scheduler: str | None = None,
    workers: int | None = None,
    keep_traces: bool = False,
    progress: bool = True,
    on_row: Callable[[RunOutcome], None] | None = None,
) -> SweepReport:
    """Run the plan's missing runs on Dask, writing each row as it finishes, then
    ``results.parquet``.  ``on_row`` is called after each row is saved."""
    from dask.distributed import as_completed
    from tqdm import tqdm

    out.mkdir(parents=True, exist_ok=True)
    (out / ROWS_DIR).mkdir(exist_ok=True)
    (out / "sweep.toml").write_text(plan.spec.text)
    rows = load_rows(out, [r.run_id for r in plan.runs])
    kept = len(rows)
    todo = [t for t in tasks_of(plan, keep_traces=keep_traces) if t.run_id not in rows]
    failed = lost = ran = 0
    if todo:
        n_workers = default_workers() if workers is None else workers
        with dask_client(scheduler, n_workers) as client, tqdm(
            total=len(todo), desc="sweep", unit="run", disable=not progress, smoothing=0.1,
        ) as bar:
            futures = [client.submit(run_task, t, key=f"cpf-run-{t.run_id}", pure=False)
                       for t in todo]
            for fut in as_completed(futures):
                try:
                    outcome = fut.result()
                except Exception as exc:  # a lost worker or a bug: no row, a resume retries
                    lost += 1
                    bar.write(f"cpf sweep: run {fut.key} lost: {type(exc).__name__}: {exc}")
                else:
                    save_row(out, outcome)
                    rows[outcome.row["run_id"]] = outcome.row
                    ran += 1
                    failed += outcome.row["error"] is not None
                    if on_row is not None:
                        on_row(outcome)
                bar.update(1)
                bar.set_postfix(failed=failed + lost, refresh=False)
    results = write_results(out, plan, rows)
    return SweepReport(runs=len(plan.runs), kept=kept, ran=ran, failed=failed, lost=lost,
                       designs=len(plan.designs), results=results)
