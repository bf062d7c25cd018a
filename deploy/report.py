"""The verdict of a run: each program's result, the exit code, the table, ``result.json``.

Everything here is pure (supervisord's process infos in, values out) except the
readers of ``supervisord.log`` and of the programs' logs and :func:`write_result`.

Exit codes (:func:`run_outcome`, :func:`down_exit_code`):

* ``cpf run``: 0 when every program EXITED with status 0 by itself and nothing went
  wrong; 130 when interrupted (SIGINT/SIGTERM); 1 otherwise -- a program failed
  (could not start, exited non-zero, died of a signal), had to be killed while
  stopping, a process of the run was left over, or the launcher hit an error.
* ``cpf down``: 0 when every program stopped cleanly; 1 when one had failed before
  (exited non-zero, killed, FATAL), had to be killed because it did not stop after
  SIGTERM, supervisord had to be killed, or a leftover process was killed.
"""

from __future__ import annotations

import json
import re
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cpf.deploy.programs import SUPERVISORD_LOG, Program
from cpf.rundir import RESULT_FILE, RunInfo

BAD_STATES = frozenset({"FATAL", "BACKOFF", "UNKNOWN"})
EXIT_OK, EXIT_FAILED, EXIT_INTERRUPTED = 0, 1, 130


@dataclass(frozen=True)
class ProgramResult:
    """Final state of one program of a run.

    Attributes:
        failed: it could not start, exited with a non-zero status or died of a signal
            on its own (not while being stopped).
        killed: it did not exit after SIGTERM and was killed (SIGKILL) while stopping.
        message: supervisord's last word on it ("exit status 1", "terminated by
            SIGKILL", ...) or "not started".
    """

    program: str
    role: str
    ident: int
    pid: int | None
    state: str
    exitstatus: int | None
    failed: bool
    message: str
    log: str
    killed: bool = False

    @property
    def bad(self) -> bool:
        """Failed, or had to be killed."""
        return self.failed or self.killed

    def to_json(self) -> dict[str, Any]:
        return {"program": self.program, "role": self.role, "id": self.ident, "pid": self.pid,
                "state": self.state, "exitstatus": self.exitstatus, "failed": self.failed,
                "killed": self.killed, "message": self.message, "log": self.log}


def exit_messages(run_dir: Path) -> dict[str, str]:
    """supervisord's last "exited:"/"stopped:" message per program, from supervisord.log."""
    out: dict[str, str] = {}
    try:
        text = (run_dir / SUPERVISORD_LOG).read_text(errors="replace")
    except OSError:
        return out
    return parse_exit_messages(text)


_EXIT_RE = re.compile(r"(?:exited|stopped): (\S+) \((.*)\)\s*$")


def parse_exit_messages(text: str) -> dict[str, str]:
    """The last "exited: NAME (msg)" / "stopped: NAME (msg)" of each program in ``text``."""
    out: dict[str, str] = {}
    for line in text.splitlines():
        m = _EXIT_RE.search(line)
        if m:
            out[m.group(1)] = m.group(2)
    return out


def log_tail(path: Path, lines: int = 3) -> list[str]:
    """The last ``lines`` non-blank lines of a log ([] if it cannot be read)."""
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return []
    return [ln for ln in text.splitlines() if ln.strip()][-lines:]


def program_failed(info: Mapping[str, Any]) -> bool:
    """A program failed: it could not start, or exited with a non-zero status or a signal."""
    state = info["statename"]
    return state in BAD_STATES or (state == "EXITED" and info["exitstatus"] != 0)


def summarize(
    info: RunInfo, programs: Sequence[Program], infos: Sequence[Mapping[str, Any]],
    pids: Mapping[str, int], killed: Collection[str] = (),
    messages: Mapping[str, str] | None = None,
) -> list[ProgramResult]:
    """One result per program from supervisord's final process infos.

    Args:
        pids: pid of every program that was started (absent: never started; 0: started,
            pid unknown).
        killed: programs the launcher had to SIGKILL while stopping them.
        messages: supervisord's exit messages (default: read from supervisord.log).
    """
    by_name = {i["name"]: i for i in infos}
    msgs = exit_messages(info.path) if messages is None else messages
    out = []
    for prog in programs:
        pi = by_name.get(prog.name)
        state = pi["statename"] if pi is not None else "UNKNOWN"
        started = prog.name in pids
        exitstatus = int(pi["exitstatus"]) if pi is not None and started else None
        failed = pi is not None and started and program_failed(pi)
        if not started:
            msg = "not started"
        else:
            msg = msgs.get(prog.name, "") or (pi["spawnerr"] if pi else "") or state.lower()
        was_killed = started and (prog.name in killed
                                  or (state == "STOPPED" and "SIGKILL" in msg))
        out.append(ProgramResult(prog.name, prog.role.value, prog.ident,
                                 pids.get(prog.name) or None,
                                 state, exitstatus, failed, msg, str(prog.log_file(info)),
                                 killed=was_killed))
    return out


def run_outcome(results: Sequence[ProgramResult], *, interrupted: bool, error: str | None,
                leftovers: Sequence[str]) -> tuple[bool, int]:
    """(ok, exit code) of ``cpf run``/``cpf up`` (see the module's docstring)."""
    ok = (not interrupted and error is None and not leftovers and bool(results)
          and all(r.state == "EXITED" and not r.bad for r in results))
    if ok:
        return True, EXIT_OK
    return False, EXIT_INTERRUPTED if interrupted else EXIT_FAILED


def down_exit_code(results: Sequence[ProgramResult], *, leftovers: Sequence[str],
                   supervisord_killed: bool = False) -> int:
    """Exit code of ``cpf down`` (see the module's docstring)."""
    if any(r.bad for r in results) or leftovers or supervisord_killed:
        return EXIT_FAILED
    return EXIT_OK


def format_table(results: Sequence[ProgramResult]) -> list[str]:
    """The table of results, one line per program under a header."""
    rows = [("program", "pid", "state", "exit", "result")]
    for r in results:
        verdict = ("FAILED: " if r.failed else "KILLED: " if r.killed else "") + r.message
        rows.append((r.program, "-" if r.pid is None else str(r.pid), r.state,
                     "-" if r.exitstatus is None else str(r.exitstatus), verdict))
    widths = [max(len(row[k]) for row in rows) for k in range(4)]
    return ["  ".join(c.ljust(w) for c, w in zip(row[:4], widths, strict=True)) + "  " + row[4]
            for row in rows]


def verdict(ok: bool, interrupted: bool) -> str:
    return "ok" if ok else ("interrupted" if interrupted else "FAILED")


def write_result(info: RunInfo, results: Sequence[ProgramResult], *, ok: bool, rc: int,
                 interrupted: bool, error: str | None, leftovers: Sequence[str],
                 restarts: Mapping[str, int] | None = None) -> None:
    """Write ``RUN/result.json`` (atomically); ``restarts``: restarts per program."""
    doc = {
        "v": 1,
        "run_id": info.run_id,
        "fleet": info.fleet,
        "ok": ok,
        "rc": rc,
        "interrupted": interrupted,
        "error": error,
        "programs": [r.to_json() for r in results],
        "failed_logs": [r.log for r in results if r.failed],
        "killed": [r.program for r in results if r.killed],
        "leftovers_killed": list(leftovers),
        "restarts": dict(sorted((restarts or {}).items())),
        "out": info.out,
    }
    tmp = info.path / (RESULT_FILE + ".tmp")
    tmp.write_text(json.dumps(doc, indent=2, sort_keys=True))
    tmp.replace(info.path / RESULT_FILE)
