"""``cpf sweep plot DIR``: the figures of a sweep, from ``DIR/results.parquet``.

* ``heatmap``: a metric (default ``coordination.rho_measured``, the geometric-mean
  contraction of the coordination error per period) averaged over the replicates, on
  the grid of two axes (numbers or strings); each cell also prints ``rho_predicted``,
  rho(E11) of the run's gains and graph computed by :func:`cpf.theory.coordination_rho`
  in the analysis, and where both axes are numeric and rho_predicted crosses 1 the
  contour rho(E11) = 1 (the ideal-network stability boundary) is drawn;
* ``rho``: rho predicted against measured for every run, coloured by the first axis
  (the diagonal is the ideal-network theory);
* ``laws`` (when ``coordination.law`` is an axis): coordination error after settling
  against transmissions per vehicle, one series per law, and the lag behind the
  reference ``lag_final`` against h (or transmissions) per law.

Each figure is written as PNG and/or PDF.  matplotlib is imported here only.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cpf.errors import CpfError
from cpf.study.execute import RESULTS, SWEEP_JSON

LAW_FIELD = "coordination.law"
_LAW_STYLE = {"periodic": ("o", "C0"), "zoh": ("s", "C3"), "event": ("^", "C2")}


@dataclass(frozen=True)
class PlotOptions:
    """What to draw: the heat map's ``metric`` column and axes (``x``, ``y``: axis fields;
    None: the second and first axis), the laws figure's error column, the formats."""

    metric: str = "coordination.rho_measured"
    x: str | None = None
    y: str | None = None
    error_metric: str = "coordination_error_max_after_settle"
    formats: tuple[str, ...] = ("png", "pdf")


def _load(sweep_dir: Path) -> tuple[Any, list[list[str]]]:
    import pandas as pd

    res = sweep_dir / RESULTS
    if not res.is_file():
        raise CpfError(f"{sweep_dir}: no {RESULTS} (run 'cpf sweep SWEEP.toml --out "
                       f"{sweep_dir}' first)")
    df = pd.read_parquet(res)
    try:
        meta = json.loads((sweep_dir / SWEEP_JSON).read_text())
        axes = [[str(f) for f in ax["fields"]] for ax in meta["axes"]]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise CpfError(f"{sweep_dir}: unreadable {SWEEP_JSON}: {exc}") from None
    return df, axes


def _order(values: Sequence[Any]) -> list[Any]:
    uniq = list(dict.fromkeys(values))
    if all(isinstance(v, int | float) and not isinstance(v, bool) for v in uniq):
        return sorted(uniq)
    return uniq  # grid order for strings


def _numeric(values: Sequence[Any]) -> bool:
    return all(isinstance(v, int | float) and not isinstance(v, bool) for v in values)


def _save(fig: Any, out: Path, stem: str, formats: Sequence[str]) -> list[Path]:
    written = []
    for fmt in formats:
        p = out / f"{stem}.{fmt}"
        fig.savefig(p, dpi=120, bbox_inches="tight")
        written.append(p)
    return written


def stability_contour(xs: Sequence[Any], ys: Sequence[Any], rho: Sequence[float]) -> bool:
    """Whether the map draws the contour rho(E11) = 1: both axes numeric with two values
    or more, and the predicted rho of the cells on both sides of 1."""
    return (_numeric(xs) and _numeric(ys) and len(xs) > 1 and len(ys) > 1 and len(rho) > 0
            and min(rho) < 1.0 < max(rho))


def heatmap(df: Any, x: str, y: str, metric: str, out: Path, formats: Sequence[str]
            ) -> list[Path]:
    """The stability map of ``metric`` over axes ``x`` and ``y`` (see the module doc)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    xs, ys = _order(df[x].tolist()), _order(df[y].tolist())
    grid = np.full((len(ys), len(xs)), np.nan)
    pred = np.full((len(ys), len(xs)), np.nan)
    for (yi, xi), g in df.groupby([y, x], sort=False):
        r, c = ys.index(yi), xs.index(xi)
        vals = g[metric].dropna()
        grid[r, c] = vals.mean() if len(vals) else np.nan
        if "coordination.rho_predicted" in g:
            p = g["coordination.rho_predicted"].dropna()
            pred[r, c] = p.mean() if len(p) else np.nan
    fig, ax = plt.subplots(figsize=(1.6 + 1.3 * len(xs), 1.2 + 0.9 * len(ys)))
    im = ax.imshow(np.ma.masked_invalid(grid), origin="lower", aspect="auto", cmap="viridis")
    fig.colorbar(im, ax=ax, label=metric)
    for r in range(len(ys)):
        for c in range(len(xs)):
            missing = math.isnan(grid[r, c])
            text = "n/a" if missing else f"{grid[r, c]:.3g}"
            if not math.isnan(pred[r, c]):
                text += f"\npred {pred[r, c]:.3g}"
            ax.text(c, r, text, ha="center", va="center", fontsize=8,
                    color="k" if missing else "w")
    ax.set_xticks(range(len(xs)), [f"{v:g}" if _numeric([v]) else str(v) for v in xs])
    ax.set_yticks(range(len(ys)), [f"{v:g}" if _numeric([v]) else str(v) for v in ys])
    ax.set_xlabel(x)
    ax.set_ylabel(y)
    note = "rho(E11) < 1 at every point"
    finite = pred[np.isfinite(pred)]
    if stability_contour(xs, ys, finite.tolist()):
        cs = ax.contour(np.arange(len(xs)), np.arange(len(ys)), pred, levels=[1.0],
                        colors="r", linewidths=2)
        ax.clabel(cs, fmt={1.0: "rho(E11) = 1"})
        note = "red: rho(E11) = 1"
    elif finite.size and finite.max() >= 1.0:
        note = "rho(E11) >= 1 somewhere"
    ax.set_title(f"{metric} (mean over replicates; n/a: no value)\nideal-network theory: "
                 f"{note}", fontsize=9)
    written = _save(fig, out, "heatmap", formats)
    plt.close(fig)
    return written


def rho_panel(df: Any, colour_by: str | None, out: Path, formats: Sequence[str]
              ) -> list[Path]:
    """rho predicted (x) against rho measured (y), one point per run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = df.dropna(subset=["coordination.rho_predicted", "coordination.rho_measured"])
    fig, ax = plt.subplots(figsize=(5.0, 4.2))
    if colour_by is not None and len(d):
        for k, val in enumerate(_order(d[colour_by].tolist())):
            g = d[d[colour_by] == val]
            ax.scatter(g["coordination.rho_predicted"], g["coordination.rho_measured"],
                       s=22, color=f"C{k % 10}", label=f"{colour_by} = {val}")
        ax.legend(fontsize=7)
    else:
        ax.scatter(d["coordination.rho_predicted"], d["coordination.rho_measured"], s=22)
    lo = min([0.0, *d["coordination.rho_measured"].tolist()])
    hi = max([1.0, *d["coordination.rho_measured"].tolist()])
    ax.plot([lo, hi], [lo, hi], "k--", lw=1, label="measured = predicted")
    ax.axhline(1.0, color="r", lw=0.8)
    ax.set_xlabel("rho(E11) predicted (ideal network, cpf.theory)")
    ax.set_ylabel("rho measured (contraction per period)")
    ax.set_title("coordination contraction: theory vs runs", fontsize=9)
    written = _save(fig, out, "rho", formats)
    plt.close(fig)
    return written


def laws_panel(df: Any, error_metric: str, out: Path, formats: Sequence[str]) -> list[Path]:
    """Error against transmissions per vehicle per law, and the lag behind the reference."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10.0, 4.2))
    lag_x = "time.h" if "time.h" in df.columns else "transmissions_per_vehicle"
    for law in _order(df[LAW_FIELD].tolist()):
        g = df[(df[LAW_FIELD] == law) & df["error"].isna()]
        g = g.groupby(["transmissions_per_vehicle", lag_x], as_index=False)[
            [error_metric, "lag_final"]].mean().sort_values("transmissions_per_vehicle")
        marker, colour = _LAW_STYLE.get(str(law), ("x", "k"))
        # the event law's points differ by threshold, not by a schedule: not joined
        style: dict[str, Any] = {"marker": marker, "color": colour, "label": str(law),
                                 "ls": "none" if law == "event" else "-", "ms": 7,
                                 "mfc": "none" if law == "zoh" else colour}
        if law == "zoh":
            style["ms"] = 11
        a1.plot(g["transmissions_per_vehicle"], g[error_metric], **style)
        gl = g.sort_values(lag_x)
        a2.plot(gl[lag_x], gl["lag_final"], **style)
    a1.set_yscale("log")
    a1.set_xlabel("transmissions per vehicle")
    a1.set_ylabel(f"{error_metric} (m of xi)")
    a1.set_title("coordination error vs transmissions, per law", fontsize=9)
    a1.legend(fontsize=8)
    a2.set_xlabel(lag_x + (" (s)" if lag_x == "time.h" else ""))
    a2.set_ylabel("lag_final: v_L t - (chi(t) - chi(t0)), m of xi")
    a2.set_title("lag behind the reference xi_L = v_L t", fontsize=9)
    a2.legend(fontsize=8)
    written = _save(fig, out, "laws", formats)
    plt.close(fig)
    return written


def make_sweep_plots(sweep_dir: Path, opts: PlotOptions, out: Path | None = None
                     ) -> list[Path]:
    """Every figure the sweep's axes allow (see the module docstring), into ``out``
    (default ``sweep_dir``).

    Raises:
        CpfError: no results, or a metric / axis that is not a column (named).
    """
    df, groups = _load(sweep_dir)
    axes = [f for g in groups for f in g]
    target = sweep_dir if out is None else out
    target.mkdir(parents=True, exist_ok=True)
    for name, col in (("--metric", opts.metric), ("--x", opts.x), ("--y", opts.y)):
        if col is not None and col not in df.columns:
            raise CpfError(f"{name} {col!r}: not a column of {sweep_dir / RESULTS} "
                           f"(axes: {', '.join(axes) or 'none'})")
    for name, col in (("--x", opts.x), ("--y", opts.y)):
        if col is not None and col not in axes:
            raise CpfError(f"{name} {col!r}: not an axis of the sweep (axes: "
                           f"{', '.join(axes) or 'none'})")
    ok = df[df["error"].isna()]
    written: list[Path] = []
    # default heat map axes: the first field of the first two axes (not zipped together)
    firsts = [g[0] for g in groups]
    y = opts.y if opts.y is not None else (firsts[0] if len(firsts) >= 2 else None)
    x = opts.x if opts.x is not None else (
        next((a for a in firsts if a != y), None) if y is not None else None)
    if x is not None and y is not None and x != y:
        written += heatmap(df, x, y, opts.metric, target, opts.formats)
    if "coordination.rho_measured" in df.columns and len(ok):
        written += rho_panel(ok, axes[0] if axes else None, target, opts.formats)
    if LAW_FIELD in axes:
        if opts.error_metric not in df.columns:
            raise CpfError(f"{opts.error_metric!r}: not a column of {sweep_dir / RESULTS}")
        written += laws_panel(df, opts.error_metric, target, opts.formats)
    if not written:
        raise CpfError(f"{sweep_dir}: nothing to plot (a heat map needs two axes, the laws "
                       "figure an axis coordination.law)")
    return written
