"""Offline analysis of MCAP traces (``cpf analyze``, ``cpf recover``).

* :mod:`cpf.analysis.reader`: robust record-level reading, truncated and damaged files
  included (:func:`scan_mcap`, :class:`Damage`);
* :mod:`cpf.analysis.decode`: bulk extraction of JSON fields into numpy columns;
* :mod:`cpf.analysis.run`: a run's typed tables per topic kind (:func:`load_run`);
* :mod:`cpf.analysis.metrics`: the metrics as pure numpy functions (coordination
  contraction against rho(E11), age of information, jitter, settling);
* :mod:`cpf.analysis.faults`: the ``faults`` section (lost, frozen, restarted vehicles,
  late deliveries, rejections, trace gaps, the run's failure);
* :mod:`cpf.analysis.summary`: :func:`analyze`, the text summary and comparisons;
* :mod:`cpf.analysis.plots` (matplotlib) and :mod:`cpf.analysis.rerun_export` (rerun),
  both imported lazily; :mod:`cpf.analysis.recover`; :mod:`cpf.analysis.cli`.
"""

from __future__ import annotations

import importlib
from typing import Any

# Names resolved on first use (PEP 562), so that ``import cpf.analysis.cli`` -- done by
# every ``cpf`` invocation to register the subcommands -- stays cheap.
_EXPORTS = {
    "AnalysisOptions": "cpf.analysis.summary",
    "Damage": "cpf.analysis.reader",
    "DamageKind": "cpf.analysis.reader",
    "RawTrace": "cpf.analysis.reader",
    "RecoveryReport": "cpf.analysis.recover",
    "Run": "cpf.analysis.run",
    "analyze": "cpf.analysis.summary",
    "compare": "cpf.analysis.summary",
    "load_run": "cpf.analysis.run",
    "recover": "cpf.analysis.recover",
    "render_compare": "cpf.analysis.summary",
    "render_text": "cpf.analysis.summary",
    "scan_mcap": "cpf.analysis.reader",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    mod = _EXPORTS.get(name)
    if mod is None:
        raise AttributeError(f"module 'cpf.analysis' has no attribute {name!r}")
    return getattr(importlib.import_module(mod), name)
