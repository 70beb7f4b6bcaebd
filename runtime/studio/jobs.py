"""Background jobs of the studio: real ``sphgraph run`` (and ``sphgraph compare``) processes.

A :class:`Job` starts ``python -m sphgraph.runtime.cli ARGS`` as a child process in its own
session (a Ctrl-C in the studio's terminal does not reach it; the studio stops it): forked
from the studio's warm launcher where it can (``studio/warm_start.py``: the same command,
without importing torch again), else started fresh. Runs get
``--control-stdin`` (``runtime/run_control.py``), so the job can pause, step and resume
between solver steps, and report progress on standard output (``@progress t=...``); the run's
MCAP file grows as it goes and the studio plays it while it is written. What "step" means:
run on to the next frame time given (the studio sends the next ``/particles`` frame), then
pause with the file written out; a solver step is never cut in half.

Stopping sends ``stop`` (the run finishes its MCAP file properly and exits 130), then SIGINT,
then SIGKILL, each after a grace period; :meth:`Jobs.stop_all` does that for every job, and
the studio calls :meth:`Jobs.close` (that, then the launcher) when it shuts down, so no process
outlives it.
"""
from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from pathlib import Path
from typing import Callable, Sequence

from sphgraph.runtime.studio.warm_start import WarmLauncher, WarmProcess

__all__ = ["Job", "Jobs"]

_DONE = re.compile(r": (\d+) steps to t = ([-+.\deE]+) s")
STATES = ("starting", "running", "paused", "done", "failed", "stopped")


class Job:
    def __init__(self, name: str, args: Sequence[str], *, end_time: float | None = None,
                 control: bool = True, out_dir: Path | None = None,
                 on_change: Callable[["Job"], None] | None = None):
        self.name = name
        self.args = list(args) + (["--control-stdin"] if control else [])
        self.argv = [sys.executable, "-m", "sphgraph.runtime.cli", *self.args]
        self.end_time = end_time
        self.control = control
        self.out_dir = out_dir
        self.state = "starting"
        self.time = 0.0          # simulated time reached [s]
        self.steps = 0
        self.returncode: int | None = None
        self.lines: deque[str] = deque(maxlen=200)
        self.error: str | None = None
        self.started = self.ended = None
        self._on_change = on_change
        self._proc: subprocess.Popen | WarmProcess | None = None
        self.warm = False        # whether the process was forked from the warm launcher
        self._lock = threading.Lock()
        self._reader: threading.Thread | None = None

    # -- life cycle --------------------------------------------------------------------------
    def start(self, launcher: WarmLauncher | None = None) -> "Job":
        """Start the process: forked from ``launcher`` where it can (a warm start,
        ``studio/warm_start.py``), else a fresh ``python -m sphgraph.runtime.cli``."""
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self._proc = None if launcher is None else launcher.spawn(self.args, env)
        self.warm = self._proc is not None
        if self._proc is None:
            self._proc = subprocess.Popen(
                self.argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT, text=True, bufsize=1, env=env, start_new_session=True)
        self.started = time.time()
        self.state = "running"
        self._reader = threading.Thread(target=self._read, name=f"job-{self.name}", daemon=True)
        self._reader.start()
        self._changed()
        return self

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc else None

    @property
    def alive(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    @property
    def progress(self) -> float:
        """Fraction done, 0..1 (1 when finished well)."""
        if self.state == "done":
            return 1.0
        if not self.end_time:
            return 0.0
        return max(0.0, min(1.0, self.time / self.end_time))

    def _read(self) -> None:
        assert self._proc is not None and self._proc.stdout is not None
        for raw in self._proc.stdout:
            line = raw.rstrip("\n")
            if line.startswith("@"):
                self._protocol(line)
            elif line.strip():
                self.lines.append(line)
                done = _DONE.search(line)     # the run's last line: "...: N steps to t = T s"
                if done:
                    self.steps, self.time = int(done.group(1)), float(done.group(2))
                if line.startswith("error:"):
                    self.error = line[len("error:"):].strip()
        rc = self._proc.wait()
        with self._lock:
            self.returncode = rc
            self.ended = time.time()
            if self.state != "stopped":
                self.state = "done" if rc == 0 else "failed"
            if rc not in (0, 130) and self.error is None:
                self.error = self.lines[-1] if self.lines else f"exit code {rc}"
        self._changed()

    def _protocol(self, line: str) -> None:
        word, *rest = line[1:].split()
        values = dict(item.split("=", 1) for item in rest if "=" in item)
        with self._lock:
            if "t" in values:
                self.time = float(values["t"])
            if "step" in values:
                self.steps = int(values["step"])
            if word == "paused":
                self.state = "paused"
            elif word in ("running", "progress") and self.state in ("paused", "starting"):
                self.state = "running"
            elif word == "error":
                self.lines.append(line)
        self._changed()

    def _changed(self) -> None:
        if self._on_change is not None:
            try:
                self._on_change(self)
            except Exception:  # a GUI callback must not kill the reader
                pass

    # -- commands ----------------------------------------------------------------------------
    def send(self, command: str) -> bool:
        if not (self.control and self.alive and self._proc and self._proc.stdin):
            return False
        try:
            self._proc.stdin.write(command + "\n")
            self._proc.stdin.flush()
            return True
        except (BrokenPipeError, OSError, ValueError):
            return False

    def pause(self) -> bool:
        return self.send("pause")

    def resume(self) -> bool:
        return self.send("resume")

    def step(self, until: float | None = None) -> bool:
        return self.send("step" if until is None else f"step {until!r}")

    def stop(self, grace: float = 5.0) -> None:
        """Stop and wait: ``stop`` command, then SIGINT, then SIGKILL (each after ``grace``)."""
        if not self.alive:
            return
        with self._lock:
            self.state = "stopped"
        proc = self._proc
        assert proc is not None
        attempts = ([lambda: self.send("stop")] if self.control else []) + [
            lambda: _signal(proc, signal.SIGINT), lambda: _signal(proc, signal.SIGKILL)]
        for attempt in attempts:
            attempt()
            try:
                proc.wait(grace)
                break
            except subprocess.TimeoutExpired:
                continue
        if self._reader is not None:
            self._reader.join(grace)
        self._changed()

    def wait(self, timeout: float | None = None) -> int | None:
        if self._proc is None:
            return None
        try:
            self._proc.wait(timeout)
        except subprocess.TimeoutExpired:
            return None
        if self._reader is not None:
            self._reader.join(timeout)
        return self.returncode

    def describe(self) -> str:
        where = f"t = {self.time:.3f}" + (f" / {self.end_time:g} s" if self.end_time else " s")
        text = f"{self.name}: {self.state}, {where}"
        if self.error and self.state == "failed":
            text += f" ({self.error})"
        return text


def _signal(proc: subprocess.Popen | WarmProcess, sig: int) -> None:
    try:
        os.killpg(proc.pid, sig)   # its own session: the run and anything it started
    except (ProcessLookupError, PermissionError):
        pass


class Jobs:
    """The studio's jobs by name; starting a job of a name stops the one before it. With
    ``warm`` the jobs are forked from a :class:`WarmLauncher` started now (each then starts in
    milliseconds instead of importing torch again; until it is ready, or where it cannot
    serve a job, jobs start cold); :meth:`close` ends it."""

    def __init__(self, warm: bool = False):
        self._jobs: dict[str, Job] = {}
        self._lock = threading.Lock()
        self.launcher = WarmLauncher.start() if warm else None

    def start(self, job: Job) -> Job:
        old = self.get(job.name)
        if old is not None:
            old.stop(grace=1.0)
        with self._lock:
            self._jobs[job.name] = job
        return job.start(self.launcher)

    def get(self, name: str) -> Job | None:
        with self._lock:
            return self._jobs.get(name)

    def all(self) -> list[Job]:
        with self._lock:
            return list(self._jobs.values())

    def running(self) -> list[Job]:
        return [j for j in self.all() if j.alive]

    def stop_all(self) -> None:
        for job in self.all():
            job.stop()

    def close(self) -> None:
        """Stop every job, then the warm launcher (idempotent)."""
        self.stop_all()
        if self.launcher is not None:
            self.launcher.close()
            self.launcher = None
