"""Export a run to a Rerun recording (``.rrd``), written with columnar sends.

Entities (timeline ``sim_time``, a duration in simulated seconds):

* ``plane/paths/{i}``: desired path of vehicle i (static ``LineStrips2D``, m);
* ``plane/trajectories/{i}``: its whole trajectory (static ``LineStrips2D``);
* ``plane/vehicles/{i}``: its position over time (``Points2D``);
* ``vehicles/{i}/pf_error`` (m), ``vehicles/{i}/chi`` (m of xi): ``Scalars``;
* the raw state of vehicle i (``Scalars``): ``vehicles/{i}/psi`` (heading, rad),
  ``vehicles/{i}/nu/{u,v,r}`` (body velocity: m/s, m/s, rad/s) and
  ``vehicles/{i}/tau/{u,v,r}`` (the controller's forces and moment, the plant's units);
* ``network/delay/{j}_to_{i}``: the delay (s) of each delivery on edge j->i, at its send
  time, and ``network/delivered/{j}_to_{i}``: 1 for a delivery, 0 for a drop;
* ``along_path/{i}-{j}`` and ``along_path/{i}-{j}/desired``: ``xi_i - xi_j`` and
  ``phi_i - phi_j`` (``Scalars``);
* ``coordination/error_norm`` and ``coordination/bound`` at the update instants;
* ``events``: drops, topology and formation changes and reading damage (``TextLog``).

The recording carries a blueprint (:func:`blueprint`) that opens on the plane view,
the coordination errors (with the along-path distances) and the network panel.

``rerun`` is imported only inside :func:`export_rrd` and :func:`read_rrd` (it is an
optional dependency).  :func:`read_rrd` reads a recording back with Rerun's own
reader (``rerun.chunk.RrdReader``), without a viewer.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cpf.analysis.metrics import along_path_pairs, common_instants
from cpf.analysis.run import Run

TIMELINE = "sim_time"


def _event_log(run: Run, summary: Mapping[str, Any]) -> tuple[list[float], list[str], list[str]]:
    rows: list[tuple[float, str, str]] = []
    net = run.net()
    for t, j, i, ok, r, seq in zip(
        net.t_send.tolist(),
        net.src.tolist(),
        net.dst.tolist(),
        net.delivered.tolist(),
        net.reason.tolist(),
        net.tx_seq.tolist(),
        strict=True,
    ):
        if not ok:
            rows.append((t, f"dropped {j}->{i} tx_seq {seq}: {r or 'unknown'}", "WARN"))
    for ev in summary["formation"]["events"]:
        if ev["kind"] == "formation":
            rows.append((ev["t"], f"formation change (duration {ev.get('duration')} s)", "INFO"))
        elif ev["kind"] == "topology":
            rows.append((ev["t"], f"topology version {ev.get('version')} effective", "INFO"))
    for p in summary["coordination"]["flagged_periods"]:
        rows.append(
            (
                p["t"],
                f"coordination error {p['error_norm']:.3e} exceeds the bound "
                f"{p['bound']:.3e} (k = {p['k']})",
                "WARN",
            )
        )
    for d in summary["file"]["damage"]:
        t = d.get("t_start")
        rows.append((0.0 if t is None else float(t), f"trace: {d['detail']}", "ERROR"))
    rows.sort(key=lambda r: r[0])
    return [r[0] for r in rows], [r[1] for r in rows], [r[2] for r in rows]


#: State columns (:data:`cpf.analysis.run.STATE_EXTRA`) -> entity under ``vehicles/{i}/``.
RAW_STATE = {
    "psi": "psi",
    "u": "nu/u",
    "v": "nu/v",
    "r": "nu/r",
    "tau_u": "tau/u",
    "tau_v": "tau/v",
    "tau_r": "tau/r",
}

#: The blueprint's views: (name, kind, origin).
VIEWS = (
    ("plane", "Spatial2DView", "/plane"),
    ("coordination error", "TimeSeriesView", "/coordination"),
    ("along-path distances", "TimeSeriesView", "/along_path"),
    ("network delays (s)", "TimeSeriesView", "/network/delay"),
    ("events", "TextLogView", "/events"),
)


def blueprint() -> Any:
    """The layout the recording opens with: the plane view on the left; on the right the
    coordination error, the along-path distances and the network delays over time, and
    the event log below."""
    import rerun.blueprint as rrb

    views = {name: getattr(rrb, kind)(name=name, origin=origin)
             for name, kind, origin in VIEWS}
    return rrb.Blueprint(
        rrb.Horizontal(
            views["plane"],
            rrb.Vertical(views["coordination error"], views["along-path distances"],
                         views["network delays (s)"], views["events"],
                         row_shares=[3, 2, 2, 1]),
            column_shares=[3, 2],
        ),
        collapse_panels=False,
    )


@dataclass(frozen=True)
class RrdContents:
    """What a recording holds: rows per entity path and the text of the event log."""

    application_id: str
    recording_id: str
    rows: dict[str, int]
    static: frozenset[str]
    events: tuple[str, ...]
    scalars: dict[str, np.ndarray]
    #: the blueprint's views: (class, name, origin), sorted by name
    views: tuple[tuple[str, str, str], ...] = ()


def export_rrd(run: Run, summary: Mapping[str, Any], path: str | Path) -> Path:
    """Write ``run`` to the Rerun recording ``path`` (see the module docstring)."""
    import rerun as rr

    from cpf.analysis.plots import desired_paths

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    rid = hashlib.sha1(str(run.raw.path.resolve()).encode()).hexdigest()[:16]
    rec = rr.RecordingStream("cpf-analysis", recording_id=f"{run.fleet}-{rid}")
    rec.save(p, default_blueprint=blueprint())

    def scalars(entity: str, t: np.ndarray, v: np.ndarray) -> None:
        ok = np.isfinite(v)
        if not ok.any():
            return
        rr.send_columns(
            entity,
            indexes=[rr.TimeColumn(TIMELINE, duration=t[ok])],
            columns=rr.Scalars.columns(scalars=v[ok]),
            recording=rec,
        )

    for vid, xy in desired_paths(run).items():
        rec.log(f"plane/paths/{vid}", rr.LineStrips2D([xy]), static=True)
    states = run.states(("x", "y", *RAW_STATE))
    ids = sorted(states)
    for vid in ids:
        s = states[vid]
        t = s.t
        x, y = s.extra["x"], s.extra["y"]
        ok = np.isfinite(x) & np.isfinite(y)
        if ok.any():
            xy = np.stack([x[ok], y[ok]], axis=1)
            rec.log(f"plane/trajectories/{vid}", rr.LineStrips2D([xy]), static=True)
            rr.send_columns(
                f"plane/vehicles/{vid}",
                indexes=[rr.TimeColumn(TIMELINE, duration=t[ok])],
                columns=rr.Points2D.columns(positions=xy),
                recording=rec,
            )
        scalars(f"vehicles/{vid}/pf_error", t, s.pf_error)
        scalars(f"vehicles/{vid}/chi", t, s.chi)
        for field, entity in RAW_STATE.items():
            scalars(f"vehicles/{vid}/{entity}", t, s.extra[field])
    for i, j in along_path_pairs(ids):
        common, (ki, kj) = common_instants([states[i].t_ns, states[j].t_ns])
        t = common * 1e-9
        scalars(f"along_path/{i}-{j}", t, states[i].xi[ki] - states[j].xi[kj])
        scalars(f"along_path/{i}-{j}/desired", t, states[i].phi[ki] - states[j].phi[kj])
    periods = summary["coordination"]["periods"]
    if periods:
        tk = np.array([q["t"] for q in periods])
        scalars("coordination/error_norm", tk, np.array([q["error_norm"] for q in periods]))
        scalars("coordination/bound", tk, np.array([q["bound"] for q in periods]))
    net = run.net()
    if len(net):
        for j, i in sorted({(int(a), int(b)) for a, b in zip(net.src.tolist(), net.dst.tolist(),
                                                                strict=True)}):
            sel = (net.src == j) & (net.dst == i)
            ts = net.t_send[sel]
            order = np.argsort(ts, kind="stable")
            scalars(f"network/delay/{j}_to_{i}", ts[order], net.delay[sel][order])
            scalars(f"network/delivered/{j}_to_{i}", ts[order],
                    net.delivered[sel][order].astype(float))
    te, text, level = _event_log(run, summary)
    if te:
        rr.send_columns(
            "events",
            indexes=[rr.TimeColumn(TIMELINE, duration=np.asarray(te))],
            columns=rr.TextLog.columns(text=text, level=level),
            recording=rec,
        )
    rec.flush()
    rec.disconnect()
    return p


def read_rrd(path: str | Path) -> RrdContents:
    """Read a recording back with ``rerun.chunk.RrdReader`` (rows per entity, events)."""
    from rerun.chunk import RrdReader

    reader = RrdReader(str(path))
    stores = reader.recordings()
    if not stores:
        raise ValueError(f"{path}: no recording store")
    store = stores[0]
    rows: dict[str, int] = {}
    static: set[str] = set()
    events: list[tuple[float, str]] = []
    scal: dict[str, list[tuple[float, float]]] = {}
    for ch in reader.stream(store=store):
        ent = ch.entity_path
        if ent.startswith("/__"):
            continue
        rows[ent] = rows.get(ent, 0) + ch.num_rows
        if ch.is_static:
            static.add(ent)
        batch = ch.to_record_batch()
        names = batch.schema.names
        if "TextLog:text" in names:
            tt = batch.column(TIMELINE).to_pylist()
            for t, txt in zip(tt, batch.column("TextLog:text").to_pylist(), strict=True):
                events.append((t.total_seconds(), txt[0]))
        if "Scalars:scalars" in names and TIMELINE in names:
            tt = batch.column(TIMELINE).to_pylist()
            vv = batch.column("Scalars:scalars").to_pylist()
            scal.setdefault(ent, []).extend(
                (t.total_seconds(), v[0]) for t, v in zip(tt, vv, strict=True)
            )
    views = []
    for bp in reader.blueprints():
        for ch in reader.stream(store=bp):
            batch = ch.to_record_batch()
            cols = ("ViewBlueprint:class_identifier", "ViewBlueprint:display_name",
                    "ViewBlueprint:space_origin")
            if all(c in batch.schema.names for c in cols):
                got = [batch.column(c).to_pylist() for c in cols]
                for cls, name, origin in zip(*got, strict=True):
                    views.append((cls[0], name[0], origin[0]))
    events.sort(key=lambda e: e[0])
    scalars = {}
    for ent, pts in scal.items():
        pts.sort()
        scalars[ent] = np.array(pts, dtype=float)
    return RrdContents(
        application_id=store.application_id,
        recording_id=store.recording_id,
        rows=dict(sorted(rows.items())),
        static=frozenset(static),
        events=tuple(e[1] for e in events),
        scalars=scalars,
        views=tuple(sorted(views, key=lambda v: v[1])),
    )
