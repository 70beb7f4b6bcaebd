"""``sphgraph studio [GRAPH.json | RUN_DIR | FILE.mcap]``: a browser workspace to preview a
graph, place match points, launch the HR runs and compare them with the preview
(docs/studio.md).

Modules: ``app`` (the viser server and its layout), ``playback`` (timeline and point clouds),
``runlog`` (MCAP frames read on demand), ``params`` and ``panel`` (the parameter panel from
each node's pydantic Params), ``placements`` and ``editor`` (match points and saving),
``jobs`` (background ``sphgraph run`` processes), ``runs`` (what is opened, which HR runs
exist), ``launch`` (preview, HR and compare controls), ``plots``, ``scene``.

This module stays light: the command line imports it to register the subcommand, and viser
(the optional extra ``sphgraph[studio]``) is imported only when the studio starts.
"""
from __future__ import annotations

import sys

from sphgraph.runtime.errors import CommandError

INSTALL_HINT = "pip install 'sphgraph[studio]'"


def cmd_studio(args) -> int:
    try:
        import viser  # noqa: F401
    except ImportError:
        raise CommandError(f"studio needs viser, which is not installed: {INSTALL_HINT}") \
            from None
    from sphgraph.runtime.studio.app import Studio
    from sphgraph.runtime.studio.runs import open_target
    from sphgraph.runtime.studio.warm_start import become_subreaper
    opened = open_target(args.target, args.workdir)
    if not args.cold_start:
        become_subreaper()      # a warm run outliving its launcher still reports its exit code
    try:
        studio = Studio(opened, host=args.host, port=args.port, device=args.device,
                        autorun=not args.no_run, warm_start=not args.cold_start)
    except OSError as e:
        raise CommandError(f"studio: cannot serve on {args.host}:{args.port} ({e})") from None
    print(f"sphgraph studio: {opened.graph.name} at {studio.url}  (workspace "
          f"{opened.workspace}; Ctrl-C stops it and its runs)", flush=True)
    studio.serve_forever()
    print("sphgraph studio: stopped", file=sys.stderr)
    return 0


def add_parser(sub) -> None:
    p = sub.add_parser("studio", help="browser workspace: preview, match points, HR runs, "
                       "compare (needs the studio extra)")
    p.add_argument("target", nargs="?", metavar="GRAPH.json|RUN_DIR|FILE.mcap",
                   help="a graph to preview, a run directory (or a sphgraph demo output), or "
                        "a run log (default: the shipped splash_preview graph)")
    p.add_argument("--host", default="127.0.0.1", help="address to serve on (default "
                   "127.0.0.1; 0.0.0.0 to reach it from other machines)")
    p.add_argument("--port", type=int, default=8080, help="port (default 8080)")
    p.add_argument("--workdir", metavar="DIR", help="where the studio's runs go (default "
                   "runs/studio/<graph name>; a RUN_DIR of runs is its own workspace)")
    p.add_argument("--device", default="cpu", help="device of the runs: cpu (default), cuda, "
                   "auto")
    p.add_argument("--no-run", action="store_true", help="do not start the preview run when "
                   "a graph without a preview run is opened")
    p.add_argument("--cold-start", action="store_true", help="start every run as a fresh "
                   "process instead of forking it from the warm launcher (each then imports "
                   "torch again, about 2 s; for sphgraph's own code edited while the studio "
                   "runs)")
    p.set_defaults(func=cmd_studio)
