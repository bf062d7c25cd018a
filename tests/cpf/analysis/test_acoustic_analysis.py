"""``cpf analyze`` on an acoustic trace (issue 14): per-edge SNR statistics from the net
events' own fields, and the SNR/loss-against-range figure."""

from __future__ import annotations

import json
import math
from collections.abc import Callable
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
from cpf.trace import TraceWriter, iter_messages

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
    # like every figure: 300 dpi PNG by default, and in the format asked for
    with Image.open(path) as im:
        assert round(im.info["dpi"][0]) == 300
    from cpf.analysis.plots import FigureFormat

    (pdf,) = acoustic_plot(run, summary, tmp_path, FigureFormat.PDF)
    assert pdf.name == "acoustic_snr_range.pdf" and pdf.read_bytes().startswith(b"%PDF")


def test_no_acoustic_section_without_acoustic_fields(paper_trace: Path, tmp_path: Path) -> None:
    run = load_run(paper_trace)
    summary = analyze(run)
    assert "acoustic" not in summary
    assert "acoustic channel" not in render_text(summary)
    assert acoustic_plot(run, summary, tmp_path) == []


# damaged acoustic fields: the first events carrying p_loss get, in turn, a string p_loss,
# a NaN range, p_loss = 7.5 (outside [0, 1]) and an array SNR
DAMAGE = (b'"p_loss":"x","zz":', b'"range_m":NaN,"zz":', b'"p_loss":7.5,"zz":',
          b'"snr_db":[1],"zz":')


def _copy(src: Path, dst: Path, edit: Callable[[bytes], bytes]) -> None:
    """``src`` rewritten to ``dst`` with every net event's payload passed through ``edit``."""
    from mcap.reader import make_reader

    with open(src, "rb") as f, TraceWriter(dst) as w:
        reader = make_reader(f)
        for md in reader.iter_metadata():
            w.add_metadata(md.name, md.metadata)
        for att in reader.iter_attachments():
            w.add_attachment(att.name, att.data, att.media_type, att.log_time)
        for _sch, ch, msg in reader.iter_messages():
            data = edit(msg.data) if ch.topic.endswith("/net/event") else msg.data
            w.write(ch.topic, msg.log_time, data, msg.publish_time)


def _damaged_copy(src: Path, dst: Path) -> None:
    k = 0

    def edit(data: bytes) -> bytes:
        nonlocal k
        if b'"p_loss"' in data and k < len(DAMAGE):
            data = data.replace(DAMAGE[k].split(b":", 1)[0] + b":", DAMAGE[k], 1)
            k += 1
        return data

    _copy(src, dst, edit)
    assert k == len(DAMAGE)


def test_damaged_acoustic_fields_are_left_out_not_a_traceback(
        sonar_trace: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "damaged.mcap"
    _damaged_copy(sonar_trace, bad)
    clean = acoustic_summary(load_run(sonar_trace))
    assert clean is not None
    s = acoustic_summary(load_run(bad))
    assert s is not None
    # the four events fail the protocol's bounds (decode_net_event): left out, counted
    assert s["totals"]["events"] == clean["totals"]["events"] - len(DAMAGE)
    assert s["totals"]["invalid"] == len(DAMAGE) and clean["totals"]["invalid"] == 0
    for st in s["edges"].values():
        assert st["p_loss_mean"] is None or 0.0 <= st["p_loss_mean"] <= 1.0
        assert all(math.isfinite(v) for v in st["range_m"].values())
    assert main(["analyze", str(bad), "--json", "--plots", str(tmp_path / "figs")]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["acoustic"]["totals"]["invalid"] == len(DAMAGE)
    assert (tmp_path / "figs" / "acoustic_snr_range.png").exists()


def test_receiver_down_drops_are_not_expected_channel_losses(sonar_trace: Path,
                                                             tmp_path: Path) -> None:
    # the first three delivered 1->3 frames become receiver-down drops (realtime: the
    # link model drew, but the event hides whether the frame survived its bit errors)
    changed: list[float] = []

    def edit(data: bytes) -> bytes:
        obj = json.loads(data)
        if (obj["src"], obj["dst"], obj["outcome"]) == (1, 3, "delivered") and len(changed) < 3:
            changed.append(float(obj["p_loss"]))
            obj.update(outcome="dropped", reason="receiver-down", t_deliver=None, delay=None)
            return json.dumps(obj, separators=(",", ":")).encode()
        return data

    out = tmp_path / "down.mcap"
    _copy(sonar_trace, out, edit)
    clean, down = (acoustic_summary(load_run(p)) for p in (sonar_trace, out))
    assert clean is not None and down is not None and len(changed) == 3
    a, b = clean["edges"]["1->3"], down["edges"]["1->3"]
    assert b["other_drops"] == 3 and b["lost_channel"] == a["lost_channel"]
    assert_allclose(b["expected_channel_losses"], a["expected_channel_losses"] - sum(changed),
                    rtol=1e-12)  # sums of the same floats
