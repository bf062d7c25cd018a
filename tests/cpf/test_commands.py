"""The `cpf simulate` command: output, trace metadata, and one-line errors with exit codes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from cpf.cli import main
from cpf.trace import read_attachments, read_metadata

ROOT = Path(__file__).resolve().parents[2]


def test_simulate_writes_trace_and_summary(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "leader.mcap"
    rc = main(["simulate", str(ROOT / "scenarios" / "leader6.toml"), "--out", str(out), "-q"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "vehicle 1: " in text and "virtual" in text and "rho(E11)" in text
    meta = read_metadata(out)["cpf.run"]
    assert meta["mode"] == "simulate" and meta["fleet"] == "leader6"
    procs = json.loads(meta["processes"])
    assert procs[0]["role"] == "simulator" and procs[0]["pid"] > 0
    gains = json.loads(meta["gains"])
    assert len(gains["Kc"]) == 6 and 0.0 <= gains["rho"] < 1.0
    assert "numpy" in json.loads(meta["versions"])
    assert b"schema = 1" in read_attachments(out)["scenario.toml"]


def _write(tmp_path: Path, old: str, new: str) -> Path:
    text = (ROOT / "scenarios" / "paper.toml").read_text()
    assert old in text
    p = tmp_path / "bad.toml"
    p.write_text(text.replace(old, new, 1))
    return p


@pytest.mark.parametrize(
    ("old", "new", "code", "needle"),
    [
        ("dt = 0.05", "dt = -0.05", 2, "time.dt"),
        ("h = 10.0", "h = nan", 2, "time.h"),
        ('family = "ring"', 'family = "edges"\nedges = "2->1,3->1"', 2, "globally reachable"),
        ('family = "ring"', 'family = "edges"\nedges = "2->1,9->2"', 2, "topology.edges"),
        ("seed = 1", "seed = 1\ncolour = 3", 2, "colour"),
    ],
)
@pytest.mark.integration
def test_simulate_bad_scenarios_one_line(tmp_path: Path, old: str, new: str, code: int,
                                         needle: str) -> None:
    bad = _write(tmp_path, old, new)
    proc = subprocess.run(
        [sys.executable, "-m", "cpf.cli", "simulate", str(bad), "-q"],
        capture_output=True, text=True, timeout=120, cwd=ROOT,
    )
    assert proc.returncode == code, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert needle in lines[0] and lines[0].startswith("cpf simulate: error:")


@pytest.mark.integration
def test_missing_file_and_bad_arguments(tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, "-m", "cpf.cli", "simulate", str(tmp_path / "no.toml")],
                          capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert proc.returncode == 2 and "no.toml" in proc.stderr
    proc = subprocess.run([sys.executable, "-m", "cpf.cli", "simulate"],
                          capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert proc.returncode == 2 and "usage" in proc.stderr


# --------------------------------------------------------------------------- cpf check


def test_check_reports_each_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    good = [ROOT / "scenarios" / name for name in ("paper.toml", "leader6.toml")]
    bad = _write(tmp_path, "dt = 0.05", "dt = -0.05")
    huge = tmp_path / "huge.toml"
    huge.write_text((ROOT / "scenarios" / "paper.toml").read_text().replace(
        "heading_deg = 120.0", "heading_deg = 1" + "0" * 400))
    missing = tmp_path / "missing.toml"
    rc = main(["check", str(good[0]), str(bad), str(huge), str(missing), str(good[1])])
    out, err = capsys.readouterr()
    assert rc == 2
    assert out.splitlines() == [f"{good[0]}: ok", f"{good[1]}: ok"]
    lines = err.splitlines()
    assert len(lines) == 3
    assert lines[0] == f"cpf check: {bad}: time.dt: expected a number > 0, found -0.05"
    assert lines[1].startswith(f"cpf check: {huge}: vehicles[2].heading_deg: expected a finite")
    assert lines[2].startswith(f"cpf check: {missing}: <file>: cannot read scenario")


def test_check_all_valid_and_options(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    files = [str(p) for p in sorted((ROOT / "scenarios").glob("*.toml"))]
    assert main(["check", *files]) == 0
    out, err = capsys.readouterr()
    assert out.splitlines() == [f"{f}: ok" for f in files] and err == ""
    assert main(["check", "--quiet", "--no-design", *files]) == 0
    assert capsys.readouterr().out == ""


def test_check_runs_the_fleet_design(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Refusals found only when the fleet is built name their field too."""
    preset = _write(tmp_path, 'id = 2\npreset = "paper-vessel"', 'id = 2\npreset = "submarine"')
    assert main(["check", "--no-design", str(preset)]) == 0  # the loader knows no models
    capsys.readouterr()
    assert main(["check", str(preset)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"cpf check: {preset}: vehicles[1].preset: unknown vehicle preset")
    text = (ROOT / "scenarios" / "paper.toml").read_text()
    gains = next(ln for ln in text.splitlines() if ln.startswith("gains = "))
    kc = tmp_path / "kc.toml"
    kc.write_text(text.replace(gains, 'gains = "explicit"\nKc = [0.0693, 0.0, 0.0693]'))
    assert main(["check", str(kc)]) == 2
    assert f"cpf check: {kc}: coordination.Kc: k_c2 = 0.0 must be > 0" in capsys.readouterr().err
    kc.write_text(text.replace(gains, 'gains = "explicit"\nKc = [1e3, 1e3, 1e3]'))
    assert main(["check", str(kc)]) == 2
    assert f"cpf check: {kc}: coordination.Kc: rho(E11)" in capsys.readouterr().err


@pytest.mark.integration
def test_check_command_line(tmp_path: Path) -> None:
    bad = _write(tmp_path, 'family = "ring"', 'edges = "2->1,3->2,1->3"')
    proc = subprocess.run(
        [sys.executable, "-m", "cpf.cli", "check", str(ROOT / "scenarios" / "paper.toml"),
         str(bad)], capture_output=True, text=True, timeout=120, cwd=ROOT,
    )
    assert proc.returncode == 2, proc.stderr
    assert proc.stdout == f"{ROOT / 'scenarios' / 'paper.toml'}: ok\n"
    assert proc.stderr == (f'cpf check: {bad}: topology.family: required key is missing: add '
                           'family = "edges" to use the edges given here\n')
    proc = subprocess.run([sys.executable, "-m", "cpf.cli", "check", "--help"],
                          capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert proc.returncode == 0
    assert "FILE" in proc.stdout and "Exit codes" in proc.stdout and "--no-design" in proc.stdout
    proc = subprocess.run([sys.executable, "-m", "cpf.cli", "check"],
                          capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert proc.returncode == 2 and "usage" in proc.stderr
