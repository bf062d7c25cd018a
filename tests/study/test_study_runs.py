"""One run's worker code (run_task, no cluster) against closed forms, and `cpf sweep plot`."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from cpf.errors import CpfError
from cpf.study.execute import make_plan, run_task, tasks_of, write_results
from cpf.study.plots import PlotOptions, make_sweep_plots
from cpf.study.sweepfile import load_sweep

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "scenarios" / "paper.toml"


@pytest.fixture(scope="module")
def laws_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """periodic and zoh at h = 5, 10 on the paper's example (100 s), run by run_task in
    this process, and their results table."""
    d = tmp_path_factory.mktemp("laws")
    (d / "s.toml").write_text(f"""
schema = 1
base = "{PAPER}"
[set]
"time.duration" = 100.0
[[axes]]
field = "coordination.law"
values = ["periodic", "zoh"]
[[axes]]
field = "time.h"
values = [5.0, 10.0]
""")
    plan = make_plan(load_sweep(d / "s.toml"))
    rows = {t.run_id: run_task(t).row for t in tasks_of(plan, keep_traces=False)}
    write_results(d, plan, rows)
    return d


def test_lag_behind_the_reference_matches_the_closed_forms(laws_dir: Path) -> None:
    """Directed ring, one neighbour each, equal gains k: the mean of chi obeys
    mean' = v_L - k (mean - mean of the predictors).  Periodic law: the predictors move at
    v_L, so mean - v_L t is constant (lag 0).  Zero-order hold: they are held at
    chi(t_k), so each period loses v_L (h - (1 - exp(-k h)) / k) exactly."""
    import pandas as pd

    df = pd.read_parquet(laws_dir / "results.parquet")
    assert df["error"].isna().all()
    for _, row in df.iterrows():
        h = row["time.h"]
        k = 0.6931471805599453 / h  # the SOCP's K_c* = k_c* / h, k_c* = ln 2 (rho = 0.5)
        assert row["coordination.rho_predicted"] == pytest.approx(0.5, abs=1e-6)
        if row["coordination.law"] == "periodic":
            assert abs(row["lag_final"]) < 1e-9  # RK4 and rounding over 100 s
        else:
            want = (100.0 / h) * (h - (1.0 - math.exp(-k * h)) / k)
            # k from the SOCP's solution (solver tolerance ~1e-6 on k_c*): rtol 1e-5
            assert row["lag_final"] == pytest.approx(want, rel=1e-5)
    # the disagreement dynamics are the same for both laws (uniform gains on a ring)
    p = df[df["coordination.law"] == "periodic"].reset_index(drop=True)
    z = df[df["coordination.law"] == "zoh"].reset_index(drop=True)
    assert (p["coordination.rho_measured"] - z["coordination.rho_measured"]).abs().max() < 1e-6
    # without the predictor the path-following target xi moves slower than v_d assumes:
    # the vessel runs ahead of its reference point
    assert (z["vehicles.1.pf_error_max_after_settle"]
            > 10 * p["vehicles.1.pf_error_max_after_settle"]).all()


def test_sweep_plot_writes_the_figures(laws_dir: Path, tmp_path: Path) -> None:
    written = make_sweep_plots(laws_dir, PlotOptions(), tmp_path)
    names = sorted(p.name for p in written)
    # two axes: the heat map over (time.h, coordination.law); a law axis: the laws figure
    assert names == ["heatmap.pdf", "heatmap.png", "laws.pdf", "laws.png", "rho.pdf",
                     "rho.png"]
    for p in written:
        assert p.stat().st_size > 1000
        head = p.read_bytes()[:8]
        assert head.startswith(b"\x89PNG") if p.suffix == ".png" else head.startswith(b"%PDF")
    heat = make_sweep_plots(laws_dir, PlotOptions(x="coordination.law", y="time.h",
                                                  metric="lag_final", formats=("png",)),
                            tmp_path / "h")
    assert [p.name for p in heat] == ["heatmap.png", "rho.png", "laws.png"]


def test_sweep_plot_errors_name_the_option(laws_dir: Path, tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    from cpf.cli import main

    with pytest.raises(CpfError, match="--metric 'nope'"):
        make_sweep_plots(laws_dir, PlotOptions(metric="nope"), tmp_path)
    with pytest.raises(CpfError, match="--x 'seed': not an axis"):
        make_sweep_plots(laws_dir, PlotOptions(x="seed"), tmp_path)
    assert main(["sweep", "plot", str(tmp_path / "empty")]) == 2
    err = capsys.readouterr().err
    assert "no results.parquet" in err and len(err.strip().splitlines()) == 1
    assert main(["sweep", "plot", str(laws_dir), "--out", str(tmp_path / "f"),
                 "--format", "png"]) == 0
    assert sorted(p.name for p in (tmp_path / "f").iterdir()) == ["heatmap.png", "laws.png",
                                                                   "rho.png"]


def test_stability_contour_only_where_rho_crosses_one(tmp_path: Path) -> None:
    import pandas as pd

    from cpf.study.plots import heatmap, stability_contour

    assert stability_contour([1.0, 2.0], [0.1, 0.2], [0.5, 1.2])
    assert not stability_contour([1.0, 2.0], [0.1, 0.2], [0.5, 0.9])  # stable everywhere
    assert not stability_contour(["ring", "chain"], [0.1, 0.2], [0.5, 1.2])  # categorical
    assert not stability_contour([1.0], [0.1, 0.2], [0.5, 1.2])  # one column: no contour
    # a synthetic map whose predicted rho crosses 1 is drawn with its contour
    rows = [{"a": a, "b": b, "m": a * b, "coordination.rho_predicted": 0.4 * a * b}
            for a in (1.0, 2.0, 3.0) for b in (0.5, 1.0, 1.5)]
    out = heatmap(pd.DataFrame(rows), "a", "b", "m", tmp_path, ("png",))
    assert out == [tmp_path / "heatmap.png"] and out[0].stat().st_size > 1000


def test_keep_traces_returns_and_stores_the_run_mcap(tmp_path: Path) -> None:
    from cpf.analysis.export import load_frames
    from cpf.study.execute import ROWS_DIR, TRACES_DIR, save_row

    (tmp_path / "s.toml").write_text(f'schema = 1\nbase = "{PAPER}"\n[set]\n'
                                     '"time.duration" = 20.0\n')
    plan = make_plan(load_sweep(tmp_path / "s.toml"))
    task = tasks_of(plan, keep_traces=True)[0]
    outcome = run_task(task)
    assert outcome.trace is not None and outcome.trace[:5] == b"\x89MCAP"
    (tmp_path / ROWS_DIR).mkdir()
    save_row(tmp_path, outcome)
    traces = list((tmp_path / TRACES_DIR).glob("*.mcap"))
    assert [p.name for p in traces] == [f"p0000-r000-{task.run_id}.mcap"]
    f = load_frames(traces[0])
    # h = 10 s over 20 s: transmissions at 0, 10, 20 s per vehicle, as the row counts
    assert len(f.transmissions) == 9 == 3 * outcome.row["transmissions_per_vehicle"]
    assert run_task(tasks_of(plan, keep_traces=False)[0]).trace is None
