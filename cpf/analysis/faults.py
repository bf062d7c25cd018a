"""The ``faults`` section of the analysis: what went wrong during a run, from its trace.

``faults(run)`` (key names are part of the CLI's ``--json`` contract):

* ``vehicles``: one entry per outage, ``{"vehicle": i, "kind": k, "from": t0, "to": t1}``
  in order of ``from`` (simulated s), from the ``net/status`` records: ``vehicle-lost``
  then ``vehicle-rejoined`` is ``"restarted"`` (``from`` = the rejoin's ``since``),
  ``vehicle-frozen`` then ``vehicle-resumed`` is ``"frozen"``; ``to`` is None while
  the vehicle is still out at the end of the trace (a lost vehicle never back has kind
  ``"lost"``);
* ``late_deliveries``: ``vehicles`` ``{id: n}`` (vehicles with n > 0, n the ``late``
  counter of the vehicle's last telemetry sample) and ``total``;
* ``rejected``: ``net`` (the shim's ``net/reject`` records) and ``logger``
  (``logger/reject``), each ``{"by_reason": {reason: n}, "total": n}`` (a record counts
  its ``count`` refusals, default 1);
* ``trace_gaps``: ``sequence`` ``{key: {"gaps": g, "missing": m}}`` for the keys of the
  ``cpf.sequence`` metadata with missing messages (heartbeats are numbered by wall time:
  their jumps are not lost messages and are left out), ``missing_at_end`` (the
  logger's ``{key: {"expected_last_seq", "last_seq"}}``), ``logger_end`` (the logger's
  end reason when it is not ``"ended"``, else None) and ``file_damage`` (what the reader
  found wrong with the file, and a ``cpf recover`` origin; see ``file.damage``);
* ``behind``: the realtime fleet did not keep up with its speed: one entry per late
  party, ``{"vehicle": i or None (the shim), "t": the late message's instant, "at": when
  it went}`` from the ``behind`` statuses (the first one of each party; the shim's fault
  lines count them all);
* ``run_failed``: why the run failed (the last ``fault`` status's last fault), or None;
* ``clean``: True iff all of the above are empty, zero or None.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from typing import Any

from cpf.analysis.reader import DamageKind
from cpf.analysis.run import Run
from cpf.errors import MessageError
from cpf.messages import KeyKind, parse_key

#: Metadata records of the fleet logger (cpf.recorder.logger.METADATA_LOGGER/SEQUENCE).
METADATA_LOGGER = "cpf.logger"
METADATA_SEQUENCE = "cpf.sequence"

_OPENS = {"vehicle-lost": "lost", "vehicle-frozen": "frozen"}
_CLOSES = {"vehicle-rejoined": "lost", "vehicle-resumed": "frozen"}
_CLOSED_KIND = {"lost": "restarted", "frozen": "frozen"}


def _time(x: Any) -> float | None:
    if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x):
        return None
    return float(x)


def _vehicle(x: Any) -> int | None:
    return x if isinstance(x, int) and not isinstance(x, bool) else None


def _count(x: Any) -> int:
    return x if isinstance(x, int) and not isinstance(x, bool) and x >= 0 else 0


def vehicle_outages(status: Iterable[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Outages of the vehicles from the run statuses, in time order (see the module doc).

    A closing status without its opening one (lost from a damaged trace) still gives an
    outage, from its ``since``; a repeated opening status of an open outage is ignored.
    """
    out: list[dict[str, Any]] = []
    open_: dict[tuple[int, str], dict[str, Any]] = {}
    for st in status:
        state = st.get("state")
        vid = _vehicle(st.get("vehicle"))
        t = _time(st.get("t"))
        if vid is None or t is None:
            continue
        if state in _OPENS:
            what = _OPENS[state]
            if (vid, what) not in open_:
                entry: dict[str, Any] = {"vehicle": vid, "kind": what, "from": t, "to": None}
                open_[(vid, what)] = entry
                out.append(entry)
        elif state in _CLOSES:
            what = _CLOSES[state]
            since = _time(st.get("since"))
            closed = open_.pop((vid, what), None)
            if closed is None:
                closed = {"vehicle": vid, "kind": what, "from": t if since is None else since}
                out.append(closed)
            elif since is not None:
                closed["from"] = since
            closed["kind"] = _CLOSED_KIND[what]
            closed["to"] = t
    out.sort(key=lambda e: (e["from"], e["vehicle"]))
    return out


def _rejected(records: Iterable[Mapping[str, Any]]) -> dict[str, Any]:
    by_reason: dict[str, int] = {}
    for rec in records:
        reason = rec.get("reason")
        if not isinstance(reason, str) or not reason:
            reason = "unknown"
        n = rec.get("count", 1)
        n = n if isinstance(n, int) and not isinstance(n, bool) and n >= 1 else 1
        by_reason[reason] = by_reason.get(reason, 0) + n
    return {"by_reason": dict(sorted(by_reason.items())), "total": sum(by_reason.values())}


def _json_field(meta: Mapping[str, str], name: str) -> Any:
    try:
        return json.loads(meta[name])
    except (KeyError, TypeError, ValueError):
        return None


def _is_heartbeat(key: str) -> bool:
    try:
        return parse_key(key).kind is KeyKind.HEARTBEAT
    except MessageError:
        return False


def _trace_gaps(run: Run) -> dict[str, Any]:
    sequence: dict[str, dict[str, int]] = {}
    for key, text in sorted((run.raw.metadata.get(METADATA_SEQUENCE) or {}).items()):
        try:
            acc = json.loads(text)
        except (TypeError, ValueError):
            continue
        if not isinstance(acc, dict) or _is_heartbeat(key):
            continue
        missing = _count(acc.get("missing"))
        if missing > 0:
            sequence[key] = {"gaps": _count(acc.get("gaps")), "missing": missing}
    logger = run.raw.metadata.get(METADATA_LOGGER) or {}
    at_end: dict[str, dict[str, Any]] = {}
    got = _json_field(logger, "missing_at_end")
    for key, v in sorted(got.items()) if isinstance(got, dict) else []:
        if isinstance(v, dict):
            at_end[str(key)] = {
                "expected_last_seq": v.get("expected_last_seq"),
                "last_seq": v.get("last_seq"),
            }
    end = logger.get("end")
    file_damage = [d.to_json() for d in run.raw.damage]
    file_damage += [d.to_json() for d in run.damage if d.kind is DamageKind.RECOVERED]
    return {
        "sequence": sequence,
        "missing_at_end": at_end,
        # a cpf up fleet ends by cpf down, whose signal stops the logger: not a fault
        "logger_end": None if end is None or end == "ended" or run.stopped_by_down
        else str(end),
        "file_damage": file_damage,
    }


def _run_failed(status: Iterable[Mapping[str, Any]]) -> str | None:
    reason = None
    for st in status:
        if st.get("state") == "fault":
            fl = st.get("faults")
            last = fl[-1] if isinstance(fl, list) and fl else None
            reason = last if isinstance(last, str) and last else "the run failed (no reason given)"
    return reason


def _behind(status: Iterable[Mapping[str, Any]]) -> list[dict[str, Any]]:
    out = []
    for st in status:
        if st.get("state") == "behind":
            out.append({"vehicle": _vehicle(st.get("vehicle")), "t": _time(st.get("since")),
                        "at": _time(st.get("t"))})
    return out


def faults(run: Run) -> dict[str, Any]:
    """The ``faults`` section of :func:`cpf.analysis.summary.analyze` (module doc)."""
    status = run.status()
    late = {str(v): n for v, n in run.late_deliveries().items() if n > 0}
    out: dict[str, Any] = {
        "clean": True,
        "vehicles": vehicle_outages(status),
        "late_deliveries": {"vehicles": late, "total": sum(late.values())},
        "rejected": {src: _rejected(run.rejects(src)) for src in ("net", "logger")},
        "trace_gaps": _trace_gaps(run),
        "behind": _behind(status),
        "run_failed": _run_failed(status),
    }
    g = out["trace_gaps"]
    out["clean"] = not (
        out["vehicles"]
        or out["late_deliveries"]["total"]
        or any(r["total"] for r in out["rejected"].values())
        or g["sequence"]
        or g["missing_at_end"]
        or g["logger_end"] is not None
        or g["file_damage"]
        or out["behind"]
        or out["run_failed"] is not None
    )
    return out


# --------------------------------------------------------------------------- text
def _t(x: float | None) -> str:
    return "-" if x is None else f"{x:.10g}"


def _seq(x: Any) -> str:
    return "none" if x is None else str(x)


_LOGGER_END = {
    "incomplete": "the run ended but expected messages never arrived",
    "signal": "stopped by a signal before the end of the run",
    "error": "the logger failed",
}


def _counts(d: Mapping[str, int]) -> str:
    return ", ".join(f"{k}: {v}" for k, v in d.items())


def render_faults(f: Mapping[str, Any], *, max_rows: int = 12) -> list[str]:
    """The text lines of a ``faults`` section (one line ``faults: none`` when clean)."""
    if f["clean"]:
        return ["faults: none"]
    out = ["faults:"]
    if f["run_failed"] is not None:
        out.append(f"  RUN FAILED: {f['run_failed']}")
    veh = f["vehicles"]
    for o in veh[:max_rows]:
        v, a, b = o["vehicle"], _t(o["from"]), o["to"]
        if o["kind"] == "restarted":
            out.append(f"  vehicle {v} restarted: out from t = {a} s to t = {_t(b)} s")
        elif o["kind"] == "frozen":
            until = "the end" if b is None else f"t = {_t(b)} s"
            out.append(f"  vehicle {v} frozen from t = {a} s to {until}")
        else:
            out.append(f"  vehicle {v} lost at t = {a} s, not back")
    if len(veh) > max_rows:
        out.append(f"  ... {len(veh) - max_rows} more outages (see --json)")
    for b in f.get("behind", []):
        who = "the shim" if b["vehicle"] is None else f"vehicle {b['vehicle']}"
        out.append(f"  not keeping up with the speed: {who}'s message of t = {_t(b['t'])} s "
                   f"went at t = {_t(b['at'])} s")
    late = f["late_deliveries"]
    if late["total"]:
        per = ", ".join(f"vehicle {v}: {n}" for v, n in late["vehicles"].items())
        out.append(f"  late deliveries: {late['total']} ({per})")
    for src, who in (("net", "the shim"), ("logger", "the logger")):
        r = f["rejected"][src]
        if r["total"]:
            out.append(f"  rejected by {who}: {r['total']} ({_counts(r['by_reason'])})")
    g = f["trace_gaps"]
    seq = list(g["sequence"].items())
    for key, s in seq[:max_rows]:
        out.append(
            f"  sequence gaps: {key}: {s['missing']} message(s) missing in {s['gaps']} gap(s)"
        )
    if len(seq) > max_rows:
        out.append(f"  ... {len(seq) - max_rows} more keys with gaps")
    end = list(g["missing_at_end"].items())
    for key, m in end[:max_rows]:
        out.append(
            f"  missing at the end: {key}: last seq {_seq(m['last_seq'])} of "
            f"{_seq(m['expected_last_seq'])}"
        )
    if len(end) > max_rows:
        out.append(f"  ... {len(end) - max_rows} more keys missing at the end")
    if g["logger_end"] is not None:
        why = _LOGGER_END.get(g["logger_end"], "")
        out.append(f"  logger end: {g['logger_end']}" + (f" ({why})" if why else ""))
    if g["file_damage"]:
        kinds = sorted({d["kind"] for d in g["file_damage"]})
        out.append(
            f"  file damage: {len(g['file_damage'])} problem(s) ({', '.join(kinds)}; "
            "see the warnings)"
        )
    return out
