"""What a worker does with one job: run its command as a child process, then read its results.

The command (``sphgraph run GRAPH --out DIR ...``, or a function through ``call.py``) runs as a
child process with its own thread count (``OMP_NUM_THREADS`` and friends = the job's CPUs),
output to ``DIR/run.log``. A crashed or killed run cannot take the worker down, and the worker's
death takes the run with it: on Linux the child asks the kernel for SIGKILL when its parent
dies (``prctl(PR_SET_PDEATHSIG)``), so a killed Ray worker leaves no orphan. The child runs in a
session of its own, so a terminal's Ctrl-C reaches the sweep's driver only, which cancels the
tasks (and writes ``jobs.STOP`` into their folders); a cancelled task stops its run with SIGINT
(the run closes its log properly), then SIGKILL if it has not ended within ``STOP_GRACE_S``.

Exit status 0 (and 3, a numerical blow-up, for runs: a result, recorded and not retried) gives
a result, written with the job's key to ``done.json``; anything else raises :class:`RunFailed`
with the run's one-line error, which the executor retries once. This module does not import
Ray: the executor wraps :func:`execute` in ``ray.remote``.
"""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from sphgraph.nodes.errors import NumericalError
from sphgraph.runtime.sweep import jobs

EXIT_BLOWUP = NumericalError.exit_code
STOP_GRACE_S = 10.0
WAIT_SLICE_S = 0.2
THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


class RunFailed(RuntimeError):
    """A run ended without a result; the message is one line (the run's error, or how it died)."""


def _child_setup():
    """The child's pre-exec hook: SIGINT back to its default and unblocked (a Ray worker blocks
    it, and the mask would pass through exec, so the run could not be stopped gracefully); on
    Linux, SIGKILL when the parent dies (prctl PR_SET_PDEATHSIG, resolved here, before the
    fork)."""
    prctl = None
    if sys.platform.startswith("linux"):
        import ctypes
        try:
            prctl = ctypes.CDLL(None, use_errno=True).prctl
        except (OSError, AttributeError):
            prctl = None
    parent = os.getpid()

    def hook():
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        if prctl is not None:
            prctl(1, signal.SIGKILL)      # PR_SET_PDEATHSIG
            if os.getppid() != parent:    # the parent died before the call
                os._exit(1)
    return hook


def _where() -> dict[str, Any]:
    info: dict[str, Any] = {"host": socket.gethostname(), "pid": os.getpid()}
    ray = sys.modules.get("ray")
    # only inside a connected worker: the runtime context of an uninitialised Ray would start one
    if ray is not None and getattr(ray, "is_initialized", lambda: False)():
        try:
            ctx = ray.get_runtime_context()
            info.update(node=ctx.get_node_id(), worker=ctx.get_worker_id())
        except Exception:  # a driver, not a worker
            pass
    return info


def execute(job: dict[str, Any]) -> dict[str, Any]:
    """Run one job (a ``jobs.Job`` as a dict) and return its result (also in ``done.json``)."""
    folder = Path(job["dir"])
    folder.mkdir(parents=True, exist_ok=True)
    attempt = 1 + sum(1 for r in jobs.read_attempts(folder) if r.get("event") == "start")
    log = folder / jobs.LOG
    if attempt > 1 and log.exists():
        log.replace(folder / f"run.attempt{attempt - 1}.log")
    for name in (jobs.DONE, jobs.MCAP, jobs.RESULT, jobs.STOP):
        (folder / name).unlink(missing_ok=True)
    jobs.append_attempt(folder, {"event": "start", "attempt": attempt, "time": time.time(),
                                 **_where()})
    env = dict(os.environ)
    env.update({v: str(job["threads"]) for v in THREAD_VARS})
    cwd = job["cwd"] if Path(job["cwd"]).is_dir() else str(folder)
    t0 = time.perf_counter()
    with open(log, "w") as out:
        child = subprocess.Popen(job["argv"], cwd=cwd, env=env, stdin=subprocess.DEVNULL,
                                 stdout=out, stderr=subprocess.STDOUT, start_new_session=True,
                                 preexec_fn=_child_setup())
        jobs.append_attempt(folder, {"event": "child", "attempt": attempt, "pid": child.pid})
        try:
            rc, cpu_s = _wait(child, folder / jobs.STOP)
        except BaseException:             # ray.cancel or the driver's stop file (_wait)
            rc = _stop(child)
            jobs.append_attempt(folder, {"event": "end", "attempt": attempt, "rc": rc,
                                         "cancelled": True, "time": time.time()})
            raise
    process_s = time.perf_counter() - t0
    error = one_line_error(log, rc)
    jobs.append_attempt(folder, {"event": "end", "attempt": attempt, "rc": rc,
                                 "error": error, "time": time.time()})
    blowup = job["kind"] == "run" and rc == EXIT_BLOWUP
    if rc != 0 and not blowup:
        raise RunFailed(error)
    summary = last_json_line(log) or {}
    result: dict[str, Any] = {"status": "blow-up" if blowup else "ok", "attempts": attempt,
                              "process_s": process_s, "cpu_s": cpu_s,
                              "host": socket.gethostname()}
    if blowup:
        result["error"] = error
    from sphgraph.runtime.sweep.metrics import collect
    result.update(collect(job, summary, folder))
    jobs.write_done(folder, job["key"], result)
    return result


def _wait(child: subprocess.Popen, stop: Path) -> tuple[int, float | None]:
    """(exit status, CPU seconds of the run) once it ends. Waits in short slices: ray.cancel
    raises KeyboardInterrupt between Python bytecodes, which a blocking waitpid would hold off
    until the run ends. The CPU time is the child's own (wait4's resource usage).

    The file ``stop`` (the driver writes it on Ctrl-C, beside its ``ray.cancel``) raises the
    same KeyboardInterrupt: Ray's soft cancellation of a running task was seen not to arrive at
    all on a loaded machine, leaving the run going until the driver's force-kill."""
    if not hasattr(os, "wait4"):
        while True:
            if stop.exists():
                raise KeyboardInterrupt(f"{stop} asks the run to stop")
            try:
                return child.wait(timeout=WAIT_SLICE_S), None
            except subprocess.TimeoutExpired:
                continue
    while True:
        if stop.exists():
            raise KeyboardInterrupt(f"{stop} asks the run to stop")
        pid, status, usage = os.wait4(child.pid, os.WNOHANG)
        if pid:
            child.returncode = os.waitstatus_to_exitcode(status)
            return child.returncode, usage.ru_utime + usage.ru_stime
        time.sleep(WAIT_SLICE_S)


def _stop(child: subprocess.Popen) -> int:
    """SIGINT to the run's process group (it closes its log), SIGKILL after the grace time."""
    for sig, grace in ((signal.SIGINT, STOP_GRACE_S), (signal.SIGKILL, 5.0)):
        try:
            os.killpg(child.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass
        try:
            return child.wait(timeout=grace)
        except subprocess.TimeoutExpired:
            continue
    return child.wait()


def one_line_error(log: Path, rc: int) -> str | None:
    """The run's own ``error: ...`` line, or how it ended (signal, exit status)."""
    if rc == 0:
        return None
    try:
        lines = log.read_text(errors="replace").splitlines()
    except OSError:
        lines = []
    for line in reversed(lines):
        if line.startswith("error: "):
            return line[len("error: "):].strip()
    if rc < 0:
        try:
            name = signal.Signals(-rc).name
        except ValueError:
            name = f"signal {-rc}"
        return f"killed by {name}"
    last = next((ln.strip() for ln in reversed(lines) if ln.strip()), "")
    return f"exit status {rc}" + (f": {last[:300]}" if last else "")


def last_json_line(log: Path) -> dict[str, Any] | None:
    """The last line of the log that is a JSON object (``sphgraph run --json``'s summary)."""
    try:
        text = log.read_text(errors="replace")
    except OSError:
        return None
    return last_json_object(text)


def last_json_object(text: str) -> dict[str, Any] | None:
    """The last line of ``text`` that is a JSON object (``sphgraph run --json``'s summary in
    a run's output), None if none is."""
    for line in reversed(text.splitlines()):
        line = line.strip()
        if line.startswith("{") and line.endswith("}"):
            try:
                data = json.loads(line)
            except ValueError:
                continue
            if isinstance(data, dict):
                return data
    return None
