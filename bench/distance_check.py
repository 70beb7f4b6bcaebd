"""An independent check of the closeness figures (docs/control.md, "Where it stands"): the
distance of each HR run of a `sphgraph demo` directory to its preview, measured its own way,
not by the project's comparison code (runtime/compare) or the guide's grid.

Each run's fluid is the union of its particles' cubes (side: the run's particle spacing, kept
inside the tank), deposited by their exact overlaps on a grid of this script's own (cell
``--cell``, offset by a third of a cell from the tank's corner), normalised to the fluid's
volume, then smoothed by a Gaussian of width ``--sigma`` (numpy, separable, 3 sigma); the
distance is half the L1 difference to the preview's field, averaged over the frames every run
has. ``--sigma 0`` measures unsmoothed cells: below the preview's spacing the preview holds
only its particles' noise (its own re-run with the lattice jittered by 1e-5 spacings, when
`sphgraph bench control-bound --jitter` has made one, is printed beside it as that floor).

    python bench/distance_check.py runs/demo_obstacle                  # 0.03 m cells, sigma 0.045 m
    python bench/distance_check.py runs/demo_obstacle --cell 0.04 --sigma 0.09
    python bench/distance_check.py runs/demo_obstacle --cell 0.1 --sigma 0

Not a test: it reads every frame of three or four runs (seconds to a minute).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from sphgraph.runtime.compare.reading import iter_frames, open_run
from sphgraph.runtime.compare.scene import graph_spacing, tank_box
from sphgraph.runtime.errors import CommandError

RUNS = ("hr", "hr_standard", "hr_blended", "hr_guided")
JITTER = "bound/lr_jitter"          # sphgraph bench control-bound --jitter's re-run


def cube_occupancy(x: np.ndarray, side: float, lo: np.ndarray, cell: float, shape,
                   tank: tuple[np.ndarray, np.ndarray] | None) -> np.ndarray:
    """Volume fractions (shape) of the particles' cubes of ``side`` centred at x (N, 3), by
    their exact overlaps with the cells lo + (i, i + 1) cell, normalised to sum 1; each cube
    first moved inside ``tank`` (lo, hi) when given."""
    if tank is not None:
        x = np.clip(x, tank[0] + side / 2, tank[1] - side / 2)
    u = (x - side / 2 - lo) / cell                 # the cubes' low faces, in cells
    w = side / cell
    k = int(np.ceil(w)) + 1
    first = np.floor(u).astype(np.int64)
    index, overlap = [], []
    for a in range(3):
        c = first[:, a:a + 1] + np.arange(k)
        o = np.minimum(u[:, a:a + 1] + w, c + 1) - np.maximum(u[:, a:a + 1], c)
        inside = (c >= 0) & (c < shape[a])
        overlap.append(np.where(inside, np.clip(o, 0.0, None), 0.0))
        index.append(np.clip(c, 0, shape[a] - 1))
    g = np.zeros(shape)
    for i in range(k):
        for j in range(k):
            for m in range(k):
                np.add.at(g, (index[0][:, i], index[1][:, j], index[2][:, m]),
                          overlap[0][:, i] * overlap[1][:, j] * overlap[2][:, m])
    total = g.sum()
    return g / total if total > 0 else g


def gaussian(g: np.ndarray, sigma_cells: float) -> np.ndarray:
    """g smoothed by a normalised Gaussian of ``sigma_cells`` along each axis, cut at 3 sigma,
    zero beyond the grid."""
    if sigma_cells <= 0:
        return g
    r = int(np.ceil(3 * sigma_cells))
    taps = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma_cells) ** 2)
    taps /= taps.sum()
    for axis in range(3):
        g = np.apply_along_axis(lambda line: np.convolve(line, taps, mode="same"), axis, g)
    return g


def distances(demo: Path, cell: float, sigma: float) -> dict:
    """{run: mean distance to the preview} for the demo's runs (module docstring)."""
    names = ["lr"] + [r for r in (*RUNS, JITTER) if (demo / r / "run.mcap").exists()]
    logs = {name: open_run(demo / name / "run.mcap") for name in names}
    box = tank_box(logs["lr"].graph)
    if box is None:
        raise SystemExit(f"{demo}/lr/run.mcap: its graph has no box tank")
    tank = (np.array(box[0], dtype=float), np.array(box[1], dtype=float))
    lo = tank[0] - cell / 3
    shape = tuple(int(n) for n in np.ceil((tank[1] + cell - lo) / cell).astype(int) + 1)
    fields = {}
    for name in names:
        spacing = graph_spacing(logs[name].graph)
        if not spacing:
            raise SystemExit(f"{demo}/{name}/run.mcap: its graph gives no particle spacing")
        fields[name] = {round(f.time, 6): gaussian(cube_occupancy(f.x, spacing, lo, cell, shape,
                                                                  tank), sigma / cell)
                        for f in iter_frames(logs[name])}
    common = sorted(set.intersection(*(set(f) for f in fields.values())))
    if not common:
        raise SystemExit(f"{demo}: the runs share no frame times")
    ref = fields["lr"]
    return {"frames": len(common), "cell": cell, "sigma": sigma,
            "distance": {n: float(np.mean([0.5 * np.abs(fields[n][t] - ref[t]).sum()
                                           for t in common])) for n in names if n != "lr"}}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("demo", type=Path, help="a `sphgraph demo` output directory")
    ap.add_argument("--cell", type=float, default=0.03, help="this check's grid cell [m]")
    ap.add_argument("--sigma", type=float, default=0.045,
                    help="Gaussian smoothing [m] (0: unsmoothed cells)")
    args = ap.parse_args()
    if args.cell <= 0 or args.sigma < 0:
        print("distance_check: --cell must be > 0 and --sigma >= 0", file=sys.stderr)
        return 2
    try:
        r = distances(args.demo, args.cell, args.sigma)
    except CommandError as e:
        print(f"distance_check: {e}", file=sys.stderr)
        return 2
    d = r["distance"]
    print(f"{r['frames']} frames, cells {r['cell']} m, sigma {r['sigma']} m")
    for name, value in d.items():
        closer = "" if name in ("hr", JITTER) or "hr" not in d else f"  {d['hr'] / value:.2f}x"
        print(f"  {name:<16} {value:.4f}{closer}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
