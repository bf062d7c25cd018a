"""The analysis of whole runs: golden summaries, the paper's example, closed forms."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from numpy.testing import assert_allclose

from cpf.analysis.reader import scan_mcap
from cpf.analysis.run import load_run
from cpf.analysis.summary import analyze, compare, flatten, render_text
from cpf.graphs import Digraph
from cpf.theory import coordination_rho

GOLDEN_NAMES = [
    "ring3",
    "ring3_truncated",
    "ring3_corrupt",
    "ring3_badlength",
    "lossy4",
    "lossy4_truncated",
    "realtime3",
]


def _make_golden(golden: Path) -> Any:
    spec = importlib.util.spec_from_file_location("make_golden", golden / "make_golden.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _same(a: Any, b: Any, where: str = "") -> None:
    """Equal JSON documents; floats to 1e-9 relative (the analysis is deterministic,
    only LAPACK's rounding in eigvals/SVD may differ between machines)."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b), (where, set(a) ^ set(b))
        for k in a:
            _same(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), where
        for k, (x, y) in enumerate(zip(a, b, strict=True)):
            _same(x, y, f"{where}[{k}]")
    elif isinstance(a, float) and isinstance(b, float):
        assert math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-12), (where, a, b)
    else:
        assert a == b, (where, a, b)


@pytest.mark.parametrize("name", GOLDEN_NAMES)
def test_golden_summary(golden: Path, name: str) -> None:
    path = golden / f"{name}.mcap"
    assert path.stat().st_size < 200_000
    got = analyze(load_run(path))
    got["file"]["path"] = path.name
    want = json.loads((golden / f"{name}.mcap.expected.json").read_text())
    _same(json.loads(json.dumps(got, allow_nan=False)), want, name)
    assert render_text(got)  # the text form renders every golden case


def test_paper_example(paper_trace: Path) -> None:
    """Sec. VII: rho(E11) = 0.5 with k_c* = ln 2; formation (5, -10, 5)/3 after t1."""
    s = analyze(load_run(paper_trace))
    c = s["coordination"]
    assert_allclose(c["rho_predicted"], 0.5, atol=1e-9)  # SOCP optimum (paper: 0.5)
    assert c["rho_consistent"] is True
    assert abs(c["rho_measured"] - c["rho_predicted"]) <= 0.01  # the tolerance
    # closed form (circulant B, both modes of modulus 1/2): exact up to RK4 error ~1e-12
    assert_allclose(c["rho_measured"], 0.5, rtol=1e-7)
    assert c["within_bound"] is True and c["flagged_periods"] == []
    ap = s["along_path"]
    for pair, want in (("1-2", 5.0), ("2-3", -5.0), ("1-3", 0.0)):
        assert abs(ap[pair]["final"] - want) <= 0.01, pair  # the tolerance
        assert ap[pair]["desired_final"] == pytest.approx(want, abs=1e-12)
    for vid in ("1", "2", "3"):
        assert s["vehicles"][vid]["pf_error_max_after_settle"] < 1e-3  # Fig. 3: converged
    ev = {e["kind"]: e for e in s["formation"]["events"]}
    assert 0.0 < ev["formation"]["settling_time"] <= 20.0  # within the 20 s transition
    for e in s["network"]["edges"].values():
        assert e["sent"] == e["delivered"] == 31 and e["dropped"] == {}
        assert e["delay_p99"] == 0.0 and e["aoi_p50"] == 10.0  # ideal network: age = h


def test_chi_topic_equals_state_update_samples(paper_trace: Path) -> None:
    """The coordination uses transmissions; they carry the state's chi at update=true."""
    run = load_run(paper_trace)
    states = run.states(("update",))
    for vid, c in run.chi().items():
        s = states[vid]
        upd = s.extra["update"]
        assert np.array_equal(s.t_ns[upd], c.t_ns)
        assert np.array_equal(s.chi[upd], c.chi)


def test_lossy_network_statistics_are_the_link_models(golden: Path) -> None:
    """Recompute every link decision (make_golden.lossy_decision) from the transmissions
    in the trace and the topology in effect: counts, reasons and delays must match."""
    mg = _make_golden(golden)
    run = load_run(golden / "lossy4.mcap")
    s = analyze(run)
    tops = run.topologies()
    assert [t.version for t in tops] == [1, 2] and tops[1].t_effective == 45.0
    want: dict[str, dict[str, Any]] = {}
    for vid, c in run.chi().items():
        for t_ns, seq in zip(c.t_ns.tolist(), c.seq.tolist(), strict=True):
            t = t_ns * 1e-9
            top = [x for x in tops if x.t_effective <= t][-1]
            for j, i in top.edges:
                if j != vid:
                    continue
                ok, delay, reason = mg.lossy_decision(j, i, seq, t)
                e = want.setdefault(
                    f"{j}->{i}", {"sent": 0, "delivered": 0, "dropped": {}, "delays": []}
                )
                e["sent"] += 1
                if ok:
                    e["delivered"] += 1
                    e["delays"].append(delay)
                else:
                    e["dropped"][reason] = e["dropped"].get(reason, 0) + 1
    got = s["network"]["edges"]
    assert set(got) == set(want)
    for k, w in want.items():
        g = got[k]
        assert (g["sent"], g["delivered"], g["dropped"]) == (
            w["sent"],
            w["delivered"],
            w["dropped"],
        ), k
        assert_allclose(g["delay_p50"], np.quantile(w["delays"], 0.5), rtol=1e-12)
        assert_allclose(g["delay_p99"], np.quantile(w["delays"], 0.99), rtol=1e-12)
    assert s["network"]["totals"]["dropped"].keys() == {"loss", "outage"}
    # age of information only while the edge exists: 2->3 from the switch at 45 s on
    # (vehicle 3's instants 50..80 s, none lost on that edge), 1->3 before it (<= 9)
    assert got["2->3"]["aoi_samples"] == 7 and got["2->3"]["aoi_max"] == 5.0
    assert 0 < got["1->3"]["aoi_samples"] <= 9


def test_theory_in_the_loop_flags_the_lossy_run_only(golden: Path) -> None:
    ideal = analyze(load_run(golden / "ring3.mcap"))["coordination"]
    assert ideal["within_bound"] is True and ideal["flagged_periods"] == []
    lossy = analyze(load_run(golden / "lossy4.mcap"))
    c = lossy["coordination"]
    assert c["within_bound"] is False and c["flagged_periods"]
    for p in c["flagged_periods"]:
        assert p["error_norm"] > p["bound"]
    assert any("theory in the loop" in w for w in lossy["warnings"])
    assert "THEORY IN THE LOOP" in render_text(lossy)
    # one rho per topology version, recomputed from that version's graph and gains
    for v, edges in zip(c["versions"], ("1->2,1->3,1->4", "1->2,2->3,3->4"), strict=True):
        g = Digraph.from_text([1, 2, 3, 4], edges)
        assert v["rho_predicted"] == coordination_rho(g, v["Kc"], v["h"])
        assert v["rho_consistent"] is True


def test_truncated_fleet_trace_without_metadata(golden: Path) -> None:
    s = analyze(load_run(golden / "lossy4_truncated.mcap"))
    w = " ".join(s["warnings"])
    assert "'cpf.run' is missing" in w and "file ends inside the chunk" in w
    assert "no end-of-run status" in w
    assert s["run"]["mode"] is None
    # gains and graph from the topology topic: rho still predicted
    assert_allclose(s["coordination"]["rho_predicted"], np.exp(-0.5), rtol=1e-12)  # 1-w


def test_complete_fleet_trace_has_nothing_missing(golden: Path) -> None:
    s = analyze(load_run(golden / "lossy4.mcap"))
    assert s["file"]["complete"] is True
    assert not any(d["kind"] in ("missing_messages", "incomplete_run") for d in s["file"]["damage"])


def test_realtime_jitter_is_the_injected_noise(golden: Path) -> None:
    """make_golden drew one N(0, (2 ms)^2) per message in file order; the jitter std per
    vehicle is the std of that noise minus its least-squares fit on [1, t]."""
    mg = _make_golden(golden)
    path = golden / "realtime3.mcap"
    raw = scan_mcap(path)
    draws = np.random.default_rng(mg.REALTIME_SEED).normal(
        0.0, mg.REALTIME_JITTER, len(raw.messages)
    )
    s = analyze(load_run(path))
    tm = s["timing"]
    assert tm["mode"] == "realtime"
    rows = raw.topic_rows()
    for vid in ("1", "2", "3"):
        r = rows[f"cpf/ring3/vehicle/{vid}/chi"]
        t = raw.messages.log_ns[r] * 1e-9
        A = np.stack([np.ones(t.size), t], axis=1)
        noise = draws[r]
        res = noise - A @ np.linalg.lstsq(A, noise, rcond=None)[0]
        v = tm["vehicles"][vid]
        assert_allclose(v["jitter_std"], np.std(res), rtol=1e-5)  # ns rounding of stamps
        assert_allclose(v["speed"], mg.REALTIME_SPEED, rtol=1e-3)  # 2 ms noise over 100 s


def test_compare_identical_and_realtime_runs(golden: Path) -> None:
    a = analyze(load_run(golden / "ring3.mcap"))
    b = analyze(load_run(golden / "realtime3.mcap"))
    same = compare(a, a)
    assert all(r["diff"] == 0 for r in same["metrics"].values())
    c = compare(a, b)
    changed = {k for k, r in c["metrics"].items() if r["diff"] not in (0, 0.0)}
    # the same simulation: only timing (absent from a) and the end status count differ
    assert all(k.startswith(("timing.", "file.")) for k in changed), changed
    assert any(k.startswith("timing.") and c["metrics"][k]["a"] is None for k in c["metrics"])
    assert set(flatten(a)) <= set(c["metrics"])


def test_ideal_chain_stays_within_the_transient_bound(golden: Path, tmp_path: Path) -> None:
    """A chain is non-normal (Jordan block, C > 1): over the ideal network the error may
    grow relative to rho^k ||e_0|| but never beyond C rho^k ||e_0||."""
    from cpf.commands import Summary, simulate
    from cpf.fleet import build_fleet
    from cpf.scenario import parse_scenario

    text = (golden / "lossy4.toml").read_text()
    text = text.replace('family = "star"\nleader = 1', 'family = "chain"')
    text = text.split("[[events]]")[0] + "[formation]" + text.split("[formation]", 1)[1]
    out = tmp_path / "chain.mcap"
    simulate(build_fleet(parse_scenario(text)), out, progress=None, summary=Summary())
    c = analyze(load_run(out))["coordination"]
    assert c["C"] > 2.0
    assert c["within_bound"] is True
    norms = np.array([p["error_norm"] for p in c["periods"]])
    k = np.array([p["k"] for p in c["periods"]], dtype=float)
    # the plain rho^k envelope is exceeded (transient growth), the C rho^k one is not
    assert np.any(norms > 1.01 * norms[0] * c["rho_predicted"] ** k)


def test_end_status_names_the_keys_with_missing_messages(golden: Path, tmp_path: Path) -> None:
    """Corrupt one middle chunk of the fleet-like trace: the end-of-run status announces the
    last sequence numbers, so the analysis says, per key, how many messages are missing."""
    from mcap.reader import make_reader

    src = golden / "lossy4.mcap"
    with open(src, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    chunk = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)[2]
    data = bytearray(src.read_bytes())
    data[chunk.chunk_start_offset + 120] ^= 0x5A
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    n_lost = len(scan_mcap(src).messages) - len(scan_mcap(bad).messages)
    assert n_lost > 0
    s = analyze(load_run(bad))
    missing = [d for d in s["file"]["damage"] if d["kind"] == "missing_messages"]
    per_key = [d for d in missing if "announced by the end-of-run status" in d["detail"]]
    assert per_key, s["warnings"]
    assert any(d["kind"] == "corrupt_chunk" for d in s["file"]["damage"])
    announced = next(d for d in missing if "the summary announces" in d["detail"])
    # the per-key counts add up to what the file's statistics say is lost: the messages
    # of the dropped chunk (no status, topology or inbox message is in it)
    assert sum(d["messages"] for d in per_key) == announced["messages"] == n_lost
    assert any("/state:" in d["detail"] for d in per_key)
    assert any("/net/event:" in d["detail"] for d in per_key)


def _simulate_text(text: str, out: Path) -> dict[str, Any]:
    from cpf.commands import Summary, simulate
    from cpf.fleet import build_fleet
    from cpf.scenario import parse_scenario

    simulate(build_fleet(parse_scenario(text)), out, progress=None, summary=Summary())
    return analyze(load_run(out))


def test_duplicated_messages_are_counted_once_as_sent(golden: Path, tmp_path: Path) -> None:
    text = (golden / "ring3.toml").read_text() + "\n[network.duplicate]\np = 0.5\n"
    s = _simulate_text(text, tmp_path / "dup.mcap")
    net = load_run(tmp_path / "dup.mcap").net()
    for e, st in s["network"]["edges"].items():
        assert st["sent"] == 11 == st["delivered"] + st["dropped_total"], e  # 11 periods
        j, i = (int(x) for x in e.split("->"))
        copies = int(np.sum(net.delivered & (net.src == j) & (net.dst == i)))
        assert st["delivered"] + st["duplicates"] == copies
    assert s["network"]["totals"]["duplicates"] > 0


def test_tdma_falls_back_to_state_samples_on_the_period_grid(golden: Path, tmp_path: Path) -> None:
    """With TDMA slots the vehicles never send at a common instant; the disagreement is
    then measured on the state samples at t0 + k h (every h = 10 s of the 1 s grid)."""
    text = (golden / "ring3.toml").read_text() + "\n[network.tdma]\nslot = 2.0\n"
    s = _simulate_text(text, tmp_path / "tdma.mcap")
    c = s["coordination"]
    v = c["versions"][0]
    assert "state samples" in v["source"]
    assert [p["k"] for p in c["periods"]] == list(range(11))
    assert c["rho_measured"] is not None
    chi = load_run(tmp_path / "tdma.mcap").chi()
    assert len({int(t[0]) for t in (x.t_ns for x in chi.values())}) == 3  # 3 distinct slots
