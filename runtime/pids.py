"""Whether a process id names a running process on this host: the one check the run folder's
lock (runtime/outdir.py: a lock whose holder has gone is stale) and the studio's warm launcher
(runtime/studio/warm_start.py: a job whose launcher has gone) share.
"""
from __future__ import annotations

import os


def pid_alive(pid: int) -> bool:
    """Whether a process with this pid runs on this host (another user's counts). A zombie
    (exited, not yet reaped: in a container whose first process reaps nothing, a killed run
    stays one) does not run and holds nothing."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except OSError:
        return False
    return not _zombie(pid)


def _zombie(pid: int) -> bool:
    """Linux: the process's state in /proc is Z; elsewhere (no /proc) False."""
    try:       # bytes: the name in parentheses is any 15 bytes, maybe half a UTF-8 character
        with open(f"/proc/{pid}/stat", "rb") as f:
            return f.read().rsplit(b")", 1)[1].split()[0] == b"Z"
    except (OSError, IndexError, ValueError):
        return False
