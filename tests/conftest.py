"""Shared fixtures: scenario paths and a cached run of the paper's example."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"


@pytest.fixture(scope="session")
def paper_scenario_path() -> Path:
    return SCENARIOS / "paper.toml"


@pytest.fixture(scope="session")
def paper_trace(tmp_path_factory: pytest.TempPathFactory, paper_scenario_path: Path) -> Path:
    """The paper's example simulated once per test session, as an MCAP file."""
    from cpf.commands import Summary, simulate
    from cpf.fleet import build_fleet
    from cpf.scenario import load_scenario

    out = tmp_path_factory.mktemp("paper") / "paper.mcap"
    fleet = build_fleet(load_scenario(paper_scenario_path))
    simulate(fleet, out, progress=None, summary=Summary())
    return out
