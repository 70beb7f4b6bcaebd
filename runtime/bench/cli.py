"""The ``sphgraph bench`` subcommands: accuracy, throughput, scaling, neighbours, control-bound,
validation, realtime.

Each benchmark lives in its own module (runtime.bench.accuracy, .throughput, .scaling,
.neighbours, .control_bound, .validation, .realtime) with an ``add_parser(sub)`` of its own;
the shared helpers are in runtime.bench.common. Bad options raise runtime.errors.CommandError
(one line, exit 2).
"""
from __future__ import annotations

import importlib

BENCHMARKS = ("accuracy", "throughput", "scaling", "neighbours", "control_bound", "validation",
              "realtime")


def add_parser(sub) -> None:
    p = sub.add_parser("bench", help="benchmarks: accuracy, throughput, scaling, neighbours, "
                       "control-bound, validation, realtime",
                       description="Benchmarks (commands, never timed tests); docs/benchmarks.md "
                       "lists the figures they gave and how to reproduce them.")
    bench = p.add_subparsers(dest="benchmark", required=True)
    for name in BENCHMARKS:
        importlib.import_module(f"sphgraph.runtime.bench.{name}").add_parser(bench)
