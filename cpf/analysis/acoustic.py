"""The acoustic channel as the trace recorded it: per-edge range, SNR and loss statistics.

Every net event of an acoustic edge carries ``range_m`` (m), ``p_loss`` (the loss
probability its draw was made against) and, with the sonar model, ``snr_db``
(docs/acoustics.md, docs/protocol.md).  :func:`acoustic_summary` is the ``acoustic``
section of ``cpf analyze --json`` (None when no event carries them):

* ``model``: ``"sonar"`` when events carry an SNR, else ``"range"``;
* ``edges.{"j->i"}``: ``events``, ``delivered``, ``lost_channel`` (frame-error,
  range-loss or out-of-range: what p_loss predicts), ``half_duplex``, ``collision``,
  ``other_drops``; ``range_m`` and ``snr_db`` as {min, p10, p50, mean, max};
  ``p_loss_mean`` and ``expected_channel_losses`` = sum of p_loss over the events that
  reached the channel's draw (not dropped earlier by a window, the modem or a loss
  model, nor ``receiver-down``, whose draw's outcome is hidden), so ``lost_channel``
  can be checked against it;
* ``totals``: the same counts summed over edges, and ``invalid``: events mentioning
  ``range_m`` that the protocol's decoder refuses (a damaged trace), left out.

:func:`acoustic_plot` draws ``acoustic_snr_range.png``: SNR (or p_loss) against range,
per edge, delivered and lost frames marked, and the loss frequency per range bin against
the mean p_loss of the bin.  matplotlib is imported there (lazily).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from cpf.analysis.run import Run
from cpf.errors import MessageError
from cpf.messages import NetEvent, decode_net_event
from cpf.trace import Kind

#: Drop reasons the channel's own draw (p_loss) explains.
CHANNEL_REASONS = frozenset({"frame-error", "range-loss", "out-of-range"})
#: Drop reasons decided before the channel's draw (the draw was not made), and
#: ``receiver-down`` (made, but its outcome is not in the trace): left out of the
#: expected channel losses.
EARLIER_REASONS = frozenset({"partition", "link-down", "capacity", "loss-burst", "loss",
                             "receiver-down"})
RANGE_BINS = 8
_KEY = b'"range_m"'


def _event_obj(ev: NetEvent) -> dict[str, Any]:
    return {"src": ev.src, "dst": ev.dst, "t_send": ev.t_send, "outcome": ev.outcome.value,
            "reason": ev.reason, "range_m": ev.range_m, "snr_db": ev.snr_db,
            "p_loss": ev.p_loss}


def acoustic_events_checked(run: Run) -> tuple[list[dict[str, Any]], int]:
    """The net events that carry ``range_m``, decoded by the protocol's own decoder
    (:func:`cpf.messages.decode_net_event`: types, finiteness, range_m in [0, 1e9],
    p_loss in [0, 1], bounded snr_db) as objects with the keys src, dst, t_send,
    outcome, reason, range_m, snr_db, p_loss; and the number of events mentioning
    ``range_m`` that it refused (left out)."""
    out: list[dict[str, Any]] = []
    invalid = 0
    for topic in run.by_kind.get(Kind.NET_EVENT, []):
        rows = run.topic_rows[topic]
        payloads = run.raw.payloads(rows)
        if not any(_KEY in p for p in payloads):
            continue  # no acoustic edge: skip the decoding of every event
        for p in payloads:
            if _KEY not in p:
                continue
            try:
                ev = decode_net_event(p)
            except (MessageError, UnicodeDecodeError):
                invalid += 1
                continue
            if ev.range_m is not None:
                out.append(_event_obj(ev))
    return out, invalid


def acoustic_events(run: Run) -> list[dict[str, Any]]:
    """The valid net events that carry ``range_m`` (see :func:`acoustic_events_checked`)."""
    return acoustic_events_checked(run)[0]


def _stats(x: np.ndarray) -> dict[str, float] | None:
    if x.size == 0:
        return None
    return {"min": float(x.min()), "p10": float(np.quantile(x, 0.1)),
            "p50": float(np.quantile(x, 0.5)), "mean": float(x.mean()), "max": float(x.max())}


def _counts(evs: list[dict[str, Any]]) -> dict[str, int]:
    reasons = [e.get("reason") for e in evs]
    return {
        "events": len(evs),
        "delivered": sum(e.get("outcome") == "delivered" for e in evs),
        "lost_channel": sum(r in CHANNEL_REASONS for r in reasons),
        "half_duplex": sum(r == "half-duplex" for r in reasons),
        "collision": sum(r == "collision" for r in reasons),
        "other_drops": sum(r is not None and r not in CHANNEL_REASONS
                           and r not in ("half-duplex", "collision") for r in reasons),
    }


def acoustic_summary(run: Run) -> dict[str, Any] | None:
    """The ``acoustic`` section of the summary (see the module docstring); None without
    acoustic fields in the trace."""
    evs, invalid = acoustic_events_checked(run)
    if not evs:
        return None
    by_edge: dict[tuple[int, int], list[dict[str, Any]]] = {}
    for e in evs:
        by_edge.setdefault((int(e["src"]), int(e["dst"])), []).append(e)
    edges: dict[str, Any] = {}
    for (j, i), lst in sorted(by_edge.items(), key=lambda kv: (kv[0][1], kv[0][0])):
        rng = np.array([float(e["range_m"]) for e in lst])
        snr = np.array([float(e["snr_db"]) for e in lst if isinstance(e.get("snr_db"),
                                                                      int | float)])
        drawn = [float(e["p_loss"]) for e in lst
                 if isinstance(e.get("p_loss"), int | float)
                 and e.get("reason") not in EARLIER_REASONS]
        entry: dict[str, Any] = _counts(lst)
        entry.update({
            "range_m": _stats(rng),
            "snr_db": _stats(snr),
            "p_loss_mean": float(np.mean(drawn)) if drawn else None,
            "expected_channel_losses": float(np.sum(drawn)) if drawn else 0.0,
        })
        edges[f"{j}->{i}"] = entry
    totals: dict[str, Any] = dict(_counts(evs))
    totals["invalid"] = invalid
    totals["expected_channel_losses"] = float(
        sum(e["expected_channel_losses"] for e in edges.values()))
    return {
        "model": "sonar" if any("snr_db" in e for e in evs) else "range",
        "edges": edges,
        "totals": totals,
    }


def render_acoustic(section: Mapping[str, Any] | None, *, max_rows: int = 12) -> list[str]:
    """Text lines of the ``acoustic`` section (none when it is None)."""
    if not section:
        return []
    t = section["totals"]
    out = [
        f"acoustic channel ({section['model']}): {t['events']} frames, {t['delivered']} "
        f"delivered, {t['lost_channel']} lost to the channel (expected "
        f"{t['expected_channel_losses']:.1f} from p_loss), {t['half_duplex']} half-duplex, "
        f"{t['collision']} collisions"
        + (f"; {t['invalid']} invalid event(s) left out" if t.get("invalid") else "")
    ]
    items = list(section["edges"].items())
    for e, st in items[:max_rows]:
        r, s = st["range_m"], st["snr_db"]
        snr = ("" if s is None else
               f", SNR min/p50/max {s['min']:.1f}/{s['p50']:.1f}/{s['max']:.1f} dB")
        pm = st["p_loss_mean"]
        out.append(
            f"  {e}: range {r['min']:.1f}..{r['max']:.1f} m{snr}, p_loss mean "
            f"{'-' if pm is None else format(pm, '.3g')}, lost {st['lost_channel']}"
            f"/{st['events']} (expected {st['expected_channel_losses']:.1f}), half-duplex "
            f"{st['half_duplex']}, collision {st['collision']}"
        )
    if len(items) > max_rows:
        out.append(f"  ... {len(items) - max_rows} more edges")
    return out


def acoustic_plot(run: Run, summary: Mapping[str, Any], outdir: str | Path,
                  fmt: Any = None) -> list[Path]:
    """Write ``acoustic_snr_range.<fmt>`` (a :class:`cpf.analysis.plots.FigureFormat`;
    PNG at the figures' resolution by default) into ``outdir`` when the trace has
    acoustic fields; returns the paths written."""
    section = summary.get("acoustic")
    if not section:
        return []
    from cpf.analysis.plots import PNG_DPI, FigureFormat, _metadata

    fmt = FigureFormat.PNG if fmt is None else fmt
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    evs = acoustic_events(run)
    sonar = section["model"] == "sonar"
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7, 7), sharex=True)
    by_edge: dict[str, list[dict[str, Any]]] = {}
    for e in evs:
        by_edge.setdefault(f"{e['src']}->{e['dst']}", []).append(e)
    for name, lst in sorted(by_edge.items())[:20]:
        rng = np.array([float(e["range_m"]) for e in lst])
        y = np.array([float(e.get("snr_db" if sonar else "p_loss") or 0.0) for e in lst])
        ok = np.array([e.get("outcome") == "delivered" for e in lst])
        (line,) = a1.plot(rng[ok], y[ok], ".", markersize=4, label=f"{name} delivered")
        a1.plot(rng[~ok], y[~ok], "x", markersize=6, color=line.get_color(),
                label=f"{name} lost")
    a1.set_ylabel("SNR (dB)" if sonar else "p_loss")
    a1.legend(fontsize=7, loc="best")
    # loss against range: p_loss of each frame, and the loss frequency per range bin
    rng = np.array([float(e["range_m"]) for e in evs])
    p = np.array([float(e.get("p_loss") or 0.0) for e in evs])
    lost = np.array([e.get("reason") in CHANNEL_REASONS for e in evs])
    drawn = np.array([e.get("reason") not in EARLIER_REASONS for e in evs])
    a2.plot(rng, p, ".", markersize=3, color="0.6", label="p_loss of each frame")
    edges = np.linspace(rng.min(), rng.max() + 1e-9, RANGE_BINS + 1)
    k = np.clip(np.searchsorted(edges, rng, side="right") - 1, 0, RANGE_BINS - 1)
    centre, freq, mean_p = [], [], []
    for b in range(RANGE_BINS):
        sel = (k == b) & drawn
        if sel.any():
            centre.append(0.5 * (edges[b] + edges[b + 1]))
            freq.append(float(lost[sel].mean()))
            mean_p.append(float(p[sel].mean()))
    a2.plot(centre, freq, "o-", color="tab:red", label="loss frequency (range bin)")
    a2.plot(centre, mean_p, "s--", color="tab:blue", label="mean p_loss (range bin)")
    a2.set_xlabel("range (m)")
    a2.set_ylabel("frame loss")
    a2.legend(fontsize=7, loc="best")
    t = section["totals"]
    a1.set_title(
        f"{summary['run']['fleet']}: acoustic channel ({section['model']}), "
        f"{t['lost_channel']} of {t['events']} frames lost to the channel\n"
        f"(expected {t['expected_channel_losses']:.1f}), {t['half_duplex']} half-duplex, "
        f"{t['collision']} collisions", fontsize=10)
    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"acoustic_snr_range.{fmt.value}"
    fig.savefig(path, format=fmt.value, dpi=PNG_DPI if fmt is FigureFormat.PNG else None,
                metadata=_metadata(
                    fmt, "acoustic channel: SNR and loss against range",
                    f"model={section['model']} edges={len(section['edges'])} "
                    f"events={t['events']} lost_channel={t['lost_channel']} "
                    f"expected={t['expected_channel_losses']:.3f} "
                    f"half_duplex={t['half_duplex']} collision={t['collision']}"))
    plt.close(fig)
    return [path]
