"""The Rerun recording's raw state (psi, nu, tau), per-edge network delays and its
blueprint (plane view, coordination error, network panel), each read back with Rerun's own
reader."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cpf.analysis.rerun_export import VIEWS, export_rrd, read_rrd
from cpf.analysis.run import load_run
from cpf.analysis.summary import analyze


def test_raw_state_delays_and_blueprint(golden: Path, tmp_path: Path) -> None:
    run = load_run(golden / "lossy4.mcap")
    c = read_rrd(export_rrd(run, analyze(run), tmp_path / "run.rrd"))
    st = run.states(("psi", "u", "v", "r", "tau_u", "tau_v", "tau_r"))
    for vid in (2, 3, 4):  # the real vessels (1 is a virtual leader: no plant)
        for field, entity in (("psi", "psi"), ("u", "nu/u"), ("r", "nu/r"),
                              ("tau_u", "tau/u"), ("tau_r", "tau/r")):
            got = c.scalars[f"/vehicles/{vid}/{entity}"]
            np.testing.assert_array_equal(got[:, 1], st[vid].extra[field])  # float64 kept
    assert "/vehicles/1/nu/u" not in c.scalars
    net = run.net()
    for j, i in {(int(a), int(b)) for a, b in zip(net.src, net.dst, strict=True)}:
        sel = (net.src == j) & (net.dst == i)
        d = c.scalars[f"/network/delay/{j}_to_{i}"]
        ok = sel & net.delivered
        np.testing.assert_array_equal(np.sort(d[:, 1]), np.sort(net.delay[ok]))
        flags = c.scalars[f"/network/delivered/{j}_to_{i}"]
        assert flags.shape[0] == int(sel.sum())
        assert int(flags[:, 1].sum()) == int(ok.sum())
    kinds = {"Spatial2DView": "2D", "TimeSeriesView": "TimeSeries", "TextLogView": "TextLog"}
    want = sorted(((kinds[k], name, origin) for name, k, origin in VIEWS), key=lambda v: v[1])
    assert list(c.views) == want
    assert ("2D", "plane", "/plane") in c.views
    assert ("TimeSeries", "coordination error", "/coordination") in c.views
    assert ("TimeSeries", "network delays (s)", "/network/delay") in c.views
