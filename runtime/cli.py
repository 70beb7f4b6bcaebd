"""The ``sphgraph`` command line: run, validate, plan, schema, nodes, replay; demo, compare,
bench and sweep live in runtime.demo, runtime.compare, runtime.bench.cli and runtime.sweep.cli.

Exit codes: 0 success; 2 bad input (graph file, parameter, device, MCAP file, an unusable
--out); 3 numerical blow-up (the outputs keep every good step); 4 writing the outputs failed
during the run (a full disk, the output directory removed: the files keep every complete
chunk) or memory ran out; 70 an internal error (a defect: one line naming the node,
SPHGRAPH_TRACEBACK=1 for the traceback); 130 interrupted (Ctrl-C); 143 terminated (SIGTERM,
handled as Ctrl-C is).
"""
from __future__ import annotations

import argparse
import contextlib
import errno
import json
import os
import signal
import sys
from typing import Sequence

# the exit codes of errors are SphgraphError.exit_code and its subclasses' (graph/errors.py)
EXIT_BAD_INPUT, EXIT_WRITE, EXIT_INTERRUPTED, EXIT_TERMINATED = 2, 4, 130, 143
# a machine's fault, not the input's: exit 4 like a failed write during a run
_WRITE_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EIO}
EXIT_BROKEN_PIPE = 141  # 128 + SIGPIPE, as a shell reports a reader that left


def _err(line: str) -> None:
    print(f"error: {line}", file=sys.stderr)


def cmd_run(args) -> int:
    from sphgraph.runtime.session import prepare, profile_table, run_graph
    if args.from_mcap is not None:
        if args.graph is not None:
            _err("give either a graph file or --from FILE.mcap, not both")
            return EXIT_BAD_INPUT
        from sphgraph.runtime.mcap_read import McapReadError
        from sphgraph.runtime.session import prepare_from_mcap
        try:
            prep = prepare_from_mcap(args.from_mcap, args.set or [])
        except McapReadError as e:
            _err(str(e))
            return EXIT_BAD_INPUT
    elif args.graph is None:
        _err("give a graph file, or --from FILE.mcap to re-run the graph stored in a log")
        return EXIT_BAD_INPUT
    else:
        prep = prepare(args.graph, args.set or [])
    if args.progress_lines is not None and not args.progress_lines > 0:
        _err(f"--progress-lines must be a positive number of seconds (got {args.progress_lines})")
        return EXIT_BAD_INPUT
    control = None
    if args.control_stdin:
        from sphgraph.runtime.run_control import RunControl
        control = RunControl().start()
    result = run_graph(prep.graph, out=args.out, device=args.device, until=args.until,
                       profile=args.profile, progress=None if not args.quiet else False,
                       prepared=prep, control=control, progress_lines=args.progress_lines,
                       max_steps=args.steps)
    if args.json:
        print(json.dumps(_run_summary(prep, result, args)))
        return 0
    where = f", wrote {args.out}/run.mcap" if args.out else ""
    print(f"{prep.graph.name}: {result.steps} steps to t = {result.time:.4g} s in "
          f"{result.wall_s:.2f} s ({1e3 * result.wall_s / max(result.steps, 1):.2f} ms/step)"
          f"{where}")
    if args.profile:
        print(profile_table(prep, result))
    return 0


def _run_summary(prep, result, args) -> dict:
    """``sphgraph run --json``: what the run did, as one JSON object (read by sphgraph sweep)."""
    import torch
    fluid = result.state.get("fluid")
    return {"graph": prep.graph.name, "steps": result.steps, "time": result.time,
            "wall_s": result.wall_s, "ms_per_step": 1e3 * result.wall_s / max(result.steps, 1),
            "particles": int(fluid.n) if hasattr(fluid, "n") else None,
            "threads": torch.get_num_threads(),
            "mcap": f"{args.out}/run.mcap" if args.out else None}


def cmd_replay(args) -> int:
    """Summary of a log; export, frames, video and plots on request (see runtime.replay)."""
    from sphgraph.runtime.mcap_read import McapReadError
    from sphgraph.runtime.replay import ReplayError, export_topic, open_checked_or_warn
    try:
        log = open_checked_or_warn(args.file)
        s = log.summary
        if args.json:
            print(json.dumps({**s, "metadata": log.metadata}, indent=2))
        else:
            print(_format_summary(log))
        if args.export is not None:
            if args.topic is None:
                raise ReplayError("--export needs --topic T (the topic to export)")
            info = export_topic(log, args.topic, args.export)
            print(f"exported {info['messages']} messages of {args.topic} to {args.export}")
        if args.render is not None or args.video is not None or args.plots is not None:
            from sphgraph.nodes.topics import PARTICLES_TOPIC
            from sphgraph.runtime import render
            topic = args.topic or PARTICLES_TOPIC
            surf = {"surface": args.surface}
            if args.surface:
                from sphgraph.runtime.surface import settings_from_args
                surf["settings"] = settings_from_args(args)
            if args.render is not None:
                paths = render.render_frames(log, args.render, topic=topic, view=args.view,
                                             every=args.every, **surf)
                what = "surfaces" if args.surface else "frames"
                print(f"rendered {len(paths)} {what} of {topic} to {args.render}/")
            if args.video is not None:
                n = render.write_video(log, args.video, topic=topic, view=args.view,
                                       every=args.every, fps=args.fps, **surf)
                print(f"wrote {args.video} ({n} frames)")
            if args.plots is not None:
                paths = render.plot_metrics(log, args.plots)
                print(f"plotted {len(paths)} topic(s) to {args.plots}/: "
                      + (", ".join(p.name for p in paths) or "no metric topic in this log"))
    except (McapReadError, ReplayError) as e:
        _err(str(e))
        return EXIT_BAD_INPUT
    return 0


def _format_summary(log) -> str:
    s, meta = log.summary, log.run_metadata
    state = "complete" if s["complete"] else "DAMAGED (read up to its last complete chunk)"
    lines = [f"{s['path']}: {log.path.stat().st_size} bytes, {state}",
             f"  library: {s['library']}"]
    if s["message_count"]:
        lines.append(f"  time: {s['start_time']:.6g} .. {s['end_time']:.6g} s simulated, "
                     f"{s['message_count']} messages in {s['chunk_count']} chunks")
    else:
        lines.append("  no messages")
    att = s["attachments"]
    if att["count"]:
        lines.append(f"  attachments: {att['count']} ({att['bytes'] / 1e6:.3g} MB; the guide "
                     "frames' values: docs/control.md)")
    lines.append("  topics:")
    width = max([len(t) for t in s["topics"]] + [5])
    for topic, info in s["topics"].items():
        lines.append(f"    {topic:<{width}}  {info['count']:>7} messages  {info['schema']} "
                     f"({info['schema_encoding']}, {info['message_encoding']})")
    graph = log.graph
    if graph is not None:
        lines.append(f"  graph: {graph.get('name', '?')} ({len(graph.get('nodes', []))} nodes; "
                     f"`sphgraph run --from {log.path}` re-runs it)")
    for key in ("graph_file", "device", "seed", "end_time", "command_line"):
        if key in meta:
            lines.append(f"  {key}: {meta[key]}")
    versions = [f"{k[len('version.'):]} {v}" for k, v in meta.items() if k.startswith("version.")]
    if versions:
        lines.append(f"  versions: {', '.join(versions)}")
    others = [name for name in log.metadata if name != "sphgraph"]
    if others:
        lines.append(f"  other metadata records: {', '.join(others)}")
    return "\n".join(lines)


def cmd_validate(args) -> int:
    from sphgraph.runtime.session import prepare
    from sphgraph.runtime.sizes import format_bytes
    prep = prepare(args.graph, args.set or [], device=args.device)
    s = prep.sizes
    size = (f"; {s.fluid:,} fluid particles, {s.wall:,} wall samples, about "
            f"{format_bytes(s.bytes)}") if s.parts else ""
    print(f"{args.graph}: valid ({len(prep.graph.nodes)} nodes, {len(prep.plan.pruned)} pruned"
          f"{size})")
    return 0


def cmd_plan(args) -> int:
    from sphgraph.runtime.session import prepare
    prep = prepare(args.graph, args.set or [], device=args.device)
    if args.resolved:
        print(prep.graph.to_json())
    else:
        print(prep.plan.describe())
        print(prep.sizes.describe())
    return 0


def cmd_schema(args) -> int:
    from sphgraph.graph.model import json_schema
    print(json.dumps(json_schema(), indent=2))
    return 0


def cmd_nodes(args) -> int:
    from sphgraph.runtime.session import default_registry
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
            value = "(required)" if f.is_required() \
                else f"= {f.get_default(call_default_factory=True)!r}"
            print(f"    param {name} {value}  {f.description or ''}")
    return 0


def _describe_json(t) -> dict:
    return {"type": t.type_name, "description": t.description, "sink": t.is_sink,
            "inputs": {k: {"type": p.type, "optional": p.optional, "multiple": p.multiple,
                           "doc": p.doc} for k, p in t.inputs.items()},
            "outputs": {k: {"type": p.type, "doc": p.doc} for k, p in t.outputs.items()},
            "params": t.Params.model_json_schema()}


def _positive_int(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}")
    return n


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="sphgraph", description="Node-graph SPH liquid simulation "
                                 "with artistic control by match points")
    sub = ap.add_subparsers(dest="command", required=True)

    def graph_cmd(name, help_):
        p = sub.add_parser(name, help=help_)
        p.add_argument("graph", help="graph file (JSON)")
        p.add_argument("--set", action="append", metavar="NODE.PARAM=VALUE",
                       help="override a node parameter (repeatable); run.end_time, run.seed too")
        p.add_argument("--device", default="auto",
                       help="the device whose free memory the particles must fit (auto, cpu, "
                            "cuda)")
        return p

    p = sub.add_parser("run", help="run a graph")
    p.add_argument("graph", nargs="?", help="graph file (JSON); or --from FILE.mcap")
    p.add_argument("--set", action="append", metavar="NODE.PARAM=VALUE",
                   help="override a node parameter (repeatable); run.end_time, run.seed too")
    p.add_argument("--from", dest="from_mcap", metavar="FILE.mcap",
                   help="re-run the graph (and seed, end time) stored in a run log; --set, "
                        "--until, --out, --device apply on top")
    p.add_argument("--out", metavar="DIR", help="write DIR/run.mcap (and CSV tables)")
    p.add_argument("--device", default="auto", help="auto (CUDA when present), cpu or cuda")
    p.add_argument("--until", type=float, metavar="SECONDS", help="simulated end time")
    p.add_argument("--steps", type=_positive_int, metavar="N",
                   help="stop after N steps (a quick check that a graph runs)")
    p.add_argument("--profile", action="store_true", help="print wall time per node")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--progress-lines", type=float, metavar="SECONDS",
                   help="a plain progress line on stderr every SECONDS of wall time (for logs)")
    p.add_argument("--json", action="store_true",
                   help="print what the run did as one JSON object (steps, time, wall_s, ...)")
    p.add_argument("--control-stdin", action="store_true",
                   help="take pause / resume / step [T] / stop commands, one per line, from "
                        "standard input (how sphgraph studio drives its runs; see "
                        "runtime/run_control.py)")
    p.set_defaults(func=cmd_run)
    graph_cmd("validate", "check a graph; every problem, one line each").set_defaults(
        func=cmd_validate)
    p = graph_cmd("plan", "execution order and pruned nodes")
    p.add_argument("--resolved", action="store_true",
                   help="print the flattened graph instead: a plain graph file (JSON) with every "
                        "'extends' followed and --set applied, that validates and runs alone")
    p.set_defaults(func=cmd_plan)
    sub.add_parser("schema", help="JSON Schema of graph files").set_defaults(func=cmd_schema)
    p = sub.add_parser("replay", help="summary of a run log; export, render, video, plots")
    p.add_argument("file", help="an MCAP run log (DIR/run.mcap)")
    p.add_argument("--topic", metavar="T", help="topic to export or render (render: /particles)")
    p.add_argument("--export", metavar="OUT", help="write --topic to OUT.npz or OUT.csv")
    p.add_argument("--render", metavar="DIR", help="frames of the point cloud to DIR/*.png")
    p.add_argument("--video", metavar="OUT.mp4", help="the frames as a video (ffmpeg)")
    p.add_argument("--plots", metavar="DIR", help="plots of every metric topic to DIR/*.png")
    p.add_argument("--view", default="iso", choices=["iso", "front", "side", "top"],
                   help="fixed camera of --render/--video (default iso)")
    p.add_argument("--every", type=int, default=1, metavar="N", help="render every N-th frame")
    p.add_argument("--fps", type=float, help="video frame rate (default: real time, at most 60)")
    p.add_argument("--json", action="store_true", help="the summary as JSON")
    p.add_argument("--surface", action="store_true",
                   help="--render/--video draw the liquid surface: /surface when logged, else "
                        "reconstructed per frame (splashsurf; the options below)")
    from sphgraph.runtime.surface import add_surface_options
    add_surface_options(p)
    p.set_defaults(func=cmd_replay)
    p = sub.add_parser("nodes", help="node types with their ports and parameters")
    p.add_argument("type", nargs="?", help="show one type only")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_nodes)
    # commands that live in their own modules (each defines add_parser(sub))
    import importlib
    for module in ("sphgraph.runtime.demo", "sphgraph.runtime.compare",
                   "sphgraph.runtime.bench.cli", "sphgraph.runtime.export",
                   "sphgraph.runtime.surface", "sphgraph.runtime.studio",
                   "sphgraph.runtime.sweep.cli"):
        importlib.import_module(module).add_parser(sub)
    return ap


def _terminate(signum, frame):
    from sphgraph.runtime.errors import Terminated
    raise Terminated()


@contextlib.contextmanager
def _sigterm_as_interrupt():
    """SIGTERM raises Terminated (a KeyboardInterrupt): outputs are finished as for Ctrl-C."""
    try:
        previous = signal.signal(signal.SIGTERM, _terminate)
    except ValueError:  # not the main thread: leave signals alone
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def main(argv: Sequence[str] | None = None) -> int:
    with _sigterm_as_interrupt():
        try:
            return _main(argv)
        except BrokenPipeError:  # `sphgraph replay F | head`: the reader left, say nothing
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
            return EXIT_BROKEN_PIPE


def _main(argv: Sequence[str] | None) -> int:
    from sphgraph.graph.errors import SphgraphError
    from sphgraph.nodes.errors import NumericalError
    from sphgraph.runtime.allocator import tune_allocator
    from sphgraph.runtime.errors import InternalError, Terminated
    args = build_parser().parse_args(argv)
    tune_allocator()        # before the command's tensors (runtime/allocator.py)
    try:
        return args.func(args)
    except SphgraphError as e:
        if isinstance(e, InternalError) and os.environ.get("SPHGRAPH_TRACEBACK"):
            raise
        for line in e.lines():
            _err(line)
        if isinstance(e, NumericalError) and getattr(args, "json", False) \
                and args.func is cmd_run:
            print(json.dumps({"status": "blow-up", "error": str(e), "steps": e.step,
                              "time": e.time}))
        return e.exit_code
    except OSError as e:  # a file a command reads or writes (replay --export, compare --json)
        where = f"{e.filename}: " if e.filename else ""
        _err(f"{where}{e.strerror or e}")
        return EXIT_WRITE if e.errno in _WRITE_ERRNOS else EXIT_BAD_INPUT
    except Terminated:
        _err("terminated by SIGTERM (outputs keep every completed step)")
        return EXIT_TERMINATED
    except KeyboardInterrupt:
        _err("interrupted (outputs keep every completed step)")
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
