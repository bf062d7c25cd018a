"""The ``faults`` section of ``cpf analyze``: synthetic fleet traces with every kind of fault."""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import pytest

from cpf.agent import Telemetry
from cpf.analysis.faults import render_faults, vehicle_outages
from cpf.analysis.recover import recover
from cpf.analysis.run import load_run
from cpf.analysis.summary import analyze, render_text
from cpf.cli import main
from cpf.messages import (
    Keys,
    RejectRecord,
    RunState,
    RunStatus,
    encode_reject,
    encode_status,
    encode_telemetry,
)
from cpf.trace import TraceWriter, seconds_to_ns

FLEET = "ft"
KEYS = Keys(FLEET)
LOGGER_LEFT = "the logger left before the end of the run: the trace is incomplete"

CLEAN: dict[str, Any] = {
    "clean": True,
    "vehicles": [],
    "late_deliveries": {"vehicles": {}, "total": 0},
    "rejected": {
        "net": {"by_reason": {}, "total": 0},
        "logger": {"by_reason": {}, "total": 0},
    },
    "trace_gaps": {"sequence": {}, "missing_at_end": {}, "logger_end": None, "file_damage": []},
    "behind": [],
    "run_failed": None,
}


def _status(
    state: RunState,
    t: float,
    *,
    vehicle: int | None = None,
    since: float | None = None,
    faults: Iterable[str] = (),
) -> bytes:
    return encode_status(
        RunStatus(
            state=state,
            t=t,
            mode="realtime",
            fleet=FLEET,
            faults=tuple(faults),
            vehicle=vehicle,
            since=since,
        )
    )


def _telemetry(vid: int, seq: int, t: float, late: int | None) -> bytes:
    data = encode_telemetry(
        Telemetry(
            vehicle_id=vid,
            seq=seq,
            t=t,
            update=False,
            xi=0.1 * t,
            chi=0.1 * t,
            phi=0.0,
            phi_dot=0.0,
            chi_hat=(),
            topology_version=1,
            pf_error=0.0,
            late=late or 0,
        )
    )
    if late is None:  # a trace written before telemetry had the field
        obj = json.loads(data)
        del obj["late"]
        data = json.dumps(obj, separators=(",", ":")).encode()
    return data


Late = Callable[[int, float], int | None]


def _write(
    path: Path,
    statuses: list[tuple[float, bytes]],
    *,
    late: Late = lambda vid, t: 0,
    net_rejects: Sequence[tuple[float, bytes]] = (),
    logger_rejects: Sequence[tuple[float, bytes]] = (),
    metadata: dict[str, dict[str, str]] | None = None,
    duration: int = 60,
) -> Path:
    """Telemetry of vehicles 1..3 every second on [0, duration], then the records."""
    msgs: list[tuple[float, str, bytes]] = []
    for vid in (1, 2, 3):
        for k in range(duration + 1):
            msgs.append((float(k), KEYS.state(vid), _telemetry(vid, k, float(k), late(vid, k))))
    msgs += [(t, KEYS.net_status, d) for t, d in statuses]
    msgs += [(t, KEYS.net_reject, d) for t, d in net_rejects]
    msgs += [(t, KEYS.logger_reject, d) for t, d in logger_rejects]
    msgs.sort(key=lambda m: m[0])
    with TraceWriter(path, chunk_size=2048, flush_interval=1e9) as w:
        for t, topic, data in msgs:
            w.write(topic, seconds_to_ns(t), data)
        for name, rec in (metadata or {}).items():
            w.add_metadata(name, rec)
    return path


def _late(vid: int, t: float) -> int:
    """Vehicle 2 applies 4 deliveries late by t = 30 s, then resumes from a checkpoint
    that had 3; vehicle 3 applies 2 late at t = 45 s; vehicle 1 none."""
    if vid == 2:
        return 0 if t < 20 else 4 if t < 40 else 3
    if vid == 3:
        return 2 if t >= 45 else 0
    return 0


def _faulty(path: Path) -> Path:
    S = RunState
    statuses = [
        (0.0, _status(S.RUNNING, 0.0)),
        (10.0, _status(S.VEHICLE_LOST, 10.0, vehicle=2, faults=["v2 left"])),
        (14.5, _status(S.VEHICLE_REJOINED, 14.5, vehicle=2, since=10.0)),
        (20.0, _status(S.VEHICLE_FROZEN, 20.0, vehicle=3)),
        (23.25, _status(S.VEHICLE_RESUMED, 23.25, vehicle=3, since=20.0)),
        (40.0, _status(S.VEHICLE_FROZEN, 40.0, vehicle=1)),
        (50.0, _status(S.VEHICLE_LOST, 50.0, vehicle=3)),
        (52.0, _status(S.BEHIND, 52.0, vehicle=1, since=50.5)),  # a transmission 1.5 s late
        (53.0, _status(S.BEHIND, 53.0, since=51.0)),  # the shim's deliveries
        (55.0, _status(S.FAULT, 55.0, faults=["v2 left", LOGGER_LEFT])),
    ]
    no_count = json.dumps(
        {
            "v": 1,
            "t": 7.0,
            "key": KEYS.chi(1),
            "reason": "sequence",
            "detail": "seq 3 after 5",
            "size": 40,
        }
    ).encode()
    net_rejects = [
        (5.0, encode_reject(RejectRecord(5.0, KEYS.chi(2), "size", "2000 bytes", 2000, 3))),
        (6.0, encode_reject(RejectRecord(6.0, KEYS.chi(2), "size", "2000 bytes", 2000, 2))),
        (7.0, no_count),
    ]
    logger_rejects = [
        (t, encode_reject(RejectRecord(t, KEYS.state(1), "json", "bad", 3, payload="{{{")))
        for t in (8.0, 9.0)
    ]
    acc = {"received": 50, "last_seq": 60, "rejected": 0}
    metadata = {
        "cpf.sequence": {
            KEYS.state(2): json.dumps({**acc, "gaps": 2, "missing": 10}),
            KEYS.chi(1): json.dumps({**acc, "gaps": 0, "missing": 0}),
            # heartbeats are numbered by wall time: a frozen vehicle's jump is no loss
            KEYS.heartbeat(3): json.dumps({**acc, "gaps": 5, "missing": 40}),
        },
        "cpf.logger": {
            "received": "300",
            "written": "298",
            "rejected_total": "2",
            "replays": json.dumps({KEYS.state(2): 4}),
            "end": "signal",
            "missing_at_end": json.dumps({KEYS.chi(3): {"expected_last_seq": 60, "last_seq": 49}}),
        },
    }
    return _write(
        path,
        statuses,
        late=_late,
        net_rejects=net_rejects,
        logger_rejects=logger_rejects,
        metadata=metadata,
    )


FAULTY: dict[str, Any] = {
    "clean": False,
    "vehicles": [
        {"vehicle": 2, "kind": "restarted", "from": 10.0, "to": 14.5},
        {"vehicle": 3, "kind": "frozen", "from": 20.0, "to": 23.25},
        {"vehicle": 1, "kind": "frozen", "from": 40.0, "to": None},
        {"vehicle": 3, "kind": "lost", "from": 50.0, "to": None},
    ],
    "late_deliveries": {"vehicles": {"2": 3, "3": 2}, "total": 5},
    "rejected": {
        "net": {"by_reason": {"sequence": 1, "size": 5}, "total": 6},
        "logger": {"by_reason": {"json": 2}, "total": 2},
    },
    "trace_gaps": {
        "sequence": {KEYS.state(2): {"gaps": 2, "missing": 10}},
        "missing_at_end": {KEYS.chi(3): {"expected_last_seq": 60, "last_seq": 49}},
        "logger_end": "signal",
        "file_damage": [],
    },
    "behind": [{"vehicle": 1, "t": 50.5, "at": 52.0}, {"vehicle": None, "t": 51.0, "at": 53.0}],
    "run_failed": LOGGER_LEFT,
}


def test_faults_of_a_run_with_every_kind_of_fault(tmp_path: Path) -> None:
    s = analyze(load_run(_faulty(tmp_path / "faulty.mcap")))
    assert s["faults"] == FAULTY
    assert json.loads(json.dumps(s["faults"], allow_nan=False)) == FAULTY
    # the late counters are read without damaging the rest of the analysis
    assert not any(d["kind"] == "bad_message" for d in s["file"]["damage"]), s["warnings"]
    assert s["vehicles"]["2"]["samples"] == 61


def test_faults_in_the_text_summary(tmp_path: Path) -> None:
    s = analyze(load_run(_faulty(tmp_path / "faulty.mcap")))
    block = [
        "faults:",
        f"  RUN FAILED: {LOGGER_LEFT}",
        "  vehicle 2 restarted: out from t = 10 s to t = 14.5 s",
        "  vehicle 3 frozen from t = 20 s to t = 23.25 s",
        "  vehicle 1 frozen from t = 40 s to the end",
        "  vehicle 3 lost at t = 50 s, not back",
        "  not keeping up with the speed: vehicle 1's message of t = 50.5 s went at t = 52 s",
        "  not keeping up with the speed: the shim's message of t = 51 s went at t = 53 s",
        "  late deliveries: 5 (vehicle 2: 3, vehicle 3: 2)",
        "  rejected by the shim: 6 (sequence: 1, size: 5)",
        "  rejected by the logger: 2 (json: 2)",
        f"  sequence gaps: {KEYS.state(2)}: 10 message(s) missing in 2 gap(s)",
        f"  missing at the end: {KEYS.chi(3)}: last seq 49 of 60",
        "  logger end: signal (stopped by a signal before the end of the run)",
    ]
    assert render_faults(s["faults"]) == block
    lines = render_text(s).splitlines()
    start = lines.index("faults:")
    assert lines[start : start + len(block)] == block
    assert lines[start + len(block)] == ""  # then the warnings, as before
    assert lines[start + len(block) + 1] == "warnings:"
    assert render_faults(s["faults"], max_rows=1)[3] == "  ... 3 more outages (see --json)"


@pytest.mark.parametrize("name", ["ring3", "lossy4", "realtime3"])
def test_clean_golden_traces(golden: Path, name: str) -> None:
    s = analyze(load_run(golden / f"{name}.mcap"))
    assert s["faults"] == CLEAN
    assert "faults: none" in render_text(s).splitlines()


def test_damaged_golden_trace_lists_the_file_damage(golden: Path) -> None:
    s = analyze(load_run(golden / "ring3_truncated.mcap"))
    f = s["faults"]
    damage = f["trace_gaps"]["file_damage"]
    gaps = {**CLEAN["trace_gaps"], "file_damage": damage}
    assert f == {**CLEAN, "clean": False, "trace_gaps": gaps}
    assert [d["kind"] for d in f["trace_gaps"]["file_damage"]] == ["truncated", "no_summary"]
    assert all(d in s["file"]["damage"] for d in f["trace_gaps"]["file_damage"])
    assert render_faults(f) == [
        "faults:",
        "  file damage: 2 problem(s) (no_summary, truncated; see the warnings)",
    ]


def test_truncated_and_recovered_fleet_trace(tmp_path: Path) -> None:
    src = _faulty(tmp_path / "faulty.mcap")
    cut = tmp_path / "cut.mcap"
    data = src.read_bytes()
    cut.write_bytes(data[: int(0.7 * len(data))])
    f = analyze(load_run(cut))["faults"]
    kinds = [d["kind"] for d in f["trace_gaps"]["file_damage"]]
    assert "truncated" in kinds and "no_summary" in kinds
    # the metadata (written at the end) is gone: no logger end, no sequence accounting
    assert f["trace_gaps"]["sequence"] == {} and f["trace_gaps"]["logger_end"] is None
    assert f["clean"] is False
    fixed = tmp_path / "fixed.mcap"
    recover(cut, fixed)
    g = analyze(load_run(fixed))["faults"]
    assert [d["kind"] for d in g["trace_gaps"]["file_damage"]] == ["recovered"]
    assert g["vehicles"] == f["vehicles"] and g["clean"] is False


def test_old_telemetry_without_late_and_unpaired_statuses(tmp_path: Path) -> None:
    S = RunState
    statuses = [
        # the lost status is not in the trace: the outage starts at the rejoin's since
        (12.0, _status(S.VEHICLE_REJOINED, 12.0, vehicle=1, since=9.5)),
        (20.0, _status(S.VEHICLE_LOST, 20.0, vehicle=2)),
        (21.0, _status(S.VEHICLE_LOST, 21.0, vehicle=2)),  # repeated: the outage is open
        (22.0, json.dumps({"v": 1, "state": "vehicle-lost", "t": 22.0}).encode()),  # no one
        (30.0, _status(S.FAULT, 30.0)),
        (31.0, _status(S.ENDED, 31.0)),
    ]
    s = analyze(load_run(_write(tmp_path / "old.mcap", statuses, late=lambda v, t: None)))
    assert s["faults"] == {
        **CLEAN,
        "clean": False,
        "vehicles": [
            {"vehicle": 1, "kind": "restarted", "from": 9.5, "to": 12.0},
            {"vehicle": 2, "kind": "lost", "from": 20.0, "to": None},
        ],
        "run_failed": "the run failed (no reason given)",
    }
    assert not any(d["kind"] == "bad_message" for d in s["file"]["damage"]), s["warnings"]


def test_a_run_without_faults_is_clean(tmp_path: Path) -> None:
    statuses = [(0.0, _status(RunState.RUNNING, 0.0)), (60.0, _status(RunState.ENDED, 60.0))]
    meta = {
        "cpf.sequence": {
            KEYS.state(1): json.dumps(
                {"received": 61, "last_seq": 60, "gaps": 0, "missing": 0, "rejected": 0}
            )
        },
        "cpf.logger": {
            "end": "ended",
            "missing_at_end": "{}",
            "rejected_total": "0",
            "replays": "{}",
        },
    }
    s = analyze(load_run(_write(tmp_path / "ok.mcap", statuses, metadata=meta)))
    assert s["faults"] == CLEAN


def test_vehicle_outages_pairs_by_vehicle_and_kind() -> None:
    st = [
        {"state": "vehicle-frozen", "vehicle": 1, "t": 1.0},
        {"state": "vehicle-lost", "vehicle": 1, "t": 2.0},  # frozen, then its token went
        {"state": "vehicle-rejoined", "vehicle": 1, "t": 5.0, "since": 2.0},
        {"state": "vehicle-resumed", "vehicle": 1, "t": 6.0, "since": 1.0},
        {"state": "vehicle-lost", "vehicle": True, "t": 7.0},  # not a vehicle id
        {"state": "vehicle-lost", "vehicle": 4, "t": "8"},  # not a time
    ]
    assert vehicle_outages(st) == [
        {"vehicle": 1, "kind": "frozen", "from": 1.0, "to": 6.0},
        {"vehicle": 1, "kind": "restarted", "from": 2.0, "to": 5.0},
    ]


def test_cli_json_and_help_show_the_faults(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = _faulty(tmp_path / "faulty.mcap")
    assert main(["analyze", str(path), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["faults"] == FAULTY
    assert main(["analyze", str(path)]) == 0
    assert "  vehicle 3 lost at t = 50 s, not back" in capsys.readouterr().out.splitlines()
    with pytest.raises(SystemExit):
        main(["analyze", "--help"])
    out = capsys.readouterr().out
    assert "faults" in out and "restarted" in out
