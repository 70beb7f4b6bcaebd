"""bench/gpu_check.py, the check a session lent a GPU runs first, in its CPU dry run: it runs
to the end, the device-against-CPU agreement passes (on the CPU, exactly), the Triton check says
why it is skipped, and the throughput part reports finite state (it had broken unnoticed when
the emitters began to reserve their particles with the run context)."""
import json
import subprocess
import sys

from tests.conftest import ROOT


def test_the_gpu_check_dry_run_passes_on_the_cpu(tmp_path):
    cmd = [sys.executable, str(ROOT / "bench" / "gpu_check.py"), "--device", "cpu",
           "--particles", "2000", "--steps", "2", "--check-particles", "500",
           "--check-steps", "2"]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert run.returncode == 0, run.stderr[-2000:]
    rows = [json.loads(line) for line in run.stdout.splitlines() if line.startswith("{")]
    checks = {r["check"]: r for r in rows}
    agreement = [r for r in rows if r["check"] == "agreement"]
    assert len(agreement) == 2 and all(r["passed"] and r["max_rel_err_density"] == 0.0
                                       for r in agreement)
    assert "skipped" in checks["triton_density"]
    assert checks["throughput"]["finite"] and checks["summary"]["passed"]
