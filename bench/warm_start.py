"""The studio's jobs started warm (forked from its launcher, runtime/studio/warm_start.py)
against cold (a fresh ``python -m sphgraph.runtime.cli`` each), as the studio starts them:
rounds alternating which goes first, the same graph and end time.

    .venv/bin/python bench/warm_start.py                                    # splash preview
    .venv/bin/python bench/warm_start.py --graph dam_break_obstacle_preview --until 0.6

Per arm: the wall time from the job's start to its end (what the artist waits for after a
tweak), and the run's own wall time (its report: the step loop, what ``sphgraph bench
realtime`` measures). A benchmark, not a test: the machine is shared, compare the medians.
"""
from __future__ import annotations

import argparse
import re
import statistics
import sys
import tempfile
import time
from pathlib import Path

import sphgraph
from sphgraph.runtime.bench.common import cpu_model
from sphgraph.runtime.studio.jobs import Job, Jobs

REPORT = re.compile(r"steps to t = [-+.\deE]+ s in ([\d.]+) s")


def run_job(jobs: Jobs, graph: Path, until: float, out: Path, warm: bool) -> tuple[float, float]:
    job = Job("bench", ["run", str(graph), "--out", str(out), "--until", repr(until)],
              end_time=until)
    t0 = time.perf_counter()
    job.start(jobs.launcher if warm else None)
    job.wait(600)
    total = time.perf_counter() - t0
    if job.returncode != 0 or job.warm != warm:
        raise SystemExit(f"bench/warm_start.py: the {'warm' if warm else 'cold'} job failed "
                         f"(exit {job.returncode}, warm {job.warm}): "
                         f"{job.error or list(job.lines)[-1:]}")
    found = [REPORT.search(line) for line in job.lines]
    own = [float(m.group(1)) for m in found if m]
    if not own:
        raise SystemExit("bench/warm_start.py: the run printed no report line")
    return total, own[-1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--graph", default="splash_preview", help="a shipped graph's name or a file")
    ap.add_argument("--until", type=float, default=0.3, help="simulated end time [s]")
    ap.add_argument("--rounds", type=int, default=8, help="jobs of each arm")
    args = ap.parse_args()
    try:
        graph = Path(args.graph) if Path(args.graph).is_file() else sphgraph.graphs.path(args.graph)
    except Exception as e:
        raise SystemExit(f"bench/warm_start.py: --graph: {e}") from None
    jobs = Jobs(warm=True)
    if jobs.launcher is None or not jobs.launcher.wait_ready():
        raise SystemExit("bench/warm_start.py: the warm launcher did not start on this platform")
    rows = {False: [], True: []}
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for r in range(args.rounds):
                for warm in ((True, False) if r % 2 == 0 else (False, True)):
                    rows[warm].append(run_job(jobs, graph, args.until,
                                              Path(tmp) / f"{r}_{warm}", warm))
                    print(f"  round {r} {'warm' if warm else 'cold'}: "
                          f"{rows[warm][-1][0]:.3f} s start to end, run {rows[warm][-1][1]:.3f} s",
                          file=sys.stderr, flush=True)
    finally:
        jobs.close()
    print(f"{graph.stem} to {args.until:g} s, {args.rounds} rounds, {cpu_model()}")
    for warm in (False, True):
        total = [t for t, _ in rows[warm]]
        own = [o for _, o in rows[warm]]
        print(f"  {'warm' if warm else 'cold'}: start to end {min(total):.3f}-{max(total):.3f} s "
              f"(median {statistics.median(total):.3f}), the run itself median "
              f"{statistics.median(own):.3f} s")
    ratio = statistics.median(rows[True][k][0] / rows[False][k][0] for k in range(args.rounds))
    print(f"  warm / cold, start to end, median pair: {ratio:.3f}")


if __name__ == "__main__":
    main()
