"""Studies: parameter sweeps of scenarios on Dask, their results table and plots.

* :mod:`cpf.study.sweepfile`: the sweep file (schema 1): a base scenario, fixed
  overrides and axes by dotted scenario path, replicates; every point is expanded and
  validated by :func:`cpf.scenario.parse_scenario` before anything runs.
* :mod:`cpf.study.execute`: the runs (the reference simulator, the same
  :class:`cpf.agent.AgentCore` code path as ``cpf simulate``, then the analysis of
  ``cpf analyze --json``) on a ``dask.distributed`` cluster, ``results.parquet`` and
  resuming.
* :mod:`cpf.study.plots`: ``cpf sweep plot``.
* :mod:`cpf.study.cli`: the ``cpf sweep`` command.
"""
