"""``sphgraph demo SCENE --out DIR``: the whole match-point workflow in one command.

1. ``DIR/lr``          the low-resolution preview (``graphs/SCENE_preview.json``), recording
                       keyframes and the guide fields;
2. ``DIR/hr``          the high-resolution run without control (``graphs/SCENE.json``);
3. ``DIR/hr_standard`` HR with standard matching (``graphs/SCENE_controlled.json``);
4. ``DIR/hr_blended``  HR with blended matching (``graphs/SCENE_blended.json``);
5. ``DIR/hr_guided``   HR with guided matching (``graphs/SCENE_guided.json``);

then ``DIR/compare.json`` (per HR run: wall time, distance to the preview, inside the match
points, match-point velocity error, and the detail figures of ``runtime.detail``),
``DIR/distance.png`` and ``DIR/side_by_side.png`` (LR | HR | HR standard | HR blended | HR
guided). Every run logs ``/particles`` at the same frame times, so they compare frame by frame.

The window is the preview graph's ``run.end_time`` unless ``--until`` says otherwise; ``--set
NODE.PARAM=VALUE`` applies to every run whose graph has that node (``run.*`` to all), so a
variant of a scene is one command (``--set drop.velocity=[0,-2,0]``); ``--lr-set`` applies to
the preview alone and ``--hr-set`` to the HR runs alone (a faster preview, ``--lr-set
solver.cfl=0.8``, against the same HR runs); the demo itself sets ``res.level`` (``--lr``,
``--hr``) and the controllers' ``keyframes``.
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path

from sphgraph import graphs as graphs_package
from sphgraph.runtime.errors import CommandError

GRAPHS = graphs_package.DIR
SCENES = ("splash", "dam_break", "collision", "dam_break_obstacle")
RUNS = (  # (directory, graph suffix, label)
    ("hr", "", "HR no control"),
    ("hr_standard", "_controlled", "HR standard"),
    ("hr_blended", "_blended", "HR blended"),
    ("hr_guided", "_guided", "HR guided"),
)
CONTROLLED = tuple(d for d, suffix, _ in RUNS if suffix)
RESERVED = ("res.level", "match.keyframes")   # the demo sets these itself
WINDOW = "run.end_time"     # one window for every run: --until, or --set for all of them
VELOCITIES = "particles.velocity=true"         # and this, before the user's --set


def user_sets(paths: list[Path], sets: list[str], flag: str = "--set",
              where: str = "any graph of the demo") -> list[list[str]]:
    """For each graph file, the ``flag`` assignments it can take: those naming one of its nodes
    whose type has that parameter (``run.*``: every graph). A CommandError for an assignment no
    graph of ``paths`` (``where``, in words) can take, or one the demo makes itself; one side's
    flags (any ``flag`` but ``--set``) cannot set the window, which all runs share."""
    if not sets:
        return [[] for _ in paths]
    from sphgraph.graph.errors import GraphError, did_you_mean
    from sphgraph.graph.loader import load_graph
    from sphgraph.runtime.session import default_registry
    registry = default_registry()
    graphs = []
    for path in paths:
        try:   # the graph as it runs: every "extends" followed
            nodes = load_graph(path).nodes
        except GraphError as e:
            raise CommandError(f"demo: cannot read {path} ({e})") from None
        graphs.append({n.id: registry.get(n.type) for n in nodes})
    every = sorted({i for g in graphs for i in g if i})
    out: list[list[str]] = [[] for _ in paths]
    for a in sets:
        key = a.partition("=")[0].strip()
        node, _, param = key.partition(".")
        if key in RESERVED:
            raise CommandError(f"demo: {flag} {a!r}: the demo sets {key} itself "
                               "(use --lr / --hr for the levels)")
        if key == WINDOW and flag != "--set":
            raise CommandError(f"demo: {flag} {a!r}: every run of the demo covers the same "
                               "window (use --until)")
        if node != "run" and node not in every:
            raise CommandError(f"demo: {flag} {a!r}: no node '{node}' in {where}"
                               f"{did_you_mean(node, every)}")
        taken = False
        for i, g in enumerate(graphs):
            t = g.get(node)
            if node == "run" or (t is not None and param in t.Params.model_fields):
                out[i].append(a)
                taken = True
        if not taken:
            raise CommandError(f"demo: {flag} {a!r}: no node '{node}' in {where} has a "
                               f"parameter '{param}'")
    return out


def run_demo(scene: str, out: str | Path, lr: str = "low", hr: str = "medium",
             until: float | None = None, device: str = "cpu", progress: bool | None = None,
             graphs: Path = GRAPHS, log=print, sets: list[str] | None = None,
             only: list[str] | None = None, lr_sets: list[str] | None = None,
             hr_sets: list[str] | None = None) -> dict:
    """Run the five runs and the comparison; returns what ``compare.json`` holds. ``only``:
    the controlled runs to make (``standard``, ``blended``, ``guided``; default all); the
    preview and the uncontrolled run are always made. ``sets`` go to every run that can take
    them, ``lr_sets`` to the preview alone, ``hr_sets`` to the HR runs alone (each applied
    after ``sets``)."""
    from sphgraph.runtime.session import prepare, run_graph
    if scene not in SCENES:
        raise CommandError(f"demo: unknown scene {scene!r}; expected one of {', '.join(SCENES)}")
    for name, level in (("--lr", lr), ("--hr", hr)):
        if level not in ("low", "medium", "high"):
            raise CommandError(f"demo: {name} must be low, medium or high, got {level!r}")
    runs = selected_runs(only)
    out = Path(out)
    keyframes = out / "lr" / "run.mcap"
    plan = [("lr", graphs / f"{scene}_preview.json", [f"res.level={lr}"], f"LR preview ({lr})")]
    for d, suffix, label in runs:
        own = [f"res.level={hr}"]
        if suffix:
            own.append(f"match.keyframes={keyframes}")
        plan.append((d, graphs / f"{scene}{suffix}.json", own, f"{label} ({hr})"))
    # every run logs its particles' velocities (graphs/dam_break_obstacle.json leaves them out
    # of its 6 s log): the match-point velocity error and the detail figures read them
    extra = user_sets([path for _, path, _, _ in plan], [VELOCITIES] + list(sets or []))
    extra[0] += user_sets([plan[0][1]], list(lr_sets or []), "--lr-set", "the preview's graph")[0]
    for i, more in enumerate(user_sets([path for _, path, _, _ in plan[1:]],
                                       list(hr_sets or []), "--hr-set", "any HR graph"), 1):
        extra[i] += more
    preps = [(d, prepare(path, own + more), label)
             for (d, path, own, label), more in zip(plan, extra)]
    end = until if until is not None else preps[0][1].graph.run.end_time
    lr_end = end + record_margin(preps[0][1].graph)
    results: dict[str, dict] = {}
    for n, (d, prep, label) in enumerate(preps, 1):
        log(f"[{n}/{len(preps)}] {label}: {prep.source} -> {out / d}/run.mcap")
        t0 = time.perf_counter()
        res = run_graph(prep.graph, out=out / d, device=device,
                        until=lr_end if d == "lr" else end, progress=progress,
                        prepared=prep)
        wall = time.perf_counter() - t0
        n_particles = int(res.state["fluid"].n) if "fluid" in res.state else None
        results[d] = {"label": label, "wall_s": wall, "steps": res.steps,
                      "particles": n_particles, "mcap": str(out / d / "run.mcap")}
        log(f"      {res.steps} steps, {n_particles} particles, {wall:.1f} s")
    from sphgraph.runtime.bench.common import cpu_model
    from sphgraph.runtime.compare import compare_runs, plot_distance, side_by_side
    labelled = {label: out / d / "run.mcap" for d, _, label in runs}
    cmp = compare_runs(keyframes, labelled)
    report = {"scene": scene, "lr": lr, "hr": hr, "until": end, "device": device,
              "sets": list(sets or []), "lr_sets": list(lr_sets or []),
              "hr_sets": list(hr_sets or []),
              "machine": f"{cpu_model()}, {os.cpu_count()} cores",
              "date": time.strftime("%Y-%m-%d"), "lr_run": results["lr"], "runs": {},
              "definitions": cmp.get("definitions")}
    for d, _, label in runs:
        c = cmp["runs"][label]
        report["runs"][d] = {**results[d], "distance": c["distance"],
                             "distance_final": c.get("distance_final"),
                             "distance_initial": c.get("distance_initial"),
                             "distance_growth": c.get("distance_growth"),
                             "distance_in_match_points": c.get("distance_in_match_points"),
                             "match_velocity_error": c["match_velocity_error"],
                             "distance_series": c.get("distance_series")}
    from sphgraph.runtime.detail import detail_figures
    report["detail"] = detail_figures({d: out / d / "run.mcap" for d, _, _ in runs},
                                      reference="hr", preview_spacing=cmp["lr"]["spacing"])
    for d in report["runs"]:
        report["runs"][d]["detail"] = report["detail"]["runs"].get(d)
    base = report["runs"]["hr"]
    for d in (d for d in CONTROLLED if d in report["runs"]):
        r = report["runs"][d]
        r["wall_overhead"] = r["wall_s"] / base["wall_s"] - 1.0
        r["closer_than_uncontrolled"] = (base["distance"] / r["distance"]
                                         if r["distance"] else float("inf"))
        r["in_match_points_closer_than_uncontrolled"] = _closer(
            base.get("distance_in_match_points"), r.get("distance_in_match_points"))
        r["growth_closer_than_uncontrolled"] = _closer(base.get("distance_growth"),
                                                       r.get("distance_growth"))
    (out / "compare.json").write_text(json.dumps(report, indent=2) + "\n")
    side_by_side(keyframes, labelled, None, out / "side_by_side.png")
    plot_distance(cmp, out / "distance.png")
    log(format_report(report))
    return report


def selected_runs(only: list[str] | None) -> tuple:
    """The entries of RUNS that ``only`` (names after ``hr_``) keeps, the uncontrolled run
    always; a CommandError naming an unknown one."""
    if not only:
        return RUNS
    names = [d[len("hr_"):] for d in CONTROLLED]
    bad = [o for o in only if o not in names]
    if bad:
        raise CommandError(f"demo: --only {','.join(bad)}: expected some of {', '.join(names)}")
    return tuple(r for r in RUNS if r[0] == "hr" or r[0][len("hr_"):] in only)


def record_margin(graph) -> float:
    """How much longer than the HR runs the preview runs: one interval of its recorder's
    keyframes and guide frames, so that both cover the HR runs' last step."""
    from sphgraph.nodes.control.recorder import KeyframeRecorder
    margin = 0.0
    for node in graph.nodes:
        if node.type == KeyframeRecorder.type_name:
            q = KeyframeRecorder.Params(**node.params)
            margin = max(margin, 1.0 / q.rate if q.rate > 0 else 0.0,
                         1.0 / q.guide_rate if q.guide else 0.0)
    return margin


def _closer(base: float | None, value: float | None) -> float | None:
    """How many times closer than the uncontrolled run (base / value); None when unknown."""
    return base / value if base is not None and value is not None and value > 0 else None


def format_report(r: dict) -> str:
    lines = [f"{r['scene']}: LR {r['lr']} -> HR {r['hr']}, t = 0 .. {r['until']:g} s "
             f"({r['machine']})",
             f"  {'run':<12} {'particles':>9} {'steps':>7} {'wall s':>8} {'overhead':>9} "
             f"{'distance':>9} {'closer':>7} {'growth':>8} {'closer':>7} {'in points':>9} "
             f"{'closer':>7} {'|dD1| m/s':>10} {'detail':>7} {'spray':>6}"]
    lr = r["lr_run"]
    lines.append(f"  {'lr':<12} {lr['particles']:>9} {lr['steps']:>7} {lr['wall_s']:>8.1f}")
    for d, x in r["runs"].items():
        over = f"{100 * x['wall_overhead']:+.1f}%" if "wall_overhead" in x else "-"
        closer = f"{x['closer_than_uncontrolled']:.2f}x" if "closer_than_uncontrolled" in x \
            else "-"
        err, g = x["match_velocity_error"], x.get("distance_growth")
        gc = x.get("growth_closer_than_uncontrolled")
        mp = x.get("distance_in_match_points")
        mc = x.get("in_match_points_closer_than_uncontrolled")
        det = x.get("detail") or {}
        fine, spray = det.get("fine_energy_ratio"), det.get("spray_ratio")
        lines.append(f"  {d:<12} {x['particles']:>9} {x['steps']:>7} {x['wall_s']:>8.1f} "
                     f"{over:>9} {x['distance']:>9.4f} {closer:>7} "
                     f"{'-' if g is None else format(g, '.4f'):>8} "
                     f"{'-' if gc is None else format(gc, '.2f') + 'x':>7} "
                     f"{'-' if mp is None else format(mp, '.4f'):>9} "
                     f"{'-' if mc is None else format(mc, '.2f') + 'x':>7} "
                     f"{'-' if err is None else format(err, '.4f'):>10} "
                     f"{'-' if fine is None else format(fine, '.2f'):>7} "
                     f"{'-' if spray is None else format(spray, '.2f'):>6}")
    lines.append("  closer: uncontrolled distance / this run's; detail, spray: this run's kinetic "
                 "energy finer than the preview's scale and its spray, over the uncontrolled "
                 "run's (runtime/detail.py)")
    return "\n".join(lines)


def scene_list() -> str:
    """One line per scene ``sphgraph demo`` runs: its default window, the shipped graphs it
    uses and what the preview shows."""
    import json
    rows = []
    for scene in SCENES:
        files = [f"{scene}_preview.json"] + [f"{scene}{suffix or ''}.json" for _, suffix, _ in RUNS]
        missing = [f for f in files if not (GRAPHS / f).is_file()]
        state = "ready" if not missing else f"missing {', '.join(missing)}"
        window = ""
        if not missing:
            spec = json.loads((GRAPHS / files[0]).read_text())
            window = f", 0 .. {spec.get('run', {}).get('end_time', 1.0):g} s"
        rows.append(f"{scene:<19} {state}{window}: {', '.join(files)}")
    return "\n".join(rows)


def cmd_demo(args) -> int:
    if args.list:
        print(scene_list())
        return 0
    if args.scene is None or args.out is None:
        raise CommandError("demo: give a SCENE and --out DIR (or --list)")
    run_demo(args.scene, args.out, lr=args.lr, hr=args.hr, until=args.until,
             device=args.device, progress=None if not args.quiet else False,
             sets=args.set, lr_sets=args.lr_set, hr_sets=args.hr_set,
             only=[o.strip() for o in args.only.split(",") if o.strip()] if args.only else None)
    print(f"wrote {args.out}/compare.json, {args.out}/side_by_side.png, "
          f"{args.out}/distance.png")
    return 0


def add_parser(sub) -> None:
    p = sub.add_parser("demo", help="LR preview, then HR without control, with standard, "
                       "blended and guided matching; compare.json and pictures")
    p.add_argument("scene", nargs="?", choices=SCENES)
    p.add_argument("--out", metavar="DIR")
    p.add_argument("--list", action="store_true", help="the scenes and the graphs they run")
    p.add_argument("--lr", default="low", help="preview resolution (default low)")
    p.add_argument("--hr", default="medium", help="HR resolution: medium (default) or high")
    p.add_argument("--until", type=float, metavar="SECONDS",
                   help="simulated time (default: the preview graph's end time)")
    p.add_argument("--set", action="append", metavar="NODE.PARAM=VALUE",
                   help="applied to every run whose graph has the node (run.* to all); "
                        "repeatable")
    p.add_argument("--lr-set", action="append", metavar="NODE.PARAM=VALUE",
                   help="applied to the preview alone, after --set (e.g. solver.cfl=0.8 for "
                        "a faster preview); repeatable")
    p.add_argument("--hr-set", action="append", metavar="NODE.PARAM=VALUE",
                   help="applied to the HR runs alone, after --set; repeatable")
    p.add_argument("--only", metavar="MODES", help="controlled runs to make, comma-separated: "
                   "standard, blended, guided (default all; the preview and the uncontrolled "
                   "run always)")
    p.add_argument("--device", default="cpu", help="cpu (default; fair wall times), cuda, auto")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_demo)
