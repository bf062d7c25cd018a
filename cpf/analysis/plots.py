"""Figures of a run, as in the paper (Almeida, Silvestre, Pascoal, Sec. VII), fit to publish.

* ``fig2_trajectories``: vehicle trajectories in the plane (x east, y north, m) over the
  desired paths (dashed), positions marked every ``mark_every`` s; the axes are fitted to
  the trajectories (equal scale, the figure's shape follows the data);
* ``fig3_path_following_errors``: ``||p - p_d(gamma)||`` (m) against t (s), linear and log;
* ``fig4_along_path``: ``xi_i - xi_j`` against t with the desired ``phi_i - phi_j``
  (dashed); with more than :data:`MAX_SERIES` pairs, the formation error
  ``|xi_i - xi_j - (phi_i - phi_j)|`` over all pairs as an envelope;
* ``coordination_error``: ``||e_k||`` at the update instants (log scale) with the theory
  bound ``C rho^k ||e_0||`` (carried over topology switches), ``rho^k ||e_0||`` and the
  noise floor; periods exceeding the bound marked;
* ``network_timeline``: per edge, deliveries and drops (by reason) against t, and the
  delays; with more than :data:`MAX_EDGE_ROWS` edges, the delivery ratio per edge as a
  heat map over time and the delay quantiles;
* ``acoustic_snr_range.png`` (acoustic networks): SNR and loss against range
  (:func:`cpf.analysis.acoustic.acoustic_plot`).

Every formation or topology change is a labelled vertical line.  Up to
:data:`MAX_SERIES` series have a legend inside the axes, up to :data:`MAX_LEGEND` a legend
outside; beyond, lines are coloured by vehicle id with a colour bar (trajectories) or
summarised as envelopes (median, min-max band), so a figure reads the same at 3, 30 or
100 vessels.  Formats: PNG at 300 dpi, PDF or SVG (:class:`FigureFormat`).

matplotlib is imported inside :func:`make_plots` with the Agg backend (no display).
Every file carries ``Title`` and ``Description`` metadata (the figure's key numbers; in a
PDF the description is its ``Subject``) so a test can read a figure back.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cpf.analysis.acoustic import acoustic_plot
from cpf.analysis.metrics import along_path_pairs, common_instants
from cpf.analysis.run import Run

#: Most series drawn with a legend inside the axes.
MAX_SERIES = 6
#: Most series drawn one by one with a legend (outside the axes beyond MAX_SERIES).
MAX_LEGEND = 12
#: Most vehicles drawn one by one as lines (beyond: envelopes; trajectories: all, thin).
MAX_LINES = 200
#: Most edges drawn as rows of deliveries and drops (beyond: a heat map of the ratio).
MAX_EDGE_ROWS = 20
#: PNG resolution, dots per inch.
PNG_DPI = 300
#: Figure width, inches (a full text width of a two-column paper).
WIDTH_IN = 6.5
#: Largest height/width (or width/height) of the data drawn at equal scales in the plane.
MAX_ASPECT = 2.5

STYLE: dict[str, Any] = {
    "font.size": 9,
    "axes.titlesize": 9,
    "axes.labelsize": 9,
    "legend.fontsize": 7.5,
    "xtick.labelsize": 8,
    "ytick.labelsize": 8,
    "axes.grid": True,
    "grid.color": "0.9",
    "grid.linewidth": 0.6,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "lines.linewidth": 1.2,
    "savefig.bbox": "tight",
    "savefig.pad_inches": 0.05,
    "mathtext.fontset": "dejavusans",
}


class FigureFormat(enum.Enum):
    """File format of the figures."""

    PNG = "png"
    PDF = "pdf"
    SVG = "svg"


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
        n = int(min(20000, max(400, (path.gamma_end - path.gamma_start) / 0.5)))
        g = np.linspace(path.gamma_start, path.gamma_end, n)
        out[v.id] = np.array([path.eval(float(x))[:2] for x in g])
    return out


def _metadata(fmt: FigureFormat, title: str, description: str) -> dict[str, str]:
    if fmt is FigureFormat.PNG:
        return {"Title": title, "Description": description, "Software": "cpf analyze"}
    if fmt is FigureFormat.PDF:
        return {"Title": title, "Subject": description, "Creator": "cpf analyze"}
    return {"Title": title, "Description": description, "Creator": "cpf analyze"}


def _event_label(ev: Mapping[str, Any]) -> str:
    if ev["kind"] == "formation":
        return "formation change"
    if ev["kind"] == "topology":
        return f"topology v{ev.get('version', '?')}"
    return str(ev["kind"])


def _events(ax: Any, summary: Mapping[str, Any], *, label: bool = True) -> None:
    """The formation and topology changes as vertical lines, each labelled at the top."""
    import matplotlib.transforms as mtransforms

    trans = mtransforms.blended_transform_factory(ax.transData, ax.transAxes)
    for ev in summary["formation"]["events"]:
        if ev["kind"] == "start":
            continue
        style = "--" if ev["kind"] == "formation" else ":"
        ax.axvline(ev["t"], color="0.45", linestyle=style, linewidth=0.9, zorder=1)
        if label:
            ax.text(ev["t"], 0.98, " " + _event_label(ev), transform=trans, rotation=90,
                    va="top", ha="right", fontsize=6.5, color="0.3", zorder=5,
                    bbox={"facecolor": "white", "edgecolor": "none", "alpha": 0.7,
                          "pad": 0.5})


def _legend(ax: Any, n: int, *, loc: str = "best") -> None:
    """A legend inside the axes for few series, outside on the right for more."""
    if n == 0:
        return
    if n <= MAX_SERIES:
        ax.legend(loc=loc, frameon=True, framealpha=0.85, edgecolor="0.8")
    else:
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False,
                  ncol=1 if n <= 16 else 2, borderaxespad=0.0)


def _colors(n: int) -> list[Any]:
    import matplotlib

    if n <= 10:
        cmap = matplotlib.colormaps["tab10"]
        return [cmap(k) for k in range(n)]
    cmap = matplotlib.colormaps["viridis"]
    return [cmap(k / max(n - 1, 1)) for k in range(n)]


def _on_grid(series: Sequence[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """(t, values rows = instants, columns = series) on the densest series' instants
    (linear interpolation, nan outside each series' own span)."""
    t = max((s[0] for s in series), key=len)
    cols = []
    for ts, v in series:
        ok = np.isfinite(v)
        if ok.sum() < 2:
            cols.append(np.full(t.size, np.nan))
            continue
        c = np.interp(t, ts[ok], v[ok])
        c[(t < ts[ok][0]) | (t > ts[ok][-1])] = np.nan
        cols.append(c)
    return t, np.stack(cols, axis=1)


def _envelope(ax: Any, t: np.ndarray, V: np.ndarray, color: str, what: str) -> None:
    """Median line and min-max band of the columns of ``V`` (nan ignored)."""
    with np.errstate(all="ignore"):
        lo, med, hi = np.nanmin(V, axis=1), np.nanmedian(V, axis=1), np.nanmax(V, axis=1)
    ax.fill_between(t, lo, hi, color=color, alpha=0.25, linewidth=0,
                    label=f"min-max over {V.shape[1]} {what}")
    ax.plot(t, med, color=color, linewidth=1.2, label="median")
    ax.plot(t, hi, color=color, linewidth=0.6, alpha=0.8)


def _fit_limits(xs: Sequence[np.ndarray], ys: Sequence[np.ndarray],
                margin: float = 0.06) -> tuple[tuple[float, float], tuple[float, float]]:
    x = np.concatenate([a[np.isfinite(a)] for a in xs]) if xs else np.zeros(1)
    y = np.concatenate([a[np.isfinite(a)] for a in ys]) if ys else np.zeros(1)
    x0, x1, y0, y1 = float(x.min()), float(x.max()), float(y.min()), float(y.max())
    span = max(x1 - x0, y1 - y0, 1.0)
    dx = max(x1 - x0, 0.05 * span) * (1 + 2 * margin)
    dy = max(y1 - y0, 0.05 * span) * (1 + 2 * margin)
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    return (cx - dx / 2, cx + dx / 2), (cy - dy / 2, cy + dy / 2)


def make_plots(
    run: Run,
    summary: Mapping[str, Any],
    outdir: str | Path,
    *,
    mark_every: float = 50.0,
    fmt: FigureFormat = FigureFormat.PNG,
) -> list[Path]:
    """Write the figures of ``run`` into ``outdir`` (created) as ``fmt``; their paths."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    with plt.rc_context(STYLE):  # type: ignore[arg-type]
        _trajectories(run, summary, out, fmt, written, mark_every)
        _path_following(run, summary, out, fmt, written)
        _along_path(run, summary, out, fmt, written)
        _coordination(summary, out, fmt, written)
        _network(run, summary, out, fmt, written)
        written += acoustic_plot(run, summary, out, fmt)
    return written


def _save(fig: Any, out: Path, name: str, fmt: FigureFormat, written: list[Path],
          title: str, description: str) -> None:
    import matplotlib.pyplot as plt

    p = out / f"{name}.{fmt.value}"
    fig.savefig(p, format=fmt.value, dpi=PNG_DPI if fmt is FigureFormat.PNG else None,
                metadata=_metadata(fmt, title, description))
    plt.close(fig)
    written.append(p)


# --------------------------------------------------------------------------- figures


def _trajectories(run: Run, summary: Mapping[str, Any], out: Path, fmt: FigureFormat,
                  written: list[Path], mark_every: float) -> None:
    import matplotlib.pyplot as plt

    states = run.states(("x", "y"))
    ids = [v for v in sorted(states) if np.isfinite(states[v].extra["x"]).any()]
    fleet = summary["run"]["fleet"]
    desired = desired_paths(run)
    xs = [states[v].extra["x"] for v in ids]
    ys = [states[v].extra["y"] for v in ids]
    (x0, x1), (y0, y1) = _fit_limits(xs, ys)
    aspect = (y1 - y0) / (x1 - x0)
    # equal scales unless the data are far from square (then the plot would be a sliver)
    equal = 1 / MAX_ASPECT <= aspect <= MAX_ASPECT
    height = float(np.clip(WIDTH_IN * aspect, 2.4, 6.5)) if equal else 4.2
    width = WIDTH_IN if not equal or WIDTH_IN * aspect <= 6.5 else max(3.2, 6.5 / aspect)
    fig, ax = plt.subplots(figsize=(width, height))
    for n, xy in enumerate(desired.values()):
        ax.plot(xy[:, 0], xy[:, 1], "--", color="0.6", linewidth=0.7, zorder=1,
                label="desired paths" if n == 0 else None)
    many = len(ids) > MAX_LEGEND
    colors = _colors(len(ids))
    lw = 1.2 if len(ids) <= MAX_LEGEND else 0.8
    for c, vid in zip(colors, ids[:MAX_LINES], strict=False):
        s = states[vid]
        x, y = s.extra["x"], s.extra["y"]
        ax.plot(x, y, color=c, linewidth=lw, label=None if many else f"vehicle {vid}")
        marks = np.flatnonzero(np.isclose(np.mod(s.t - s.t[0], mark_every), 0.0, atol=1e-6))
        ax.plot(x[marks], y[marks], "o", color=c, markersize=2.5 if many else 3.5,
                label=None)
        ax.plot(x[:1], y[:1], "s", color=c, markersize=3 if many else 4)
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    if equal:
        ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel(r"$x$ (m, east)")
    ax.set_ylabel(r"$y$ (m, north)")
    ax.set_title(f"{fleet}: trajectories (squares: start; dots every {mark_every:g} s)"
                 + ("" if equal else "\nx and y at different scales"))
    if many and ids:
        import matplotlib as mpl

        sm = mpl.cm.ScalarMappable(cmap="viridis",
                                   norm=mpl.colors.Normalize(min(ids), max(ids)))
        fig.colorbar(sm, ax=ax, label="vehicle id", fraction=0.04, pad=0.02)
        if desired:
            ax.set_title(ax.get_title() + "; dashed: desired paths")
    else:
        _legend(ax, len(ids) + (1 if desired else 0))
    _save(fig, out, "fig2_trajectories", fmt, written, "trajectories",
          f"vehicles={len(ids)} desired_paths={len(desired)}")


def _path_following(run: Run, summary: Mapping[str, Any], out: Path, fmt: FigureFormat,
                    written: list[Path]) -> None:
    import matplotlib.pyplot as plt

    states = run.states()
    fleet = summary["run"]["fleet"]
    ids = [v for v in sorted(states) if np.isfinite(states[v].pf_error).any()]
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(WIDTH_IN, 4.6), sharex=True)
    layout = "lines" if len(ids) <= MAX_LEGEND else "envelope"
    if len(ids) <= MAX_LEGEND:
        for c, vid in zip(_colors(len(ids)), ids, strict=True):
            s = states[vid]
            a1.plot(s.t, s.pf_error, color=c, label=f"vehicle {vid}")
            a2.semilogy(s.t, np.maximum(s.pf_error, 1e-12), color=c, linewidth=0.9)
        _legend(a1, len(ids), loc="upper right")
    elif ids:
        t, V = _on_grid([(states[v].t, states[v].pf_error) for v in ids])
        _envelope(a1, t, V, "tab:blue", "vehicles")
        _envelope(a2, t, np.maximum(V, 1e-12), "tab:blue", "vehicles")
        a2.set_yscale("log")
        a1.legend(loc="upper right")
    for a in (a1, a2):
        _events(a, summary, label=a is a1)
    a1.set_ylabel(r"$\|p - p_d(\gamma)\|$ (m)")
    a2.set_ylabel(r"$\|p - p_d(\gamma)\|$ (m)")
    a2.set_xlabel(r"$t$ (s)")
    a1.set_title(f"{fleet}: path-following errors (Fig. 3)")
    finals = {k: v.get("pf_error_final") for k, v in summary["vehicles"].items()}
    _save(fig, out, "fig3_path_following_errors", fmt, written, "path-following errors",
          f"vehicles={len(ids)} layout={layout} pf_error_final={finals}")


def _along_path(run: Run, summary: Mapping[str, Any], out: Path, fmt: FigureFormat,
                written: list[Path]) -> None:
    import matplotlib.pyplot as plt

    states = run.states()
    fleet = summary["run"]["fleet"]
    pairs = along_path_pairs(sorted(states))
    finals_ap = {k: v["final"] for k, v in summary["along_path"].items()}
    data = []
    for i, j in pairs:
        common, (ki, kj) = common_instants([states[i].t_ns, states[j].t_ns])
        data.append((common * 1e-9, states[i].xi[ki] - states[j].xi[kj],
                     states[i].phi[ki] - states[j].phi[kj]))
    if len(pairs) <= MAX_SERIES:
        fig, ax = plt.subplots(figsize=(WIDTH_IN, 3.4))
        for c, (i, j), (t, d, phi) in zip(_colors(len(pairs)), pairs, data, strict=True):
            ax.plot(t, d, color=c, label=rf"$\xi_{{{i}}} - \xi_{{{j}}}$")
            ax.plot(t, phi, "--", color=c, linewidth=0.8)
        ax.plot([], [], "--", color="0.4", linewidth=0.8,
                label=r"desired $\phi_i - \phi_j$")
        _events(ax, summary)
        ax.set_ylabel(r"$\xi_i - \xi_j$ (m)")
        _legend(ax, len(pairs) + 1)
        ax.set_title(f"{fleet}: along-path distances (Fig. 4)")
    else:
        fig, (a1, a2) = plt.subplots(2, 1, figsize=(WIDTH_IN, 4.6), sharex=True)
        for c, (t, d, phi) in zip(_colors(len(pairs)), data, strict=True):
            a1.plot(t, d, color=c, linewidth=0.7)
            a1.plot(t, phi, "--", color=c, linewidth=0.5)
        t, E = _on_grid([(t, np.abs(d - phi)) for t, d, phi in data])
        _envelope(a2, t, np.maximum(E, 1e-12), "tab:red", "pairs")
        a2.set_yscale("log")
        for a in (a1, a2):
            _events(a, summary, label=a is a1)
        a1.set_ylabel(r"$\xi_i - \xi_j$ (m)")
        a1.set_title(f"{fleet}: along-path distances of {len(pairs)} pairs (dashed: desired "
                     r"$\phi_i - \phi_j$; colour: pair)")
        a2.set_ylabel(r"$|\xi_i - \xi_j - (\phi_i - \phi_j)|$ (m)")
        a2.legend(loc="upper right")
        ax = a2
    ax.set_xlabel(r"$t$ (s)")
    _save(fig, out, "fig4_along_path", fmt, written, "along-path distances",
          f"pairs={len(pairs)} layout={'lines' if len(pairs) <= MAX_SERIES else 'envelope'} "
          f"final={finals_ap}")


def _coordination(summary: Mapping[str, Any], out: Path, fmt: FigureFormat,
                  written: list[Path]) -> None:
    import matplotlib.pyplot as plt

    coord = summary["coordination"]
    fleet = summary["run"]["fleet"]
    fig, ax = plt.subplots(figsize=(WIDTH_IN, 3.6))
    floors = []
    lows = []
    tops: list[float] = []
    first = True
    bad_labelled = False
    for v in coord["versions"]:
        periods = v.get("periods") or []
        if not periods:
            continue
        t = np.array([p["t"] for p in periods])
        e = np.array([p["error_norm"] for p in periods])
        b = np.array([p["bound"] for p in periods])
        k = np.array([p["k"] for p in periods], dtype=float)
        rho = v.get("rho_predicted") or 0.0
        floor = float(v.get("noise_floor") or 0.0)
        floors.append(floor)
        pos = e[e > 0]
        if pos.size:
            lows.append(float(pos.min()))
        ax.semilogy(t, np.where(e > 0, e, np.nan), "o-", color="tab:blue", markersize=3,
                    label=r"measured $\|e_k\|$" if first else None, zorder=3)
        ax.semilogy(t, b, "-", color="0.25", linewidth=0.9,
                    label=r"bound $C\rho^k\|e_0\|$ + floor" if first else None)
        ref = e[0] * np.power(rho, k - k[0]) if e.size else t
        ax.semilogy(t, np.where(ref > 0, ref, np.nan), ":", color="0.45", linewidth=0.9,
                    label=r"$\rho^k\|e_0\|$" if first else None)
        tops.append(float(max(np.nanmax(e), np.nanmax(b))))
        if len(coord["versions"]) > 1:
            ax.annotate(rf"v{v['version']}: $\rho$ = {rho:.3g}, C = {v.get('C', 1):.3g}",
                        (t[0], b[0]), textcoords="offset points", xytext=(4, 4), fontsize=7,
                        color="0.25")
        bad = [p for p in periods if p["exceeds_bound"]]
        if bad:
            ax.semilogy([p["t"] for p in bad], [p["error_norm"] for p in bad], "s",
                        color="tab:red", markersize=6, fillstyle="none",
                        label=None if bad_labelled
                        else f"exceeds the bound ({len(coord['flagged_periods'])})")
            bad_labelled = True
        first = False
    if floors:
        # fitted to the data: the noise floor is shown when within 3 decades of them
        fl = max(floors)
        top = max(tops) * 5 if tops else ax.get_ylim()[1]
        low = min(lows) / 3 if lows else (fl / 10 if fl > 0 else top / 1e3)
        shown = fl > 0 and fl >= low / 1e3
        if shown:
            low = min(low, fl / 3)
        if fl > 0:
            ax.axhline(fl, color="tab:gray", linewidth=0.8, linestyle="-.",
                       label=f"noise floor {fl:.1e}" + ("" if shown else " (below the axes)"))
        if low < top:
            ax.set_ylim(low, top)
    _events(ax, summary)
    ax.set_xlabel(r"update instants $t_k$ (s)")
    ax.set_ylabel(r"$\|e_k\| = \|\chi(t_k^-) - \mathrm{mean}\,\chi(t_k^-)\|$")
    ax.set_title(
        f"{fleet}: coordination error; " + r"$\rho$ predicted "
        f"{coord['rho_predicted'] or 0:.4g}, measured {coord['rho_measured'] or 0:.4g}"
    )
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False, borderaxespad=0.0)
    _save(fig, out, "coordination_error", fmt, written, "coordination error",
          f"rho_predicted={coord['rho_predicted']} rho_measured={coord['rho_measured']} "
          f"flagged={len(coord['flagged_periods'])}")


def _network(run: Run, summary: Mapping[str, Any], out: Path, fmt: FigureFormat,
             written: list[Path]) -> None:
    import matplotlib.pyplot as plt

    net = run.net()
    fleet = summary["run"]["fleet"]
    edges = list(summary["network"]["edges"])
    tot = summary["network"]["totals"]
    heat = len(edges) > MAX_EDGE_ROWS
    rows_h = 0.16 * len(edges) if not heat else 2.6
    fig, (a1, a2) = plt.subplots(
        2, 1, figsize=(WIDTH_IN, float(np.clip(1.8 + rows_h + 1.6, 3.6, 8.0))), sharex=True,
        gridspec_kw={"height_ratios": [max(rows_h, 1.2), 1.6]},
    )
    row = {e: n for n, e in enumerate(edges)}
    ek = [f"{j}->{i}" for j, i in zip(net.src.tolist(), net.dst.tolist(), strict=True)]
    y = np.array([row.get(e, -1) for e in ek], dtype=float)
    d = net.delivered if len(net) else np.zeros(0, dtype=bool)
    reasons = sorted({r or "unknown" for r, ok in zip(net.reason.tolist(), d.tolist(),
                                                      strict=True) if not ok})
    if not heat:
        a1.plot(net.t_send[d], y[d], "|", color="tab:green", markersize=5, markeredgewidth=0.8,
                label="delivered")
        for r, mk in zip(reasons, "xv^<>+*", strict=False):
            sel = (~d) & np.array([(x or "unknown") == r for x in net.reason.tolist()])
            a1.plot(net.t_send[sel], y[sel], mk, markersize=4, label=f"dropped: {r}")
        a1.set_yticks(range(len(edges)))
        a1.set_yticklabels(edges, fontsize=6.5 if len(edges) > 10 else 7.5)
        a1.set_ylim(-0.7, len(edges) - 0.3)
        a1.invert_yaxis()
        a1.set_ylabel(r"edge $j \to i$")
        a1.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False,
                  borderaxespad=0.0)
        if len(net):
            a2.plot(net.t_send[d], net.delay[d], ".", markersize=2, color="tab:blue",
                    label="delay of a delivery")
    elif len(net):
        h = _period(run, net.t_send)
        t0, t1 = float(net.t_send.min()), float(net.t_send.max())
        nb = int(min(120, max(1, np.ceil((t1 - t0 + h) / h))))
        bins = np.linspace(t0, t1 + h * 1e-6, nb + 1)
        b = np.clip(np.searchsorted(bins, net.t_send, side="right") - 1, 0, nb - 1)
        sent = np.zeros((len(edges), nb))
        got = np.zeros((len(edges), nb))
        ok = y >= 0
        np.add.at(sent, (y[ok].astype(int), b[ok]), 1.0)
        np.add.at(got, (y[ok & d].astype(int), b[ok & d]), 1.0)
        with np.errstate(invalid="ignore", divide="ignore"):
            ratio = np.where(sent > 0, got / sent, np.nan)
        im = a1.imshow(ratio, aspect="auto", interpolation="nearest", cmap="RdYlGn",
                       vmin=0.0, vmax=1.0, extent=(bins[0], bins[-1], len(edges) - 0.5, -0.5))
        step = max(1, len(edges) // 25)
        a1.set_yticks(range(0, len(edges), step))
        a1.set_yticklabels(edges[::step], fontsize=6)
        a1.set_ylabel(f"edge $j \\to i$ ({len(edges)} edges)")
        a1.grid(False)
        fig.colorbar(im, ax=[a1, a2], label="delivery ratio per period", fraction=0.04,
                     pad=0.02, shrink=0.55, anchor=(0.0, 1.0))
        dl = d & np.isfinite(net.delay)
        if dl.any():
            q = np.full((nb, 3), np.nan)
            for k in range(nb):
                sel = dl & (b == k)
                if sel.any():
                    q[k] = np.quantile(net.delay[sel], [0.5, 0.95, 1.0])
            mid = (bins[:-1] + bins[1:]) / 2
            a2.fill_between(mid, q[:, 0], q[:, 1], color="tab:blue", alpha=0.3, linewidth=0,
                            label="median to p95")
            a2.plot(mid, q[:, 0], color="tab:blue", linewidth=1.0, label="median delay")
            a2.plot(mid, q[:, 2], color="tab:blue", linewidth=0.6, linestyle="--",
                    label="max delay")
    for a in (a1, a2):
        _events(a, summary, label=a is a2)
    a2.set_ylabel("delay (s)")
    a2.set_xlabel(r"send time $t$ (s)")
    dd = net.delay[d][np.isfinite(net.delay[d])] if d.any() else np.zeros(0)
    if dd.size == 0 or float(dd.max()) == float(dd.min()):  # nothing to spread: start at 0
        top = float(dd.max()) if dd.size else 0.0
        a2.set_ylim(0.0, 2 * top if top > 0 else 1.0)
        if dd.size:
            a2.text(0.01, 0.08, f"every delivery with delay {top:g} s", transform=a2.transAxes,
                    ha="left", va="bottom", fontsize=8, color="0.3",
                    bbox={"facecolor": "white", "edgecolor": "none", "alpha": 0.8})
    else:
        a2.set_ylim(bottom=max(0.0, a2.get_ylim()[0]))
    if a2.get_legend_handles_labels()[0]:
        a2.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False,
                  borderaxespad=0.0)
    a1.set_title(f"{fleet}: network ({tot['sent']} sent, {tot['delivered']} delivered, "
                 f"{tot['dropped_total']} dropped)")
    _save(fig, out, "network_timeline", fmt, written, "network events",
          f"edges={len(edges)} layout={'heatmap' if heat else 'rows'} sent={tot['sent']} "
          f"delivered={tot['delivered']} dropped={tot['dropped_total']}")


def _period(run: Run, t_send: np.ndarray) -> float:
    """The communication period h (s) of the run (from the scenario, else the sends)."""
    spec = run.time_spec()
    if spec is not None and spec["h"] > 0:
        return float(spec["h"])
    u = np.unique(np.round(t_send, 6))
    return float(np.median(np.diff(u))) if u.size > 1 else 1.0
