"""The warm launcher's own side (runtime/studio/warm_start.py holds the studio's): the process
``WarmLauncher`` starts as ``python -m sphgraph.runtime.studio.warm_serve FD``. It imports
what a run needs (``warm_start.PRELOAD``), freezes its heap, says it is ready, then forks one
job per request that comes over the socket FD (the job's pipes with it, ``SCM_RIGHTS``), sends
back each job's pid once the job has its own session and, once reaped, its exit code; it ends
when the studio's end closes. It runs no torch operation itself, so every fork starts from the
state a fresh process reaches after its imports.
"""
from __future__ import annotations

import gc
import json
import os
import select
import signal
import socket
import sys

from sphgraph.runtime.studio.warm_start import MAX_MESSAGE, PRELOAD


def serve(fd: int) -> None:
    """The launcher: import :data:`PRELOAD`, say ready, then fork a job per request and send
    each one's pid and, once reaped, its exit code; ends when the studio's end closes."""
    import importlib
    sock = socket.socket(fileno=fd)
    for name in PRELOAD:
        importlib.import_module(name)
    from sphgraph.runtime import cli
    cli.build_parser()                         # the commands' modules, imported by the parser
    # what is imported now is never collected: out of the collector's reach, so that a job's
    # collections do not write to (and so copy) every page of it (the gc docs' advice for a
    # process that forks workers)
    gc.collect()
    gc.freeze()
    wake_r, wake_w = os.pipe()
    os.set_blocking(wake_w, False)
    signal.set_wakeup_fd(wake_w)
    signal.signal(signal.SIGCHLD, lambda *_: None)
    try:
        sock.send(json.dumps({"ready": True}).encode())
    except OSError:                            # the studio has gone already
        return
    while True:
        readable, _, _ = select.select([sock, wake_r], [], [])
        if wake_r in readable:
            os.read(wake_r, 4096)
        _reap(sock)
        if sock in readable:
            try:
                data, fds, _, _ = socket.recv_fds(sock, MAX_MESSAGE, 3)
            except OSError:
                break
            if not data:
                break
            request = json.loads(data)
            try:
                reply = {"pid": _fork_job(request["args"], request["env"], fds, sock,
                                          (wake_r, wake_w))}
            except OSError as e:               # no fork (EAGAIN, ENOMEM): the job starts cold
                reply = {"error": str(e)}
            for f in fds:
                os.close(f)
            try:
                sock.send(json.dumps({"id": request["id"], **reply}).encode())
            except OSError:
                break
    sock.close()


def _reap(sock: socket.socket) -> None:
    while True:
        try:
            pid, status = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            return
        if pid == 0:
            return
        try:
            sock.send(json.dumps({"exit": pid, "code": os.waitstatus_to_exitcode(status)})
                      .encode())
        except OSError:
            return


def _fork_job(args: list[str], env: dict, fds: list[int], sock: socket.socket,
              wake: tuple[int, int]) -> int:
    """Fork the job and return its pid once it has its own session (so that a signal to its
    process group reaches it from the first moment the studio knows the pid)."""
    import fcntl                               # POSIX only, as fork itself
    started_r, started_w = os.pipe()
    pid = os.fork()
    if pid:
        os.close(started_w)
        os.read(started_r, 1)                  # EOF once the child has its session (or died)
        os.close(started_r)
        return pid
    os.close(started_r)
    try:                                       # the job: a fresh process from here on
        os.setsid()
        os.close(started_w)
        signal.set_wakeup_fd(-1)
        signal.signal(signal.SIGCHLD, signal.SIG_DFL)
        signal.signal(signal.SIGINT, signal.default_int_handler)
        sock.close()
        for f in wake:
            os.close(f)
        high = [fcntl.fcntl(f, fcntl.F_DUPFD, 3) for f in fds]   # none of them on 0-2 now
        for k, f in enumerate(high):
            os.dup2(f, k)
        for f in {*fds, *high}:
            os.close(f)
        # the launcher's own streams (unbuffered, as the studio's jobs are) now write to the
        # job's pipes; it never wrote to them, so nothing of its own is buffered
        sys.stdin = sys.stdin or open(0, "r", closefd=False)
        sys.stdout = sys.stdout or open(1, "w", buffering=1, closefd=False)
        sys.stderr = sys.stderr or open(2, "w", buffering=1, closefd=False)
        os.environ.clear()
        os.environ.update(env)
        from sphgraph.runtime import cli
        sys.argv = [cli.__file__, *args]
        code = _exit_code(cli.main(args))
    except SystemExit as e:                    # argparse's errors and --help
        code = _exit_code(e.code)
    except KeyboardInterrupt:                  # outside the command's own handling: as a
        _flush()                               # cold process, killed by the signal
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        os.kill(os.getpid(), signal.SIGINT)
        code = 130
    except BaseException:                      # what a cold process would print and exit 1 on
        import traceback
        traceback.print_exc()
        code = 1
    _flush()
    os._exit(code)


def _exit_code(code) -> int:
    """The exit status Python gives ``sys.exit(code)``: None is 0, an int itself, anything
    else printed to standard error, and 1."""
    if code is None:
        return 0
    if isinstance(code, int):
        return code & 0xFF
    print(code, file=sys.stderr)
    return 1


def _flush() -> None:
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except Exception:
            pass


if __name__ == "__main__":
    serve(int(sys.argv[1]))
