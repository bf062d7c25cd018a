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


def test_missing_file_and_bad_arguments(tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, "-m", "cpf.cli", "simulate", str(tmp_path / "no.toml")],
                          capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert proc.returncode == 2 and "no.toml" in proc.stderr
    proc = subprocess.run([sys.executable, "-m", "cpf.cli", "simulate"],
                          capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert proc.returncode == 2 and "usage" in proc.stderr
