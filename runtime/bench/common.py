"""Helpers shared by the benchmarks: the machine, graphs with a swapped solver or a spacing for a
particle count, running a prepared graph for an exact number of steps, peak memory, option
parsing and JSON output.

Benchmarks are commands, never timed tests: nothing here asserts on a duration.
"""
from __future__ import annotations

import datetime
import json
import math
import os
import platform
import resource
import threading
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import torch

from sphgraph import graphs as graphs_package
from sphgraph.graph import GraphFile
from sphgraph.graph.loader import load_graph
from sphgraph.runtime.errors import CommandError

GRAPHS = graphs_package.DIR
DAM_BREAK = GRAPHS / "dam_break.json"
HYDROSTATIC = GRAPHS / "hydrostatic.json"
SOLVER_NODE = "solver"


# -- the machine --------------------------------------------------------------------------------

def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine(device: torch.device | str | None = None) -> dict[str, Any]:
    """Where and when a figure was measured (docs/benchmarks.md quotes this with every figure)."""
    info: dict[str, Any] = {
        "cpu": cpu_model(), "cores": os.cpu_count(), "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__, "python": platform.python_version(),
        "date": datetime.date.today().isoformat(),
        "load_avg_1min": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None,
    }
    if torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(0)
    if device is not None:
        info["device"] = str(device)
    return info


PROBE_SIZE = 640        # the compute probe's square float32 matmul: 0.5 GFLOP


def compute_probe(repeats: int = 5) -> dict[str, Any]:
    """What the machine's cores give right now, for reading a wall time taken on a shared VM:
    the best of ``repeats`` float32 matmuls (PROBE_SIZE^3) on one thread and on torch's
    threads, and their ratio. A host that gives its two vCPUs one core's compute (measured
    on the 2-core VM in a slow stretch: 1.03x) shows here, where a preview's wall time alone
    cannot tell a slower code from a slower machine."""
    a = torch.randn(PROBE_SIZE, PROBE_SIZE, generator=torch.Generator().manual_seed(0))
    threads = torch.get_num_threads()

    def best(n: int) -> float:
        torch.set_num_threads(n)
        torch.mm(a, a)
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            torch.mm(a, a)
            times.append(time.perf_counter() - t0)
        return min(times)

    try:
        one, many = best(1), best(threads)
    finally:
        torch.set_num_threads(threads)
    return {"matmul": PROBE_SIZE, "one_thread_ms": round(one * 1e3, 3), "threads": threads,
            "all_threads_ms": round(many * 1e3, 3), "speedup": round(one / many, 3)}


def describe_probe(probe: dict[str, Any]) -> str:
    return (f"compute probe: {probe['matmul']}^3 matmul {probe['one_thread_ms']:.1f} ms on one "
            f"thread, {probe['speedup']:.2f}x that on {probe['threads']}")


def set_threads(n: int | None) -> None:
    """``--threads N``: torch's CPU threads (intra-op). On a loaded machine one thread per
    process avoids OpenMP threads spinning against other processes for the same cores."""
    if n is None:
        return
    if n < 1:
        raise CommandError(f"--threads must be >= 1 (got {n})")
    torch.set_num_threads(n)


# -- graphs -------------------------------------------------------------------------------------

def registered_solvers() -> list[str]:
    """Solver short names (``wcsph``, ``pcisph``, ... ``dfsph`` once it is registered)."""
    from sphgraph.runtime.session import default_registry
    return [t.type_name.split(".", 1)[1] for t in default_registry()
            if t.type_name.startswith("solver.")]


def solver_type(name: str) -> str:
    short = name.split(".", 1)[1] if name.startswith("solver.") else name
    known = registered_solvers()
    if short not in known:
        raise CommandError(f"unknown solver {name!r}; registered: {', '.join(known)}")
    return f"solver.{short}"


def scene(path: str | Path, solver: str | None = None) -> GraphFile:
    """The graph at ``path``, its ``solver`` node's type swapped to ``solver`` (short or full
    name). The node keeps the parameters the new type accepts (cfl, fixed_dt, ...) and drops the
    others (WCSPH's sound_speed means nothing to PCISPH): one ``type`` changes, as in a graph
    file edited by hand."""
    spec = load_graph(path)
    if solver is None:
        return spec
    from sphgraph.runtime.session import default_registry
    new_type = solver_type(solver)
    node = spec.node(SOLVER_NODE)
    if node is None:
        raise CommandError(f"{path}: no node '{SOLVER_NODE}' to swap")
    if node.type != new_type:
        fields = default_registry().get(new_type).Params.model_fields
        node.params = {k: v for k, v in node.params.items() if k in fields}
        node.type = new_type
    return spec


def prepare_scene(path: str | Path, solver: str | None = None, sets: Sequence[str] = ()):
    from sphgraph.runtime.session import prepare
    return prepare(scene(path, solver), list(sets), source=str(path))


# the dam break's column (graphs/dam_break.json): a x a x depth
DAM_COLUMN = (0.1, 0.1, 0.05)


def dam_break_count(spacing: float) -> int:
    """Particles the dam break's column emits at this spacing (nodes/emitters.lattice_in_box)."""
    n = 1
    for extent in DAM_COLUMN:
        n *= int(math.floor(extent / spacing + 1e-6))
    return n


def spacing_for_particles(n: int) -> float:
    """The spacing that makes the dam break's column hold about ``n`` particles: the volume
    a * a * depth over n, then nudged so that the lattice count is the closest to n."""
    if n < 1:
        raise CommandError(f"--particles must be >= 1 (got {n})")
    vol = DAM_COLUMN[0] * DAM_COLUMN[1] * DAM_COLUMN[2]
    s0 = (vol / n) ** (1.0 / 3.0)
    if s0 > min(DAM_COLUMN):
        raise CommandError(f"--particles {n}: too few for the dam break's column")
    best = min((s0 * f for f in [1.0 + 0.002 * k for k in range(-40, 41)]),
               key=lambda s: (abs(dam_break_count(s) - n), abs(s - s0)))
    return best


def acoustic_dt(spacing: float, sound_speed: float = 20.0, cfl: float = 0.4) -> float:
    """The WCSPH step at rest, cfl * d / c: the fixed step of the throughput benchmark."""
    return cfl * spacing / sound_speed


# -- running ------------------------------------------------------------------------------------

class StepRun:
    """The outcome of ``run_steps``: the timed steps only (warm-up excluded)."""

    def __init__(self, steps, wall_s, sim_time, state, node_seconds, node_calls, plan,
                 cpu_s=None):
        self.steps, self.wall_s, self.sim_time, self.state = steps, wall_s, sim_time, state
        self.cpu_s = cpu_s          # CPU time of this process over the timed steps
        self.node_seconds, self.node_calls, self.plan = node_seconds, node_calls, plan

    def per_node_ms(self) -> dict[str, float]:
        return {nid: round(1e3 * s / max(self.node_calls.get(nid, 1), 1), 4)
                for nid, s in self.node_seconds.items()}


def run_steps(prep, steps: int, warmup: int = 3, device: str = "cpu", profile: bool = True,
              until: float | None = None) -> StepRun:
    """Run a prepared graph for ``warmup`` + ``steps`` steps exactly and time the last
    ``steps`` (the scheduler's loop as ``runtime.session.run_graph`` drives it, without outputs:
    no MCAP, no progress bar). With ``profile``, per-node wall times of the timed steps.
    ``until`` bounds the simulated time (default: far beyond any step count)."""
    from sphgraph.runtime.context import Context
    from sphgraph.runtime.devices import pick_device, synchronize
    from sphgraph.runtime.mcap_output import NullOutput
    from sphgraph.runtime.scheduler import Scheduler

    dev = pick_device(device)
    spec = prep.graph
    torch.manual_seed(spec.run.seed)
    ctx = Context(device=dev, seed=spec.run.seed, output=NullOutput(),
                  end_time=until if until is not None else 1e9)
    marks: dict[str, float] = {}
    sim: dict[str, float] = {}

    def on_step(t: float, n: int, dt: float) -> None:
        if n == warmup:
            synchronize(dev)
            marks["t0"] = time.perf_counter()
            marks["c0"] = time.process_time()
            sim["t0"] = t
            sched.node_seconds.clear()
            sched.node_calls.clear()
        if n == warmup + steps:
            synchronize(dev)
            marks["t1"] = time.perf_counter()
            marks["c1"] = time.process_time()
            sim["t1"] = t
            ctx.end_time = t        # the loop stops here (then one observe pass)

    sched = Scheduler(prep.plan, ctx, profile=profile, on_step=on_step)
    if warmup == 0:
        on_step(0.0, 0, 0.0)
    try:
        result = sched.run()
    finally:
        sched.finish()
    if "t1" not in marks:
        synchronize(dev)
        marks["t1"] = time.perf_counter()
        marks["c1"] = time.process_time()
        sim["t1"] = result.time
    done = max(result.steps - warmup, 0)
    return StepRun(done, marks["t1"] - marks.get("t0", marks["t1"]),
                   sim["t1"] - sim.get("t0", sim["t1"]), result.state,
                   dict(sched.node_seconds), dict(sched.node_calls), prep.plan,
                   marks["c1"] - marks.get("c0", marks["c1"]))


# -- memory -------------------------------------------------------------------------------------

def rss_bytes() -> int:
    """Resident set size of this process now (Linux /proc; falls back to ru_maxrss)."""
    try:
        pages = int(Path("/proc/self/statm").read_text().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


class PeakMemory:
    """Peak memory of a block: on CUDA torch.cuda.max_memory_allocated (reset on entry); on the
    CPU the resident set size, sampled by a thread every ``interval`` seconds (torch releases
    the GIL inside its kernels, so the sampler sees their allocations). ``peak`` is the highest
    value, ``delta`` the rise above the value on entry, both in bytes."""

    def __init__(self, device: torch.device | str = "cpu", interval: float = 0.002):
        self.device = torch.device(device)
        self.interval = interval
        self.peak = self.base = self.delta = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def __enter__(self) -> "PeakMemory":
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            torch.cuda.reset_peak_memory_stats(self.device)
            self.base = torch.cuda.memory_allocated(self.device)
        else:
            self.base = self.peak = rss_bytes()
            self._thread = threading.Thread(target=self._sample, daemon=True)
            self._thread.start()
        return self

    def _sample(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, rss_bytes())
            self._stop.wait(self.interval)

    def __exit__(self, *exc) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            self.peak = torch.cuda.max_memory_allocated(self.device)
        else:
            self._stop.set()
            if self._thread is not None:
                self._thread.join()
            self.peak = max(self.peak, rss_bytes())
        self.delta = max(self.peak - self.base, 0)

    @property
    def kind(self) -> str:
        return "cuda_max_memory_allocated" if self.device.type == "cuda" else "cpu_rss_sampled"


# -- options and output -------------------------------------------------------------------------

def parse_list(text: str, kind: Callable[[str], Any], option: str) -> list:
    """``"0.01,0.008"`` -> [0.01, 0.008]; a bad item is a CommandError naming the option."""
    items = [t.strip() for t in str(text).split(",") if t.strip()]
    if not items:
        raise CommandError(f"{option}: expected a comma-separated list, got {text!r}")
    out = []
    for t in items:
        try:
            out.append(kind(t))
        except ValueError:
            raise CommandError(f"{option}: {t!r} is not a valid {kind.__name__}") from None
    return out


def positive(value: float, option: str, integer: bool = False) -> None:
    if not (value > 0) or (integer and int(value) != value) or not math.isfinite(value):
        raise CommandError(f"{option} must be a positive {'integer' if integer else 'number'} "
                           f"(got {value})")


def write_json(path: str | Path, data: Any) -> Path:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(data, indent=2, default=_jsonable) + "\n")
    return p


def json_line(data: Any) -> str:
    return json.dumps(data, default=_jsonable)


def _jsonable(o):
    if isinstance(o, torch.Tensor):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def fit_exponent(ns: Sequence[float], ts: Sequence[float]) -> float | None:
    """Least-squares slope of log t against log n: t ~ n^k."""
    pts = [(math.log(n), math.log(t)) for n, t in zip(ns, ts) if n > 0 and t > 0]
    if len(pts) < 2:
        return None
    mx = sum(p[0] for p in pts) / len(pts)
    my = sum(p[1] for p in pts) / len(pts)
    sxx = sum((p[0] - mx) ** 2 for p in pts)
    if sxx == 0:
        return None
    return sum((p[0] - mx) * (p[1] - my) for p in pts) / sxx


def fmt(v, spec: str = ".3g") -> str:
    """A number for a log line, "-" for None."""
    return "-" if v is None else format(v, spec)


def argv_tail() -> list[str]:
    """The command line after ``bench`` (recorded with every result)."""
    import sys
    argv = sys.argv[1:]
    return argv[argv.index("bench") + 1:] if "bench" in argv else argv
