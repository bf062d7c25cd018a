"""The README's commands: each one parses with the real ``cpf`` parser (no option the README
shows is missing), the offline ones run, and the first-study walk-through runs as written
(a real fleet: integration)."""

from __future__ import annotations

import json
import re
import shlex
import shutil
from pathlib import Path

import pytest
from conftest import ROOT, CpfCli, leftovers

from cpf.cli import build_parser

README = ROOT / "README.md"


def readme_commands(text: str | None = None) -> list[str]:
    """Every ``cpf ...`` command of the ``sh`` blocks of ``text`` (default: the README),
    comments removed, one per ``&&`` part, optional ``[...]`` groups kept as given
    (brackets dropped)."""
    text = README.read_text(encoding="utf-8") if text is None else text
    out = []
    for block in re.findall(r"```sh\n(.*?)```", text, flags=re.S):
        for line in block.splitlines():
            line = re.sub(r"\s+#.*$", "", line.strip())
            for part in line.split("&&"):
                part = part.strip()
                if part.startswith("cpf "):
                    out.append(part.replace("[", "").replace("]", ""))
    return out


def test_the_readme_shows_every_subcommand() -> None:
    used = {shlex.split(c)[1] for c in readme_commands()}
    assert used >= {"simulate", "run", "up", "fleets", "status", "topology", "down", "gains",
                    "check", "analyze", "recover"}


@pytest.mark.parametrize("command", readme_commands())
def test_each_readme_command_parses(command: str) -> None:
    argv = shlex.split(command.replace("SCENARIO", "scenarios/paper.toml"))[1:]
    args = build_parser().parse_args(argv)  # SystemExit (a test failure) if not
    assert callable(args.func)


@pytest.mark.slow
def test_the_offline_readme_commands_run(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    """simulate, gains, check, analyze (json, plots, rrd, compare) and recover, as written."""
    from cpf.cli import main

    shutil.copytree(ROOT / "scenarios", tmp_path / "scenarios")
    monkeypatch.chdir(tmp_path)
    assert main(["simulate", "scenarios/paper.toml", "--out", "run.mcap", "-q"]) == 0
    assert main(["simulate", "scenarios/paper-switch.toml", "--out", "a.mcap", "-q"]) == 0
    Path("b.mcap").write_bytes(Path("run.mcap").read_bytes())
    Path("damaged.mcap").write_bytes(Path("run.mcap").read_bytes()[:-5000])
    ran = 0
    for command in readme_commands():
        argv = shlex.split(command)[1:]
        if argv[0] not in ("gains", "check", "analyze", "recover") or "live.mcap" in argv:
            continue
        if argv[0] == "check":
            argv = ["check", *sorted(str(p) for p in Path("scenarios").glob("*.toml"))]
        if argv[0] == "analyze" and not Path(argv[1]).exists():
            continue  # the walk-through's traces: test_the_first_study_walk_through
        assert main(argv) == 0, command
        ran += 1
    assert ran >= 9
    assert Path("figs/coordination_error.png").is_file() and Path("run.rrd").is_file()
    assert Path("fixed.mcap").is_file()
    capsys.readouterr()


@pytest.mark.integration
@pytest.mark.timeout(400)
def test_the_first_study_walk_through(fleet_dir: Path) -> None:
    """The README's "first study": simulate, cpf up at x10, cpf fleets, a live topology
    change, cpf topology show, cpf down, analyze with figures and a Rerun recording, and the
    comparison -- each command as written, from the repository's directory layout."""
    shutil.copytree(ROOT / "scenarios", fleet_dir / "scenarios")
    cpf = CpfCli(fleet_dir)
    text = README.read_text(encoding="utf-8")
    study = text[text.index("## A first study"):]
    study = study[: study.index("\n## ", 5)]
    steps = readme_commands(study)
    assert steps[0].startswith("cpf simulate") and steps[-1].startswith("cpf analyze")
    outputs: dict[str, str] = {}
    for command in steps:
        argv = shlex.split(command)[1:]
        if argv[0] == "simulate" and "paper-switch" in command:
            continue  # the picture's own run (shown, not part of the study)
        r = cpf.run(*argv, timeout=240)
        assert r.returncode == 0, (command, r.stderr, r.stdout)
        outputs[command] = r.stdout
    fleets = next(v for k, v in outputs.items() if k == "cpf fleets")
    assert "paper-" in fleets and "realtime" in fleets
    assert "accepted: topology version 2" in outputs["cpf topology set --family biring"]
    assert json.loads(outputs["cpf topology show"])["fleet"].startswith("paper-")
    assert (fleet_dir / "figs" / "coordination_error.png").is_file()
    assert (fleet_dir / "live.rrd").is_file()
    assert leftovers(fleet_dir) == []
