"""The run directory (``--out DIR``): its lock, and output files that fail cleanly.

``RunLock`` keeps two runs from writing the same directory at once: ``DIR/run.mcap.lock`` is
held with ``flock`` for the whole run and names its holder (pid, host, start time, command).
The operating system releases an ``flock`` when its process dies, SIGKILL included, so a lock
file left behind by a killed run is stale by construction and the next run takes it over. On a
filesystem without ``flock`` (some network filesystems) the lock file is created exclusively and
a stale one is recognised by its pid: a process that no longer runs on this host.

``GuardedFile`` is the binary file under every output (the MCAP log and the CSV tables). It
writes through to the operating system (no user-space buffer: every ``write`` is a sequence of
whole records), remembers the offset after the last whole write, and when a write fails (a full
disk, an I/O error) cuts the file back to that offset, so the file stays readable up to its last
complete record, and raises :class:`~sphgraph.runtime.errors.WriteError` with one line saying
what happened. ``check()`` notices a file whose directory was removed (or replaced) under the
run: the open file still holds the data, so it is written back to its path (the directory
recreated) before the error is raised; nothing already written is lost.
"""
from __future__ import annotations

import contextlib
import csv
import errno
import io
import json
import os
import signal
import socket
import sys
import threading
import time
from pathlib import Path
from typing import Any, Sequence

from sphgraph.runtime.errors import OutDirError, WriteError
from sphgraph.runtime.pids import pid_alive

LOCK_SUFFIX = ".lock"
_COPY_BLOCK = 1 << 20

try:  # POSIX; elsewhere the exclusive-create lock is used
    import fcntl
except ImportError:  # pragma: no cover
    fcntl = None


def _reason(exc: OSError) -> str:
    return exc.strerror or str(exc) or type(exc).__name__


# --------------------------------------------------------------------------------------------
# The lock


def _holder_text(raw: str) -> str:
    try:
        info = json.loads(raw)
        return (f"pid {info['pid']} on {info['host']} since {info['started']}: "
                f"{info.get('command', '?')}")
    except (ValueError, KeyError, TypeError):
        return "holder unknown"


class RunLock:
    """An exclusive lock on a run directory, held until :meth:`release`."""

    def __init__(self, path: Path, fd: int | None):
        self.path, self._fd = path, fd

    @classmethod
    def acquire(cls, directory: Path, target: Path) -> "RunLock":
        """Lock ``target``'s writing in ``directory`` (OutDirError when another run holds it)."""
        path = target.with_name(target.name + LOCK_SUFFIX)
        if fcntl is not None:
            for _ in range(5):
                try:
                    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
                except OSError as e:
                    raise OutDirError(f"--out {directory}: cannot create the lock file "
                                      f"{path.name}: {_reason(e)}") from None
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except BlockingIOError:
                    holder = _holder_text(_read_fd(fd))
                    os.close(fd)
                    raise cls._busy(directory, holder, path) from None
                except OSError as e:  # no flock on this filesystem: the pid lock
                    os.close(fd)
                    if e.errno in (errno.ENOLCK, errno.EOPNOTSUPP, errno.EINVAL, errno.ENOSYS):
                        return cls._acquire_exclusive(directory, path)
                    raise OutDirError(f"--out {directory}: cannot lock {path.name}: "
                                      f"{_reason(e)}") from None
                # the previous holder may have removed the file between our open and flock
                if _same_file(fd, path):
                    _write_fd(fd, _holder_info())
                    return cls(path, fd)
                os.close(fd)
            raise OutDirError(f"--out {directory}: the lock file {path.name} keeps changing; "
                              "is another run starting there?")
        return cls._acquire_exclusive(directory, path)

    @classmethod
    def _acquire_exclusive(cls, directory: Path, path: Path) -> "RunLock":
        """Lock by exclusive creation; a lock file of a dead process on this host is removed."""
        for _ in range(2):
            try:
                fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o644)
            except FileExistsError:
                raw = path.read_text(encoding="utf-8", errors="replace") if path.exists() else ""
                try:
                    info = json.loads(raw)
                    stale = info["host"] == socket.gethostname() and not pid_alive(int(info["pid"]))
                except (ValueError, KeyError, TypeError):
                    stale = False
                if not stale:
                    raise cls._busy(directory, _holder_text(raw), path) from None
                path.unlink(missing_ok=True)  # its process is gone
                continue
            except OSError as e:
                raise OutDirError(f"--out {directory}: cannot create the lock file "
                                  f"{path.name}: {_reason(e)}") from None
            _write_fd(fd, _holder_info())
            os.close(fd)
            return cls(path, None)
        raise cls._busy(directory, "a run that keeps re-creating it", path)

    @staticmethod
    def _busy(directory: Path, holder: str, lock: Path) -> OutDirError:
        hint = (f"; if no run writes there, remove {lock}"
                if holder == "holder unknown" else "")
        return OutDirError(f"--out {directory} is being written by another run ({holder}); "
                           f"wait for it to finish or choose another --out{hint}")

    def release(self) -> None:
        if self.path is None:
            return
        try:
            if self._fd is None or _same_file(self._fd, self.path):
                self.path.unlink(missing_ok=True)
        except OSError:
            pass  # the directory is gone: nothing to release
        finally:
            if self._fd is not None:
                os.close(self._fd)
            self.path, self._fd = None, None


def lock_holder(mcap_path: Path) -> str | None:
    """Who is writing ``mcap_path`` right now, from its lock file, or None when nobody is (no
    lock file, or its process is gone). It only reads: taking the lock, even shared, could make
    a run starting at that moment think the directory busy."""
    path = mcap_path.with_name(mcap_path.name + LOCK_SUFFIX)
    try:
        raw = path.read_text(encoding="utf-8", errors="replace")
        info = json.loads(raw)
        alive = info["host"] != socket.gethostname() or pid_alive(int(info["pid"]))
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return _holder_text(raw) if alive else None


def _holder_info() -> str:
    return json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                       "started": time.strftime("%Y-%m-%d %H:%M:%S"),
                       "command": " ".join(sys.argv)[:500]})


def _read_fd(fd: int) -> str:
    try:
        return os.pread(fd, 4096, 0).decode("utf-8", errors="replace")
    except OSError:
        return ""


def _write_fd(fd: int, text: str) -> None:
    data = text.encode("utf-8")
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, data, 0)
    except OSError:
        pass  # the lock holds without its description


def _same_file(fd: int, path: Path) -> bool:
    try:
        a, b = os.fstat(fd), os.stat(path)
    except OSError:
        return False
    return (a.st_dev, a.st_ino) == (b.st_dev, b.st_ino)


# --------------------------------------------------------------------------------------------
# Files that fail cleanly


_DEFERRED = (int(signal.SIGINT), int(signal.SIGTERM))
try:  # signal's C functions without its enum conversions: 3 us a deferred write, not 30
    import _signal as _handlers
except ImportError:  # pragma: no cover - an interpreter without the C module
    _handlers = signal


@contextlib.contextmanager
def interrupts_deferred():
    """Hold SIGINT and SIGTERM while a record is written; deliver them right after (Python's
    handler raises KeyboardInterrupt; the CLI's SIGTERM handler raises Terminated).

    Only the main thread can install signal handlers; elsewhere this does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    try:
        previous = {s: _handlers.getsignal(s) for s in _DEFERRED}
    except (ValueError, OSError):  # pragma: no cover - no signal support
        yield
        return
    held = {s: h for s, h in previous.items() if h is not None}  # None: installed from C
    pending: list[int] = []

    def hold(signum, frame):
        pending.append(signum)

    for s in held:
        _handlers.signal(s, hold)
    try:
        yield
    finally:
        for s, h in held.items():
            _handlers.signal(s, h)
        for s in dict.fromkeys(pending):
            handler = held[s]
            if handler == signal.SIG_DFL:
                os.kill(os.getpid(), s)
            elif callable(handler):
                handler(s, None)  # default_int_handler raises KeyboardInterrupt


class GuardedFile:
    """A write-through binary output file (``write``, ``tell``, ``flush``, ``close``) that cuts
    itself back to its last whole write when a write fails; see the module docstring.

    ``what`` names the file in error messages; ``durable`` (a callable returning a short text,
    e.g. "up to t = 0.2 s") says what the file still holds when a write fails."""

    _os_write = staticmethod(os.write)   # the one system call every write goes through

    def __init__(self, path: Path, what: str | None = None):
        self.path = Path(path)
        self.what = what or str(self.path)
        self.good = 0              # bytes known whole: the offset after the last whole write
        self.failure: WriteError | None = None
        self.durable = lambda: ""
        self._pos = 0
        # read-write: a file whose directory vanished is read back through this descriptor
        self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC, 0o666)
        st = os.fstat(self._fd)
        self._ident = (st.st_dev, st.st_ino)

    @property
    def closed(self) -> bool:
        return self._fd is None

    def write(self, data) -> int:
        if self.failure is not None:
            raise self.failure
        view = memoryview(data).cast("B")
        total = len(view)
        try:
            while len(view):
                n = self._os_write(self._fd, view)
                self._pos += n
                view = view[n:]
        except OSError as e:
            self._fail(f"cannot write {self.what}: {_reason(e)}", e, cut=True)
        self.good = self._pos
        return total

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        """Nothing is buffered here: every write has already reached the operating system."""
        if self.failure is not None:
            raise self.failure

    def check(self) -> None:
        """WriteError when the file's path no longer leads to this file (its directory was
        removed, renamed or unmounted); what was written is put back first when possible.
        A file that has failed already was reported then: nothing more to check."""
        if self.failure is not None or self._fd is None:
            return
        try:
            st = os.stat(self.path)
            here = (st.st_dev, st.st_ino) == self._ident
        except OSError:
            here = False
        if here:
            return
        saved = self._put_back()
        self._fail(f"{self.what} vanished during the run (its directory was removed, renamed or "
                   f"unmounted); {saved}", None, cut=False)

    def _put_back(self) -> str:
        if self.path.exists():
            return f"something else is at {self.path} now, so what was written is lost"
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            out = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o666)
        except OSError as e:
            return f"what was written could not be saved again ({_reason(e)})"
        try:
            offset = 0
            while offset < self.good:
                block = os.pread(self._fd, min(_COPY_BLOCK, self.good - offset), offset)
                if not block:
                    break
                os.write(out, block)
                offset += len(block)
        except OSError as e:
            return f"saving what was written again failed ({_reason(e)})"
        finally:
            os.close(out)
        return f"what was written is saved again at {self.path}"

    def _fail(self, message: str, cause: OSError | None, cut: bool) -> None:
        if cut:
            try:  # shrinking needs no space: drop the partial record
                os.ftruncate(self._fd, self.good)
            except OSError:
                pass
        held = self.durable()
        self.failure = WriteError(message + (f"; {held}" if held else ""))
        raise self.failure from cause

    def close(self) -> None:
        if self._fd is not None:
            fd, self._fd = self._fd, None
            os.close(fd)


class CsvTable:
    """A CSV file with a header row; every ``append`` is one write of whole rows, at once."""

    def __init__(self, path: Path, columns: Sequence[str]):
        self.path = path
        self.columns = [str(c) for c in columns]
        self._file = GuardedFile(path)
        self._file.durable = lambda: f"{path.name} keeps its rows written before"
        self._row(self.columns)

    def _row(self, cells: Sequence[Any]) -> None:
        line = io.StringIO()
        csv.writer(line).writerow(cells)
        with interrupts_deferred():
            self._file.write(line.getvalue().encode("utf-8"))

    @staticmethod
    def _cell(value: Any) -> Any:
        if hasattr(value, "detach"):
            value = value.detach().cpu()
            value = value.item() if value.numel() == 1 else value.tolist()
        elif hasattr(value, "item") and getattr(value, "size", 2) == 1:
            value = value.item()  # numpy scalar / 1-element array -> Python number
        if isinstance(value, float):
            return repr(value)  # shortest string that round-trips exactly
        return value

    def append(self, row: Sequence[float]) -> None:
        if self._file.closed:
            raise RuntimeError(f"table {self.path.name!r} is closed")
        cells = [self._cell(v) for v in row]
        if len(cells) != len(self.columns):
            raise ValueError(
                f"table {self.path.name!r}: row has {len(cells)} values, expected "
                f"{len(self.columns)} ({', '.join(self.columns)})"
            )
        self._row(cells)

    def check(self) -> None:
        if not self._file.closed:
            self._file.check()

    def close(self) -> None:
        self._file.close()
