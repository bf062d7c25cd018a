"""A trace's tables as pandas DataFrames and Parquet files (``cpf analyze RUN.mcap --export
DIR``).

The Python entry point::

    from cpf.analysis.export import load_frames
    frames = load_frames("run.mcap")          # a Frames of four pandas DataFrames
    frames.telemetry.groupby("vehicle")["pf_error"].max()

reads the trace with :func:`cpf.analysis.run.load_run` (truncated or damaged files are
read as far as they go; ``frames.damage`` lists what was lost) and returns, one row per
message, sorted by vehicle then time (network events by send time):

* ``telemetry`` (``vehicle/{i}/state``): ``vehicle``, ``t`` (s), ``t_ns`` (the MCAP log
  time, ns), ``seq``, ``update`` (a transmission instant), ``topology_version``, ``xi``,
  ``chi``, ``phi`` (m of xi), ``pf_error`` (m), ``x``, ``y`` (m), ``psi`` (rad),
  ``gamma`` (m), ``V`` (the Lyapunov function of Sec. V); plant fields are NaN for a
  virtual vehicle;
* ``transmissions`` (``vehicle/{i}/chi``): ``vehicle``, ``t`` (s, the send instant),
  ``t_ns``, ``seq``, ``chi`` (chi_i(t^-), m of xi), ``pub_ns`` (publication time, ns);
* ``network`` (``net/event``): ``seq`` (the network's event counter), ``src``, ``dst``,
  ``tx_seq``, ``t_send`` (s), ``delivered``, ``t_deliver``, ``delay`` (s, NaN for a
  drop), ``reason`` (drop reason, None for a delivery);
* ``topology`` (``topology``): ``version``, ``t_effective`` (s), ``ids`` and ``Kc``
  (JSON arrays), ``edges`` (``"j->i,..."``), ``h`` (s), ``kc``, ``rho`` (rho(E11)),
  ``gains_mode``.

:func:`export_parquet` writes them as ``DIR/{telemetry,transmissions,network,
topology}.parquet``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cpf.analysis.reader import Damage
from cpf.analysis.run import STATE_EXTRA, Run, load_run

TABLES = ("telemetry", "transmissions", "network", "topology")
_TELEMETRY_EXTRA = ("seq", "update", "topology_version", "x", "y", "psi", "gamma", "V")


@dataclass(frozen=True)
class Frames:
    """A trace's tables (pandas DataFrames, see the module docstring) and its damage."""

    telemetry: Any
    transmissions: Any
    network: Any
    topology: Any
    damage: tuple[Damage, ...]

    def tables(self) -> dict[str, Any]:
        """The four tables by name (:data:`TABLES` order)."""
        return {name: getattr(self, name) for name in TABLES}


def _telemetry(run: Run) -> Any:
    import pandas as pd

    assert set(_TELEMETRY_EXTRA) <= set(STATE_EXTRA)
    states = run.states(extra=_TELEMETRY_EXTRA)
    parts = []
    for vid in sorted(states):
        s = states[vid]
        n = s.t_ns.size
        cols: dict[str, Any] = {
            "vehicle": np.full(n, vid, dtype=np.int64),
            "t": s.t,
            "t_ns": s.t_ns,
            "seq": s.extra["seq"].astype(np.int64),
            "update": s.extra["update"].astype(bool),
            "topology_version": s.extra["topology_version"].astype(np.int64),
            "xi": s.xi,
            "chi": s.chi,
            "phi": s.phi,
            "pf_error": s.pf_error,
        }
        for name in ("x", "y", "psi", "gamma", "V"):
            cols[name] = s.extra[name].astype(np.float64)
        parts.append(pd.DataFrame(cols))
    if not parts:
        return pd.DataFrame({c: pd.Series(dtype="float64") for c in (
            "vehicle", "t", "t_ns", "seq", "update", "topology_version", "xi", "chi", "phi",
            "pf_error", "x", "y", "psi", "gamma", "V")})
    return pd.concat(parts, ignore_index=True)


def _transmissions(run: Run) -> Any:
    import pandas as pd

    chi = run.chi()
    parts = [pd.DataFrame({
        "vehicle": np.full(c.t_ns.size, vid, dtype=np.int64),
        "t": c.t_ns * 1e-9,
        "t_ns": c.t_ns,
        "seq": c.seq.astype(np.int64),
        "chi": c.chi,
        "pub_ns": c.pub_ns,
    }) for vid, c in sorted(chi.items())]
    if not parts:
        return pd.DataFrame({c: pd.Series(dtype="float64") for c in (
            "vehicle", "t", "t_ns", "seq", "chi", "pub_ns")})
    return pd.concat(parts, ignore_index=True)


def _network(run: Run) -> Any:
    import pandas as pd

    net = run.net()
    return pd.DataFrame({
        "seq": net.seq.astype(np.int64),
        "src": net.src.astype(np.int64),
        "dst": net.dst.astype(np.int64),
        "tx_seq": net.tx_seq.astype(np.int64),
        "t_send": net.t_send.astype(np.float64),
        "delivered": net.delivered.astype(bool),
        "t_deliver": net.t_deliver.astype(np.float64),
        "delay": net.delay.astype(np.float64),
        "reason": pd.Series(list(net.reason), dtype=object),
    })


def _topology(run: Run) -> Any:
    import pandas as pd

    tops = run.topologies()
    return pd.DataFrame({
        "version": pd.Series([t.version for t in tops], dtype="int64"),
        "t_effective": pd.Series([t.t_effective for t in tops], dtype="float64"),
        "ids": pd.Series([json.dumps(list(t.ids)) for t in tops], dtype=object),
        "edges": pd.Series([",".join(f"{j}->{i}" for j, i in t.edges) for t in tops],
                           dtype=object),
        "h": pd.Series([t.h for t in tops], dtype="float64"),
        "Kc": pd.Series([json.dumps(list(t.Kc)) for t in tops], dtype=object),
        "kc": pd.Series([np.nan if t.kc is None else t.kc for t in tops], dtype="float64"),
        "rho": pd.Series([np.nan if t.rho is None else t.rho for t in tops], dtype="float64"),
        "gains_mode": pd.Series([t.gains_mode for t in tops], dtype=object),
    })


def frames_of(run: Run) -> Frames:
    """The tables of a loaded run."""
    tel, tx, net, top = _telemetry(run), _transmissions(run), _network(run), _topology(run)
    return Frames(telemetry=tel, transmissions=tx, network=net, topology=top,
                  damage=tuple(run.damage))


def load_frames(path: str | Path) -> Frames:
    """Load an MCAP trace (``cpf simulate`` or a fleet run) into pandas DataFrames.

    Raises:
        cpf.errors.TraceError: the file cannot be read at all (missing, not MCAP).
    """
    return frames_of(load_run(path))


def export_parquet(path: str | Path, out_dir: str | Path) -> list[Path]:
    """Write the trace's tables as ``out_dir/<table>.parquet``; returns the files written.

    Raises:
        cpf.errors.TraceError: the trace cannot be read.
        OSError: ``out_dir`` cannot be created or written.
    """
    frames = load_frames(path)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name, df in frames.tables().items():
        p = out / f"{name}.parquet"
        df.to_parquet(p, index=False)
        written.append(p)
    return written
