"""An exclusive lock on an output folder, so that two builds never write into one folder.

The lock is a file, ``FOLDER/.meshloc-build.lock``, created with ``O_EXCL`` (exactly one
process can create it) and holding JSON: pid, host, start time and a random token. It is
removed when the holder ends (``finally``: errors and Ctrl-C included). A holder killed
outright leaves it behind; such a lock is *stale* when it names this host and a pid that no
longer runs, and is then taken over with a warning (the holder is dead, so nothing else can be
writing). A lock from another host is never taken over: this process cannot see whether that
build still runs, so the message says which file to delete once it is known not to.
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import socket
from collections.abc import Callable, Iterator
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from meshloc.errors import InputError

LOCK_FILE = ".meshloc-build.lock"


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` runs on this host (a pid of another user's process counts)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except OSError:  # pragma: no cover - e.g. Windows without that pid
        return False
    return True


def read_lock(path: Path) -> dict[str, Any] | None:
    """The holder recorded in a lock file; None when the file is gone; {} when unreadable."""
    try:
        d = json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError):
        return {}
    return d if isinstance(d, dict) else {}


def _holder(d: dict[str, Any]) -> str:
    return f"pid {d.get('pid')} on host {d.get('host')} (since {d.get('started')})"


@contextlib.contextmanager
def folder_lock(folder: str | Path, what: str = "build", say: Callable[[str], None] | None = None) -> Iterator[Path]:
    """Hold the lock of ``folder`` (created if needed) for the ``with`` block; InputError when another
    process holds it. ``say`` receives the warning line when a stale lock is taken over."""
    folder = Path(folder)
    path = folder / LOCK_FILE
    me = {"pid": os.getpid(), "host": socket.gethostname(),
          "started": datetime.now(timezone.utc).isoformat(timespec="seconds"), "what": what,
          "token": secrets.token_hex(8)}
    _acquire(path, me, say or (lambda msg: None))
    try:
        yield path
    finally:
        if (read_lock(path) or {}).get("token") == me["token"]:  # never remove a lock that is not ours
            path.unlink()


def _acquire(path: Path, me: dict[str, Any], say: Callable[[str], None]) -> None:
    folder = path.parent
    for _ in range(3):  # a lock released or taken over meanwhile: look again
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:
            held = read_lock(path)
            if held is None:
                continue
            if not held.get("pid") or not held.get("host"):
                raise InputError(folder, f"is locked by {path.name}, which is unreadable (a build starting "
                                         f"now, or a damaged lock); delete {path} if no build runs") from None
            if held["host"] != me["host"]:
                raise InputError(folder, f"another {held.get('what', 'build')} holds this folder: "
                                         f"{_holder(held)}; if it no longer runs there, delete {path}") from None
            if pid_alive(int(held["pid"])):
                raise InputError(folder, f"another {held.get('what', 'build')} is writing into this folder: "
                                         f"{_holder(held)}; wait for it to end or stop it") from None
            say(f"warning: {path}: taking over the stale lock of {_holder(held)}, which no longer runs")
            _break(path, held)
            continue
        except OSError as e:
            raise InputError(folder, f"cannot create the lock file {path.name} ({e.strerror})") from None
        with os.fdopen(fd, "w") as f:
            json.dump(me, f)
            f.flush()
            os.fsync(f.fileno())
        return
    raise InputError(folder, f"could not take the lock {path.name}: other processes keep taking it")


def _break(path: Path, stale: dict[str, Any]) -> None:
    """Remove the stale lock ``stale``, and only it: renamed aside first, so that when two processes
    take over the same stale lock, the second one's rename finds the first one's fresh lock,
    which it puts back."""
    aside = path.with_name(f"{path.name}.{secrets.token_hex(4)}.tmp")
    try:
        os.rename(path, aside)
    except FileNotFoundError:
        return
    if read_lock(aside) != stale:
        with contextlib.suppress(FileExistsError):
            os.link(aside, path)
    aside.unlink()
