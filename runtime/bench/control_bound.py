"""``sphgraph bench control-bound DEMO_DIR``: how close any velocity control could bring the HR
run to its preview, measured on the output of ``sphgraph demo`` (docs/control.md).

Match-point control (docs/control.md) only changes HR velocities. Its strongest possible form
gives *every* HR particle, at *every* instant, the preview's own velocity there. This command
runs that form directly, as a reference for what the matchers could at best do:

**Velocity oracle.**  The HR run's particles, from its first frame, are carried by the preview's
velocity field

    u(x, t) = sum_j v_j W(x - x_j, h) / sum_j W(x - x_j, h),   W = (h^2 - r^2)^3 for r < h

(Shepard-normalised poly6 over the preview's particles; the nearest preview particle's velocity
where none is within h), with the preview re-run from its stored graph logging frames at
``rate`` times the demo's frame rate; between two such frames u is linear in time and the
particles take one midpoint (RK2) step, kept inside the tank. There are no HR dynamics at
all: no pressure, no viscosity, no control gain. Its distance (``sphgraph compare``'s,
against the preview that drove it) is what copying the preview's motion exactly gives on that
metric; a controlled HR run, which also obeys its own dynamics, is not expected to get closer.

(It is not a proof: HR's own pressure keeps its particles evenly spread, which kinematic
advection does not, and a smaller h follows the preview's particles more closely but clumps
HR's; the sweep over h shows how much that matters.)

**Preview re-run.**  The re-run preview differs from the demo's only in where a few time steps
land (on the denser frame times); its distance from the demo's preview is how far two runs of
the *same* preview drift apart, the scene's sensitivity to the step sequence.

**Jittered preview** (``jitter`` > 0).  The preview run again at the demo's own frame rate with
every emitter's lattice offset by at most ``jitter`` spacings per coordinate (the emitters'
``jitter``, seeded by the run's seed): at 1e-5 a few float32 ulps of the positions, what a run
on another device or with another summation order starts from. Its distance from the demo's
preview is the scene's sensitivity to rounding, the smallest re-run noise a deterministic
engine has; the uncontrolled run's distance over it is reported beside the re-run's.

The report (printed as a table; JSON with ``--out OUT.json``) holds, with the machine and the
date: the demo's HR runs (their distance measured again, their wall time from
``DEMO_DIR/compare.json``), the oracle's distance for each ``h`` (in preview
spacings), its ratio to the uncontrolled run's, the re-run distance, the uncontrolled run's distance
over it (a scene diverges with resolution at DIVERGES = 3x or more), and the series.
"""
from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np
import torch

from sphgraph.runtime.errors import CommandError

DEFAULT_H = (0.75, 1.0, 1.3, 2.0)   # oracle kernel radii, in preview spacings
DEFAULT_RATE = 33             # dense frames per demo frame (30 fps -> 990 fps)
DIVERGES = 3.0                # a scene diverges with resolution when its uncontrolled HR run is
                              # this many times further from the preview than the re-run is
EMITTERS = ("emit.fluid_box", "emit.sphere", "emit.mesh")   # the node types with a lattice jitter


def preview_velocity(xs: torch.Tensor, vs: torch.Tensor, x: torch.Tensor, h: float,
                     backend: str = "auto") -> torch.Tensor:
    """u(x): the Shepard-normalised poly6 interpolant of the velocities ``vs`` of particles at
    ``xs`` (float64), at the points ``x``; the nearest particle's velocity where none is
    within ``h``."""
    from sphgraph.nodes.pairs import sum_to
    from sphgraph.nodes.search import auto_backend, radius_pairs
    if backend == "auto":
        backend = auto_backend(x.device)[0]
    i, j = radius_pairs(x, xs, h, backend=backend)
    w = (h * h - ((x.index_select(0, i) - xs.index_select(0, j)) ** 2).sum(-1)).clamp_min(0.0) ** 3
    den = sum_to(i, w, len(x))
    u = sum_to(i, w.unsqueeze(-1) * vs.index_select(0, j), len(x)) / den.clamp_min(1e-300)[:, None]
    far = den <= 0
    if bool(far.any()):
        u[far] = vs[torch.cdist(x[far], xs).argmin(1)]
    return u


def advect(frames: Sequence[tuple[float, np.ndarray, np.ndarray]], x0, h: float, lo, hi,
           backend: str = "auto") -> Iterator[tuple[float, np.ndarray]]:
    """Carry points from ``x0`` (at the first frame's time) by the velocity field of
    ``frames`` ((time, x, v) in increasing time, the same particles in each): one midpoint
    step per frame interval, u linear in time between frames, positions kept in [lo, hi].
    Yields (time, positions) at every frame, the first included."""
    def tensors(frame):
        return tuple(torch.as_tensor(a, dtype=torch.float64) for a in frame[1:])

    x = torch.as_tensor(np.asarray(x0), dtype=torch.float64).clone()
    lo_t, hi_t = (torch.as_tensor(b, dtype=torch.float64) for b in (lo, hi))
    yield frames[0][0], x.numpy().copy()
    t_a, (xa, va) = frames[0][0], tensors(frames[0])
    for cur in frames[1:]:
        dt = cur[0] - t_a
        xb, vb = tensors(cur)
        xm = x + 0.5 * dt * preview_velocity(xa, va, x, h, backend)
        u2 = 0.5 * (preview_velocity(xa, va, xm, h, backend)
                    + preview_velocity(xb, vb, xm, h, backend))
        x = torch.minimum(torch.maximum(x + dt * u2, lo_t), hi_t)
        yield cur[0], x.numpy().copy()
        t_a, xa, va = cur[0], xb, vb


def _dense_preview(lr_mcap: Path, out: Path, fps: float, until: float, log) -> Path:
    from sphgraph.runtime.session import prepare_from_mcap, run_graph
    prep = prepare_from_mcap(lr_mcap, [f"particles.fps={fps:.12g}"])
    log(f"re-running the preview with frames at {fps:g} fps -> {out}/run.mcap")
    t0 = time.perf_counter()
    res = run_graph(prep.graph, out=out, until=until, progress=False, prepared=prep)
    log(f"      {res.steps} steps, {time.perf_counter() - t0:.1f} s")
    return out / "run.mcap"


def _jittered_preview(lr_mcap: Path, out: Path, jitter: float, until: float, log) -> Path:
    """The preview's stored graph run again with every emitter's ``jitter`` raised by
    ``jitter`` (capped at 0.5, the emitters' own bound)."""
    from sphgraph.runtime.replay import open_log
    from sphgraph.runtime.session import prepare_from_mcap, run_graph
    nodes = (open_log(lr_mcap).graph or {}).get("nodes", [])
    own = {n["id"]: float((n.get("params") or {}).get("jitter", 0.0)) for n in nodes
           if n.get("type") in EMITTERS}
    if not own:
        raise CommandError(f"{lr_mcap}: the preview's graph has no emitter to jitter "
                           f"({', '.join(EMITTERS)})")
    # on top of an emitter's own jitter: its offsets (drawn from the same seeded stream) grow
    # by the factor (j + jitter) / j, a change of at most ``jitter`` spacings too
    sets = [f"{i}.jitter={min(j + jitter, 0.5)!r}" for i, j in own.items()]
    prep = prepare_from_mcap(lr_mcap, sets)
    log(f"re-running the preview with its lattice jittered by {jitter:g} spacings more "
        f"({', '.join(own)}) -> {out}/run.mcap")
    t0 = time.perf_counter()
    res = run_graph(prep.graph, out=out, until=until, progress=False, prepared=prep)
    log(f"      {res.steps} steps, {time.perf_counter() - t0:.1f} s")
    return out / "run.mcap"


def control_bound(demo: str | Path, h: Sequence[float] = DEFAULT_H, rate: int = DEFAULT_RATE,
                  work: str | Path | None = None, log=print, jitter: float = 0.0) -> dict:
    """The report described in the module docstring, for the demo output ``demo``."""
    if not 0.0 <= jitter <= 0.5:
        raise CommandError(f"--jitter {jitter:g}: expected a fraction of the spacing in "
                           "[0, 0.5] (0: no jittered re-run)")
    from sphgraph.runtime.bench.common import machine
    from sphgraph.runtime.compare import compare_runs, open_reference, read_frames, run_spacing, tank_box
    from sphgraph.runtime.replay import open_log
    demo = Path(demo)
    cmp_path = demo / "compare.json"
    if not cmp_path.exists():
        raise CommandError(f"{cmp_path}: no such file (run `sphgraph demo SCENE --out {demo}` "
                           "first)")
    try:
        report_in = json.loads(cmp_path.read_text())
    except (OSError, ValueError) as e:
        raise CommandError(f"{cmp_path}: cannot read the demo's report ({e})") from None
    lr_mcap, hr_mcap = demo / "lr" / "run.mcap", demo / "hr" / "run.mcap"
    for p in (lr_mcap, hr_mcap):
        if not p.exists():
            raise CommandError(f"{p}: no such file (an incomplete demo output?)")
    ref = open_reference(lr_mcap)
    frame_times = sorted(ref.frames)
    if len(frame_times) < 2:
        raise CommandError(f"{lr_mcap}: fewer than two frames")
    # the demo's frame rate (frame times are whole nanoseconds: round it back)
    fps = rate * round((len(frame_times) - 1) * 1e9 / (frame_times[-1] - frame_times[0]), 3)
    until = frame_times[-1] / 1e9
    work = Path(work) if work is not None else demo / "bound"
    dense_path = _dense_preview(lr_mcap, work / "lr_dense", fps, until, log)
    dense = open_reference(dense_path)
    frames = [(f.time, f.x, f.v) for f in read_frames(dense_path)]
    if h and any(v is None for _, _, v in frames):   # the oracle advects by them
        raise CommandError(f"{dense_path}: /particles has no vx, vy, vz")
    first = next(read_frames(hr_mcap))
    s_hr, _ = run_spacing(open_log(hr_mcap), first)
    box = tank_box(dense.log.graph)
    if box is None:
        raise CommandError(f"{lr_mcap}: the preview's graph has no boundary.box_tank")
    lo, hi = box
    # the dense frames at the demo's frame times, where the distance is taken
    wanted = {dense.lookup(ns) for ns in frame_times} - {None}
    oracle = {}
    for hf in h:
        radius = hf * ref.spacing
        t0 = time.perf_counter()
        times, values = [], []
        for t, x in advect(frames, first.x, radius, lo, hi):
            ns = dense.lookup(int(round(t * 1e9)))
            if ns not in wanted:
                continue
            times.append(round(t, 9))
            values.append(dense.distance_to(ns, x, s_hr ** 3))
        wall = time.perf_counter() - t0
        oracle[f"{hf:g}"] = {"h": radius, "distance": float(np.mean(values)),
                             "series": {"time": times, "value": values}, "wall_s": wall}
        log(f"oracle h = {hf:g} preview spacings: distance {np.mean(values):.4f} "
            f"({len(values)} frames, {wall:.1f} s)")
    again = compare_runs(dense_path, {"demo preview": lr_mcap, "HR no control": hr_mcap},
                         self_check=False)["runs"]
    # the demo's HR runs, measured now (compare.json may predate a change of the definition)
    hr_runs = {d: demo / d / "run.mcap" for d in report_in.get("runs", {})
               if (demo / d / "run.mcap").exists()}
    measured = compare_runs(lr_mcap, hr_runs, self_check=False)["runs"]
    runs = {d: {"label": report_in["runs"][d].get("label"), "distance": measured[d]["distance"],
                "wall_s": report_in["runs"][d].get("wall_s")} for d in hr_runs}
    none = runs.get("hr", {}).get("distance")
    for r in (*oracle.values(), *runs.values()):
        r["closer_than_uncontrolled"] = (none / r["distance"]) if none and r["distance"] else None
    jittered = {}
    if jitter > 0:
        path = _jittered_preview(lr_mcap, work / "lr_jitter", jitter, until, log)
        j = compare_runs(lr_mcap, {"jittered": path}, self_check=False)["runs"]["jittered"]
        jittered = {"preview_jitter": jitter, "preview_jitter_distance": j["distance"],
                    "uncontrolled_over_jitter": (none / j["distance"]
                                                 if none and j["distance"] else None),
                    "preview_jitter_series": j["distance_series"]}
    return {
        "demo": str(demo), "scene": report_in.get("scene"), "lr": report_in.get("lr"),
        "hr": report_in.get("hr"), "until": until, "dense_fps": fps,
        "machine": machine(),
        "runs": runs, "oracle": oracle,
        "preview_rerun_distance": again["demo preview"]["distance"],
        "uncontrolled_over_rerun": (none / again["demo preview"]["distance"]
                                    if none and again["demo preview"]["distance"] else None),
        "preview_rerun_series": again["demo preview"]["distance_series"],
        "uncontrolled_vs_rerun_distance": again["HR no control"]["distance"],
        **jittered,
        "definitions": {
            "oracle": "HR's first frame carried by the re-run preview's Shepard-poly6 velocity "
                      "field (radius h), RK2 per dense frame, no HR dynamics; distance to that "
                      "preview (sphgraph compare's definition)",
            "preview_rerun_distance": "the preview re-run with denser frames (only where a few "
                                      "steps land differs) against the demo's preview",
            "preview_jitter_distance": "the preview re-run with every emitter's lattice "
                                       "jittered by preview_jitter spacings, against the demo's "
                                       "preview (its sensitivity to rounding)",
        },
    }


def verdict(name: str, ratio: float, reading: str) -> str:
    """One reading of the divergence criterion for the table: what the re-run measures, and
    whether the uncontrolled HR run is DIVERGES times as far from the preview as it."""
    holds = ratio >= DIVERGES
    return (f"uncontrolled HR / {name}: {ratio:.1f}x ({'>=' if holds else 'under'} "
            f"{DIVERGES:g}x: {'diverges with resolution' if holds else 'does not diverge'} "
            f"against {reading})")


def format_table(report: dict) -> str:
    """The report as a short table: distance and ratio to the uncontrolled run per row."""
    def row(name, r):
        d, c = r.get("distance"), r.get("closer_than_uncontrolled")
        return (f"{name:<24} {'-' if d is None else f'{d:.4f}':>9} "
                f"{'-' if c is None else f'{c:.2f}x':>7}")
    lines = [f"{'run':<24} {'distance':>9} {'closer':>7}"]
    lines += [row(d, r) for d, r in report["runs"].items()]
    lines += [row(f"oracle h={k} s_LR", o) for k, o in report["oracle"].items()]
    lines.append(row("preview re-run", {"distance": report["preview_rerun_distance"]}))
    ratio = report.get("uncontrolled_over_rerun")
    if ratio is not None:
        lines.append(verdict("preview re-run", ratio, "its sensitivity to the step sequence"))
    if report.get("preview_jitter_distance") is not None:
        lines.append(row(f"preview jitter {report['preview_jitter']:g}",
                         {"distance": report["preview_jitter_distance"]}))
        jr = report.get("uncontrolled_over_jitter")
        if jr is not None:
            lines.append(verdict("jittered preview", jr,
                                 "its sensitivity to rounding, the re-run noise"))
    return "\n".join(lines)


def add_parser(sub) -> None:
    p = sub.add_parser("control-bound", help="the best any velocity control could do on a demo",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("demo", help="an output directory of `sphgraph demo`")
    p.add_argument("--h", default=",".join(f"{v:g}" for v in DEFAULT_H),
                   help="oracle kernel radii in preview spacings, comma-separated "
                        "(default %(default)s; none: only the re-run noise)")
    p.add_argument("--rate", type=int, default=DEFAULT_RATE,
                   help="dense frames per demo frame (default %(default)s)")
    p.add_argument("--jitter", type=float, default=0.0,
                   help="also re-run the preview with its emitters' lattice jittered by this "
                        "fraction of the spacing (1e-5: a few float32 ulps, its sensitivity "
                        "to rounding; default 0: not run)")
    p.add_argument("--threads", type=int, help="torch CPU threads (default: torch's choice)")
    p.add_argument("--out", help="also write the report to this JSON file")
    p.set_defaults(func=cmd_control_bound)


def cmd_control_bound(args) -> int:
    from sphgraph.runtime.bench.common import parse_list, positive, set_threads, write_json
    set_threads(args.threads)
    h = [] if args.h.strip().lower() == "none" else parse_list(args.h, float, "--h")
    for v in h:
        positive(v, "--h")
    positive(args.rate, "--rate", integer=True)
    report = control_bound(args.demo, h=h, rate=args.rate, jitter=args.jitter)
    print(format_table(report))
    if args.out:
        print(f"wrote {write_json(args.out, report)}")
    return 0


__all__ = ["advect", "control_bound", "format_table", "preview_velocity", "add_parser",
           "cmd_control_bound"]
