"""Running a graph file from Python: the whole of ``sphgraph run`` without the command line.

    from sphgraph.runtime.session import run_graph
    result = run_graph("graphs/dam_break.json", sets=["res.level=low"], out="runs/db", until=0.5)
"""
from __future__ import annotations

import json
import math
import platform
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import torch

from sphgraph.graph import GraphError, GraphFile, Registry
from sphgraph.graph.loader import apply_overrides, load_graph
from sphgraph.graph.plan import Plan, make_plan
from sphgraph.graph.validate import validate
from sphgraph.runtime.allocator import tune_allocator
from sphgraph.runtime.context import Context
from sphgraph.runtime.devices import pick_device
from sphgraph.runtime.errors import CommandError, OutDirError
from sphgraph.runtime.mcap_output import MCAP_FILENAME, McapOutput, NullOutput
from sphgraph.runtime.progress import Progress
from sphgraph.runtime.scheduler import RunResult, Scheduler
from sphgraph.runtime.sizes import SizeReport, size_problems, size_report

ENTRY_POINT_GROUP = "sphgraph.nodes"


def default_registry() -> Registry:
    reg = Registry().load_entry_points(ENTRY_POINT_GROUP)
    from sphgraph.nodes.builtin import NODE_TYPES  # running from a source tree without installing
    for t in NODE_TYPES:
        if t.type_name not in reg:
            reg.register(t)
    return reg


@dataclass
class Prepared:
    graph: GraphFile
    plan: Plan
    source: str
    sizes: SizeReport | None = None


def prepare(graph: str | Path | GraphFile, sets: Sequence[str] = (),
            registry: Registry | None = None, source: str | None = None,
            device: str | torch.device | None = None) -> Prepared:
    """Load, apply overrides, validate and plan (raises GraphError listing every problem).
    With a ``device``, also check that the particles fit there (``check_sizes``)."""
    source = source or (str(graph) if not isinstance(graph, GraphFile) else "<graph>")
    spec = graph if isinstance(graph, GraphFile) else load_graph(graph)
    if sets:
        spec = apply_overrides(spec, sets)
    valid = validate(spec, registry or default_registry(), source)
    prep = Prepared(spec, make_plan(valid), source)
    if device is not None:
        check_sizes(prep, device if isinstance(device, torch.device) else pick_device(device))
    return prep


def check_sizes(prep: Prepared, device: torch.device) -> SizeReport:
    """Count the particles the run will create (before anything is allocated) and raise
    GraphError naming the parameter when they pass run.max_particles or the device's free
    memory; the report is kept on ``prep.sizes``."""
    prep.sizes = size_report(prep.plan)
    problems = size_problems(prep.sizes, device, prep.graph.run.max_particles)
    if problems:
        raise GraphError(problems, prep.source)
    return prep.sizes


def versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version
    out = {"python": platform.python_version(), "torch": torch.__version__}
    for pkg in ("sphgraph", "mcap", "numpy"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = "not installed"
    return out


def run_graph(graph: str | Path | GraphFile, sets: Sequence[str] = (),
              out: str | Path | None = None, device: str = "auto", until: float | None = None,
              profile: bool = False, progress: bool | None = None, prepared: Prepared | None = None,
              control: Any = None, max_steps: int | None = None,
              progress_lines: float | None = None, on_node=None) -> RunResult:
    """Run a graph; ``until`` [s] ends it early, ``max_steps`` stops it after that many steps
    (a smoke test of a graph); ``control`` (a :class:`runtime.run_control.RunControl`) lets
    another program pause, step and stop the run between steps; ``progress``: the terminal
    bar (None: on a terminal), ``progress_lines``: a plain progress line on stderr every that
    many seconds of wall time (for logs); ``on_node``: the scheduler's hook
    (``runtime.scheduler``: called after each node ran, with its outputs, the phase and its
    inputs)."""
    tune_allocator()
    prep = prepared or prepare(graph, sets)
    spec = prep.graph
    if until is not None and not (math.isfinite(until) and until > 0):
        raise CommandError(f"--until {until}: expected a finite number of seconds > 0")
    dev = pick_device(device)
    check_sizes(prep, dev)
    end_time = until if until is not None else spec.run.end_time
    torch.manual_seed(spec.run.seed)
    meta: dict[str, Any] = {
        "graph": spec.to_json(), "graph_file": prep.source, "device": str(dev),
        "seed": str(spec.run.seed), "end_time": repr(end_time),
        "command_line": " ".join(sys.argv), **{f"version.{k}": v for k, v in versions().items()},
    }
    if out is not None:
        _check_not_read(prep, Path(out))
    output = McapOutput(Path(out), meta) if out is not None else NullOutput()
    ctx = Context(device=dev, seed=spec.run.seed, output=output, end_time=end_time,
                  max_particles=spec.run.max_particles)
    bar = Progress(end_time, spec.name, enabled=progress, lines_every=progress_lines)
    on_step = bar.update
    if control is not None:
        control.attach(output)

        def on_step(t: float, step: int, dt: float) -> None:
            bar.update(t, step, dt)
            control.on_step(t, step, dt)
    sched = Scheduler(prep.plan, ctx, profile=profile, on_step=on_step,
                      max_steps=max_steps, on_node=on_node)
    try:
        result = sched.run()
    finally:
        bar.close()
        sched.finish()
        output.close()
    return result


def _check_not_read(prep: Prepared, out: Path) -> None:
    """OutDirError when a node reads the file this run would overwrite (an HR run given its
    preview's directory as --out would truncate the keyframes it is about to read)."""
    target = (out / MCAP_FILENAME).resolve()
    for nid, node in prep.plan.graph.nodes.items():
        for name, value in node.params:
            if isinstance(value, (str, Path)) and str(value).endswith(".mcap") \
                    and Path(value).resolve() == target:
                raise OutDirError(f"node '{nid}' param '{name}' reads {value}, which this run "
                                  f"would overwrite (--out {out}): write to another directory")


def profile_table(prep: Prepared, result: RunResult) -> str:
    total = sum(result.node_seconds.values()) or 1e-12
    lines = [f"{'node':<20} {'type':<28} {'calls':>7} {'total s':>9} {'ms/call':>9} {'share':>6}"]
    for nid in prep.plan.once + prep.plan.step:
        s = result.node_seconds.get(nid, 0.0)
        c = result.node_calls.get(nid, 0)
        lines.append(f"{nid:<20} {type(prep.plan.graph.nodes[nid]).type_name:<28} {c:>7} "
                     f"{s:>9.3f} {1e3 * s / max(c, 1):>9.3f} {100 * s / total:>5.1f}%")
    for nid in prep.plan.pruned:
        lines.append(f"{nid:<20} {type(prep.plan.graph.nodes[nid]).type_name:<28} "
                     f"{'pruned':>7} {0.0:>9.3f} {'-':>9} {0.0:>5.1f}%")
    lines.append(f"{result.steps} steps, {result.wall_s:.2f} s wall, "
                 f"{1e3 * result.wall_s / max(result.steps, 1):.2f} ms/step")
    return "\n".join(lines)


def graph_from_mcap(path: str | Path) -> GraphFile:
    """The resolved graph a run stored in its log (metadata record ``sphgraph``, key ``graph``),
    with the stored ``seed`` and ``end_time`` of that run applied, so that running it again
    reproduces the run.  A truncated log works too (the metadata is written before the first
    message).  Raises ``McapReadError`` (missing, not MCAP, no graph) or ``GraphError``."""
    from sphgraph.graph.loader import graph_from_dict
    from sphgraph.runtime.mcap_read import McapReadError, read_metadata

    p = Path(path)
    meta = read_metadata(p).get("sphgraph")
    if not meta or "graph" not in meta:
        raise McapReadError(f"{p}: no graph stored in this log (metadata record 'sphgraph', "
                            "key 'graph')")
    try:
        data = json.loads(meta["graph"])
    except ValueError as e:
        raise McapReadError(f"{p}: the stored graph is not valid JSON ({e})") from None
    updates: dict[str, Any] = {}
    for key, kind in (("seed", int), ("end_time", float)):
        if key in meta:
            try:
                updates[key] = kind(meta[key])
            except ValueError:
                raise McapReadError(f"{p}: stored {key} {meta[key]!r} is not a number") from None
    if isinstance(data, dict) and updates:
        data["run"] = {**(data.get("run") or {}), **updates}
    return graph_from_dict(data, f"{p} (stored graph)")


def prepare_from_mcap(path: str | Path, sets: Sequence[str] = (),
                      registry: Registry | None = None) -> Prepared:
    """``prepare`` for the graph stored in a log (``sphgraph run --from FILE.mcap``)."""
    return prepare(graph_from_mcap(path), sets, registry, source=f"{path} (stored graph)")
