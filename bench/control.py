"""Benchmark of match-point control (docs/control.md, "Measured"): runs `sphgraph demo` for
each divergent scene and reports, per HR run, the distance to the preview, the distance inside
the match points, the wall time and the detail figures (runtime/detail.py), then checks the
bars.

    python bench/control.py                          # every divergent scene, demo defaults
    python bench/control.py --scene collision --until 0.4
    python bench/control.py --scene splash --hr high
    python bench/control.py --interleave 3           # + wall time, no control vs guided,
                                                     #   interleaved (the overhead bar)
    python bench/control.py --bound                  # + the preview's re-run noise and the
                                                     #   velocity oracle (control-bound)
    python bench/control.py --bound noise            # + only the re-run noise (cheaper)
    python bench/control.py --only guided            # no control and guided only
    python bench/control.py --set match.position_time=0.2     # a variant (sphgraph demo --set)
    python bench/control.py --pool bench/results/control_obstacle_*.json   # rounds pooled

Bars: on the obstacle dam break, guided matching >= 2x closer to the preview than no control
for <= 10 % extra wall time (interleaved); on the splash, no control mode further from the
preview than no control. Wall times are only comparable measured interleaved on one machine:
the demo's single runs are printed, the bar uses --interleave. Writes OUT/SCENE/compare.json
(the demo's), OUT/SCENE/bench.json and prints the tables. Not a test: it takes minutes to tens
of minutes per scene on 2 cores.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

from sphgraph.runtime.bench.common import machine
from sphgraph.runtime.demo import RUNS, SCENES, run_demo

DIVERGENT = ("dam_break_obstacle", "collision", "splash")   # those shipped are run


def interleaved(scene: str, demo: Path, runs: int, hr: str, until: float, sets: list[str],
                log=print) -> dict:
    """Wall and CPU time of the uncontrolled and the guided HR run, alternating, ``runs``
    times each, from the demo's preview; the overhead on the fastest of each."""
    from sphgraph.runtime.demo import GRAPHS, user_sets
    from sphgraph.runtime.session import prepare, run_graph
    graphs = {"hr": GRAPHS / f"{scene}.json", "hr_guided": GRAPHS / f"{scene}_guided.json"}
    # the preview's graph too, so that a --set only the preview takes is no error here
    preview = GRAPHS / f"{scene}_preview.json"
    extra = dict(zip(graphs, user_sets(list(graphs.values()) + [preview], sets)[:2]))
    own = {"hr": [f"res.level={hr}"],
           "hr_guided": [f"res.level={hr}", f"match.keyframes={demo / 'lr' / 'run.mcap'}"]}
    times: dict[str, list] = {k: [] for k in graphs}
    for n in range(runs):
        for k, path in graphs.items():
            prep = prepare(path, own[k] + extra[k])
            w0, c0 = time.perf_counter(), time.process_time()
            run_graph(prep.graph, until=until, progress=False, prepared=prep, device="cpu")
            wall, cpu = time.perf_counter() - w0, time.process_time() - c0
            times[k].append({"wall_s": wall, "cpu_s": cpu})
            log(f"  interleaved {n + 1}/{runs} {k:<10} wall {wall:7.1f} s  cpu {cpu:7.1f} s  "
                f"(load {os.getloadavg()[0]:.1f})")
    return {"runs": times, **overheads(times)}


def overheads(times: dict[str, list[dict]]) -> dict:
    """The guided run's extra time from interleaved ``times`` (per run kind, a list of
    {wall_s, cpu_s}): on the fastest of each (the bar's measure), on the medians and pair by
    pair (each guided run against the uncontrolled run just before it), which say how far
    the machine's scatter reaches."""
    best = {k: {m: min(r[m] for r in v) for m in ("wall_s", "cpu_s")} for k, v in times.items()}
    walls = {k: [r["wall_s"] for r in v] for k, v in times.items()}
    return {"fastest": best,
            "wall_overhead": best["hr_guided"]["wall_s"] / best["hr"]["wall_s"] - 1.0,
            "cpu_overhead": best["hr_guided"]["cpu_s"] / best["hr"]["cpu_s"] - 1.0,
            "median_wall_overhead": statistics.median(walls["hr_guided"])
            / statistics.median(walls["hr"]) - 1.0,
            "pair_wall_overheads": [g / h - 1.0 for h, g in zip(walls["hr"], walls["hr_guided"])]}


def _spread(timing: dict) -> str:
    """The overhead on the medians and its range pair by pair, for the bar's line."""
    pairs = timing.get("pair_wall_overheads")
    if not pairs:
        return ""
    return (f" (fastest against fastest; medians {100 * timing['median_wall_overhead']:+.1f} %, "
            f"pair by pair {100 * min(pairs):+.1f} to {100 * max(pairs):+.1f} %)")


def bars(scene: str, report: dict, timing: dict | None) -> list[str]:
    """One line per bar that applies to the scene: met or NOT met, with the figures."""
    runs = report["runs"]
    lines = []
    if scene == "dam_break_obstacle" and "hr_guided" in runs:
        closer = runs["hr_guided"]["closer_than_uncontrolled"]
        over = None if timing is None else timing["wall_overhead"]
        ok = closer >= 2.0 and over is not None and over <= 0.10
        lines.append(f"bar (guided >= 2x closer, <= 10 % wall, interleaved): "
                     f"{'met' if ok else 'NOT met'}: {closer:.2f}x, "
                     + ("overhead not measured (--interleave N)" if over is None
                        else f"{100 * over:+.1f} % wall" + _spread(timing)))
    if scene == "splash":
        worst = min(runs[d]["closer_than_uncontrolled"] for d, suffix, _ in RUNS
                    if suffix and d in runs)
        lines.append(f"bar (no mode further than no control): "
                     f"{'met' if worst >= 1.0 else 'NOT met'}: worst {worst:.2f}x")
    return lines


def pooled(paths: list[str], resamples: int = 10_000) -> dict:
    """The guided run's extra wall time over the interleaved pairs of several bench.json
    rounds: the median of every pair's overhead with its 95 % bootstrap interval (the pairs
    resampled with a fixed seed, so the figures repeat), and how many rounds met the bar's
    own measure (fastest against fastest). Each pair runs its two runs back to back, so the
    VM's drift between rounds cancels within a pair; pooled, the rounds' scatter averages out
    where a single round's fastest runs need not."""
    import random
    pairs, held, rounds = [], 0, 0
    for path in paths:
        timing = json.loads(Path(path).read_text()).get("interleaved")
        if not timing or not timing.get("pair_wall_overheads"):
            raise SystemExit(f"{path}: no interleaved timing (a round made with --interleave N)")
        pairs += timing["pair_wall_overheads"]
        rounds += 1
        held += timing["wall_overhead"] <= 0.10
    draw = random.Random(0)
    medians = sorted(statistics.median(draw.choices(pairs, k=len(pairs)))
                     for _ in range(resamples))
    return {"rounds": rounds, "rounds_met": held, "pairs": len(pairs),
            "median_pair_overhead": statistics.median(pairs),
            "interval_95": [medians[int(0.025 * resamples)], medians[int(0.975 * resamples)]]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", action="append", choices=SCENES,
                    help="repeatable (default: every shipped divergent scene)")
    ap.add_argument("--lr", default="low")
    ap.add_argument("--hr", default="medium")
    ap.add_argument("--until", type=float, help="default: each preview graph's end time")
    ap.add_argument("--set", action="append", default=[], metavar="NODE.PARAM=VALUE")
    ap.add_argument("--out", default="runs/bench_control")
    ap.add_argument("--only", metavar="MODES", help="controlled runs to make (sphgraph demo "
                    "--only): standard, blended, guided; default all")
    ap.add_argument("--interleave", type=int, default=0, metavar="N",
                    help="also time no control and guided N times each, interleaved")
    ap.add_argument("--bound", nargs="?", const="oracle", choices=("oracle", "noise"),
                    help="also the preview re-run noise and the velocity oracle (noise: the "
                    "re-run only)")
    ap.add_argument("--pool", nargs="+", metavar="BENCH.json",
                    help="run nothing: pool the interleaved pairs of these rounds (pooled)")
    args = ap.parse_args()
    if args.pool:
        p = pooled(args.pool)
        low, high = p["interval_95"]
        print(f"{p['pairs']} interleaved pairs from {p['rounds']} rounds: the guided run's "
              f"extra wall time {100 * p['median_pair_overhead']:+.1f} % (median; 95 % "
              f"interval {100 * low:+.1f} to {100 * high:+.1f} %); fastest against fastest "
              f"<= 10 % in {p['rounds_met']} of {p['rounds']} rounds")
        return 0
    scenes = args.scene or [s for s in DIVERGENT if s in SCENES]
    summary = {}
    for scene in scenes:
        out = Path(args.out) / f"{scene}_{args.lr}_{args.hr}"
        report = run_demo(scene, out, lr=args.lr, hr=args.hr, until=args.until,
                          progress=False, sets=args.set,
                          only=args.only.split(",") if args.only else None)
        result = {"scene": scene, "machine": machine(), "sets": list(args.set or []),
                  "load_before": os.getloadavg()[0],
                  "runs": {d: {k: r.get(k) for k in ("distance", "distance_in_match_points",
                                                     "wall_s", "closer_than_uncontrolled",
                                                     "in_match_points_closer_than_uncontrolled",
                                                     "detail")}
                           for d, r in report["runs"].items()}}
        timing = None
        if args.interleave:
            timing = interleaved(scene, out, args.interleave, args.hr, report["until"], args.set)
            result["interleaved"] = timing
        if args.bound:
            from sphgraph.runtime.bench.control_bound import DEFAULT_H, control_bound, \
                format_table
            bound = control_bound(out, h=[] if args.bound == "noise" else DEFAULT_H)
            print(format_table(bound))
            noise = bound["preview_rerun_distance"]
            result["preview_rerun_distance"] = noise
            result["uncontrolled_over_noise"] = report["runs"]["hr"]["distance"] / noise
            print(f"uncontrolled HR / preview re-run noise: "
                  f"{result['uncontrolled_over_noise']:.1f}x (>= 3 for a divergent scene)")
        result["bars"] = bars(scene, report, timing)
        for line in result["bars"]:
            print(line)
        (out / "bench.json").write_text(json.dumps(result, indent=2) + "\n")
        summary[scene] = result
        print(f"wrote {out}/compare.json, {out}/bench.json, {out}/side_by_side.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
