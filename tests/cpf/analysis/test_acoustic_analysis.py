"""``cpf analyze`` on an acoustic trace (issue 14): per-edge SNR statistics from the net
events' own fields, and the SNR/loss-against-range figure."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_allclose

from cpf.analysis.acoustic import acoustic_plot, acoustic_summary
from cpf.analysis.run import load_run
from cpf.analysis.summary import analyze, render_text
from cpf.cli import main
from cpf.commands import Summary, simulate
from cpf.fleet import build_fleet
from cpf.scenario import load_scenario
from cpf.trace import iter_messages

SCENARIOS = Path(__file__).resolve().parents[3] / "scenarios"


@pytest.fixture(scope="module")
def sonar_trace(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sonar") / "sonar.mcap"
    simulate(build_fleet(load_scenario(SCENARIOS / "paper-sonar.toml")), out, progress=None,
             summary=Summary())
    return out


def _net_events(path: Path) -> list[dict[str, object]]:
    return [m.data for m in iter_messages(path) if m.topic.endswith("/net/event")]


def test_summary_matches_the_trace_events(sonar_trace: Path) -> None:
    evs = _net_events(sonar_trace)
    s = acoustic_summary(load_run(sonar_trace))
    assert s is not None and s["model"] == "sonar"
    assert set(s["edges"]) == {"2->1", "3->2", "1->3"}
    for name, st in s["edges"].items():
        j, i = map(int, name.split("->"))
        mine = [e for e in evs if (e["src"], e["dst"]) == (j, i)]
        snr = np.array([float(str(e["snr_db"])) for e in mine])
        p = np.array([float(str(e["p_loss"])) for e in mine])
        assert st["events"] == len(mine)
        assert st["lost_channel"] == sum(e["reason"] == "frame-error" for e in mine)
        assert st["snr_db"]["min"] == snr.min() and st["snr_db"]["max"] == snr.max()
        assert_allclose(st["snr_db"]["p50"], np.median(snr), rtol=1e-12)
        assert_allclose(st["expected_channel_losses"], p.sum(), rtol=1e-12)
    far = s["edges"]["1->3"]
    assert far["lost_channel"] > 0 and far["range_m"]["max"] > 39.0
    assert s["edges"]["2->1"]["lost_channel"] == 0
    assert s["totals"]["half_duplex"] == s["totals"]["collision"] == 0


def test_analyze_text_json_and_plot(sonar_trace: Path, tmp_path: Path,
                                    capsys: pytest.CaptureFixture[str]) -> None:
    from PIL import Image

    run = load_run(sonar_trace)
    summary = analyze(run)
    text = render_text(summary)
    assert "acoustic channel (sonar)" in text and "1->3: range" in text
    (path,) = acoustic_plot(run, summary, tmp_path)
    with Image.open(path) as im:
        desc = im.text["Description"]  # type: ignore[attr-defined]
        px = np.asarray(im.convert("L"), dtype=float)
    t = summary["acoustic"]["totals"]
    assert f"lost_channel={t['lost_channel']}" in desc and "model=sonar" in desc
    assert px.std() > 5.0
    assert main(["analyze", str(sonar_trace), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["acoustic"]["totals"] == t


def test_no_acoustic_section_without_acoustic_fields(paper_trace: Path, tmp_path: Path) -> None:
    run = load_run(paper_trace)
    summary = analyze(run)
    assert "acoustic" not in summary
    assert "acoustic channel" not in render_text(summary)
    assert acoustic_plot(run, summary, tmp_path) == []
