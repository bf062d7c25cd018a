"""`cpf analyze RUN.mcap --export DIR` and cpf.analysis.export.load_frames."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from numpy.testing import assert_array_equal

from cpf.analysis.export import TABLES, export_parquet, load_frames
from cpf.analysis.run import load_run
from cpf.analysis.summary import analyze
from cpf.trace import iter_messages


def test_frames_hold_every_message_of_the_trace(paper_trace: Path) -> None:
    f = load_frames(paper_trace)
    counts: dict[str, int] = {}
    for msg in iter_messages(paper_trace):
        kind = msg.topic.split("/")[-1]
        counts[kind] = counts.get(kind, 0) + 1
    assert len(f.telemetry) == counts["state"]
    assert len(f.transmissions) == counts["chi"]
    assert len(f.network) == counts["event"]
    assert len(f.topology) == counts["topology"] == 1
    assert f.damage == ()
    # the paper's example: 3 vessels, samples every 1 s over 300 s, h = 10 s
    assert f.telemetry.groupby("vehicle").size().tolist() == [301] * 3
    assert f.transmissions.groupby("vehicle").size().tolist() == [31] * 3
    assert f.telemetry["update"].sum() == 93
    assert f.topology["edges"].iloc[0] == "1->3,2->1,3->2"
    assert f.network["delivered"].all() and f.network["reason"].isna().all()


def test_frames_agree_with_the_analysis(paper_trace: Path) -> None:
    run = load_run(paper_trace)
    s = analyze(run)
    f = load_frames(paper_trace)
    for vid in (1, 2, 3):
        tel = f.telemetry[f.telemetry["vehicle"] == vid]
        assert tel["xi"].iloc[-1] == s["vehicles"][str(vid)]["xi_final"]
        assert tel["pf_error"].max() == s["vehicles"][str(vid)]["pf_error_max"]
        assert_array_equal(tel["t_ns"].to_numpy(), run.states()[vid].t_ns)
        tx = f.transmissions[f.transmissions["vehicle"] == vid]
        assert_array_equal(tx["chi"].to_numpy(), run.chi()[vid].chi)
        # a transmission carries chi_i(t^-), the value of the update sample at that instant
        upd = tel[tel["update"]]
        assert_array_equal(upd["chi"].to_numpy(), tx["chi"].to_numpy())
        assert_array_equal(upd["t_ns"].to_numpy(), tx["t_ns"].to_numpy())
    assert f.topology["rho"].iloc[0] == pytest.approx(s["coordination"]["rho_predicted"],
                                                      abs=1e-9)  # rho_tol of the analysis


def test_export_writes_parquet_and_the_cli_registers_it(
        paper_trace: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from cpf.cli import main

    written = export_parquet(paper_trace, tmp_path / "a")
    assert [p.name for p in written] == [f"{t}.parquet" for t in TABLES]
    f = load_frames(paper_trace)
    for name, df in f.tables().items():
        back = pd.read_parquet(tmp_path / "a" / f"{name}.parquet")
        # text columns come back as pandas' string dtype: values compared, not dtypes
        pd.testing.assert_frame_equal(back, df, check_dtype=False)
    assert main(["analyze", str(paper_trace), "--export", str(tmp_path / "b")]) == 0
    out = capsys.readouterr().out
    assert f"wrote {tmp_path / 'b' / 'network.parquet'}" in out
    assert np.isfinite(pd.read_parquet(tmp_path / "b" / "telemetry.parquet")["x"]).all()
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert main(["analyze", str(paper_trace), "--export", str(blocker)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("cpf analyze: error: --export") and len(err.splitlines()) == 1
