"""Least privilege: the system users a fleet runs as, and who owns what of a run.

When the launcher runs as root (effective uid 0) every program of the run runs as its own
unprivileged system user (supervisord's ``user=``), and each holds only its own
credentials:

=====================  ==========================================================
system user            runs / owns
=====================  ==========================================================
``cpf-shim``           the shim (the Zenoh router); owns ``RUN/credentials.txt`` (0600)
``cpf-logger``         the logger; owns ``RUN/secrets/logger`` (0600) and, during the run,
                       the trace ``--out`` (0600, created by the launcher and handed over)
``cpf-operator``       owns ``RUN/secrets/operator`` (0600); no program runs as it: the
                       launcher's own session and ``cpf topology`` run by root read it as
                       root (``sudo -u cpf-operator cpf topology ...`` delegates the right)
``cpf-v<i>``           vehicle i; owns ``RUN/secrets/vehicle-<i>`` (0600) and
                       ``RUN/state/vehicle-<i>/`` (0700).  One user per vehicle id, so no
                       vehicle can read another's password or state.
=====================  ==========================================================

Missing users are created (:func:`ensure_accounts`: ``useradd --system --no-create-home
--home-dir /nonexistent --shell /usr/sbin/nologin --user-group``) and are kept for later
runs.  Everything else of the run directory is root's: ``RUN`` (0755) and the files every
program reads (``run.json``, ``scenario.toml``, ``gains.json``, ``processes.json``: 0644),
``RUN/secrets/`` (0711: enterable, not listable), ``RUN/logs/`` (0700, written by
supervisord), ``supervisord.conf``, the XML-RPC socket (0700).

When the launcher does not run as root nothing of this applies: every program runs as
the invoking user, as the launcher does, and the trace is written by the logger itself.
"""

from __future__ import annotations

import os
import pwd
import shutil
import stat
import subprocess
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from cpf.deploy.programs import LaunchError, Program
from cpf.messages import Role, user_name
from cpf.rundir import Owner

SHIM_USER = "cpf-shim"
LOGGER_USER = "cpf-logger"
OPERATOR_USER = "cpf-operator"
#: Shells that refuse a login, in order of preference.
NOLOGIN = ("/usr/sbin/nologin", "/sbin/nologin", "/bin/false")
#: Times ``useradd`` is retried when another process holds the lock on /etc/passwd.
USERADD_TRIES = 5
#: Mode of the trace while the logger writes it, and once the launcher took it back.
TRACE_MODE_RUNNING = 0o600
TRACE_MODE_DONE = 0o644


def vehicle_user(vid: int) -> str:
    """The system user of vehicle ``vid``: ``cpf-v<vid>``."""
    return f"cpf-v{int(vid)}"


def privileged() -> bool:
    """The launcher runs as root, so the programs run as their own system users."""
    return os.geteuid() == 0


@dataclass(frozen=True)
class Account:
    """One system user: its name, uid and primary gid."""

    name: str
    uid: int
    gid: int

    @property
    def owner(self) -> Owner:
        return (self.uid, self.gid)


@dataclass(frozen=True)
class FleetAccounts:
    """The system users of one run.

    Attributes:
        programs: supervisord program name (``shim``, ``logger``, ``vehicle-<i>``) -> its
            account.
        operator: the owner of the operator's secret.
    """

    programs: Mapping[str, Account]
    operator: Account

    @property
    def users(self) -> dict[str, str]:
        """Program name -> system user name (for ``supervisord.conf``)."""
        return {name: a.name for name, a in self.programs.items()}

    def secret_owners(self, programs: Sequence[Program]) -> dict[str, Owner]:
        """Zenoh user (``logger``, ``operator``, ``vehicle-<i>``) -> owner of its secret."""
        out = {user_name(Role.OPERATOR): self.operator.owner}
        for p in programs:
            if p.role is not Role.SHIM:
                out[user_name(p.role, p.ident)] = self.programs[p.name].owner
        return out


def account_names(programs: Iterable[Program]) -> dict[str, str]:
    """Program name -> the system user it runs as when the launcher is root."""
    out = {}
    for p in programs:
        out[p.name] = (SHIM_USER if p.role is Role.SHIM else LOGGER_USER
                       if p.role is Role.LOGGER else vehicle_user(p.ident))
    return out


def ensure_accounts(programs: Sequence[Program]) -> FleetAccounts:
    """The accounts of ``programs`` and the operator, creating the missing system users
    (root only; LaunchError with one line saying what to do if that fails)."""
    names = account_names(programs)
    accounts = {n: ensure_user(u) for n, u in names.items()}
    return FleetAccounts(accounts, ensure_user(OPERATOR_USER))


def _lookup(name: str) -> Account | None:
    try:
        pw = pwd.getpwnam(name)
    except KeyError:
        return None
    if pw.pw_uid == 0:
        raise LaunchError(f"system user {name} has uid 0: the fleet will not run as root "
                          "under another name; give it its own uid")
    return Account(name, pw.pw_uid, pw.pw_gid)


def ensure_user(name: str) -> Account:
    """The system user ``name``, created with ``useradd --system`` if it does not exist."""
    found = _lookup(name)
    if found is not None:
        return found
    useradd = shutil.which("useradd") or next(
        (p for p in ("/usr/sbin/useradd", "/sbin/useradd") if os.access(p, os.X_OK)), None)
    if useradd is None:
        raise LaunchError(f"cannot create the system user {name} for the fleet: no useradd; "
                          f"create it (adduser --system --group {name}) or run cpf as a "
                          "non-root user")
    shell = next((s for s in NOLOGIN if os.access(s, os.X_OK)), NOLOGIN[-1])
    argv = [useradd, "--system", "--no-create-home", "--home-dir", "/nonexistent",
            "--shell", shell, "--user-group", "--comment", "cpf-fleet run", name]
    why = ""
    for attempt in range(USERADD_TRIES):
        res = subprocess.run(argv, capture_output=True, text=True, check=False)
        found = _lookup(name)  # created by us, or by a concurrent launcher (exit 9)
        if found is not None:
            return found
        why = (res.stderr.strip().splitlines() or [f"exit status {res.returncode}"])[-1]
        if res.returncode != 10:  # 10: cannot lock /etc/passwd (someone else is editing)
            break
        time.sleep(0.2 * (attempt + 1))
    raise LaunchError(f"cannot create the system user {name} for the fleet ({why}); create "
                      f"it (useradd --system --user-group {name}) or run cpf as a non-root "
                      "user")


def require_usable(paths: Iterable[Path]) -> None:
    """LaunchError unless other users may use each of ``paths`` itself: read and enter a
    directory, read a file (and execute it when its owner may).  Directories above a path
    that they may not enter are the business of :mod:`cpf.deploy.fsview`."""
    for p in paths:
        try:
            mode = os.stat(p).st_mode
        except OSError as exc:
            raise LaunchError(f"the fleet needs {p}: {exc.strerror}") from None
        need = (stat.S_IROTH | stat.S_IXOTH if stat.S_ISDIR(mode) else
                stat.S_IROTH | (stat.S_IXOTH if mode & stat.S_IXUSR else 0))
        if mode & need != need:
            raise LaunchError(
                f"the fleet's users ({LOGGER_USER}, {SHIM_USER}, cpf-v<i>) cannot use {p} "
                f"(mode {stat.S_IMODE(mode):04o}): make it readable by others, or run cpf as "
                "a non-root user")


# --------------------------------------------------------------------------- the trace


def hand_over_trace(out: Path, logger: Account) -> None:
    """Create (or truncate) the trace ``out`` and give it to the logger's user (0600), so
    the logger writes it in place without any right on its directory.

    The file is opened without following a symbolic link and must be a regular file
    with one link: root never truncates or chowns anything else on the logger's behalf.
    """
    try:
        fd = os.open(out, os.O_WRONLY | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK
                     | os.O_CLOEXEC, TRACE_MODE_RUNNING)
    except OSError as exc:
        raise LaunchError(f"--out {out}: cannot create the trace: {exc.strerror}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or st.st_nlink != 1:
            raise LaunchError(f"--out {out}: not a regular file with a single link")
        try:
            os.ftruncate(fd, 0)
            os.fchmod(fd, TRACE_MODE_RUNNING)
            os.fchown(fd, logger.uid, logger.gid)
        except OSError as exc:
            raise LaunchError(f"--out {out}: cannot give the trace to {logger.name}: "
                              f"{exc.strerror}") from None
    finally:
        os.close(fd)


def take_back_trace(out: str | Path, logger_uid: int | None = None) -> bool:
    """Give the trace back to the invoking user (root), mode 0644, once the logger is
    gone; True if it did.  An empty one (the logger never started) is removed, as if the
    launcher had never created it.

    Only a regular file owned by the logger's user is touched (opened without following
    a symbolic link), so this is a no-op when the run was not privileged.  ``logger_uid``:
    that user's uid (default: the uid of ``cpf-logger``)."""
    if logger_uid is None:
        try:
            logger_uid = pwd.getpwnam(LOGGER_USER).pw_uid
        except KeyError:
            return False
    try:
        fd = os.open(out, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError:
        return False
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or st.st_uid != logger_uid:
            return False
        try:
            if st.st_size == 0:
                now = os.lstat(out)
                if (now.st_dev, now.st_ino) == (st.st_dev, st.st_ino):
                    os.unlink(out)
                return False
            os.fchown(fd, os.geteuid(), os.getegid())
            os.fchmod(fd, TRACE_MODE_DONE)
        except OSError:
            return False
        return True
    finally:
        os.close(fd)
