"""Pausing, stepping and stopping a real ``sphgraph run --control-stdin`` (the studio's jobs):
while paused every frame simulated so far is readable from the growing log; ``step T`` lands
exactly on T; ``stop`` closes the log properly and exits 130."""
from __future__ import annotations

import io
from pathlib import Path

import pytest

from sphgraph.runtime.run_control import RunControl
from sphgraph.runtime.studio.jobs import Job
from sphgraph.runtime.studio.runlog import RunLog
from tests.helpers import wait_until

ROOT = Path(__file__).resolve().parent.parent
TINY = ROOT / "tests" / "data" / "studio" / "tiny_preview.json"
FRAME = 1.0 / 200.0      # tiny_preview's output.particles fps



def _frames_before(t: float) -> int:
    """Frames the run has written when its clock is at t: those of times below t (the frame
    at t is written by the step that starts there)."""
    return sum(1 for k in range(1000) if k * FRAME < t - 1e-12)


def test_pause_step_stop_a_real_run(tmp_path, monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    out = tmp_path / "lr"
    job = Job("preview", ["run", str(TINY), "--out", str(out)], end_time=0.03)
    job.start()
    try:
        assert job.pause()
        assert wait_until(lambda: job.state == "paused"), list(job.lines)
        t0 = job.time
        assert 0 < t0 < 0.03
        log = RunLog(out / "run.mcap")
        log.refresh()
        assert len(log.frames) == _frames_before(t0)      # the file was written out
        assert job.step(3 * FRAME)
        assert wait_until(lambda: job.state == "paused" and job.time >= 3 * FRAME - 1e-12)
        assert job.time == pytest.approx(3 * FRAME, abs=1e-12)   # landed on the frame time
        log.refresh()
        assert len(log.frames) == 3 and log.frames[-1].time == pytest.approx(2 * FRAME)
        job.stop()
        assert job.returncode == 130 and job.state == "stopped"
        log.refresh()
        assert log.complete                               # closed properly by the run
    finally:
        job.stop()
    assert not job.alive


def test_protocol_errors_and_end_of_input():
    reply = io.StringIO()
    control = RunControl(io.StringIO("dance\nstep soon\n"), reply).start()
    control._thread.join(5)
    assert "@error unknown command 'dance'" in reply.getvalue()
    assert "@error step: 'soon' is not a time in seconds" in reply.getvalue()
    with pytest.raises(KeyboardInterrupt):        # input ended: the controller has gone
        control.on_step(0.1, 1, 0.1)
