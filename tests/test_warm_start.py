"""The studio's warm starts (runtime/studio/warm_start.py): a job forked from the launcher is the
cold process's job, output for output and exit code for exit code; it pauses, steps and stops
the same way; where the launcher cannot serve a job (another environment, closed, killed) the
job starts cold or ends without hanging."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from mcap.reader import make_reader

from sphgraph.runtime.studio import warm_start
from sphgraph.runtime.studio.jobs import Job, Jobs
from tests.helpers import wait_until

ROOT = Path(__file__).resolve().parent.parent
TINY = ROOT / "tests" / "data" / "studio" / "tiny_preview.json"

pytestmark = pytest.mark.skipif(not warm_start.supported(),
                                reason="no fork or fd passing on this platform: jobs start cold")


@pytest.fixture(scope="module")
def jobs():
    jobs = Jobs(warm=True)
    assert jobs.launcher is not None and jobs.launcher.wait_ready(), "the launcher never got ready"
    yield jobs
    jobs.close()


def _run(jobs, args, warm: bool, control: bool = True, timeout: float = 120.0) -> Job:
    job = Job("j", args, control=control)
    job.start(jobs.launcher if warm else None)
    assert job.warm == warm
    job.wait(timeout)
    return job


def _messages(path: Path) -> list[tuple[str, int, bytes]]:
    with open(path, "rb") as f:
        return [(c.topic, m.log_time, m.data) for _, c, m in make_reader(f).iter_messages()]


def test_a_warm_job_writes_what_the_cold_one_writes(jobs, tmp_path):
    logs = {}
    for name, warm in (("cold", False), ("warm", True), ("warm_again", True)):
        job = _run(jobs, ["run", str(TINY), "--out", str(tmp_path / name)], warm)
        assert job.returncode == 0 and job.state == "done", list(job.lines)
        assert job.steps > 0 and job.time == pytest.approx(0.03)
        logs[name] = _messages(tmp_path / name / "run.mcap")
    topics = {t for t, _, _ in logs["cold"]}
    assert "/particles" in topics and "/keyframes" in topics
    # the same messages in the same order, bit for bit (each warm job starts from the
    # launcher's state, not from the job before it)
    assert logs["warm"] == logs["cold"] and logs["warm_again"] == logs["cold"]


@pytest.mark.parametrize("args, code", [(["run", "no_such_graph.json"], 2),
                                        (["run", "--no-such-option"], 2),
                                        (["validate", str(TINY)], 0)])
def test_warm_jobs_exit_and_report_as_cold_ones(jobs, args, code):
    cold = _run(jobs, args, False, control=False)
    warm = _run(jobs, args, True, control=False)
    assert cold.returncode == warm.returncode == code
    assert list(warm.lines) == list(cold.lines) and warm.error == cold.error


def test_pause_step_stop_and_signals_reach_a_warm_run(jobs, tmp_path):
    out = tmp_path / "lr"
    job = Job("preview", ["run", str(TINY), "--out", str(out), "--until", "5"], end_time=5.0)
    job.start(jobs.launcher)
    assert job.warm
    try:
        assert job.pause()
        assert wait_until(lambda: job.state == "paused"), list(job.lines)
        assert job.step(job.time + 0.005)
        assert wait_until(lambda: job.state == "paused" and job.steps > 0)
        job.stop()                                # the stop command: log closed, exit 130
        assert job.returncode == 130 and job.state == "stopped"
    finally:
        job.stop()
    # without the control protocol: SIGINT to its own process group, as for a cold job
    other = Job("hr", ["run", str(TINY), "--out", str(tmp_path / "hr"), "--until", "5"],
                control=False)
    other.start(jobs.launcher)
    assert other.warm and wait_until(lambda: (tmp_path / "hr" / "run.mcap").exists())
    assert os.getpgid(other.pid) == other.pid    # a session of its own
    os.killpg(other.pid, signal.SIGINT)
    assert other.wait(60) == 130, list(other.lines)


def test_a_signal_sent_as_soon_as_the_job_has_its_pid_reaches_it(jobs, tmp_path):
    """The launcher answers with the pid once the fork has its own session, so a signal to
    the job's process group at once is not lost (as for a cold Popen, which returns after
    exec)."""
    for _ in range(3):
        job = Job("hr", ["run", str(TINY), "--out", str(tmp_path / "hr"), "--until", "5"],
                  control=False)
        job.start(jobs.launcher)
        assert job.warm
        os.killpg(job.pid, signal.SIGKILL)
        assert job.wait(60) == -signal.SIGKILL


def test_jobs_start_cold_where_the_launcher_cannot_serve_them(tmp_path, monkeypatch):
    jobs = Jobs(warm=True)
    try:
        assert jobs.launcher.wait_ready()
        env = dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1")
        assert jobs.launcher.spawn(["validate", str(TINY)], env) is None   # read at import
        monkeypatch.setenv("OMP_NUM_THREADS", "1")
        job = Job("v", ["validate", str(TINY)], control=False)
        jobs.start(job)
        assert not job.warm and job.wait(120) == 0
        monkeypatch.delenv("OMP_NUM_THREADS")
        # a job running when the launcher dies still ends (its exit code then unknown, -1)
        job = Job("hr", ["run", str(TINY), "--out", str(tmp_path / "hr"), "--until", "5"],
                  control=False)
        jobs.start(job)
        assert job.warm
        os.kill(jobs.launcher._proc.pid, signal.SIGKILL)
        assert wait_until(lambda: not jobs.launcher.ready)
        os.killpg(job.pid, signal.SIGKILL)
        assert job.wait(60) == -1 and not job.alive
        # and from then on jobs start cold
        after = Job("v2", ["validate", str(TINY)], control=False)
        jobs.start(after)
        assert not after.warm and after.wait(120) == 0
    finally:
        jobs.close()


ORPHANS = """
import json, os, signal, sys
from pathlib import Path
from sphgraph.runtime.studio import warm_start
from sphgraph.runtime.studio.jobs import Job, Jobs
from tests.helpers import wait_until
tiny, out = sys.argv[1], Path(sys.argv[2])
subreaper = warm_start.become_subreaper()
jobs = Jobs(warm=True)
assert jobs.launcher.wait_ready()
runs = [Job(name, ["run", tiny, "--out", str(out / name), "--until", "5"], control=False)
        for name in ("a", "b")]
for job in runs:
    jobs.start(job)
    assert job.warm and wait_until(lambda: (out / job.name / "run.mcap").exists())
os.kill(jobs.launcher._proc.pid, signal.SIGKILL)
assert wait_until(lambda: not jobs.launcher.ready)
os.killpg(runs[0].pid, signal.SIGINT)            # the run's own exit: 130
os.killpg(runs[1].pid, signal.SIGKILL)
print(json.dumps({"subreaper": subreaper, "codes": [job.wait(60) for job in runs]}))
jobs.close()
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_CHILD_SUBREAPER is "
                    "Linux's; elsewhere a job outliving its launcher ends with -1 (above)")
def test_a_subreaper_reads_the_exit_codes_of_jobs_that_outlive_their_launcher(tmp_path):
    """As ``sphgraph studio`` runs: its process the subreaper of its descendants, so the warm
    jobs of a killed launcher become its children and report their real exit codes (in a
    process of its own, not to make the test session a subreaper)."""
    done = subprocess.run([sys.executable, "-c", ORPHANS, str(TINY), str(tmp_path)],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result == {"subreaper": True, "codes": [130, -signal.SIGKILL]}


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="a zombie is told from /proc")
def test_a_zombie_holds_nothing(tmp_path):
    """An exited process not yet reaped (what a killed run stays where nothing reaps it) is
    not alive: its run folder's lock is stale, a job waiting on it ends."""
    from sphgraph.runtime.pids import pid_alive
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    assert wait_until(lambda: not pid_alive(child.pid))       # a zombie until the wait below
    assert Path(f"/proc/{child.pid}").exists()               # not reaped yet: a zombie
    assert child.wait(10) == 0 and not pid_alive(child.pid)
