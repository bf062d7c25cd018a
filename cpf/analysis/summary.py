"""The analysis of one run: a JSON-serialisable summary, its text form, and comparisons.

``analyze(run)`` gathers (key names are part of the CLI's ``--json`` contract):

* ``vehicles.{id}``: ``pf_error_final``, ``pf_error_max``, ``pf_error_max_after_settle``,
  ``pf_error_rms_after_settle`` (m), ``xi_final``, sample and transmission counts;
* ``along_path.{"i-j"}``: ``final`` (xi_i - xi_j at the last common sample),
  ``desired_final`` (phi_i - phi_j), ``error_final``, ``error_max_after_settle``;
* ``formation.events``: settling time of the formation after the start, each
  formation change and each topology change;
* ``coordination``: ``rho_predicted`` (recomputed from the run's gains and graph with
  :func:`cpf.theory.coordination_rho`), ``rho_stored``, ``rho_measured`` (see
  :mod:`cpf.analysis.metrics`), ``contraction_per_period``, the error norms and the
  theory bound per update instant, ``flagged_periods`` and ``within_bound``, per
  topology version in ``versions``;
* ``network.edges.{"j->i"}``: ``sent``, ``delivered``, ``dropped`` (by reason), delay
  quantiles and age of information at the receiver's update instants;
* ``acoustic``: per-edge range, SNR and channel-loss statistics of an acoustic network
  (absent without one; see :mod:`cpf.analysis.acoustic`);
* ``timing``: transmission jitter per vehicle (realtime runs);
* ``faults``: lost, frozen and restarted vehicles with their intervals, late deliveries,
  rejected messages, gaps of the trace and the run's failure, if any, with ``clean``
  (see :mod:`cpf.analysis.faults`);
* ``file``: completeness and every damage found, ``warnings``: the same as sentences.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from cpf.analysis import metrics as mx
from cpf.analysis.acoustic import acoustic_summary, render_acoustic
from cpf.analysis.faults import faults as run_faults
from cpf.analysis.faults import render_faults
from cpf.analysis.reader import Damage, DamageKind
from cpf.analysis.run import Run, Topology
from cpf.errors import CpfError
from cpf.graphs import Digraph
from cpf.theory import coordination_rho
from cpf.trace import Kind

SCHEMA = 1


@dataclass(frozen=True)
class AnalysisOptions:
    """Parameters of the analysis.

    Attributes:
        settle_t: start of the "after settling" window, s; None = t0 + 2/3 of the duration.
        noise_rel: noise floor of the coordination error, relative to max(1, max |chi|).
        bound_rel_tol: relative slack of the theory bound.
        settle_rel, settle_abs: formation settling tolerance ``max(settle_abs,
            settle_rel * step)`` (m of xi), ``step`` the size of the formation change.
        rho_tol: |rho_predicted - rho_stored| accepted as consistent.
    """

    settle_t: float | None = None
    noise_rel: float = mx.NOISE_REL
    bound_rel_tol: float = mx.BOUND_REL_TOL
    settle_rel: float = 0.02
    settle_abs: float = 0.01
    rho_tol: float = 1e-9


def _seed(text: str | None) -> int | None:
    """The run's seed (metadata values are strings) as the integer it is."""
    try:
        return None if text is None else int(text)
    except ValueError:
        return None


def _r(x: float | None) -> float | None:
    """JSON-safe float: None for None, nan and inf."""
    if x is None or not math.isfinite(x):
        return None
    return float(x)


def _segments(tops: list[Topology], t_end_ns: int) -> list[tuple[Topology, int, int]]:
    """(version, first, last instant ns) of each topology segment, both ends included.

    A version that takes effect at the update instant ``t_s`` governs the periods from
    ``t_s`` on; ``e(t_s^-)`` is still the result of the previous version's last period,
    so ``t_s`` ends the previous segment and starts the next one.
    """
    out = []
    for k, top in enumerate(tops):
        a = round(top.t_effective * 1e9)
        b = round(tops[k + 1].t_effective * 1e9) if k + 1 < len(tops) else t_end_ns
        out.append((top, a, b))
    return out


def _instants(
    run: Run, top: Topology, members: list[Any], a_ns: int, b_ns: int, t0: float
) -> tuple[np.ndarray, np.ndarray, str]:
    """(instants ns, chi at those instants (rows), source) for one topology segment.

    The update instants common to all vehicles, from their transmissions (chi(t_k^-)).
    When the vehicles do not send at common instants (TDMA slots: vehicle i sends at
    t_k + offset_i), the state samples on the grid t0 + k h are used instead.
    """
    times = [c.t_ns[(c.t_ns >= a_ns) & (c.t_ns <= b_ns)] for c in members]
    common, _idx = mx.common_instants(times)
    most = max((t.size for t in times), default=0)
    if common.size >= max(2, most // 2):
        rows = [np.searchsorted(c.t_ns, common) for c in members]
        X = np.stack([c.chi[r] for c, r in zip(members, rows, strict=True)], axis=1)
        return common, X, "transmissions"
    states = run.states()
    h_ns = top.h * 1e9
    grids = []
    for vid in top.ids:
        s = states.get(vid)
        if s is None:
            return common[:0], np.zeros((0, len(top.ids))), "none"
        q = (s.t_ns - round(t0 * 1e9)) / h_ns
        on = (np.abs(q - np.rint(q)) < 1e-6) & (s.t_ns >= a_ns) & (s.t_ns <= b_ns)
        grids.append(s.t_ns[on])
    common, _ = mx.common_instants(grids)
    X = (
        np.stack([states[v].chi[np.searchsorted(states[v].t_ns, common)] for v in top.ids], axis=1)
        if common.size
        else np.zeros((0, len(top.ids)))
    )
    return common, X, "state samples on t0 + k h (no common transmission instants: TDMA?)"


def _coordination(run: Run, opts: AnalysisOptions, t0: float) -> dict[str, Any]:
    chi = run.chi()
    tops = run.topologies()
    out: dict[str, Any] = {
        "source": "chi_i(t_k^-) from the transmissions (the value of the state sample with "
        "update=true); state samples on t0 + k h when there are no common transmission "
        "instants (see versions[].source)",
        "measure": "e_k = chi(t_k^-) - mean(chi(t_k^-)); rho_measured = geometric mean of "
        "||e_k+1||/||e_k|| over periods above the noise floor",
        "rho_predicted": None,
        "rho_stored": None,
        "rho_consistent": None,
        "rho_measured": None,
        "rho_measured_lsq": None,
        "contraction_per_period": [],
        "periods": [],
        "flagged_periods": [],
        "within_bound": None,
        "versions": [],
    }
    if not tops or not chi:
        out["note"] = "no topology or no transmissions: coordination not analysed"
        return out
    t_end_ns = max(int(c.t_ns.max()) for c in chi.values() if c.t_ns.size)
    stored_meta = None if run.gains is None else run.gains.get("rho")
    # the bound at the end of the previous segment: (instant ns, value, version)
    carried: tuple[int, float, int] | None = None
    for n_seg, (top, a_ns, b_ns) in enumerate(_segments(tops, t_end_ns)):
        ver: dict[str, Any] = {
            "version": top.version,
            "t_effective": top.t_effective,
            "edges": ",".join(
                f"{j}->{i}" for j, i in sorted(top.edges, key=lambda e: (e[1], e[0]))
            ),
            "h": top.h,
            "Kc": list(top.Kc),
            "rho_stored": top.rho,
        }
        try:
            graph = Digraph(top.ids, frozenset(top.edges))
            rho = coordination_rho(graph, list(top.Kc), top.h)
            B = mx.disagreement_map(graph, list(top.Kc), top.h)
        except CpfError as exc:
            ver["error"] = str(exc)
            out["versions"].append(ver)
            continue
        ver["rho_predicted"] = rho
        stored = top.rho if top.rho is not None else (stored_meta if n_seg == 0 else None)
        ver["rho_consistent"] = None if stored is None else abs(rho - stored) <= opts.rho_tol
        members = [chi[i] for i in top.ids if i in chi]
        if len(members) != len(top.ids):
            ver["note"] = "some vehicles have no transmissions in the trace"
            out["versions"].append(ver)
            continue
        common, X, source = _instants(run, top, members, a_ns, b_ns, t0)
        ver["source"] = source
        t = common * 1e-9
        k = np.rint((t - t0) / top.h).astype(np.int64)
        horizon = int(k[-1] - k[0]) if k.size else 0
        C = mx.transient_constant(B, rho, max(horizon, 1))
        anchor = None
        if carried is not None and common.size and int(common[0]) == carried[0]:
            anchor = carried[1]
            ver["bound_from"] = (
                f"the bound of version {carried[2]} at the switch t = {common[0] * 1e-9:g} s "
                "(the error is not new at a switch)"
            )
        else:
            ver["bound_from"] = "the measured ||e|| at the segment's first instant"
        con = mx.contraction(t, k, X, rho, C, noise_rel=opts.noise_rel,
                             rel_tol=opts.bound_rel_tol, anchor=anchor)
        carried = (
            (int(common[-1]), float(con.bound[-1] - con.floor), top.version)
            if common.size else None
        )
        periods = []
        flagged_set = set(con.flagged.tolist())
        for m in range(k.size):
            periods.append(
                {
                    "k": int(k[m]),
                    "t": float(t[m]),
                    "error_norm": float(con.norms[m]),
                    "bound": float(con.bound[m]),
                    "contraction": None if m == 0 else _r(float(con.ratio[m - 1])),
                    "exceeds_bound": m in flagged_set,
                }
            )
        flagged = [periods[m] for m in con.flagged.tolist()]
        ver.update(
            {
                "C": C,
                "noise_floor": con.floor,
                "instants": int(k.size),
                "rho_measured": con.rho_measured,
                "rho_measured_lsq": con.rho_lsq,
                "contraction_per_period": [_r(float(x)) for x in con.ratio],
                "flagged_periods": flagged,
                "within_bound": not flagged,
                "periods": periods,
            }
        )
        out["versions"].append(ver)
    first = next((v for v in out["versions"] if "rho_predicted" in v), None)
    if first is not None:
        out["rho_predicted"] = first["rho_predicted"]
        out["rho_stored"] = first["rho_stored"] if first["rho_stored"] is not None else stored_meta
        out["rho_consistent"] = first["rho_consistent"]
        out["rho_measured"] = first.get("rho_measured")
        out["rho_measured_lsq"] = first.get("rho_measured_lsq")
        out["C"] = first.get("C")
        out["noise_floor"] = first.get("noise_floor")
    for v in out["versions"]:
        out["contraction_per_period"].extend(v.get("contraction_per_period", []))
        for p in v.get("periods", []):
            if out["periods"] and out["periods"][-1]["t"] == p["t"]:
                out["periods"][-1] = p  # a switch instant: keep it as the next segment's start
            else:
                out["periods"].append(p)
        for p in v.get("flagged_periods", []):
            if out["flagged_periods"] and out["flagged_periods"][-1]["t"] == p["t"]:
                out["flagged_periods"][-1] = p  # a switch instant, as for periods
            else:
                out["flagged_periods"].append(p)
    checked = [v for v in out["versions"] if "within_bound" in v]
    out["within_bound"] = all(v["within_bound"] for v in checked) if checked else None
    return out


def _explain(run: Run, flagged: list[dict[str, Any]], h: float,
             timing: Mapping[str, Any] | None) -> list[str]:
    """Why the flagged periods exceed the bound, from the trace: adds ``causes`` (a list of
    sentences) to each flagged period and returns the causes found over all of them.

    The bound assumes the paper's network: chi_j(t_k) delivered at t_k and applied at
    once.  What breaks that in the period (t_k - h, t_k] is looked for: deliveries the
    receivers applied late (their ``late`` counters), deliveries with a delay, losses,
    and, in realtime runs, the jitter of the transmission instants.
    """
    if not flagged:
        return []
    net = run.net()
    late = run.late_counters() if run.mode in ("realtime", None) else {}
    wall = _wall_offsets(run) if timing else {}
    found: dict[str, float] = {}
    for p in flagged:
        a, b = p["t"] - h, p["t"]
        causes = []
        n_late = 0
        for t_ns, cnt in late.values():
            if cnt.size:
                lo = np.searchsorted(t_ns, round(a * 1e9), "right")
                hi = np.searchsorted(t_ns, round(b * 1e9), "right")
                before = int(cnt[lo - 1]) if lo > 0 else 0
                n_late += int(cnt[hi - 1]) - before if hi > 0 else 0
        if n_late > 0:
            causes.append(f"{n_late} late deliveries (applied after the receiver's update "
                          "instant)")
            found["late"] = found.get("late", 0) + n_late
        if len(net):
            sel = (net.t_send > a - 1e-9) & (net.t_send <= b + 1e-9)
            delayed = sel & net.delivered & (net.delay > 0)
            lost = sel & ~net.delivered
            if delayed.any():
                dmax = float(np.nanmax(net.delay[delayed]))
                causes.append(f"{int(delayed.sum())} delayed deliveries (up to {dmax:.3g} s)")
                found["delay"] = max(found.get("delay", 0.0), dmax)
            if lost.any():
                causes.append(f"{int(lost.sum())} lost transmissions")
                found["lost"] = found.get("lost", 0) + int(lost.sum())
        off = []
        for t_ns, r in wall.values():  # the transmissions that start the period
            j = int(np.searchsorted(t_ns, round(a * 1e9)))
            if j < t_ns.size and t_ns[j] == round(a * 1e9):
                off.append(abs(float(r[j])))
        if off and max(off) > 0:
            causes.append(f"realtime timing jitter: the transmissions at t = {a:g} s were off "
                          f"the wall-clock schedule by up to {max(off):.3g} s of simulated time")
            found["jitter"] = max(found.get("jitter", 0.0), max(off))
        p["causes"] = causes
    out = []
    if "late" in found:
        out.append(f"{int(found['late'])} late deliveries")
    if "delay" in found:
        out.append(f"delayed deliveries (up to {found['delay']:.3g} s)")
    if "lost" in found:
        out.append(f"{int(found['lost'])} lost transmissions")
    if "jitter" in found:
        out.append("realtime timing jitter (transmissions off the wall-clock schedule by up "
                   f"to {found['jitter']:.3g} s of simulated time)")
    return out


def _wall_offsets(run: Run) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Per vehicle: (send instants ns, how late (+) or early (-) each transmission was
    published against the least-squares wall schedule, in simulated s) of a realtime run."""
    out = {}
    for vid, c in run.chi().items():
        if c.t_ns.size < 3:
            continue
        sim = (c.t_ns - c.t_ns[0]) * 1e-9
        wall = (c.pub_ns - c.pub_ns[0]) * 1e-9
        A = np.stack([np.ones(sim.size), sim], axis=1)
        coef, *_ = np.linalg.lstsq(A, wall, rcond=None)
        if coef[1] <= 0:
            continue
        out[vid] = (c.t_ns, (wall - A @ coef) / coef[1])
    return out


def _network(run: Run) -> dict[str, Any]:
    net = run.net()
    chi = run.chi()
    edges: dict[str, Any] = {}
    tops = run.topologies()
    known = sorted({e for top in tops for e in top.edges}, key=lambda e: (e[1], e[0]))
    pairs = {(int(j), int(i)) for j, i in zip(net.src.tolist(), net.dst.tolist(), strict=True)}
    all_edges = sorted(set(known) | pairs, key=lambda e: (e[1], e[0]))
    key = net.src * 1_000_003 + net.dst if len(net) else np.zeros(0, dtype=np.int64)
    order = np.argsort(key, kind="stable")
    sk = key[order]
    t_eff = np.array([round(t.t_effective * 1e9) for t in tops], dtype=np.int64)
    has_edge = {e: np.array([e in set(t.edges) for t in tops], dtype=bool) for e in all_edges}
    tot_sent = tot_del = tot_dup = 0
    tot_drop: dict[str, int] = {}
    for j, i in all_edges:
        kk = j * 1_000_003 + i
        lo, hi = np.searchsorted(sk, kk, "left"), np.searchsorted(sk, kk, "right")
        sel = order[lo:hi]
        dl = net.delivered[sel]
        t_del = net.t_deliver[sel][dl]
        t_snd = net.t_send[sel][dl]
        rx = chi.get(i)
        samples = rx.t_ns if rx is not None else np.zeros(0, dtype=np.int64)
        if tops:
            # only while the edge exists, in the version that governs the period ending at
            # the sample instant t (the sample is the left limit t^-)
            ver = np.clip(np.searchsorted(t_eff, samples, side="left") - 1, 0, len(tops) - 1)
            samples = samples[has_edge[(j, i)][ver]] if (j, i) in has_edge else samples[:0]
        aoi = mx.age_of_information(
            samples, np.rint(t_del * 1e9).astype(np.int64), np.rint(t_snd * 1e9).astype(np.int64)
        )
        st = mx.edge_stats(net.tx_seq[sel], dl, net.reason[sel].tolist(), net.delay[sel], aoi)
        edges[f"{j}->{i}"] = st.to_json()
        tot_sent += st.sent
        tot_del += st.delivered
        tot_dup += st.duplicates
        for r, c in st.dropped.items():
            tot_drop[r] = tot_drop.get(r, 0) + c
    return {
        "edges": edges,
        "totals": {
            "sent": tot_sent,
            "delivered": tot_del,
            "duplicates": tot_dup,
            "dropped": dict(sorted(tot_drop.items())),
            "dropped_total": sum(tot_drop.values()),
            "delivery_ratio": None if tot_sent == 0 else tot_del / tot_sent,
        },
        "aoi": "t - t_send of the freshest chi_j delivered to i strictly before t, sampled "
        "at i's update instants t_k (left limit) while the edge is in the topology, s",
    }


def _timing(run: Run) -> dict[str, Any] | None:
    mode = run.mode
    if mode not in ("realtime", None):
        return None
    chi = run.chi()
    if not chi:
        return None
    if mode is None and all(np.array_equal(c.t_ns, c.pub_ns) for c in chi.values()):
        return None
    jit = {v: mx.transmission_jitter(c.t_ns, c.pub_ns) for v, c in chi.items()}
    vehicles = {str(v): j.to_json() for v, j in jit.items()}
    stds = [j.std for j in jit.values() if j.std is not None]
    return {
        "mode": mode or "unknown (metadata missing)",
        "vehicles": vehicles,
        "jitter_std_max": max(stds) if stds else None,
        "model": "wall publish time = offset + t_send / speed (least squares per vehicle); "
        "jitter = residual, wall s",
    }


def _formation(run: Run, opts: AnalysisOptions, t0: float, t_last: float) -> dict[str, Any]:
    states = run.states()
    ids = sorted(states)
    if not ids:
        return {"events": []}
    common, idx = mx.common_instants([states[i].t_ns for i in ids])
    t = common * 1e-9
    xi = np.stack([states[i].xi[k] for i, k in zip(ids, idx, strict=True)], axis=1)
    phi = np.stack([states[i].phi[k] for i, k in zip(ids, idx, strict=True)], axis=1)
    events: list[dict[str, Any]] = [{"kind": "start", "t": t0}]
    for c in run.formation_changes():
        events.append({"kind": "formation", "t": c["t"], "duration": c["duration"]})
    if not run.formation_changes() and phi.size:
        # schedule unknown (no metadata): detect the instants where phi starts to move
        moving = np.any(np.abs(np.diff(phi, axis=0)) > 0, axis=1)
        starts = np.flatnonzero(moving & ~np.concatenate([[False], moving[:-1]]))
        for s in starts.tolist():
            events.append(
                {"kind": "formation", "t": float(t[s]), "duration": None, "detected": True}
            )
    for top in run.topologies()[1:]:
        events.append({"kind": "topology", "t": top.t_effective, "version": top.version})
    events.sort(key=lambda e: e["t"])
    for n, ev in enumerate(events):
        t_stop = events[n + 1]["t"] if n + 1 < len(events) else t_last + 1e-9
        win = (t >= ev["t"]) & (t < t_stop)
        if not win.any():
            ev["settling_time"] = None
            continue
        target = phi[np.flatnonzero(win)[-1]]
        err = mx.formation_error(xi, target)
        before = np.flatnonzero(t <= ev["t"])
        step = float(err[before[-1]]) if before.size else float(err[np.flatnonzero(win)[0]])
        tol = max(opts.settle_abs, opts.settle_rel * step)
        ev["tolerance"] = tol
        ev["error_at_event"] = step
        ev["settling_time"] = mx.settling_time(t, err, ev["t"], t_stop, tol)
        ev["error_final"] = float(err[np.flatnonzero(win)[-1]])
    return {
        "events": events,
        "definition": "formation error = max_i |(xi_i - mean xi) - (phi*_i - mean phi*)|, phi* "
        "the offsets reached at the end of the window; settling time = time after the event "
        "from which it stays within max(settle_abs, settle_rel * error at the event)",
    }


def _missing(run: Run, t_end_expected: float | None) -> list[Damage]:
    """Run-level checks: data cut short, end-of-run status, sequence gaps."""
    found: list[Damage] = []
    states = run.states()
    if t_end_expected is not None and states:
        t_last = max(float(s.t[-1]) for s in states.values() if s.t_ns.size)
        tspec = run.time_spec() or {}
        if t_last < t_end_expected - tspec.get("telemetry_period", 0.0) - 1e-9:
            found.append(
                Damage(
                    DamageKind.INCOMPLETE_RUN,
                    f"state data end at t = {t_last:g} s but the run was to end at "
                    f"t = {t_end_expected:g} s: the last {t_end_expected - t_last:g} s are "
                    "missing",
                    t_start=t_last,
                    t_end=t_end_expected,
                )
            )
    # a fleet run, or unknown (the metadata a logger writes at finish is missing)
    fleet_run = run.mode in ("lockstep", "realtime", None) or bool(run.status_topics)
    if not fleet_run:
        return found
    ended = [s for s in run.status() if s.get("state") == "ended"]
    if not ended and run.stopped_by_down:
        return found  # cpf down ends a cpf up fleet without an end-of-run status
    if not ended:
        found.append(
            Damage(
                DamageKind.INCOMPLETE_RUN,
                "no end-of-run status (net/status 'ended'): the run did not finish or the "
                "logger stopped first",
            )
        )
        return found
    expected = ended[-1].get("expected")
    if not isinstance(expected, dict):
        return found
    chi = run.chi()
    state_seq = None
    net_keys = set(run.by_kind.get(Kind.NET_EVENT, []))
    for key, last in sorted(expected.items()):
        if not isinstance(last, int):
            continue
        have: np.ndarray | None = None
        if key in net_keys:
            have = run.net().seq
        for vid, topic in run.chi_topics.items():
            if topic == key:
                have = chi[vid].seq
        for vid, topic in run.state_topics.items():
            if topic == key:
                if state_seq is None:
                    state_seq = run.states(("seq",))
                have = state_seq[vid].extra["seq"] if vid in state_seq else np.zeros(0, int)
        if have is None:
            continue
        got = int(np.unique(have).size)
        first = int(have.min()) if have.size else 0
        want = last - first + 1 if have.size else last + 1
        if got < want:
            found.append(
                Damage(
                    DamageKind.MISSING_MESSAGES,
                    f"{key}: {want - got} message(s) missing (have {got}, sequence "
                    f"{first}..{last} announced by the end-of-run status)",
                    messages=want - got,
                )
            )
    return found


def analyze(run: Run, options: AnalysisOptions | None = None) -> dict[str, Any]:
    """The summary of ``run`` (see the module docstring for the keys)."""
    opts = options or AnalysisOptions()
    states = run.states()
    chi = run.chi()
    tspec = run.time_spec()
    m = run.raw.messages
    t_first = float(m.log_ns.min()) * 1e-9 if len(m) else 0.0
    t_last = float(m.log_ns.max()) * 1e-9 if len(m) else 0.0
    t0 = tspec["t0"] if tspec else t_first
    # a cpf up fleet runs until cpf down, not to the scenario's end
    t_end_expected = tspec["t0"] + tspec["duration"] if tspec and not run.forever else None
    span_end = t_end_expected if t_end_expected is not None else t_last
    settle_t = opts.settle_t if opts.settle_t is not None else t0 + 2.0 / 3.0 * (span_end - t0)
    run_damage = _missing(run, t_end_expected)

    vehicles: dict[str, Any] = {}
    for vid in run.vehicle_ids:
        s = states.get(vid)
        c = chi.get(vid)
        entry: dict[str, Any] = {
            "samples": 0 if s is None else int(s.t_ns.size),
            "transmissions": 0 if c is None else int(c.t_ns.size),
        }
        if s is not None and s.t_ns.size:
            entry.update(mx.path_following(s.t, s.pf_error, settle_t))
            entry.update(
                {
                    "t_final": float(s.t[-1]),
                    "xi_final": float(s.xi[-1]),
                    "chi_final": float(s.chi[-1]),
                    "phi_final": float(s.phi[-1]),
                }
            )
        vehicles[str(vid)] = entry

    along: dict[str, Any] = {}
    for i, j in mx.along_path_pairs([v for v in run.vehicle_ids if v in states]):
        common, (ki, kj) = mx.common_instants([states[i].t_ns, states[j].t_ns])
        si, sj = states[i], states[j]
        along[f"{i}-{j}"] = mx.along_path(
            common * 1e-9, si.xi[ki], sj.xi[kj], si.phi[ki], sj.phi[kj], settle_t
        )

    coordination = _coordination(run, opts, t0)
    network = _network(run)
    timing = _timing(run)
    formation = _formation(run, opts, t0, t_last)
    faults = run_faults(run)  # before the damage is gathered: it may decode more topics
    meta = run.run_meta or {}
    damage: list[Damage] = []
    for d in [*run.damage, *run_damage]:  # decoding a table twice may report twice
        if d not in damage:
            damage.append(d)
    summary: dict[str, Any] = {
        "schema": SCHEMA,
        "run": {
            "fleet": run.fleet,
            "mode": run.mode,
            "seed": _seed(meta.get("seed")),
            "vehicles": list(run.vehicle_ids),
            "t_first": t_first,
            "t_last": t_last,
            "t_end_expected": t_end_expected,
            "until_stopped": run.forever,
            "settle_t": settle_t,
            "gains_mode": None if run.gains is None else run.gains.get("mode"),
        },
        "vehicles": vehicles,
        "along_path": along,
        "formation": formation,
        "coordination": coordination,
        "network": network,
        "timing": timing,
        "faults": faults,
        "file": {
            "path": str(run.raw.path),
            "size": run.raw.size,
            "complete": run.raw.complete,
            "chunks": run.raw.chunks,
            "messages": run.message_counts(),
            "metadata": sorted(run.raw.metadata),
            "attachments": sorted(run.raw.attachments),
            "damage": [d.to_json() for d in damage],
        },
        "warnings": [d.detail for d in damage],
    }
    acoustic = acoustic_summary(run)
    if acoustic is not None:
        summary["acoustic"] = acoustic
    if coordination.get("within_bound") is False:
        n = len(coordination["flagged_periods"])
        h = tspec["h"] if tspec else (run.topologies()[0].h if run.topologies() else 1.0)
        causes = _explain(run, coordination["flagged_periods"], h, timing)
        coordination["causes"] = causes
        why = (
            "; in those periods the trace shows " + ", ".join(causes)
            if causes
            else "; the trace shows no late or delayed delivery, loss or timing jitter in "
            "those periods"
        )
        summary["warnings"].append(
            f"theory in the loop: {n} period(s) exceed the bound C rho^k ||e_0|| predicted "
            f"from the run's gains and graph for the paper's ideal network{why}"
        )
    if coordination.get("rho_consistent") is False:
        summary["warnings"].append(
            f"rho recomputed from the gains ({coordination['rho_predicted']:.9g}) differs from "
            f"the stored rho ({coordination['rho_stored']})"
        )
    return summary


# --------------------------------------------------------------------------- text
def _fmt(x: Any, spec: str = ".4g") -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        return format(x, spec)
    return str(x)


def render_text(s: Mapping[str, Any], *, max_rows: int = 12) -> str:
    """A readable summary of :func:`analyze`'s output."""
    r = s["run"]
    out: list[str] = []
    out.append(
        f"run {r['fleet']}  mode {r['mode'] or 'unknown'}  seed "
        f"{'-' if r['seed'] is None else r['seed']}  "
        f"{len(r['vehicles'])} vehicles  t = {_fmt(r['t_first'], 'g')}..{_fmt(r['t_last'], 'g')} s"
        + ("" if r["t_end_expected"] is None else f" (run end {r['t_end_expected']:g} s)")
        + (" (cpf up: ran until cpf down)" if r.get("until_stopped") else "")
    )
    f = s["file"]
    out.append(
        f"file {f['path']}: {f['size']} bytes, {f['messages']['total']} messages, "
        f"{'complete' if f['complete'] else 'INCOMPLETE'}"
    )
    out.append("")
    out.append(f"path following (after t = {r['settle_t']:g} s):")
    veh = list(s["vehicles"].items())
    for vid, v in veh[:max_rows]:
        if v.get("virtual"):
            out.append(f"  vehicle {vid}: virtual leader, xi_final = {_fmt(v.get('xi_final'))}")
            continue
        out.append(
            f"  vehicle {vid}: pf_error final {_fmt(v.get('pf_error_final'), '.3e')} m, "
            f"max after settle {_fmt(v.get('pf_error_max_after_settle'), '.3e')} m, "
            f"max {_fmt(v.get('pf_error_max'), '.3g')} m"
        )
    if len(veh) > max_rows:
        out.append(f"  ... {len(veh) - max_rows} more vehicles (see --json)")
    out.append("along-path distances (final vs desired):")
    ap = list(s["along_path"].items())
    for pair, a in ap[:max_rows]:
        i, j = pair.split("-")
        out.append(
            f"  xi_{i} - xi_{j} = {_fmt(a['final'], '+.4f')}  (desired "
            f"{_fmt(a['desired_final'], '+.4f')}, max error after settle "
            f"{_fmt(a['error_max_after_settle'], '.2e')})"
        )
    if len(ap) > max_rows:
        out.append(f"  ... {len(ap) - max_rows} more pairs")
    ev = s["formation"]["events"]
    if ev:
        out.append("formation settling:")
        for e in ev:
            st = e.get("settling_time")
            out.append(
                f"  {e['kind']:9s} at t = {e['t']:g} s: "
                + ("not settled" if st is None else f"settled after {st:g} s")
                + (f" (tol {e['tolerance']:.3g})" if "tolerance" in e else "")
            )
    c = s["coordination"]
    out.append("coordination:")
    out.append(
        f"  rho predicted {_fmt(c['rho_predicted'], '.6f')} (stored {_fmt(c['rho_stored'], '.6f')})"
        f", measured {_fmt(c['rho_measured'], '.6f')} (lsq {_fmt(c['rho_measured_lsq'], '.6f')})"
    )
    for v in c["versions"][1:] if len(c["versions"]) > 1 else []:
        out.append(
            f"  topology v{v['version']} from t = {v['t_effective']:g} s: rho predicted "
            f"{_fmt(v.get('rho_predicted'), '.6f')}, measured {_fmt(v.get('rho_measured'), '.6f')}"
        )
    if c["within_bound"] is True:
        out.append(
            f"  theory in the loop: all {len(c['periods'])} update instants within "
            f"C rho^k ||e_0|| (C = {_fmt(c.get('C'), '.4g')})"
        )
    elif c["within_bound"] is False:
        out.append(
            f"  THEORY IN THE LOOP: {len(c['flagged_periods'])} update instant(s) exceed "
            "the bound C rho^k ||e_0||:"
        )
        for p in c["flagged_periods"][:max_rows]:
            why = p.get("causes")
            out.append(
                f"    k = {p['k']} (t = {p['t']:g} s): ||e|| = {p['error_norm']:.3e} > "
                f"bound {p['bound']:.3e}" + (f": {'; '.join(why)}" if why else "")
            )
        if len(c["flagged_periods"]) > max_rows:
            out.append(f"    ... {len(c['flagged_periods']) - max_rows} more (see --json)")
    n = s["network"]
    tot = n["totals"]
    out.append(
        f"network: {tot['sent']} sent, {tot['delivered']} delivered, "
        f"{tot['dropped_total']} dropped {tot['dropped'] or ''}".rstrip()
    )
    eds = list(n["edges"].items())
    for e, st in eds[:max_rows]:
        out.append(
            f"  {e}: sent {st['sent']}, delivered {st['delivered']}, dropped "
            f"{st['dropped_total']}, delay p50/p99 {_fmt(st['delay_p50'], '.3g')}/"
            f"{_fmt(st['delay_p99'], '.3g')} s, AoI p50/max {_fmt(st['aoi_p50'], '.3g')}/"
            f"{_fmt(st['aoi_max'], '.3g')} s"
        )
    if len(eds) > max_rows:
        out.append(f"  ... {len(eds) - max_rows} more edges")
    out.extend(render_acoustic(s.get("acoustic"), max_rows=max_rows))
    tm = s.get("timing")
    if tm:
        out.append(f"timing ({tm['mode']}): max jitter std {_fmt(tm['jitter_std_max'], '.3e')} s")
    if "faults" in s:  # absent from summaries written before the section existed
        out.extend(render_faults(s["faults"], max_rows=max_rows))
    if s["warnings"]:
        out.append("")
        out.append("warnings:")
        for w in s["warnings"]:
            out.append(f"  - {w}")
    return "\n".join(out)


# --------------------------------------------------------------------------- compare
def flatten(obj: Any, prefix: str = "") -> dict[str, float]:
    """Numeric leaves of a summary, keyed by dotted path (lists and text are skipped)."""
    out: dict[str, float] = {}
    if isinstance(obj, Mapping):
        for k, v in obj.items():
            if k in ("file", "periods", "versions", "flagged_periods", "warnings"):
                continue
            out.update(flatten(v, f"{prefix}{k}."))
    elif isinstance(obj, bool):
        out[prefix[:-1]] = float(obj)
    elif isinstance(obj, int | float) and not isinstance(obj, bool):
        out[prefix[:-1]] = float(obj)
    return out


def compare(a: Mapping[str, Any], b: Mapping[str, Any]) -> dict[str, Any]:
    """Metrics of two summaries side by side with ``diff = b - a`` (None where absent)."""
    fa, fb = flatten(a), flatten(b)
    rows: dict[str, Any] = {}
    for key in sorted(set(fa) | set(fb)):
        x, y = fa.get(key), fb.get(key)
        d = None if x is None or y is None else y - x
        rel = None if d is None or x is None or x == 0 else d / abs(x)
        rows[key] = {"a": x, "b": y, "diff": d, "rel_diff": rel}
    return {
        "a": a["file"]["path"],
        "b": b["file"]["path"],
        "metrics": rows,
    }


def render_compare(c: Mapping[str, Any], *, only_changed: bool = False) -> str:
    lines = [f"a: {c['a']}", f"b: {c['b']}", ""]
    w = max((len(k) for k in c["metrics"]), default=10)
    lines.append(f"{'metric':{w}s}  {'a':>14s}  {'b':>14s}  {'b - a':>12s}")
    for k, r in c["metrics"].items():
        if only_changed and r["diff"] == 0:
            continue
        lines.append(
            f"{k:{w}s}  {_fmt(r['a'], '14.6g'):>14s}  {_fmt(r['b'], '14.6g'):>14s}  "
            f"{_fmt(r['diff'], '+12.4g'):>12s}"
        )
    return "\n".join(lines)
