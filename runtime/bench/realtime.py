"""``sphgraph bench realtime``: the previews against the clock. Each graph runs to its
simulated end time as a user starts it, ``sphgraph run GRAPH --until T --json --quiet`` in a
fresh process writing its log, for several rounds; the figure is the run's own wall time
(what ``--json`` reports: set-up of the nodes and the step loop, not Python's imports) against
the simulated time.

    sphgraph bench realtime                                  # both previews, 5 rounds
    sphgraph bench realtime --graphs splash_preview:0.3 --rounds 10 --out realtime.json
    sphgraph bench realtime --baseline-python ../old/.venv/bin/python    # old against new
    sphgraph bench realtime --baseline-env OMP_NUM_THREADS=1             # 1 thread against 2

A graph is a shipped graph's name (``graphs/NAME.json``) or a file, with ``:SECONDS`` for its
end time (default: the graph's own). The defaults are the issue's bars: the splash preview
over 0.3 s and the obstacle preview over 0.6 s, each at least as fast as real time
(``realtime`` = simulated / wall seconds, at least 1). Before the first round and after the
last, a compute probe (``common.compute_probe``: a matmul on one thread and on all) says what
the machine's cores gave then: on a shared VM a slow stretch, or two vCPUs giving one core's
compute, shows there and not in the wall times alone.

With a baseline, the two alternate round by round, and each round's ratio is this code's
wall time over the baseline's: on a shared machine whose speed drifts within minutes, only
figures taken side by side compare (docs/benchmarks.md). The baseline is another interpreter
with its own sphgraph installed (``--baseline-python``: it runs its own shipped graph of the
same name), and/or environment variables set for its runs (``--baseline-env``; alone, the
baseline is this code and its graphs). The order swaps every round (baseline first in even
rounds, this code first in odd ones), so that neither side is always the first of a pair.
Run a null comparison (``--baseline-env X=1``: the same code on both sides) to see what the
machine's noise alone gives: on the 2-core VM in a slow hour, three such runs
(``bench/results/realtime_null*_2026-12-24.json``) gave median pairs of 0.91-1.25 for the
splash preview and 0.86-1.10 for the obstacle. A benchmark command, never a timed test.
"""
from __future__ import annotations

import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from sphgraph.graph.errors import did_you_mean
from sphgraph.runtime.bench.common import GRAPHS, compute_probe, describe_probe, json_line, \
    machine, parse_list, positive, write_json
from sphgraph.runtime.errors import CommandError
from sphgraph.runtime.sweep.task import last_json_object

DEFAULT_GRAPHS = "splash_preview:0.3,dam_break_obstacle_preview:0.6"
RUN_TIMEOUT_S = 3600


def parse_graph(item: str) -> tuple[str, float | None]:
    """``NAME[:SECONDS]`` -> (NAME, SECONDS or None); a bad end time is a CommandError."""
    name, sep, until = item.rpartition(":")
    if not sep or not name or "/" in until or until.endswith(".json"):
        return item, None
    try:
        value = float(until)
    except ValueError:
        raise CommandError(f"--graphs: {item!r}: the end time after ':' must be a number of "
                           "seconds") from None
    positive(value, f"--graphs {item!r}: the end time")
    return name, value


def graph_path(name: str, graphs_dir: Path) -> Path:
    """A file as given, else (a bare name, ``NAME`` or ``NAME.json``) the shipped graph
    ``graphs_dir/NAME.json``; a CommandError, with the closest shipped name for a bare one,
    when neither exists. A path with a folder is never replaced by a shipped graph."""
    given = Path(name)
    if given.suffix == ".json" and given.is_file():
        return given
    if given.parent != Path("."):
        raise CommandError(f"--graphs: no graph file {name!r}")
    shipped = graphs_dir / f"{given.stem if given.suffix == '.json' else name}.json"
    if shipped.is_file():
        return shipped
    names = sorted(p.stem for p in graphs_dir.glob("*.json"))
    hint = did_you_mean(name, names)
    raise CommandError(f"--graphs: no graph file {name!r} and no shipped graph of that name"
                       f" in {graphs_dir}{hint}")


def parse_env(items: list[str]) -> dict[str, str]:
    env = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise CommandError(f"--baseline-env: {item!r} is not KEY=VALUE")
        env[key] = value
    return env


def _call(cmd: list[str], where: str, timeout: float, failed: str,
          env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    """``cmd`` run to its end; a CommandError naming ``where`` when it cannot start, runs past
    ``timeout`` seconds or exits non-zero (``failed``, the exit code and its last stderr
    line)."""
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)
    except OSError as e:
        raise CommandError(f"{where}: cannot start {cmd[0]} ({e.strerror})") from None
    except subprocess.TimeoutExpired:
        raise CommandError(f"{where}: no answer in {timeout:g} s") from None
    if proc.returncode != 0:
        tail = (proc.stderr.strip().splitlines() or ["no output"])[-1]
        raise CommandError(f"{where}: {failed} (exit {proc.returncode}): {tail}")
    return proc


def shipped_graphs(python: str) -> Path:
    """The graphs folder of the sphgraph that ``python`` imports."""
    where = f"--baseline-python {python}"
    out = _call([python, "-c", "import sphgraph.graphs as g; print(g.DIR)"], where, 120,
                "cannot import sphgraph")
    last = (out.stdout.strip().splitlines() or [""])[-1].strip()
    if not last or not Path(last).is_absolute() or not Path(last).is_dir():
        raise CommandError(f"{where}: did not print sphgraph's graphs folder (is it a Python "
                           "with sphgraph installed?)")
    return Path(last)


REPORT_KEYS = ("steps", "time", "wall_s")


def run_once(python: str, graph: Path, until: float | None, env: dict[str, str],
             device: str | None = None, arm: str = "this") -> dict:
    """One ``sphgraph run --json`` in a fresh process, its log in a temporary folder: the
    run's report (steps, time, wall_s, particles, threads); a CommandError naming the graph
    and the arm when the run fails, times out or reports something else."""
    where = f"{graph} ({arm})"
    with tempfile.TemporaryDirectory(prefix="sphgraph-realtime-") as out:
        cmd = [python, "-m", "sphgraph.runtime.cli", "run", str(graph), "--json", "--quiet",
               "--out", out]
        if until is not None:
            cmd += ["--until", repr(until)]
        if device is not None:
            cmd += ["--device", device]
        proc = _call(cmd, where, RUN_TIMEOUT_S, "the run failed", env={**os.environ, **env})
    report = last_json_object(proc.stdout)
    if report is None or any(k not in report for k in REPORT_KEYS):
        raise CommandError(f"{where}: the run printed no JSON report with "
                           f"{', '.join(REPORT_KEYS)} (an sphgraph without `run --json`?)")
    return report


def summary(rows: list[dict]) -> dict:
    """Wall times (min, median, max), the real-time factor at the median, and how many rounds
    ran at least as fast as real time."""
    walls = [r["wall_s"] for r in rows]
    sim = rows[0]["time"]
    median = statistics.median(walls)
    return {"rounds": len(rows), "steps": rows[0]["steps"], "particles": rows[0]["particles"],
            "sim_s": sim, "wall_s_min": min(walls), "wall_s_median": median,
            "wall_s_max": max(walls), "realtime_median": sim / median if median > 0 else None,
            "rounds_realtime": sum(1 for w in walls if w <= sim)}


def realtime(graphs: list[tuple[str, float | None]], rounds: int = 5,
             baseline_python: str | None = None, baseline_env: dict[str, str] | None = None,
             threads: int | None = None, device: str | None = None, log=print,
             out: str | Path | None = None) -> dict:
    """Every graph for ``rounds`` rounds, alternating with the baseline when one is given
    (module docstring); the rows, a summary per graph and arm, the machine. With ``out``, the
    result so far is written after every run (``complete`` false until the last), so a run
    that fails in a late round leaves the earlier ones."""
    positive(rounds, "--rounds", integer=True)
    names = [name for name, _ in graphs]
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise CommandError(f"--graphs: {', '.join(repeated)} given twice (one end time each)")
    env = {} if threads is None else {"OMP_NUM_THREADS": str(threads)}
    arms = [("this", sys.executable, GRAPHS, env)]
    if baseline_python or baseline_env:
        python = baseline_python or sys.executable
        folder = shipped_graphs(python) if baseline_python else GRAPHS
        arms.insert(0, ("baseline", python, folder, {**env, **(baseline_env or {})}))
    plan = [(name, until, {arm: graph_path(name, folder) for arm, _, folder, _ in arms})
            for name, until in graphs]
    probe = compute_probe()
    log(f"  before: {describe_probe(probe)}")
    result = {"benchmark": "realtime", "machine": machine(device or "auto"),
              "compute_probe": {"before": probe},
              "rounds": int(rounds), "complete": False,
              "arms": {arm: {"python": python, "env": arm_env,
                             "graphs": {name: str(paths[arm]) for name, _, paths in plan}}
                       for arm, python, _, arm_env in arms},
              "rows": [], "summary": {}}
    rows = result["rows"]
    for k in range(int(rounds)):
        for name, until, paths in plan:
            for arm, python, _, arm_env in (arms if k % 2 == 0 else arms[::-1]):
                report = run_once(python, paths[arm], until, arm_env, device, arm)
                row = {"graph": name, "arm": arm, "round": k, "steps": report["steps"],
                       "time": report["time"], "wall_s": report["wall_s"],
                       "particles": report.get("particles"), "threads": report.get("threads")}
                rows.append(row)
                log(f"  round {k} {name:<28} {arm:<8} {row['steps']:>5} steps to "
                    f"{row['time']:g} s in {row['wall_s']:.3f} s "
                    f"({row['time'] / row['wall_s']:.2f}x real time)")
                if out:
                    write_json(out, result)
    result["compute_probe"]["after"] = probe = compute_probe()
    log(f"  after:  {describe_probe(probe)}")
    result["summary"] = summarise(rows, names, [arm for arm, *_ in arms])
    for arm, *_ in arms:         # the runs' own thread counts (machine's are this process's)
        result["arms"][arm]["threads"] = sorted({r["threads"] for r in rows
                                                 if r["arm"] == arm and r["threads"]})
    result["complete"] = True
    if out:
        write_json(out, result)
    return result


def summarise(rows: list[dict], names: list[str], arms: list[str]) -> dict:
    """Per graph, each arm's :func:`summary`; with two arms, this code's wall time over the
    baseline's in each round (pairs matched by round): their median, min and max."""
    table = {}
    for name in names:
        entry = {arm: summary([r for r in rows if r["graph"] == name and r["arm"] == arm])
                 for arm in arms}
        if len(arms) == 2:
            walls = {(r["arm"], r["round"]): r["wall_s"] for r in rows if r["graph"] == name}
            ratios = [walls[("this", k)] / walls[("baseline", k)]
                      for k in sorted({k for _, k in walls})
                      if ("this", k) in walls and ("baseline", k) in walls]
            entry["ratio_median"] = statistics.median(ratios)
            entry["ratio_min"], entry["ratio_max"] = min(ratios), max(ratios)
        table[name] = entry
    return table


def describe(name: str, entry: dict) -> str:
    parts = []
    for arm in ("baseline", "this"):
        s = entry.get(arm)
        if s:
            parts.append(f"{arm} {s['wall_s_min']:.3f}-{s['wall_s_max']:.3f} s (median "
                         f"{s['wall_s_median']:.3f}: {s['realtime_median']:.2f}x real time, "
                         f"{s['rounds_realtime']}/{s['rounds']} rounds real time)")
    ratio = entry.get("ratio_median")
    tail = (f"; this / baseline, median pair {ratio:.3f} ({entry['ratio_min']:.2f}-"
            f"{entry['ratio_max']:.2f})" if ratio is not None else "")
    s = entry["this"]
    return f"{name}: {s['steps']} steps to {s['sim_s']:g} s; " + "; ".join(parts) + tail


# the argparse declaration every bench module has (its own options): boilerplate by design
def add_parser(sub) -> None:
    p = sub.add_parser("realtime", help="the previews against the clock: wall time per "
                       "simulated time over rounds of fresh runs, optionally against a baseline")
    p.add_argument("--graphs", default=DEFAULT_GRAPHS,
                   help=f"NAME[:SECONDS],... shipped graph names or files (default "
                        f"{DEFAULT_GRAPHS})")
    p.add_argument("--rounds", type=int, default=5, help="runs of each graph (default 5)")
    p.add_argument("--baseline-python", help="another interpreter with its own sphgraph: its "
                   "runs alternate with this one's")
    p.add_argument("--baseline-env", action="append", default=[], metavar="KEY=VALUE",
                   help="environment of the baseline's runs (repeatable; alone, the baseline "
                        "is this code with it)")
    p.add_argument("--threads", type=int, help="OMP_NUM_THREADS of every run (default: "
                   "torch's choice)")
    p.add_argument("--device", help="the runs' --device: auto, cpu or cuda (default: theirs, "
                   "auto)")
    p.add_argument("--out", help="also write the result to this JSON file")
    p.add_argument("--json", action="store_true", help="one JSON line (default: a summary)")
    p.set_defaults(func=cmd_realtime)


def cmd_realtime(args) -> int:
    graphs = [parse_graph(g) for g in parse_list(args.graphs, str, "--graphs")]
    if args.threads is not None:
        positive(args.threads, "--threads", integer=True)
    result = realtime(graphs, args.rounds, args.baseline_python, parse_env(args.baseline_env),
                      args.threads, args.device,
                      log=(lambda *a, **k: None) if args.json else print, out=args.out)
    if args.json:
        print(json_line(result))
    else:
        for name, entry in result["summary"].items():
            print(describe(name, entry))
    return 0
