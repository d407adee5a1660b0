"""Which worker owns a sweep trial, and whether it is alive: a worker is its host, pid and
process start time (Linux ``/proc``), so that a reused pid is not taken for the worker."""

from __future__ import annotations

import os
import socket
from pathlib import Path
from typing import Any


def _proc_stat(pid: int) -> tuple[str, str] | None:
    """(state, start time in clock ticks since boot) of a process, from Linux /proc; None if
    there is no such process."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat.rsplit(")", 1)[1].split()
    return fields[0], fields[19]


def _proc_start(pid: int) -> str:
    """The start time of a process ('' if unknown); with the pid it identifies a process even
    after the pid is reused."""
    st = _proc_stat(pid)
    return st[1] if st else ""


def worker_identity() -> dict[str, Any]:
    pid = os.getpid()
    return {"host": socket.gethostname(), "pid": pid, "start": _proc_start(pid)}


def worker_alive(ident: dict[str, Any]) -> bool | None:
    """Is the worker that owns a trial alive? None: it ran on another host (cannot tell). A
    zombie (exited, not yet reaped by its parent) is dead."""
    if ident.get("host") != socket.gethostname():
        return None
    pid = int(ident.get("pid", -1))
    if pid <= 0:
        return False
    if Path("/proc").is_dir():
        st = _proc_stat(pid)
        if st is None or st[0] in ("Z", "X", "x"):
            return False
        return not ident.get("start") or st[1] == ident["start"]
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
