"""PNG figures of a run, as in the paper (Almeida, Silvestre, Pascoal, Sec. VII).

* ``fig2_trajectories.png``: vehicle trajectories in the plane (x east, y north, m) over
  the desired paths (dashed), with the positions marked every ``mark_every`` s;
* ``fig3_path_following_errors.png``: ``||p - p_d(gamma)||`` (m) against t (s), linear
  and log scale;
* ``fig4_along_path.png``: ``xi_i - xi_j`` against t with the desired ``phi_i - phi_j``;
* ``coordination_error.png``: ``||e_k||`` at the update instants on a log scale, with the
  theory bound ``C rho^k ||e_0||`` and ``rho^k ||e_0||``; flagged periods in red;
* ``network_timeline.png``: per edge, deliveries, drops (by reason) and delays against
  t, with topology and formation changes as vertical lines;
* ``acoustic_snr_range.png`` (acoustic networks): SNR and loss against range
  (:func:`cpf.analysis.acoustic.acoustic_plot`).

matplotlib is imported inside :func:`make_plots` with the Agg backend (no display).
Every PNG carries ``Title`` and ``Description`` text chunks (the figure's key numbers)
so a test can read a figure back and check what it shows.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from cpf.analysis.acoustic import acoustic_plot
from cpf.analysis.metrics import along_path_pairs, common_instants
from cpf.analysis.run import Run

MAX_LEGEND = 10
MAX_LINES = 200


def desired_paths(run: Run) -> dict[int, np.ndarray]:
    """Desired path of each vehicle as an (N, 2) array of (x, y), m (needs the scenario)."""
    text = run.scenario_text
    if text is None:
        return {}
    from cpf.errors import CpfError
    from cpf.fleet import build_path
    from cpf.scenario import parse_scenario

    try:
        scn = parse_scenario(text)
    except CpfError:
        return {}
    out: dict[int, np.ndarray] = {}
    for v in scn.vehicles:
        if v.path is None:
            continue
        try:
            path, _rep = build_path(scn.path(v.path))
        except CpfError:
            continue
        g = np.linspace(path.gamma_start, path.gamma_end, 400)
        out[v.id] = np.array([path.eval(float(x))[:2] for x in g])
    return out


def _event_lines(ax: Any, summary: Mapping[str, Any]) -> None:
    for ev in summary["formation"]["events"]:
        if ev["kind"] == "start":
            continue
        style = "--" if ev["kind"] == "formation" else ":"
        ax.axvline(ev["t"], color="0.5", linestyle=style, linewidth=0.8)


def make_plots(
    run: Run, summary: Mapping[str, Any], outdir: str | Path, *, mark_every: float = 50.0
) -> list[Path]:
    """Write the figures of ``run`` into ``outdir`` (created); returns their paths."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    states = run.states(("x", "y"))
    ids = sorted(states)
    fleet = summary["run"]["fleet"]
    coord = summary["coordination"]

    def save(fig: Any, name: str, title: str, description: str) -> None:
        p = out / name
        fig.savefig(
            p,
            dpi=100,
            metadata={"Title": title, "Description": description, "Software": "cpf analyze"},
        )
        plt.close(fig)
        written.append(p)

    # ---- Fig. 2: trajectories in the plane
    fig, ax = plt.subplots(figsize=(7, 6))
    desired = desired_paths(run)
    for xy in desired.values():
        ax.plot(xy[:, 0], xy[:, 1], "--", color="0.7", linewidth=0.8)
    n_drawn = 0
    for vid in ids[:MAX_LINES]:
        s = states[vid]
        x, y = s.extra["x"], s.extra["y"]
        if not np.isfinite(x).any():
            continue
        (line,) = ax.plot(x, y, linewidth=1.2, label=f"vehicle {vid}")
        t = s.t
        marks = np.flatnonzero(np.isclose(np.mod(t - t[0], mark_every), 0.0, atol=1e-6))
        ax.plot(x[marks], y[marks], "o", color=line.get_color(), markersize=3)
        n_drawn += 1
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(f"{fleet}: trajectories (Fig. 2)")
    if 0 < n_drawn <= MAX_LEGEND:
        ax.legend(fontsize=8)
    save(
        fig,
        "fig2_trajectories.png",
        "trajectories",
        f"vehicles={n_drawn} desired_paths={len(desired)}",
    )

    # ---- Fig. 3: path-following errors
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    n_real = 0
    for vid in ids[:MAX_LINES]:
        s = states[vid]
        if not np.isfinite(s.pf_error).any():
            continue
        a1.plot(s.t, s.pf_error, linewidth=1.0, label=f"vehicle {vid}")
        a2.semilogy(s.t, np.maximum(s.pf_error, 1e-12), linewidth=1.0)
        n_real += 1
    for a in (a1, a2):
        _event_lines(a, summary)
    a1.set_ylabel("||p - p_d|| (m)")
    a2.set_ylabel("||p - p_d|| (m, log)")
    a2.set_xlabel("t (s)")
    a1.set_title(f"{fleet}: path-following errors (Fig. 3)")
    if 0 < n_real <= MAX_LEGEND:
        a1.legend(fontsize=8)
    finals = {k: v.get("pf_error_final") for k, v in summary["vehicles"].items()}
    save(
        fig,
        "fig3_path_following_errors.png",
        "path-following errors",
        f"vehicles={n_real} pf_error_final={finals}",
    )

    # ---- Fig. 4: along-path distances
    fig, ax = plt.subplots(figsize=(7, 4.5))
    pairs = along_path_pairs(ids)
    for i, j in pairs[:MAX_LINES]:
        common, (ki, kj) = common_instants([states[i].t_ns, states[j].t_ns])
        t = common * 1e-9
        (line,) = ax.plot(
            t, states[i].xi[ki] - states[j].xi[kj], linewidth=1.2, label=f"xi_{i} - xi_{j}"
        )
        ax.plot(
            t, states[i].phi[ki] - states[j].phi[kj], "--", color=line.get_color(), linewidth=0.8
        )
    _event_lines(ax, summary)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("xi_i - xi_j (m)")
    ax.set_title(f"{fleet}: along-path distances (Fig. 4; dashed: phi_i - phi_j)")
    if 0 < len(pairs) <= MAX_LEGEND:
        ax.legend(fontsize=8)
    finals_ap = {k: v["final"] for k, v in summary["along_path"].items()}
    save(
        fig, "fig4_along_path.png", "along-path distances", f"pairs={len(pairs)} final={finals_ap}"
    )

    # ---- coordination error against rho^k
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for v in coord["versions"]:
        periods = v.get("periods") or []
        if not periods:
            continue
        t = np.array([p["t"] for p in periods])
        e = np.array([p["error_norm"] for p in periods])
        b = np.array([p["bound"] for p in periods])
        k = np.array([p["k"] for p in periods], dtype=float)
        rho = v.get("rho_predicted") or 0.0
        ax.semilogy(
            t, np.maximum(e, 1e-300), "o-", markersize=4, label=f"||e_k|| (v{v['version']})"
        )
        ax.semilogy(
            t,
            b,
            "-",
            color="0.4",
            linewidth=0.8,
            label=f"C rho^k ||e_0||, rho = {rho:.4g}, C = {v.get('C', 1):.3g}",
        )
        ax.semilogy(
            t, e[0] * np.power(rho, k - k[0]) if e.size else t, ":", color="0.6", linewidth=0.8
        )
        bad = [p for p in periods if p["exceeds_bound"]]
        if bad:
            ax.semilogy(
                [p["t"] for p in bad],
                [p["error_norm"] for p in bad],
                "rs",
                markersize=7,
                fillstyle="none",
                label="exceeds bound",
            )
        ax.axhline(v.get("noise_floor", 0) or 1e-300, color="0.85", linewidth=0.8)
    ax.set_xlabel("t_k (s)")
    ax.set_ylabel("||chi - mean(chi)|| at t_k^-")
    ax.set_title(
        f"{fleet}: coordination error (rho predicted {coord['rho_predicted'] or 0:.4g}, "
        f"measured {coord['rho_measured'] or 0:.4g})"
    )
    ax.legend(fontsize=7)
    save(
        fig,
        "coordination_error.png",
        "coordination error",
        f"rho_predicted={coord['rho_predicted']} rho_measured={coord['rho_measured']} "
        f"flagged={len(coord['flagged_periods'])}",
    )

    # ---- network timeline
    net = run.net()
    edges = list(summary["network"]["edges"])
    fig, (a1, a2) = plt.subplots(
        2, 1, figsize=(8, 6), sharex=True, gridspec_kw={"height_ratios": [2, 1]}
    )
    row = {e: n for n, e in enumerate(edges)}
    if len(net):
        ek = [f"{j}->{i}" for j, i in zip(net.src.tolist(), net.dst.tolist(), strict=True)]
        y = np.array([row.get(e, -1) for e in ek], dtype=float)
        d = net.delivered
        a1.plot(net.t_send[d], y[d], "|", color="tab:green", markersize=4, label="delivered")
        reasons = sorted(
            {
                r or "unknown"
                for r, ok in zip(net.reason.tolist(), d.tolist(), strict=True)
                if not ok
            }
        )
        for r in reasons:
            sel = (~d) & np.array([(x or "unknown") == r for x in net.reason.tolist()])
            a1.plot(net.t_send[sel], y[sel], "x", markersize=5, label=f"dropped: {r}")
        a2.plot(net.t_send[d], net.delay[d], ".", markersize=2, color="tab:blue")
    for a in (a1, a2):
        _event_lines(a, summary)
    if len(edges) <= 30:
        a1.set_yticks(range(len(edges)))
        a1.set_yticklabels(edges, fontsize=7)
    a1.set_ylabel("edge j->i")
    a2.set_ylabel("delay (s)")
    a2.set_xlabel("t (s)")
    tot = summary["network"]["totals"]
    a1.set_title(
        f"{fleet}: network events ({tot['delivered']} delivered, {tot['dropped_total']} "
        "dropped)\ndashed: formation change, dotted: topology change",
        fontsize=10,
    )
    a1.legend(fontsize=7, loc="upper right")
    save(
        fig,
        "network_timeline.png",
        "network events",
        f"edges={len(edges)} sent={tot['sent']} delivered={tot['delivered']} "
        f"dropped={tot['dropped_total']}",
    )
    written += acoustic_plot(run, summary, out)
    return written
