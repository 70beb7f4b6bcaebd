"""DFSPH's two solves as one native call each (``PairGradients.solve``, ``dfsph_solve`` in
nodes/native_pairs.cpp) against the same solves iterated from Python (``whole`` off: one fused
``residual`` and ``update`` call per iteration, nodes/dfsph_jacobi.py), side by side in one
process, rounds alternating which goes first. The results are bit for bit the same
(tests/test_native_pairs.py); this measures the wall time of the DFSPH node and of the run.

    .venv/bin/python bench/dfsph_solve.py                                   # splash preview
    .venv/bin/python bench/dfsph_solve.py --graph dam_break_obstacle_preview --until 0.6

Prints the medians per arm and the ratio whole / per-iteration. A benchmark, not a test: the
machine is shared, compare the ratio.
"""
from __future__ import annotations

import argparse
import statistics
import tempfile
import time

import sphgraph
from sphgraph.nodes import dfsph
from sphgraph.runtime.bench.common import cpu_model


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--graph", default="splash_preview", help="a shipped graph's name")
    ap.add_argument("--until", type=float, default=0.3, help="simulated end time [s]")
    ap.add_argument("--rounds", type=int, default=8, help="runs of each arm")
    args = ap.parse_args()
    whole = [True]
    init, solver_run = dfsph.PairGradients.__init__, dfsph.DfsphSolver.run
    node_s = [0.0]

    def arm_init(self, *a, **k):
        init(self, *a, **k)
        self.whole = whole[0]

    def timed_run(self, *a, **k):
        t0 = time.perf_counter()
        out = solver_run(self, *a, **k)
        node_s[0] += time.perf_counter() - t0
        return out
    dfsph.PairGradients.__init__, dfsph.DfsphSolver.run = arm_init, timed_run
    graph = sphgraph.graphs.path(args.graph)
    times = {True: [], False: []}
    with tempfile.TemporaryDirectory() as out:
        sphgraph.run_graph(graph, out=f"{out}/warm", until=min(args.until, 0.05))
        for k in range(args.rounds):
            for arm in (True, False) if k % 2 == 0 else (False, True):
                whole[0], node_s[0] = arm, 0.0
                t0 = time.perf_counter()
                result = sphgraph.run_graph(graph, out=f"{out}/{arm}", until=args.until)
                times[arm].append((time.perf_counter() - t0, node_s[0]))
    print(f"{args.graph} to {args.until} s, {result.steps} steps, {args.rounds} rounds, "
          f"{cpu_model()}")
    med = {arm: [statistics.median(t[q] for t in times[arm]) for q in (0, 1)] for arm in times}
    for arm, name in ((True, "one call per solve"), (False, "per iteration")):
        print(f"  {name:20s} run {med[arm][0]:.3f} s, DFSPH node {med[arm][1]:.3f} s (medians)")
    print(f"  whole / per iteration: run {med[True][0] / med[False][0]:.3f}, "
          f"DFSPH node {med[True][1] / med[False][1]:.3f}")


if __name__ == "__main__":
    main()
