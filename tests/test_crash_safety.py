"""Crash safety: cut, corrupt and killed files are read up to their last complete chunk.

The expected contents come from the mcap package's own indexed reader over the intact file
(its chunk indexes say where each chunk ends), not from our scanner.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from sphgraph.nodes.schemas import POINTCLOUD_SCHEMA, pointcloud_message, scalar_series_schema
from sphgraph.runtime.cli import main
from sphgraph.runtime.mcap_output import McapOutput
from sphgraph.runtime.mcap_read import McapReadError, read_metadata, recover_messages, summary
from tests.helpers import wait_for_chunks

ROOT = Path(__file__).resolve().parent.parent
FRONT = scalar_series_schema("sphgraph.metrics.Front", {"time": "number", "x_front": "number"})
META = {"graph": "{}", "seed": "0"}


@pytest.fixture(scope="module")
def intact(tmp_path_factory):
    """A finished file with ~8 chunks of point clouds and metrics, and what mcap says is in
    each chunk: [(end offset, [(topic, log_time, data bytes), ...]), ...]."""
    d = tmp_path_factory.mktemp("intact")
    rng = np.random.default_rng(3)
    with McapOutput(d, META, chunk_size=32 * 1024, flush_interval=0) as out:
        pc = out.channel("/particles", "foxglove.PointCloud", POINTCLOUD_SCHEMA)
        fr = out.channel("/metrics/front", "sphgraph.metrics.Front", FRONT)
        for i in range(40):
            t = i / 100
            pos = rng.random((500, 3), dtype=np.float32)
            pc.write(t, pointcloud_message(t, {"x": pos[:, 0], "y": pos[:, 1], "z": pos[:, 2]}))
            fr.write(t, {"time": t, "x_front": float(pos[:, 0].max())})
    path = d / "run.mcap"
    from mcap.records import Chunk, Message
    from mcap.stream_reader import StreamReader, breakup_chunk

    with open(path, "rb") as f:
        reader = make_reader(f)
        summ = reader.get_summary()
        ends = [ci.chunk_start_offset + ci.chunk_length
                for ci in sorted(summ.chunk_indexes, key=lambda c: c.chunk_start_offset)]
        everything = [(ch.topic, m.log_time, bytes(m.data))
                      for _, ch, m in reader.iter_messages(log_time_order=False)]
    # how many messages each chunk holds, by mcap's own chunk decoder (chunks hold consecutive
    # runs of messages in file order)
    with open(path, "rb") as f:
        counts = [sum(isinstance(r, Message) for r in breakup_chunk(rec))
                  for rec in StreamReader(f, emit_chunks=True).records if isinstance(rec, Chunk)]
    assert len(counts) == len(ends) >= 6
    bounds, k = [], 0
    for end, n in zip(ends, counts):
        bounds.append((end, everything[k:k + n]))
        k += n
    assert k == len(everything) == 80
    return {"path": path, "bytes": path.read_bytes(), "chunks": bounds, "all": everything}


def _expected_up_to(intact, cut: int):
    out = []
    for end, msgs in intact["chunks"]:
        if end <= cut:
            out += msgs
    return out


def _recovered(path):
    rec = recover_messages(path)
    got = [(ch.topic, m.log_time, bytes(m.data)) for _, ch, m in rec.raw()]
    return got, rec.report


def test_intact_file_reads_whole(intact):
    got, report = _recovered(intact["path"])
    assert got == intact["all"]
    assert report.complete and not report.damaged and report.chunks == len(intact["chunks"])
    assert report.metadata == {"sphgraph": META}
    assert "complete" in report.describe()


def test_file_cut_at_many_offsets_reads_up_to_last_complete_chunk(intact, tmp_path):
    data = intact["bytes"]
    ends = [end for end, _ in intact["chunks"]]
    first_start = ends[0] - 1
    cuts = {8, 20, 200, first_start, ends[0], ends[0] + 5, ends[1] - 7, ends[1] + 1,
            (ends[2] + ends[3]) // 2, ends[-1], ends[-1] + 30, len(data) - 1, len(data) - 9}
    for cut in sorted(cuts):
        path = tmp_path / f"cut_{cut}.mcap"
        path.write_bytes(data[:cut])
        expected = _expected_up_to(intact, cut)
        got, report = _recovered(path)
        assert got == expected, f"cut at {cut}"
        assert not report.complete
        n_topics = {t: sum(1 for m in expected if m[0] == t) for t in ("/particles", "/metrics/front")}
        for topic, n in n_topics.items():
            if n:
                assert report.topics[topic].count == n
                assert report.topics[topic].last_time == max(m[1] for m in expected if m[0] == topic) / 1e9
        line = report.describe()
        assert "\n" not in line and str(path) in line
        assert ("no message could be recovered" in line) == (not expected)
        # summary() falls back to the scan and says so
        header_end = 8 + 9 + int.from_bytes(data[9:17], "little")
        if cut < header_end:
            with pytest.raises(McapReadError, match="ends inside its header"):
                summary(path)
        else:
            s = summary(path)
            assert s["complete"] is False and s["message_count"] == len(expected)
            assert s["damage"] == line
        # the metadata record precedes every chunk: it survives any cut after it
        if cut >= ends[0]:
            assert read_metadata(path) == {"sphgraph": META}


def test_corrupt_chunk_is_skipped_and_reported(intact, tmp_path, capsys):
    data = bytearray(intact["bytes"])
    ends = [end for end, _ in intact["chunks"]]
    victim = (ends[1] + ends[2]) // 2   # inside the compressed data of the third chunk
    data[victim] ^= 0xFF
    path = tmp_path / "corrupt.mcap"
    path.write_bytes(bytes(data))
    got, report = _recovered(path)
    expected = [m for i, (_, msgs) in enumerate(intact["chunks"]) if i != 2 for m in msgs]
    assert got == expected
    assert len(report.bad_chunks) == 1 and ends[1] <= report.bad_chunks[0][0] < victim
    assert report.complete and report.damaged
    assert "corrupt chunk" in report.describe()
    # the summary section is intact, but `replay` checks every chunk and warns
    assert main(["replay", str(path)]) == 0
    assert "skipped 1 corrupt chunk" in capsys.readouterr().err


def test_replay_cli_on_damaged_files(intact, tmp_path, capsys):
    ends = [end for end, _ in intact["chunks"]]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(intact["bytes"][: ends[2] + 3])
    assert main(["replay", str(cut)]) == 0
    out, err = capsys.readouterr()
    n = len(_expected_up_to(intact, ends[2] + 3))
    assert f"recovered {n} messages" in err and "/particles" in err
    assert "DAMAGED" in out
    # export of a truncated file holds what was recovered
    npz = tmp_path / "front.npz"
    assert main(["replay", str(cut), "--topic", "/metrics/front", "--export", str(npz)]) == 0
    n_front = sum(1 for m in _expected_up_to(intact, ends[2] + 3) if m[0] == "/metrics/front")
    assert np.load(npz)["time"].tolist() == [json.loads(m[2])["time"] for m in
                                             _expected_up_to(intact, ends[2] + 3)
                                             if m[0] == "/metrics/front"]
    assert len(np.load(npz)["log_time"]) == n_front
    capsys.readouterr()
    # nothing readable: exit 2, one line
    head = tmp_path / "head.mcap"
    head.write_bytes(intact["bytes"][:300])
    assert main(["replay", str(head)]) == 2
    out, err = capsys.readouterr()
    assert err.count("\n") == 1 and "no message could be recovered" in err
    for bad in (tmp_path / "missing.mcap", tmp_path):
        assert main(["replay", str(bad)]) == 2
        assert capsys.readouterr().err.count("\n") == 1
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not mcap" * 100)
    assert main(["replay", str(junk)]) == 2
    assert "not an MCAP file" in capsys.readouterr().err
    with pytest.raises(McapReadError):
        recover_messages(junk)


# --------------------------------------------------------------------------------------------
# Real runs in a subprocess, stopped from outside


def _start_run(out_dir: Path, until: float = 2.0) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "sphgraph.runtime.cli", "run", str(ROOT / "graphs" / "splash.json"),
           "--set", "particles.fps=1000", "--until", str(until), "--out", str(out_dir), "--quiet"]
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    # SIGINT as a terminal's foreground job has it: a suite started in the background by a
    # non-interactive shell inherits SIGINT ignored, and the child would ignore our Ctrl-C
    return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


def test_sigkill_mid_run_leaves_a_readable_file(tmp_path):
    path = tmp_path / "run" / "run.mcap"
    proc = _start_run(tmp_path / "run")
    try:
        seen = wait_for_chunks(proc, path, 2)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    got, report = _recovered(path)
    assert not report.complete
    assert len(got) >= seen > 0
    assert [t for _, t, _ in got] == sorted(t for _, t, _ in got)
    frames = [(t, d) for topic, t, d in got if topic == "/particles"]  # and /solver/stats
    times = [t for t, _ in frames]
    assert times[0] == 0
    # every recovered frame decodes to the full particle count, frames 1 ms apart
    from sphgraph.nodes.schemas import decode_pointcloud
    counts = {len(decode_pointcloud(json.loads(d))["x"]) for _, d in frames}
    assert len(counts) == 1 and counts.pop() > 1000
    assert np.allclose(np.diff(times), 1e6, atol=2)
    meta = read_metadata(path)["sphgraph"]
    assert json.loads(meta["graph"])["name"] == "splash"
    # and `run --from` can take its graph from the killed run's log
    from sphgraph.runtime.session import graph_from_mcap
    assert graph_from_mcap(path).run.end_time == 2.0


def test_ctrl_c_mid_run_finishes_the_file(tmp_path):
    path = tmp_path / "run" / "run.mcap"
    proc = _start_run(tmp_path / "run")
    try:
        wait_for_chunks(proc, path, 1)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err
    with open(path, "rb") as f:          # finished properly: summary and footer
        reader = make_reader(f)
        summ = reader.get_summary()
        n = summ.statistics.message_count
        assert n == sum(1 for _ in reader.iter_messages())
    assert n > 0 and summary(path)["complete"] is True
