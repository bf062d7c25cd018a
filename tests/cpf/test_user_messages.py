"""Messages a user reads, each once misleading (issue 13, list item 8): what caused a
violated theory bound, the bound across a live topology switch, a ``cpf up`` fleet stopped
by ``cpf down``, ``cpf simulate --help``, ``--out`` over an existing file, long vectors,
an MCAP file that is not a cpf trace, and the seed's JSON type.  (``h`` longer than the
run is refused: tests/cpf/test_scenario_reference.py.)"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer
from numpy.testing import assert_allclose

from cpf.analysis.run import load_run
from cpf.analysis.summary import AnalysisOptions, analyze, render_text
from cpf.cli import build_parser, main
from cpf.commands import Summary, simulate, summarise_vector
from cpf.fleet import build_fleet
from cpf.scenario import load_scenario, parse_scenario

ROOT = Path(__file__).resolve().parents[2]
SCENARIOS = ROOT / "scenarios"


def _rewrite(src: Path, dst: Path, *, meta: dict[str, dict[str, str]],
             t_max_ns: int | None = None) -> None:
    """Copy the MCAP ``src`` to ``dst`` with metadata records replaced/added by ``meta``
    and, with ``t_max_ns``, only the messages logged up to it."""
    with open(src, "rb") as f:
        reader = make_reader(f)
        records = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        for name, values in meta.items():
            records[name] = {**records.get(name, {}), **values}
        with open(dst, "wb") as out:
            w = Writer(out)
            w.start()
            schemas: dict[int, int] = {}
            channels: dict[int, int] = {}
            for schema, channel, msg in reader.iter_messages(log_time_order=True):
                if t_max_ns is not None and msg.log_time > t_max_ns:
                    continue
                if schema is not None and schema.id not in schemas:
                    schemas[schema.id] = w.register_schema(schema.name, schema.encoding,
                                                           schema.data)
                if channel.id not in channels:
                    channels[channel.id] = w.register_channel(
                        channel.topic, channel.message_encoding,
                        schemas.get(channel.schema_id, 0))
                w.add_message(channels[channel.id], msg.log_time, msg.data, msg.publish_time)
            for name, values in records.items():
                w.add_metadata(name, values)
            w.finish()


# --------------------------------------------------------------------------- theory bound


def test_a_violated_bound_in_a_realtime_run_names_the_timing_jitter(golden: Path) -> None:
    """realtime3 (publish times with 2 ms of Gaussian jitter): with the bound halved every
    period exceeds it, and each flagged period names the jitter of the transmissions that
    started it, in simulated seconds: |wall residual| * speed, recomputed here."""
    run = load_run(golden / "realtime3.mcap")
    s = analyze(run, AnalysisOptions(bound_rel_tol=-0.5))
    flagged = s["coordination"]["flagged_periods"]
    assert flagged
    warning = next(w for w in s["warnings"] if w.startswith("theory in the loop"))
    assert "for the paper's ideal network" in warning and "realtime timing jitter" in warning
    # the residuals against the least-squares wall schedule, recomputed independently
    worst: dict[int, float] = {}
    for c in run.chi().values():
        sim = (c.t_ns - c.t_ns[0]) * 1e-9
        wall = (c.pub_ns - c.pub_ns[0]) * 1e-9
        slope, icpt = np.polyfit(sim, wall, 1)
        for t, r in zip(c.t_ns.tolist(), ((wall - (slope * sim + icpt)) / slope).tolist(),
                        strict=True):
            worst[t] = max(worst.get(t, 0.0), abs(r))
    for p in flagged:
        if p["t"] == 0.0:  # the initial instant: no period before it
            continue
        start = round((p["t"] - 10.0) * 1e9)  # h = 10 s
        cause = next(c for c in p["causes"] if c.startswith("realtime timing jitter"))
        m = re.search(r"up to ([0-9.e+-]+) s of simulated time", cause)
        assert m is not None, cause
        got = float(m.group(1))
        assert_allclose(got, worst[start], rtol=5e-3)  # 3 significant digits: <= 0.5 %
    assert "realtime timing jitter" in render_text(s)


def test_an_ideal_run_has_no_cause_to_name(golden: Path) -> None:
    s = analyze(load_run(golden / "ring3.mcap"), AnalysisOptions(bound_rel_tol=-0.5))
    warning = next(w for w in s["warnings"] if w.startswith("theory in the loop"))
    assert "shows no late or delayed delivery, loss or timing jitter" in warning


def test_the_bound_carries_over_a_live_topology_switch(tmp_path: Path) -> None:
    """paper-switch: the directed ring becomes a biring at t = 200 s (rho 0.5, then about
    0).  The second segment's bound starts from the first segment's bound at the switch,
    C_2 rho_2^m B_1(200), not from the (already tiny) measured error there."""
    out = tmp_path / "switch.mcap"
    simulate(build_fleet(load_scenario(SCENARIOS / "paper-switch.toml")), out, progress=None,
             summary=Summary())
    c = analyze(load_run(out))["coordination"]
    v1, v2 = c["versions"]
    assert "version 1" in v2["bound_from"] and "measured" in v1["bound_from"]
    b1 = v1["periods"][-1]["bound"] - v1["noise_floor"]  # B_1 at t = 200 s
    first = v2["periods"][0]
    assert first["t"] == 200.0
    # bound = (1 + tol) C rho^m B_1 + floor, tol = 1e-6 (cpf.analysis.metrics.BOUND_REL_TOL);
    # rtol 1e-12: the same double operations in another order
    for p in v2["periods"]:
        m = p["k"] - first["k"]
        want = (1 + 1e-6) * v2["C"] * v2["rho_predicted"] ** m * b1 + v2["noise_floor"]
        assert_allclose(p["bound"], want, rtol=1e-12)
    restarted = (1 + 1e-6) * v2["C"] * first["error_norm"] + v2["noise_floor"]
    assert first["bound"] > restarted  # B_1(200) > ||e(200)||: not restarted from the error
    assert c["within_bound"] is True


# --------------------------------------------------------------------------- cpf up / down


def test_a_cpf_up_fleet_stopped_by_cpf_down_is_not_an_unfinished_run(
    paper_trace: Path, tmp_path: Path
) -> None:
    """A `cpf up` trace (metadata forever = true) that the logger ended on cpf down's signal,
    at t = 120 s of a 300 s scenario, without the shim's end-of-run status: no "did not
    finish" or "last ... s missing" warning, no logger fault, and the header says so."""
    up = tmp_path / "up.mcap"
    _rewrite(paper_trace, up, t_max_ns=120_000_000_000,
             meta={"cpf.run": {"mode": "realtime", "forever": "true"},
                   "cpf.logger": {"end": "signal"}})
    s = analyze(load_run(up))
    assert not any("did not finish" in w or "missing" in w for w in s["warnings"]), s["warnings"]
    assert s["run"]["t_end_expected"] is None and s["run"]["until_stopped"] is True
    assert s["faults"]["trace_gaps"]["logger_end"] is None
    head = render_text(s).splitlines()[0]
    assert "ran until cpf down" in head and "run end" not in head
    # the same file without forever is an unfinished run, as before
    cut = tmp_path / "cut.mcap"
    _rewrite(paper_trace, cut, t_max_ns=120_000_000_000,
             meta={"cpf.run": {"mode": "realtime"}, "cpf.logger": {"end": "signal"}})
    warnings = analyze(load_run(cut))["warnings"]
    assert any("last 180 s are missing" in w for w in warnings)
    assert any("did not finish" in w for w in warnings)


# --------------------------------------------------------------------------- commands


def test_simulate_help_says_the_scenarios_network_applies(
    capsys: pytest.CaptureFixture[str],
) -> None:
    with pytest.raises(SystemExit):
        build_parser().parse_args(["simulate", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "over the scenario's network: its [network] table" in text
    assert "--force" in text


def test_out_is_not_overwritten_without_force(tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "a.mcap"
    out.write_bytes(b"precious")
    scn = str(SCENARIOS / "paper.toml")
    assert main(["simulate", scn, "--out", str(out), "-q"]) == 2
    assert out.read_bytes() == b"precious"
    assert "exists (give --force to overwrite it)" in capsys.readouterr().err
    for cmd in ("run", "up"):  # refused before anything starts
        assert main([cmd, scn, "--out", str(out)]) == 2
        assert f"cpf {cmd}: error: --out {out}: exists" in capsys.readouterr().err
    assert out.read_bytes() == b"precious"
    assert main(["simulate", scn, "--out", str(out), "-q", "--force"]) == 0
    assert out.read_bytes()[:8] == b"\x89MCAP0\r\n"


def test_long_vectors_are_summarised(capsys: pytest.CaptureFixture[str]) -> None:
    # 24 vehicles: beyond the 10 shown (a directed ring: k_c* = ln 2 for any size, so
    # K_c = ln 2 / 10 s for each, paper Sec. VII)
    assert main(["gains", "--topology", "ring", "--vehicles", "24", "--period", "10"]) == 0
    text = capsys.readouterr().out
    assert max(len(line) for line in text.splitlines()) < 250
    assert "(24 values, min 0.0693147, max 0.0693147; --json for all)" in text
    assert "(23 eigenvalues, largest modulus" in text and "(24 edges)" in text
    assert main(["gains", "--topology", "ring", "--vehicles", "24", "--period", "10",
                 "--json"]) == 0
    assert len(json.loads(capsys.readouterr().out)["Kc"]) == 24  # --json has them all
    assert summarise_vector([1.0, 2.0], [1, 2]) == "1: 1, 2: 2"


def test_simulate_summary_of_a_large_fleet_is_short() -> None:
    import sys

    sys.path.insert(0, str(ROOT))
    from benchmarks.scenarios import line_fleet_toml

    fleet = build_fleet(parse_scenario(line_fleet_toml(30, duration=20.0)))
    summary = Summary()
    simulate(fleet, None, progress=None, summary=summary)
    lines = summary.lines(fleet)
    assert len(lines) <= 1 + 10 + 1 + 10 + 1
    assert "... 20 more vehicles" in "\n".join(lines) and "(30 values" in lines[0]


# --------------------------------------------------------------------------- analyze


def test_a_foreign_mcap_is_not_a_cpf_trace(tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    p = tmp_path / "other.mcap"
    with open(p, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("pose", "jsonschema", b"{}")
        cid = w.register_channel("/robot/pose", "json", sid)
        for k in range(5):
            w.add_message(cid, k * 10**9, b'{"x": 1}', k * 10**9)
        w.finish()
    assert main(["analyze", str(p)]) == 2
    err = capsys.readouterr().err
    assert "not a cpf trace" in err and len(err.strip().splitlines()) == 1


def test_the_seed_is_an_integer_in_json(paper_trace: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["analyze", str(paper_trace), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["run"]["seed"] == 1  # scenarios/paper.toml
