"""The file system as the fleet's users see it, when it runs as unprivileged users.

The programs of a privileged run (see :mod:`cpf.deploy.accounts`) must reach the Python
interpreter and its libraries, the ``cpf`` package, the run directory and the trace.
Where one of these lies below a directory that other users may not enter -- root's home
(``/root``, mode 0700, where pyenv puts the interpreter), pytest's ``/tmp/pytest-of-root``,
any private directory -- supervisord and its programs are started in a private mount
namespace in which each such directory is replaced by an empty tmpfs (mode 0755) holding
only the paths the fleet needs, bind-mounted from the real ones at the same places.  So
every path is the same inside and outside, nothing else of the hidden directory is
visible to the fleet (not even to supervisord), and nothing is changed outside: the
mounts disappear with the namespace, i.e. with supervisord.  Nothing is masked when
every path is reachable already.

:func:`plan` decides (pure); ``fsview.py --expose PATH ... -- CMD ...``
(run as root; the launcher runs this file as a script, see :func:`command`) sets up the
namespace and then executes CMD in it.  It needs the right to
create a mount namespace (CAP_SYS_ADMIN; Linux); without it the run fails at start with
one line naming the path that could not be exposed.
"""

from __future__ import annotations

import argparse
import ctypes
import ctypes.util
import os
import stat
import sys
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

CLONE_NEWNS = 0x00020000
MS_NOSUID, MS_NODEV, MS_BIND, MS_REC, MS_PRIVATE = 2, 4, 4096, 16384, 1 << 18


def enterable_by_others(path: Path) -> bool:
    """Users other than the owner and its group may enter ``path`` (mode o+x)."""
    try:
        return bool(os.stat(path).st_mode & stat.S_IXOTH)
    except OSError:
        return False


@dataclass(frozen=True)
class Mask:
    """A directory the fleet may not enter, replaced by a tmpfs showing only ``exposed``
    (each below ``hidden``, bind-mounted at the same path)."""

    hidden: Path
    exposed: tuple[Path, ...]


def _minimal(paths: Iterable[Path]) -> list[Path]:
    """``paths`` (made absolute) without those inside another one of them, sorted."""
    out: list[Path] = []
    for p in sorted({Path(os.path.abspath(p)) for p in paths}):
        if not any(p == q or q in p.parents for q in out):
            out.append(p)
    return out


def plan(paths: Iterable[Path],
         enterable: Callable[[Path], bool] = enterable_by_others) -> tuple[Mask, ...]:
    """The masks that make every path of ``paths`` reachable by other users: for each path,
    its topmost ancestor that they may not enter hides it; () when every path is
    reachable (each path's own mode is the caller's business)."""
    hidden: dict[Path, list[Path]] = {}
    for p in _minimal(paths):
        for a in reversed(p.parents):  # from "/" down
            if a != Path("/") and not enterable(a):
                hidden.setdefault(a, []).append(p)
                break
    return tuple(Mask(h, tuple(ps)) for h, ps in sorted(hidden.items()))


def command(masks: Sequence[Mask], python: str, argv: Sequence[str]) -> list[str]:
    """``argv`` run in the fleet's view (``argv`` itself when there is nothing to mask)."""
    if not masks:
        return list(argv)
    exposed = [str(p) for m in masks for p in m.exposed]
    # this file as a script in isolated mode (-I: no script directory on sys.path, where
    # deploy/operator.py would shadow the standard library's operator; no PYTHON* variables)
    return [python, "-I", str(Path(__file__).resolve()),
            *(a for p in exposed for a in ("--expose", p)), "--", *argv]


# --------------------------------------------------------------------------- the namespace


class ViewError(OSError):
    pass


def _libc() -> ctypes.CDLL:
    name = ctypes.util.find_library("c")
    if not sys.platform.startswith("linux") or name is None:
        raise ViewError("private mount namespaces need Linux")
    return ctypes.CDLL(name, use_errno=True)


def _check(rc: int, what: str) -> None:
    if rc != 0:
        err = ctypes.get_errno()
        raise ViewError(err, f"{what}: {os.strerror(err)}")


def enter(masks: Sequence[Mask]) -> None:
    """Move this process into a new private mount namespace and apply ``masks`` there."""
    libc = _libc()
    libc.mount.argtypes = [ctypes.c_char_p, ctypes.c_char_p, ctypes.c_char_p,
                           ctypes.c_ulong, ctypes.c_char_p]
    _check(libc.unshare(CLONE_NEWNS), "cannot create a mount namespace (unshare)")
    # nothing mounted here may propagate back to the host's mounts
    _check(libc.mount(b"none", b"/", None, MS_REC | MS_PRIVATE, None),
           "cannot make / private in the new mount namespace")
    for m in masks:
        fds = {}
        try:
            for p in m.exposed:  # held open: they are hidden once the tmpfs is mounted
                fds[p] = os.open(p, os.O_PATH | os.O_CLOEXEC)
            _check(libc.mount(b"tmpfs", os.fsencode(m.hidden), b"tmpfs",
                              MS_NOSUID | MS_NODEV, b"mode=0755,size=1m,nr_inodes=4096"),
                   f"cannot hide {m.hidden} (tmpfs)")
            for p, fd in fds.items():
                rel = p.relative_to(m.hidden)
                d = m.hidden
                for part in rel.parts[:-1]:
                    d = d / part
                    if not d.is_dir():
                        d.mkdir()
                        os.chmod(d, 0o755)
                if stat.S_ISDIR(os.fstat(fd).st_mode):
                    p.mkdir(exist_ok=True)
                else:
                    p.touch()
                _check(libc.mount(os.fsencode(f"/proc/self/fd/{fd}"), os.fsencode(p), None,
                                  MS_BIND | MS_REC, None),
                       f"cannot expose {p} (bind mount)")
        finally:
            for fd in fds.values():
                os.close(fd)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="fsview.py",
        description="Run CMD in a private mount namespace in which only the given paths "
                    "are visible below the directories other users may not enter.")
    parser.add_argument("--expose", action="append", default=[], metavar="PATH")
    parser.add_argument("cmd", nargs=argparse.REMAINDER, metavar="-- CMD ...")
    args = parser.parse_args(argv)
    cmd = args.cmd[1:] if args.cmd[:1] == ["--"] else args.cmd
    if not cmd:
        parser.error("no command")
    masks = plan(Path(p) for p in args.expose)
    try:
        enter(masks)
    except (OSError, ValueError) as exc:
        print(f"cpf: cannot give the fleet's users a view of "
              f"{', '.join(args.expose)}: {exc}", file=sys.stderr, flush=True)
        return 1
    os.execv(cmd[0], cmd)
    return 1  # not reached


if __name__ == "__main__":
    sys.exit(main())
