"""Warm starts for the studio's jobs: ``sphgraph`` commands forked from a launcher process that
has already imported torch and sphgraph.

A cold ``python -m sphgraph.runtime.cli run ...`` spends most of a short run before its first
step: importing torch alone takes about 1.6 s on the 2-core VM, where the splash preview's whole
simulation takes 0.3 s (docs/benchmarks.md). The studio re-runs the preview after every tweak,
so it starts one :class:`WarmLauncher` at start-up: a child process that imports what a run
needs (:data:`PRELOAD`) and then only waits. Each job is then forked from it: the fork has
everything imported and nothing else done, so every job starts from the same state, as a fresh
process would, and in milliseconds.

The fork is a real process in its own session, with the job's own pipes as its standard input,
output and error (passed over a Unix socket, ``SCM_RIGHTS``), so the studio pauses, steps and
stops it exactly as a cold one (its ``--control-stdin`` protocol, then signals to its process
group). The launcher reaps it and sends its exit code back. What stays cold:

* a job whose working directory, or any environment variable that a library reads once as it
  loads (:data:`READ_AT_LOAD`: OpenMP's ``OMP_NUM_THREADS``, torch's, CUDA's, the loader's,
  Python's own), differs from the launcher's: in the fork it would not apply. The rest of a
  job's environment is its own (set in the fork before the command runs; sphgraph reads its
  ``SPHGRAPH_*`` switches when it uses them);
* every job until the launcher is ready (its own imports, about 2 s), and after it has gone;
* platforms without ``fork`` or ``socket.send_fds`` (the launcher is then never started).

The launcher runs no torch operation, so no OpenMP or CUDA state exists to be forked; code
edited on disk while the studio runs reaches a job only after the studio restarts (as for the
studio itself). The launcher process's own code is ``runtime/studio/warm_serve.py``.
"""
from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
from typing import Sequence

from sphgraph.runtime.pids import pid_alive

__all__ = ["WarmLauncher", "WarmProcess", "PRELOAD"]

# what the launcher imports before it serves: the CLI with every command's module (its parser
# imports them), the node registry and torch under them
PRELOAD = ("torch", "sphgraph.runtime.cli", "sphgraph.runtime.session")
# environment variables read when a library loads (in the launcher), not when it is used
READ_AT_LOAD = ("OMP_", "GOMP_", "KMP_", "MKL_", "OPENBLAS_", "TORCH_", "PYTORCH_", "CUDA_",
                "NVIDIA_", "TRITON_", "LD_", "MALLOC_", "GLIBC_", "PYTHON")
READY_TIMEOUT_S = 120.0
SPAWN_TIMEOUT_S = 30.0
MAX_MESSAGE = 1 << 20


def supported() -> bool:
    return hasattr(os, "fork") and hasattr(socket, "send_fds") and hasattr(socket, "AF_UNIX")


class WarmProcess:
    """A job forked by the launcher: the part of ``subprocess.Popen``'s interface that
    ``studio.jobs.Job`` uses (``pid``, ``stdin``, ``stdout``, ``poll``, ``wait``,
    ``returncode``)."""

    def __init__(self, pid: int, stdin, stdout, args: Sequence[str]):
        self.pid, self.stdin, self.stdout, self.args = pid, stdin, stdout, list(args)
        self.returncode: int | None = None
        self._done = threading.Event()

    def _exited(self, code: int) -> None:
        self.returncode = code
        self._done.set()

    def poll(self) -> int | None:
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        if not self._done.wait(timeout):
            raise subprocess.TimeoutExpired(self.args, timeout)
        return self.returncode


class WarmLauncher:
    """The launcher process and the studio's end of its socket. :meth:`spawn` forks a job from
    it, or returns None where the job must start cold (not ready yet, gone, or another
    environment); :meth:`close` ends the launcher (its jobs keep running: the studio stops them
    as it stops any job)."""

    def __init__(self):
        self._lock = threading.Lock()          # one request at a time on the socket
        self._children: dict[int, WarmProcess] = {}
        self._early: dict[int, int] = {}       # exit codes that came before their spawn ended
        self._replies: dict[int, dict] = {}    # spawn replies by request id
        self._requests = 0
        self._reply = threading.Condition()
        self._ready = threading.Event()
        self._gone = threading.Event()
        self.env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.cwd = os.getcwd()
        ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        self._sock = ours
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "sphgraph.runtime.studio.warm_serve", str(theirs.fileno())],
            pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL, env=self.env, cwd=self.cwd,
            start_new_session=True)
        theirs.close()
        self._reader = threading.Thread(target=self._read, name="warm-launcher", daemon=True)
        self._reader.start()

    @classmethod
    def start(cls) -> "WarmLauncher | None":
        """A launcher getting ready in the background, or None where warm starts cannot work
        (no fork or fd passing on this platform, or the process cannot start)."""
        if not supported():
            return None
        try:
            return cls()
        except OSError:
            return None

    @property
    def ready(self) -> bool:
        return self._ready.is_set() and not self._gone.is_set()

    def wait_ready(self, timeout: float = READY_TIMEOUT_S) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end and not self._gone.is_set():
            if self._ready.wait(0.05):
                return not self._gone.is_set()
        return self.ready

    def spawn(self, args: Sequence[str], env: dict | None = None) -> WarmProcess | None:
        """``python -m sphgraph.runtime.cli ARGS`` forked from the launcher, its stdin a pipe
        and its stdout and stderr one pipe (text, line-buffered: as the studio's Popen); None
        where it must start cold."""
        env = self.env if env is None else env
        if not self.ready or _at_load(env) != _at_load(self.env) or os.getcwd() != self.cwd:
            return None
        in_r, in_w = os.pipe()
        out_r, out_w = os.pipe()
        try:
            with self._lock:
                self._requests += 1
                rid = self._requests
                request = json.dumps({"id": rid, "args": list(args), "env": env}).encode()
                socket.send_fds(self._sock, [request], [in_r, out_w, out_w])
                reply = self._reply_to(rid)
        except OSError:
            reply = None
        finally:
            os.close(in_r)
            os.close(out_w)
        if reply is None or "pid" not in reply:
            os.close(in_w)
            os.close(out_r)
            if reply is None:       # no answer: a fork may exist, so no further requests
                self.close()
            return None
        proc = WarmProcess(reply["pid"], open(in_w, "w", buffering=1),
                           open(out_r, "r", buffering=1), args)
        with self._reply:
            code = self._early.pop(proc.pid, None)
            if code is None:
                self._children[proc.pid] = proc
            orphan = code is None and self._gone.is_set()   # the reader has swept already
            if orphan:
                self._children.pop(proc.pid)
        if code is not None:
            proc._exited(code)
        elif orphan:
            threading.Thread(target=_wait_for_pid, args=(proc,), daemon=True).start()
        return proc

    def _reply_to(self, rid: int, timeout: float = SPAWN_TIMEOUT_S) -> dict | None:
        """The launcher's answer to request ``rid``: the fork's pid (it has its own session
        by then) or an error; None if the launcher went or did not answer in time."""
        with self._reply:
            end = time.monotonic() + timeout
            while rid not in self._replies:
                left = end - time.monotonic()
                if left <= 0 or self._gone.is_set():
                    return None
                self._reply.wait(left)
            return self._replies.pop(rid)

    def _read(self) -> None:
        """Messages from the launcher: ready, a fork's pid (the reply to a spawn), a child's
        exit code. At its end (the launcher gone) every child still running is waited for by
        its pid (:func:`_wait_for_pid`: its real exit code where this process is a subreaper,
        else unknown, -1)."""
        try:
            while True:
                data = self._sock.recv(MAX_MESSAGE)
                if not data:
                    break
                msg = json.loads(data)
                if msg.get("ready"):
                    self._ready.set()
                elif "exit" in msg:
                    with self._reply:
                        proc = self._children.pop(msg["exit"], None)
                        if proc is None:        # exited before spawn() registered it
                            self._early[msg["exit"]] = msg["code"]
                    if proc is not None:
                        proc._exited(msg["code"])
                else:
                    with self._reply:
                        self._replies[msg["id"]] = msg
                        self._reply.notify_all()
        except (OSError, ValueError, KeyError, TypeError):
            pass
        self._gone.set()
        with self._reply:
            self._reply.notify_all()
            orphans = list(self._children.values())
            self._children.clear()
        for proc in orphans:
            threading.Thread(target=_wait_for_pid, args=(proc,), daemon=True).start()

    def close(self) -> None:
        """End the launcher (idempotent); jobs it forked are not touched."""
        try:
            self._sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        try:
            self._proc.terminate()
            self._proc.wait(5.0)
        except (OSError, subprocess.TimeoutExpired):
            self._proc.kill()
            self._proc.wait()
        self._sock.close()


def _at_load(env: dict) -> dict:
    return {k: v for k, v in env.items() if k.startswith(READ_AT_LOAD)}


PR_SET_CHILD_SUBREAPER = 36     # <linux/prctl.h>
ORPHAN_GRACE_S = 2.0            # a job not (yet) this process's child and not running: how
                                # long its reparenting may still take before the code is -1


def become_subreaper() -> bool:
    """Make this process the reaper of its orphaned descendants (Linux:
    ``prctl(PR_SET_CHILD_SUBREAPER)``), so that a job forked by the launcher becomes this
    process's child if the launcher dies, and its exit code is read as a parent reads it
    (:func:`_wait_for_pid`). ``sphgraph studio`` calls it before it starts the launcher. The
    price: any other orphaned descendant of this process (a job's own child outliving it) is
    reparented here too and stays a zombie until this process ends. False where the platform
    does not offer it (then such a job's exit code is unknown, -1)."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        import ctypes
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(PR_SET_CHILD_SUBREAPER, 1, 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def _wait_for_pid(proc: WarmProcess) -> None:
    """Wait until a job whose launcher has gone has exited. Once it has been reparented to
    this process (a subreaper: :func:`become_subreaper`) its real exit code is read by
    ``waitpid``; otherwise (no subreaper, or another process reaped it) the wait ends when its
    process is gone or a zombie nobody here can reap, the exit code then unknown (-1)."""
    gone_since = None
    while True:
        try:
            pid, status = os.waitpid(proc.pid, os.WNOHANG)
        except ChildProcessError:      # not this process's child, or not yet reparented
            pid = status = None
        if pid:
            proc._exited(os.waitstatus_to_exitcode(status))
            return
        if pid is None and not pid_alive(proc.pid):
            gone_since = time.monotonic() if gone_since is None else gone_since
            if time.monotonic() - gone_since > ORPHAN_GRACE_S:
                proc._exited(-1)
                return
        time.sleep(0.05)
