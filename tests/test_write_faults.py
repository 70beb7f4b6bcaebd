"""Faults while writing: a full disk, a vanished output directory, an unusable --out, two runs
on one --out, SIGTERM, and a preview read while it is still being written.

What a damaged file must still hold is judged against an independent reference: the same run
written to a healthy directory (runs are deterministic), read with the mcap package's own
reader, and the faulted file read by ``recover_messages`` must be a non-empty prefix of it.
"""
from __future__ import annotations

import errno
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from sphgraph.nodes.schemas import POINTCLOUD_SCHEMA, pointcloud_message
from sphgraph.runtime import mcap_output
from sphgraph.runtime.cli import main
from sphgraph.runtime.errors import OutDirError, Terminated, WriteError
from sphgraph.runtime.mcap_output import McapOutput
from sphgraph.runtime.mcap_read import recover_messages
from sphgraph.runtime.outdir import GuardedFile, RunLock, interrupts_deferred, lock_holder
from tests.helpers import wait_for_chunks

ROOT = Path(__file__).resolve().parent.parent
DAM = str(ROOT / "graphs" / "dam_break.json")
# 256 particles, a frame every simulated millisecond: many small chunks, fast steps
SMALL = ["--set", "res.low=0.0125", "--set", "particles.fps=1000", "--quiet"]


def _run_args(out, until=0.015):
    return ["run", DAM, *SMALL, "--until", str(until), "--out", str(out)]


def _start_cli_run(out: Path) -> subprocess.Popen:
    """The small run to t = 2 s in a subprocess (it is stopped long before)."""
    return subprocess.Popen([sys.executable, "-m", "sphgraph.runtime.cli", *_run_args(out, 2.0)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, OMP_NUM_THREADS="1"))


def _intact_messages(path: Path) -> list[tuple[str, int, bytes]]:
    with open(path, "rb") as f:
        return [(ch.topic, m.log_time, bytes(m.data))
                for _, ch, m in make_reader(f).iter_messages(log_time_order=False)]


def _recovered(path: Path):
    rec = recover_messages(path)
    return [(ch.topic, m.log_time, bytes(m.data)) for _, ch, m in rec.raw()], rec.report


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The small run, written whole, with 8 KiB chunks (as the faulted runs below use)."""
    d = tmp_path_factory.mktemp("reference")
    old = mcap_output.CHUNK_SIZE
    mcap_output.CHUNK_SIZE = 8 * 1024
    try:
        assert main(_run_args(d / "run")) == 0
    finally:
        mcap_output.CHUNK_SIZE = old
    return _intact_messages(d / "run" / "run.mcap")


def _one_error_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert "Traceback" not in err
    return lines[0]


def _check_cut_log(path: Path, reference, line: str):
    """The faulted log ends at a record boundary, holds a non-empty prefix of the reference,
    and the error names the time its last complete chunk reaches."""
    got, report = _recovered(path)
    assert report.stopped_at is None, report.describe()     # cut back to a whole record
    assert not report.complete and 0 < len(got) < len(reference)
    assert got == reference[:len(got)]
    t = float(re.search(r"t = ([0-9.e+-]+) s", line).group(1))
    assert t == pytest.approx(max(m[1] for m in got) / 1e9, rel=1e-5)
    assert not path.with_name("run.mcap.lock").exists()    # the lock was released


# --------------------------------------------------------------------------------------------
# A full disk


def _mount_tmpfs(where: Path, *options: str) -> bool:
    if os.geteuid() != 0 or shutil.which("mount") is None:
        return False
    where.mkdir(parents=True, exist_ok=True)
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", ",".join(options), "tmpfs", str(where)],
                       capture_output=True)
    return r.returncode == 0


@pytest.fixture
def small_fs(tmp_path):
    """A 64 KiB filesystem (tmpfs, mounted as root); skipped where mounting is not allowed
    (the injected and the RLIMIT_FSIZE tests below cover the same paths without root)."""
    where = tmp_path / "small"
    if not _mount_tmpfs(where, "size=64k", "mode=0777"):
        pytest.skip("cannot mount a size-limited tmpfs here (needs root and CAP_SYS_ADMIN)")
    yield where
    subprocess.run(["umount", "-l", str(where)], capture_output=True)


def test_full_disk_on_a_small_filesystem(small_fs, reference, monkeypatch, capsys):
    monkeypatch.setattr(mcap_output, "CHUNK_SIZE", 8 * 1024)
    assert main(_run_args(small_fs / "run")) == 4
    line = _one_error_line(capsys.readouterr().err)
    assert "No space left on device" in line and "run.mcap" in line
    assert "readable up to its last complete chunk" in line
    _check_cut_log(small_fs / "run" / "run.mcap", reference, line)


def test_full_disk_injected_into_the_writers_file(tmp_path, reference, monkeypatch, capsys):
    """ENOSPC from the write system call after 60 KiB, the failing write half done."""
    monkeypatch.setattr(mcap_output, "CHUNK_SIZE", 8 * 1024)
    budget = {"left": 60 * 1024}
    real = GuardedFile._os_write

    def write(fd, data):
        if len(data) > budget["left"]:
            n = real(fd, bytes(data[: budget["left"] // 2]))   # a partial record reaches disk
            budget["left"] = 0
            if n == 0:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            return n
        if budget["left"] == 0:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        budget["left"] -= len(data)
        return real(fd, data)

    monkeypatch.setattr(GuardedFile, "_os_write", staticmethod(write))
    assert main(_run_args(tmp_path / "run")) == 4
    line = _one_error_line(capsys.readouterr().err)
    assert "No space left on device" in line
    _check_cut_log(tmp_path / "run" / "run.mcap", reference, line)


def test_file_size_limit_in_a_subprocess(tmp_path, reference):
    """A real OS write failure without root: RLIMIT_FSIZE makes writes past 60 KiB fail
    (EFBIG; Python ignores SIGXFSZ)."""
    import resource

    def limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (60 * 1024, 60 * 1024))

    code = ("import sys; from sphgraph.runtime import mcap_output; "
            "mcap_output.CHUNK_SIZE = 8 * 1024; from sphgraph.runtime.cli import main; "
            "sys.exit(main(sys.argv[1:]))")
    r = subprocess.run([sys.executable, "-c", code, *_run_args(tmp_path / "run")],
                       capture_output=True, text=True, preexec_fn=limit, timeout=300,
                       env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert r.returncode == 4, r.stderr[-3000:]
    line = _one_error_line(r.stderr)
    assert "File too large" in line
    _check_cut_log(tmp_path / "run" / "run.mcap", reference, line)


def test_full_disk_while_finishing_keeps_every_chunk(tmp_path, monkeypatch):
    """The summary does not fit: the file keeps every chunk and its data-end record."""
    out = McapOutput(tmp_path / "run", {"k": "v"}, chunk_size=1024, flush_interval=0)
    ch = out.channel("/p", "foxglove.PointCloud", POINTCLOUD_SCHEMA)
    for i in range(20):
        ch.write(i * 0.01, pointcloud_message(i * 0.01, {"x": [float(i)] * 50}))
    expected_min = 19  # the chunk in progress is finished before the summary is written

    def full(fd, data):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    real = GuardedFile._os_write
    calls = {"n": 0}

    def after_two(fd, data):  # the last chunk and the data end fit, the summary does not
        calls["n"] += 1
        return real(fd, data) if calls["n"] <= 3 else full(fd, data)

    monkeypatch.setattr(GuardedFile, "_os_write", staticmethod(after_two))
    with pytest.raises(WriteError, match="No space left on device"):
        out.close()
    got, report = _recovered(tmp_path / "run" / "run.mcap")
    assert report.stopped_at is None and len(got) >= expected_min
    assert [m[1] for m in got] == [round(i * 0.01 * 1e9) for i in range(len(got))]
    assert not (tmp_path / "run" / "run.mcap.lock").exists()


# --------------------------------------------------------------------------------------------
# The output directory removed during the run


def test_vanished_directory_is_put_back_up_to_the_last_chunk(tmp_path):
    d = tmp_path / "run"
    out = McapOutput(d, {"k": "v"}, chunk_size=2048, flush_interval=0)
    ch = out.channel("/p", "foxglove.PointCloud", POINTCLOUD_SCHEMA)
    table = out.table("front.csv", ["time", "x"])
    written = []
    for i in range(10):
        ch.write(i * 0.01, pointcloud_message(i * 0.01, {"x": [float(i)] * 100}))
        table.append([i * 0.01, float(i)])
        written.append(round(i * 0.01 * 1e9))
    shutil.rmtree(d)
    with pytest.raises(WriteError) as e:
        for i in range(10, 40):
            written.append(round(i * 0.01 * 1e9))   # the message that closes a chunk is in it
            ch.write(i * 0.01, pointcloud_message(i * 0.01, {"x": [float(i)] * 100}))
    out.close()
    msg = str(e.value)
    assert "vanished during the run" in msg and "saved again" in msg and "\n" not in msg
    got, report = _recovered(d / "run.mcap")
    assert report.stopped_at is None and len(got) >= 10
    assert [m[1] for m in got] == written[:len(got)]
    rows = (d / "front.csv").read_text().splitlines()
    assert rows[0] == "time,x" and len(rows) == 11   # the table is put back too


def test_vanished_directory_during_a_cli_run(tmp_path):
    """A real run in a subprocess; its directory is removed after two chunks."""
    d = tmp_path / "run"
    proc = _start_cli_run(d)
    try:
        wait_for_chunks(proc, d / "run.mcap", 2)
        shutil.rmtree(d)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 4, err[-3000:]
    line = _one_error_line(err)
    assert "vanished during the run" in line and "saved again" in line
    got, report = _recovered(d / "run.mcap")
    assert report.chunks >= 2 and report.stopped_at is None and len(got) >= 2


# --------------------------------------------------------------------------------------------
# An unusable --out: a clear error before step 0


@pytest.fixture
def no_step(monkeypatch):
    """Fails the test if the scheduler starts."""
    from sphgraph.runtime.scheduler import Scheduler

    def refuse(self):
        raise AssertionError("the run started")
    monkeypatch.setattr(Scheduler, "run", refuse)


def test_out_under_a_file_is_refused_before_step_0(tmp_path, no_step, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    for out, needle in ((blocker, "exists and is not a directory"),
                        (blocker / "sub", "Not a directory")):
        assert main(_run_args(out)) == 2
        line = _one_error_line(capsys.readouterr().err)
        assert needle in line and str(out) in line


def test_read_only_out_is_refused_before_step_0(tmp_path, no_step, capsys):
    ro = tmp_path / "ro"
    if os.geteuid() == 0:  # root writes through permission bits: a read-only mount instead
        if not _mount_tmpfs(ro, "size=64k", "ro"):
            pytest.skip("root, and no read-only mount possible: permission bits do not apply")
    else:
        ro.mkdir()
        ro.chmod(0o555)
    try:
        for out in (ro, ro / "deeper"):
            assert main(_run_args(out)) == 2
            line = _one_error_line(capsys.readouterr().err)
            assert str(out) in line
            assert re.search(r"Read-only file system|not writable|Permission denied", line)
    finally:
        if os.geteuid() == 0:
            subprocess.run(["umount", "-l", str(ro)], capture_output=True)
        else:
            ro.chmod(0o755)


def test_out_that_is_the_file_a_node_reads_is_refused(tmp_path, no_step, capsys):
    preview = tmp_path / "lr"
    preview.mkdir()
    (preview / "run.mcap").write_bytes(b"precious")
    rc = main(["run", str(ROOT / "graphs" / "splash_controlled.json"), "--set",
               f"match.keyframes={preview / 'run.mcap'}", "--out", str(preview), "--quiet"])
    assert rc == 2
    line = _one_error_line(capsys.readouterr().err)
    assert "node 'match' param 'keyframes'" in line and "would overwrite" in line
    assert (preview / "run.mcap").read_bytes() == b"precious"


# --------------------------------------------------------------------------------------------
# Two runs on one --out


def test_second_writer_is_refused_and_the_first_is_unharmed(tmp_path):
    d = tmp_path / "run"
    first = McapOutput(d, {"k": "v"}, chunk_size=1024, flush_interval=0)
    ch = first.channel("/p", "foxglove.PointCloud", POINTCLOUD_SCHEMA)
    ch.write(0.0, pointcloud_message(0.0, {"x": [1.0] * 100}))
    with pytest.raises(OutDirError, match=rf"being written by another run \(pid {os.getpid()} "):
        McapOutput(d, {"k": "other"})
    ch.write(0.01, pointcloud_message(0.01, {"x": [2.0] * 100}))
    first.close()
    assert [m[1] for m in _intact_messages(d / "run.mcap")] == [0, 10_000_000]
    McapOutput(d, {}).close()   # released: the next run may write there


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def _lock_file(d: Path, pid: int) -> Path:
    import socket
    d.mkdir(parents=True, exist_ok=True)
    lock = d / "run.mcap.lock"
    lock.write_text(json.dumps({"pid": pid, "host": socket.gethostname(),
                                "started": "2026-01-01 00:00:00", "command": "sphgraph run"}))
    return lock


def test_stale_lock_of_a_killed_run_is_taken_over(tmp_path):
    lock = _lock_file(tmp_path / "run", _dead_pid())
    assert lock_holder(tmp_path / "run" / "run.mcap") is None
    McapOutput(tmp_path / "run", {}).close()
    assert not lock.exists()


@pytest.mark.parametrize("alive", [False, True])
def test_pid_lock_where_the_filesystem_has_no_flock(tmp_path, monkeypatch, alive):
    from sphgraph.runtime import outdir

    def no_flock(fd, op):
        raise OSError(errno.ENOLCK, os.strerror(errno.ENOLCK))
    monkeypatch.setattr(outdir.fcntl, "flock", no_flock)
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        lock = _lock_file(tmp_path / "run", sleeper.pid if alive else _dead_pid())
        if alive:
            with pytest.raises(OutDirError, match=f"pid {sleeper.pid} on"):
                McapOutput(tmp_path / "run", {})
            assert "pid" in lock_holder(tmp_path / "run" / "run.mcap")
        else:
            out = McapOutput(tmp_path / "run", {})
            assert json.loads(lock.read_text())["pid"] == os.getpid()
            with pytest.raises(OutDirError):  # held by us now, by pid
                McapOutput(tmp_path / "run", {})
            out.close()
            assert not lock.exists()
    finally:
        sleeper.kill()
        sleeper.wait()


def test_lock_survives_a_racing_release(tmp_path):
    """A run that opened the lock file just before its holder removed it must not lock the
    removed file: it retries on the new one."""
    d = tmp_path / "run"
    d.mkdir()
    a = RunLock.acquire(d, d / "run.mcap")
    a.release()
    b = RunLock.acquire(d, d / "run.mcap")
    with pytest.raises(OutDirError):
        RunLock.acquire(d, d / "run.mcap")
    b.release()


# --------------------------------------------------------------------------------------------
# SIGTERM


def test_busy_out_is_refused_and_sigterm_finishes_the_file(tmp_path, capsys):
    """A run in a subprocess: a second run on its --out exits 2 naming it; then SIGTERM
    ends it like Ctrl-C: exit 143, the file finished (summary and footer), the lock gone."""
    d = tmp_path / "run"
    proc = _start_cli_run(d)
    try:
        wait_for_chunks(proc, d / "run.mcap", 1)
        assert main(_run_args(d)) == 2
        line = _one_error_line(capsys.readouterr().err)
        assert f"pid {proc.pid}" in line and "being written by another run" in line
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 143, err[-3000:]
    assert "terminated by SIGTERM" in _one_error_line(err)
    with open(d / "run.mcap", "rb") as f:
        reader = make_reader(f)
        n = reader.get_summary().statistics.message_count
        assert n == sum(1 for _ in reader.iter_messages()) > 0
    assert not (d / "run.mcap.lock").exists()


def test_sigterm_during_a_record_waits_for_the_record():
    seen = []

    def handler(signum, frame):
        seen.append(signum)
        raise Terminated()
    previous = signal.signal(signal.SIGTERM, handler)
    try:
        with pytest.raises(Terminated):
            with interrupts_deferred():
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(0.05)
                assert seen == []          # held while the record is written
        assert seen == [signal.SIGTERM]
    finally:
        signal.signal(signal.SIGTERM, previous)


# --------------------------------------------------------------------------------------------
# A preview read while it is still being written


def test_reading_a_log_while_it_is_appended_gives_prefixes(tmp_path):
    """A writer thread appends and flushes; every read meanwhile is a prefix of the final
    file's messages and never fails."""
    d = tmp_path / "run"
    out = McapOutput(d, {"k": "v"}, chunk_size=4096, flush_interval=0)
    ch = out.channel("/keyframes", "sphgraph.control.Keyframe", {"type": "object"})
    done = threading.Event()

    def writer():
        for i in range(400):
            ch.write(i * 1e-3, {"time": i * 1e-3, "step": i, "pad": "x" * (i % 97)})
            if i % 50 == 49:
                time.sleep(0.01)   # so that a reader on a busy machine sees the file mid-way
        done.set()
    th = threading.Thread(target=writer)
    th.start()
    reads = []
    while not done.is_set():
        rec = recover_messages(d / "run.mcap", "/keyframes")
        reads.append(([m["step"] for _, _, m in rec], rec.report.stopped_at, rec.report.damaged))
    th.join()
    out.close()
    final = [m["step"] for _, _, m in recover_messages(d / "run.mcap", "/keyframes")]
    assert final == list(range(400))
    assert len(reads) >= 3
    for steps, _, damaged in reads:
        assert steps == final[:len(steps)] and damaged
    assert any(0 < len(s) < 400 for s, _, _ in reads)


def test_hr_run_uses_the_complete_part_of_a_preview_still_being_written(tmp_path, capsys):
    """The preview (written here and held open, its lock held) has keyframes in complete
    chunks up to some time; the HR run uses them and says the file is still being written."""
    lr = tmp_path / "lr"
    assert main(["run", str(ROOT / "graphs" / "splash_preview.json"), "--until", "0.005",
                 "--set", "record.rate=2000", "--out", str(lr), "--quiet"]) == 0
    keyframes = [(t, m) for _, t, m in recover_messages(lr / "run.mcap", "/keyframes")]
    assert len(keyframes) > 6
    with open(lr / "run.mcap", "rb") as f:
        schema = json.loads(next(s for s in make_reader(f).get_summary().schemas.values()
                                 if s.name == "sphgraph.control.Keyframe").data)
    live = tmp_path / "live"
    out = McapOutput(live, {"k": "v"}, chunk_size=1 << 30, flush_interval=0)
    try:
        ch = out.channel("/keyframes", "sphgraph.control.Keyframe", schema)
        half = len(keyframes) // 2
        for t, m in keyframes[:half]:
            ch.write(t, m)
        out.flush()                          # these reach the disk as a complete chunk
        for t, m in keyframes[half:]:
            ch.write(t, m)                   # these are still in the chunk in progress
        capsys.readouterr()
        rc = main(["run", str(ROOT / "graphs" / "splash_controlled.json"), "--set",
                   f"match.keyframes={live / 'run.mcap'}", "--set", "res.level=low",
                   "--until", "0.005", "--quiet"])
    finally:
        out.close()
    assert rc == 0
    err = capsys.readouterr().err
    assert f"using the {half} keyframes of a damaged preview" in err
    assert f"still being written by another run (pid {os.getpid()}" in err
    assert "Traceback" not in err


def test_other_commands_writing_into_a_file_path_get_one_line(tmp_path, capsys):
    out = McapOutput(tmp_path / "run", {"k": "v"})
    out.channel("/p", "foxglove.PointCloud", POINTCLOUD_SCHEMA).write(
        0.0, pointcloud_message(0.0, {"x": [1.0]}))
    out.close()
    blocker = tmp_path / "file"
    blocker.write_text("x")
    rc = main(["replay", str(tmp_path / "run" / "run.mcap"), "--topic", "/p", "--export",
               str(blocker / "x.csv")])
    assert rc == 2
    assert str(blocker) in _one_error_line(capsys.readouterr().err)
