"""Figures fit to publish: 300 dpi PNG, PDF and SVG, and layouts that stay readable with
many vessels (envelopes instead of 30 lines, a delivery-ratio heat map instead of rows of
ticks beyond 20 edges)."""

from __future__ import annotations

import re
import sys
from pathlib import Path

import pytest

from cpf.analysis.plots import MAX_EDGE_ROWS, PNG_DPI, FigureFormat, make_plots
from cpf.analysis.run import load_run
from cpf.analysis.summary import analyze
from cpf.cli import main
from cpf.commands import Summary, simulate
from cpf.fleet import build_fleet
from cpf.scenario import parse_scenario

ROOT = Path(__file__).resolve().parents[3]
NAMES = ("fig2_trajectories", "fig3_path_following_errors", "fig4_along_path",
         "coordination_error", "network_timeline")


def test_png_is_300_dpi(golden: Path, tmp_path: Path) -> None:
    from PIL import Image

    run = load_run(golden / "ring3.mcap")
    for p in make_plots(run, analyze(run), tmp_path):
        with Image.open(p) as im:
            dpi = im.info["dpi"]
            assert round(dpi[0]) == round(dpi[1]) == PNG_DPI, p.name
            assert im.size[0] >= 3 * PNG_DPI  # at least 3 in at 300 dpi (cropped to content)


@pytest.mark.parametrize("fmt", ["pdf", "svg"])
def test_cli_writes_pdf_and_svg(golden: Path, tmp_path: Path, fmt: str,
                                capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "figs"
    assert main(["analyze", str(golden / "ring3.mcap"), "--plots", str(out),
                 "--format", fmt]) == 0
    files = sorted(out.iterdir())
    assert [p.name for p in files] == sorted(f"{n}.{fmt}" for n in NAMES)
    for p in files:
        head = p.read_bytes()[:200]
        assert head.startswith(b"%PDF-") if fmt == "pdf" else b"<svg" in p.read_bytes()[:2000]
    text = (out / f"coordination_error.{fmt}").read_bytes()
    assert b"coordination error" in text  # the Title metadata
    assert f"wrote {out / f'network_timeline.{fmt}'}" in capsys.readouterr().out


def test_an_unknown_format_is_refused(golden: Path, tmp_path: Path,
                                      capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["analyze", str(golden / "ring3.mcap"), "--plots", str(tmp_path), "--format",
              "jpg"])
    assert exc.value.code == 2
    assert "invalid choice: 'jpg'" in capsys.readouterr().err


@pytest.mark.slow
def test_thirty_vessels_get_envelopes_and_a_heat_map(tmp_path: Path) -> None:
    """30 vessels on a lossy ring (30 edges > MAX_EDGE_ROWS): path-following errors and
    formation errors as envelopes, the network as a heat map of the delivery ratio."""
    from PIL import Image

    sys.path.insert(0, str(ROOT))
    from benchmarks.scenarios import line_fleet_toml

    text = line_fleet_toml(30, duration=40.0) + (
        '[network.loss]\nmodel = "bernoulli"\np = 0.3\n'
        '[network.delay]\nmodel = "uniform"\nmin = 0.1\nmax = 0.9\n')
    trace = tmp_path / "line30.mcap"
    simulate(build_fleet(parse_scenario(text)), trace, progress=None, summary=Summary())
    run = load_run(trace)
    paths = {p.stem: p for p in make_plots(run, analyze(run), tmp_path / "figs",
                                           fmt=FigureFormat.PNG)}
    desc = {}
    for name, p in paths.items():
        with Image.open(p) as im:
            desc[name] = im.text["Description"]  # type: ignore[attr-defined]
    assert 30 > MAX_EDGE_ROWS
    assert "layout=heatmap" in desc["network_timeline"] and "edges=30" in desc["network_timeline"]
    assert "layout=envelope" in desc["fig3_path_following_errors"]
    assert "layout=envelope" in desc["fig4_along_path"]
    assert re.search(r"dropped=[1-9]", desc["network_timeline"])  # the heat map has losses
    assert desc["fig2_trajectories"] == "vehicles=30 desired_paths=30"
