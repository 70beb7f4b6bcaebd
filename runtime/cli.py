"""The ``sphgraph`` command line: run, validate, plan, schema, nodes.

Exit codes: 0 success; 2 bad input (graph file, parameter, device, MCAP file); 3 numerical
blow-up (the outputs keep every good step); 130 interrupted.
"""
from __future__ import annotations

import argparse
import json
import sys
from typing import Sequence

from graph.errors import GraphError

EXIT_BAD_INPUT, EXIT_BLOWUP, EXIT_INTERRUPTED = 2, 3, 130


def _err(line: str) -> None:
    print(f"error: {line}", file=sys.stderr)


def cmd_run(args) -> int:
    from runtime.session import prepare, profile_table, run_graph
    prep = prepare(args.graph, args.set or [])
    result = run_graph(args.graph, out=args.out, device=args.device, until=args.until,
                       profile=args.profile, progress=None if not args.quiet else False,
                       prepared=prep)
    where = f", wrote {args.out}/run.mcap" if args.out else ""
    print(f"{prep.graph.name}: {result.steps} steps to t = {result.time:.4g} s in "
          f"{result.wall_s:.2f} s ({1e3 * result.wall_s / max(result.steps, 1):.2f} ms/step)"
          f"{where}")
    if args.profile:
        print(profile_table(prep, result))
    return 0


def cmd_validate(args) -> int:
    from runtime.session import prepare
    prep = prepare(args.graph, args.set or [])
    print(f"{args.graph}: valid ({len(prep.graph.nodes)} nodes, {len(prep.plan.pruned)} pruned)")
    return 0


def cmd_plan(args) -> int:
    from runtime.session import prepare
    print(prepare(args.graph, args.set or []).plan.describe())
    return 0


def cmd_schema(args) -> int:
    from graph.model import json_schema
    print(json.dumps(json_schema(), indent=2))
    return 0


def cmd_nodes(args) -> int:
    from runtime.session import default_registry
    reg = default_registry()
    if args.json:
        print(json.dumps([_describe_json(t) for t in reg], indent=2))
        return 0
    for t in reg:
        if args.type and t.type_name != args.type:
            continue
        print(f"{t.type_name}: {t.description}")
        for kind, ports in (("in ", t.inputs), ("out", t.outputs)):
            for name, p in ports.items():
                flags = ", ".join(f for f, on in (("optional", p.optional),
                                                  ("several", p.multiple)) if on)
                print(f"    {kind} {name}: {p.type}" + (f" ({flags})" if flags else "")
                      + (f"  {p.doc}" if p.doc else ""))
        for name, f in t.Params.model_fields.items():
            print(f"    param {name} = {f.default!r}  {f.description or ''}")
    return 0


def _describe_json(t) -> dict:
    return {"type": t.type_name, "description": t.description, "sink": t.is_sink,
            "inputs": {k: {"type": p.type, "optional": p.optional, "multiple": p.multiple,
                           "doc": p.doc} for k, p in t.inputs.items()},
            "outputs": {k: {"type": p.type, "doc": p.doc} for k, p in t.outputs.items()},
            "params": t.Params.model_json_schema()}


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="sphgraph", description="Node-graph SPH liquid simulation "
                                 "with artistic control by match points")
    sub = ap.add_subparsers(dest="command", required=True)

    def graph_cmd(name, help_):
        p = sub.add_parser(name, help=help_)
        p.add_argument("graph", help="graph file (JSON)")
        p.add_argument("--set", action="append", metavar="NODE.PARAM=VALUE",
                       help="override a node parameter (repeatable); run.end_time, run.seed too")
        return p

    p = graph_cmd("run", "run a graph")
    p.add_argument("--out", metavar="DIR", help="write DIR/run.mcap (and CSV tables)")
    p.add_argument("--device", default="auto", help="auto (CUDA when present), cpu or cuda")
    p.add_argument("--until", type=float, metavar="SECONDS", help="simulated end time")
    p.add_argument("--profile", action="store_true", help="print wall time per node")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_run)
    graph_cmd("validate", "check a graph; every problem, one line each").set_defaults(
        func=cmd_validate)
    graph_cmd("plan", "execution order and pruned nodes").set_defaults(func=cmd_plan)
    sub.add_parser("schema", help="JSON Schema of graph files").set_defaults(func=cmd_schema)
    p = sub.add_parser("nodes", help="node types with their ports and parameters")
    p.add_argument("type", nargs="?", help="show one type only")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_nodes)
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    from nodes.errors import NodeError, NumericalError
    from runtime.devices import DeviceError
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except GraphError as e:
        for line in e.lines():
            _err(line)
        return EXIT_BAD_INPUT
    except (NodeError, DeviceError) as e:
        _err(str(e))
        return EXIT_BAD_INPUT
    except NumericalError as e:
        _err(f"{e} (outputs keep every step before it)")
        return EXIT_BLOWUP
    except KeyboardInterrupt:
        _err("interrupted (outputs keep every completed step)")
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
