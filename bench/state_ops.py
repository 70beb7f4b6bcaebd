"""The step's whole-state operations as native passes (nodes/state_ops.py over
nodes/native_state.cpp, with the cached box corners, gravity vector and DFSPH gain) against
the tensor compositions they replaced, side by side in one process: each round runs a preview
graph once with each, the order swapped every round, to its end time without a log.

    .venv/bin/python bench/state_ops.py                                    # splash preview
    .venv/bin/python bench/state_ops.py --graph dam_break_obstacle_preview --until 0.6

"before" restores what the commit replaced: ``state_ops`` running its compositions (the
operations the timestep, the integrator and the Verlet check ran), the box corners and the
gravity vector made anew each step and the gain computed by each DFSPH solve. Both arms give
the same state bit for bit (tests/test_native_state.py). Prints the medians, the median and
the spread of the per-round ratios. A benchmark, not a test: the machine is shared; the
in-process pairs cancel most of its drift, whole processes do not (docs/benchmarks.md).
"""
from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

import torch

from sphgraph.nodes import dfsph, forces, solids, state_ops
from sphgraph.runtime.bench.common import cpu_model
from sphgraph.runtime.session import run_graph

GRAPHS = Path(__file__).resolve().parents[1] / "graphs"
AFTER = {"native": state_ops._native, "box": solids._box_tensors,
         "gravity": forces._constant_vector, "gain": dfsph.PairGradients.gain}


def _box_each_step(lo, hi, like, margin=None, inward=False):
    lo_t = torch.tensor(lo, dtype=like.dtype, device=like.device)
    hi_t = torch.tensor(hi, dtype=like.dtype, device=like.device)
    if margin is None:
        return lo_t, hi_t
    return (lo_t + margin, hi_t - margin) if inward else (lo_t - margin, hi_t + margin)


def _gain_each_solve(self, alpha, omega, dt):
    return omega * alpha / (dt * dt)


BEFORE = {"native": lambda tensors: None, "box": _box_each_step,
          "gravity": forces._constant_vector.__wrapped__, "gain": _gain_each_solve}


def use(arm: dict) -> None:
    state_ops._native = arm["native"]
    solids._box_tensors = arm["box"]
    forces._constant_vector = arm["gravity"]
    dfsph.PairGradients.gain = arm["gain"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--graph", default="splash_preview", help="shipped graph name or file")
    ap.add_argument("--until", type=float, default=0.3, help="simulated end time [s]")
    ap.add_argument("--rounds", type=int, default=12)
    args = ap.parse_args(argv)
    graph = Path(args.graph)
    if not graph.is_file():
        graph = GRAPHS / f"{args.graph}.json"
    run_graph(graph, until=args.until / 4, progress=False)      # builds, imports, first calls
    walls = {"before": [], "after": []}
    for k in range(args.rounds):
        for name in (("after", "before") if k % 2 else ("before", "after")):
            use(AFTER if name == "after" else BEFORE)
            walls[name].append(run_graph(graph, until=args.until, progress=False).wall_s)
    use(AFTER)
    ratios = [a / b for a, b in zip(walls["after"], walls["before"])]
    print(f"{graph.stem} to {args.until:g} s, {args.rounds} rounds, {torch.get_num_threads()} "
          f"threads, {cpu_model()}")
    for name, w in walls.items():
        print(f"  {name:6s}: {min(w):.3f}-{max(w):.3f} s, median {statistics.median(w):.3f} s")
    print(f"  after / before, median pair {statistics.median(ratios):.3f} "
          f"({min(ratios):.3f}-{max(ratios):.3f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
