"""Figures, Rerun recording, recovery and the command line, each read back."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from cpf.analysis.reader import DamageKind, scan_mcap
from cpf.analysis.recover import METADATA_RECOVER, recover
from cpf.analysis.run import load_run
from cpf.analysis.summary import analyze, flatten
from cpf.cli import main
from cpf.errors import TraceError

FIGURES = {
    "fig2_trajectories.png",
    "fig3_path_following_errors.png",
    "fig4_along_path.png",
    "coordination_error.png",
    "network_timeline.png",
}


def test_plots_are_written_and_read_back(golden: Path, tmp_path: Path) -> None:
    import matplotlib  # noqa: F401  (a test dependency: fail, do not skip, when missing)
    from PIL import Image

    from cpf.analysis.plots import make_plots

    run = load_run(golden / "lossy4.mcap")
    s = analyze(run)
    paths = make_plots(run, s, tmp_path / "fig")
    assert {p.name for p in paths} == FIGURES
    for p in paths:
        with Image.open(p) as im:
            assert im.format == "PNG" and im.size[0] >= 600 and im.size[1] >= 400
            px = np.asarray(im.convert("L"), dtype=float)
            text = dict(im.text)  # type: ignore[attr-defined]
        assert px.std() > 5.0, p.name  # not a blank canvas
        assert text["Software"] == "cpf analyze"
    with Image.open(tmp_path / "fig" / "coordination_error.png") as im:
        desc = im.text["Description"]  # type: ignore[attr-defined]
    assert f"rho_measured={s['coordination']['rho_measured']}" in desc
    assert f"flagged={len(s['coordination']['flagged_periods'])}" in desc
    with Image.open(tmp_path / "fig" / "network_timeline.png") as im:
        desc = im.text["Description"]  # type: ignore[attr-defined]
    assert f"dropped={s['network']['totals']['dropped_total']}" in desc
    with Image.open(tmp_path / "fig" / "fig2_trajectories.png") as im:
        desc = im.text["Description"]  # type: ignore[attr-defined]
    assert desc == "vehicles=3 desired_paths=3"  # the virtual leader has neither


def test_rerun_recording_is_read_back(golden: Path, tmp_path: Path) -> None:
    import rerun  # noqa: F401  (a test dependency: fail, do not skip, when missing)

    from cpf.analysis.rerun_export import export_rrd, read_rrd

    run = load_run(golden / "lossy4.mcap")
    s = analyze(run)
    p = export_rrd(run, s, tmp_path / "run.rrd")
    c = read_rrd(p)
    assert c.application_id == "cpf-analysis"
    states = run.states()
    for vid in (2, 3, 4):
        n = int(states[vid].t_ns.size)
        assert c.rows[f"/plane/vehicles/{vid}"] == n
        assert c.rows[f"/vehicles/{vid}/pf_error"] == n
        got = c.scalars[f"/vehicles/{vid}/pf_error"]
        np.testing.assert_array_equal(got[:, 1], states[vid].pf_error)  # float64 kept
        np.testing.assert_allclose(got[:, 0], states[vid].t, atol=1e-6)  # us timeline
        assert f"/plane/trajectories/{vid}" in c.static and f"/plane/paths/{vid}" in c.static
    assert "/plane/vehicles/1" not in c.rows  # virtual leader: no position
    assert c.rows["/vehicles/1/chi"] == int(states[1].t_ns.size)
    xi12 = c.scalars["/along_path/1-2"][:, 1]
    np.testing.assert_array_equal(xi12, states[1].xi - states[2].xi)
    assert c.rows["/coordination/error_norm"] == len(s["coordination"]["periods"])
    drops = s["network"]["totals"]["dropped_total"]
    assert sum(e.startswith("dropped ") for e in c.events) == drops
    assert any("topology version 2" in e for e in c.events)
    assert sum("exceeds the bound" in e for e in c.events) == len(
        s["coordination"]["flagged_periods"]
    )


@pytest.mark.integration
def test_rerun_cli_verifies_the_recording(golden: Path, tmp_path: Path) -> None:
    """Rerun's own command-line tool accepts the file (no viewer)."""
    import rerun  # noqa: F401  (a test dependency: fail, do not skip, when missing)
    exe = shutil.which("rerun")
    if exe is None:
        pytest.skip("rerun executable not on PATH")
    from cpf.analysis.rerun_export import export_rrd

    run = load_run(golden / "ring3.mcap")
    p = export_rrd(run, analyze(run), tmp_path / "run.rrd")
    env = {
        **os.environ,
        "HOME": str(tmp_path),
        "XDG_CONFIG_HOME": str(tmp_path),
        "XDG_DATA_HOME": str(tmp_path),
    }
    r = subprocess.run(
        [exe, "rrd", "verify", str(p)],
        capture_output=True,
        text=True,
        env=env,
        timeout=60,
        check=False,
    )
    assert r.returncode == 0, r.stderr
    r = subprocess.run(
        [exe, "rrd", "stats", str(p)],
        capture_output=True,
        text=True,
        env=env,
        timeout=60,
        check=False,
    )
    assert r.returncode == 0, r.stderr
    assert "num_entity_paths" in r.stdout + r.stderr


@pytest.mark.parametrize(
    "name", ["ring3_truncated", "ring3_corrupt", "ring3_badlength", "lossy4_truncated"]
)
def test_recover_writes_a_valid_file_with_everything_readable(
    golden: Path, tmp_path: Path, name: str
) -> None:
    src = golden / f"{name}.mcap"
    dst = tmp_path / "rec.mcap"
    rep = recover(src, dst)
    before = scan_mcap(src)
    assert rep.messages == len(before.messages) > 0
    # the mcap library reads the result with its seeking reader (summary present)
    with open(dst, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == rep.messages
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        msgs = [
            (c.topic, m.log_time, bytes(m.data))
            for _s, c, m in reader.iter_messages(log_time_order=False)
        ]
    want = [
        (
            before.channels[int(before.messages.cid[r])].topic,
            int(before.messages.log_ns[r]),
            before.payload(r),
        )
        for r in range(len(before.messages))
    ]
    assert msgs == want
    lost = json.loads(meta[METADATA_RECOVER]["damage"])
    assert [d["kind"] for d in lost] == [d.kind.value for d in before.damage]
    after = scan_mcap(dst)
    assert after.complete and after.damage == []
    # analysing the recovered file gives the same metrics, and says where it came from
    a, b = analyze(load_run(src)), analyze(load_run(dst))
    fa, fb = flatten(a), flatten(b)
    assert {k: v for k, v in fa.items() if not k.startswith("file.")} == {
        k: v for k, v in fb.items() if not k.startswith("file.")
    }
    assert any(d["kind"] == DamageKind.RECOVERED.value for d in b["file"]["damage"])


def test_recover_refuses_to_overwrite_its_source(golden: Path, tmp_path: Path) -> None:
    p = tmp_path / "x.mcap"
    shutil.copy(golden / "ring3_truncated.mcap", p)
    with pytest.raises(TraceError, match="refusing"):
        recover(p, p)


def test_cli_json_plots_rrd_compare(
    golden: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rc = main(["analyze", str(golden / "ring3.mcap"), "--json"])
    assert rc == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["coordination"]["rho_measured"] == pytest.approx(0.5, abs=1e-6)
    for key in ("pf_error_final", "pf_error_max_after_settle"):
        assert key in doc["vehicles"]["1"]
    for key in ("final", "desired_final"):
        assert key in doc["along_path"]["1-2"]
    for key in ("rho_predicted", "rho_measured", "contraction_per_period"):
        assert key in doc["coordination"]
    for key in ("sent", "delivered", "dropped", "delay_p50", "delay_p99", "aoi_p50", "aoi_max"):
        assert key in doc["network"]["edges"]["2->1"]

    rc = main(
        [
            "analyze",
            str(golden / "lossy4.mcap"),
            "--plots",
            str(tmp_path / "p"),
            "--rrd",
            str(tmp_path / "r.rrd"),
            "--compare",
            str(golden / "lossy4_truncated.mcap"),
        ]
    )
    out = capsys.readouterr()
    assert rc == 0
    assert "THEORY IN THE LOOP" in out.out and "b - a" in out.out
    assert {p.name for p in (tmp_path / "p").iterdir()} == FIGURES
    assert (tmp_path / "r.rrd").stat().st_size > 0
    assert "warning:" in out.err and "'cpf.run' is missing" in out.err

    rc = main(
        [
            "analyze",
            str(golden / "ring3.mcap"),
            "--json",
            "--compare",
            str(golden / "realtime3.mcap"),
        ]
    )
    doc = json.loads(capsys.readouterr().out)
    assert rc == 0 and set(doc) == {"a", "b", "compare"}
    assert doc["compare"]["metrics"]["coordination.rho_measured"]["diff"] == 0.0


def test_cli_exit_codes(golden: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"nope")
    assert main(["analyze", str(bad)]) == 2
    assert "not an MCAP file" in capsys.readouterr().err
    assert main(["analyze", str(golden / "ring3.mcap"), "--strict"]) == 0
    assert main(["analyze", str(golden / "lossy4.mcap"), "--strict"]) == 1  # theory flags
    capsys.readouterr()
    assert main(["recover", str(golden / "ring3_corrupt.mcap"), str(tmp_path / "r.mcap")]) == 0
    assert "fails its CRC check" in capsys.readouterr().out
    assert main(["recover", str(bad), str(tmp_path / "r2.mcap")]) == 2


@pytest.mark.integration
def test_cpf_analyze_runs_as_a_program(golden: Path) -> None:
    """The subcommand is registered on the real entry point."""
    root = Path(__file__).resolve().parents[3]
    r = subprocess.run(
        [sys.executable, "-m", "cpf.cli", "analyze", str(golden / "ring3.mcap")],
        capture_output=True,
        text=True,
        cwd=root,
        timeout=60,
        check=False,
        env={**os.environ, "PYTHONPATH": str(root)},
    )
    assert r.returncode == 0, r.stderr
    assert "rho predicted 0.500000" in r.stdout
