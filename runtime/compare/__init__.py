"""``sphgraph compare LR.mcap HR.mcap [HR2.mcap ...]``: how far high-resolution runs are from
their low-resolution preview, as numbers, a plot and a side-by-side picture (docs/control.md,
"Measured").

Command line: ``sphgraph compare LR HR [HR2 ...] [--label NAME ...] [--json OUT.json]
[--plot OUT.png] [--side-by-side OUT.png] [--times t1,t2,...] [--view iso|front|side|top]
[--sigma M] [--deposit cube|point] [--walls clip|none] [--volume spacing|equal]
[--device D]``: a short table, and the result of ``compare_runs`` (plus ``plot`` /
``side_by_side`` entries) as JSON on stdout (the table then goes to stderr) or in --json
OUT.json (the table on stdout).  Bad input: one line, exit 2.

Python API
----------
``compare_runs(lr_path, hr_paths, *, sigma=None, cell=None, volume="spacing", deposit="cube",
walls="clip", device="cpu", self_check=True)``
    ``hr_paths``: ``{label: path}`` (a path may be a run directory holding ``run.mcap``).
    Returns a JSON-ready dict::

        {"lr":    {"path", "spacing", "volume", "deposit", "walls", "spacing_source",
                   "particles", "frames", "match_points", "keyframes"},
         "grid":  {"lo", "hi", "cell", "shape", "sigma", "domain_source"},
         "runs":  {label: {"path", "complete", "spacing", "spacing_source", "particles", "frames",
                           "common_frames",
                           "distance", "distance_max", "distance_final",
                           "distance_series": {"time": [...], "value": [...]},
                           "distance_in_match_points", "distance_in_match_points_series",
                           "match_velocity_error",
                           "match_velocity_error_series": {"time": [...], "value": [...]},
                           "match_samples", "match_source": {"keyframe": n, "sampled": n}}},
         "self_check": {"distance": 0.0, "match_velocity_error": ~0},
         "definitions": {"distance": "...", "match_velocity_error": "..."}}

    Numbers that cannot be computed (no match points, no velocity fields) are ``None``.
``side_by_side(lr_path, hr_paths, times, out_png, *, view="iso", lr_label="LR preview")``
    A PNG grid (columns LR | each HR run, rows the chosen times); returns
    ``{"path", "size": [W, H], "panel": [w, h], "rows", "cols", "times", "labels"}``.
``plot_distance(result, out_png)``
    Distance (and, when known, match velocity error) over time, one line per HR run.

All raise :class:`runtime.errors.CommandError` or :class:`runtime.mcap_read.McapReadError` on
bad input (missing or corrupt file, no ``/particles``, no frame time in common).

Definitions
-----------
**Occupancy field.**  For a run with particle spacing ``s`` (from its stored graph: the
emitters' spacing, through a ``param.resolution`` node when wired; else the median
nearest-neighbour distance of its first frame) every particle carries the volume
``V = s^3`` (for a box filled exactly, ``fill: exact``, the box's volume over its particle
count: the stretched cell; :meth:`StoredScene.particle_volume`), and

    phi(g) = sum_p (C_p * K_sigma)(g),
    K_sigma(r) = (2 pi sigma^2)^(-3/2) exp(-|r|^2 / (2 sigma^2))

with C_p the indicator of the cube of volume V centred on x_p (the fluid the particle stands
for), is a smoothed fluid indicator (about 1 inside the fluid, 0 outside, whatever the
resolution): a lattice that fills a box has exactly the box's field at any spacing.
(``deposit="point"``: C_p = V delta(x - x_p) instead, the earlier definition.)
Walls (``walls="clip"``, the default, when the preview's graph has a ``boundary.box_tank``): a
cube that would reach through a wall of the tank is moved inside it (its centre to s/2 from the
wall): fluid settles at a gap from a wall that depends on the spacing (about 0.3 s instead of
0.5 s in the splash's pool), and the fluid a particle stands for is never beyond the wall.
``sigma`` (a standard deviation) is fixed in metres for all runs: the LR spacing by default.
The grid is common to all runs: cell-centred cubes of side ``cell`` (default half the smaller
of sigma and the LR spacing) covering the LR graph's ``boundary.box_tank`` box (else the LR
particles' bounding box over all frames, 10% larger), padded by ``4 sigma + cell`` so that no
smoothed volume leaves it (at most 8M cells: the cell grows beyond that).
phi is computed by depositing each cube on the grid by its exact overlap with the cells
(points: V / cell^3 with cloud-in-cell, trilinear, weights) and blurring with the separable,
sum-normalised, sampled Gaussian truncated at 4 sigma (float32 fields, float64 sums);
particles outside the grid are clamped to its edge.

**Distance.**  At a frame time t common to both runs (the same time within 1 ns),

    distance_t = sum_g |phi_LR(g, t) - phi_HR(g, t)| / sum_g phi_LR(g, t),

0 for identical fluid, 2 for equal volumes that do not overlap at all, 2 d / T for a slab of
thickness T shifted by d (T >> sigma, d < T).  ``distance`` is the mean of distance_t over the
common frame times; ``distance_max`` / ``distance_final`` its maximum and last value.

Resolution floor: with cubes, one box of fluid on lattices whose spacings divide it gives
distance 0 at any spacing; as points, lattices of 0.75, 0.6 and 0.4 times the LR spacing
differ from the LR lattice by 0.4% to 1.2% at sigma = LR spacing.  A sphere is a staircase
of cubes: the splash's drop at low vs medium resolution leaves 0.1%.  A larger distance at
t = 0 between real runs means the emitters made different fluid (``emit.fluid_box`` fills
floor(L / s) cells per axis, so a spacing that does not divide the box leaves a thinner box at
that resolution).

**Distance inside the match points.**  The same sum over the grid cells whose centres lie in
a match point's sphere (those of the keyframe in use at t: the one recorded at t, else the
latest before it), divided by the preview's phi over those cells: how far HR is from the
preview where the artist asked for control. ``distance_in_match_points`` is its mean over the
frames where the preview has fluid there (None without match points).

**Match-point velocity error.**  At each common frame time t the LR samples come from the LR
keyframe recorded at t (``/keyframes``, within 1e-9 s); if none was recorded at t, the LR frame
itself is sampled at the match points of the latest keyframe at or before t (the first
keyframe before the first; ``/match_points`` spheres, radius = diameter / 2, when there are no
keyframes).  D1_HR is sampled (``nodes.control.sampling``, eqs 10 and 13, with the preview's
recorder c1, c2) from the HR frame's x and vx, vy, vz at the same match-point positions and
radii.  value_t = mean over match points not sparse in either run of |D1_HR - D1_LR| [m/s];
``match_velocity_error`` = mean of value_t over the frames with at least one such point.

**Self-check.**  The LR run compared with itself through the same code (its frames against its
own keyframes): distance exactly 0, velocity error 0 up to float rounding.  A non-zero value
means the keyframes and the logged frames disagree (they should hold the same state).

Modules: ``reading`` (a run's log and frames), ``scene`` (the stored graph, through the graph
model), ``fields`` (occupancy fields and their distance), ``matching`` (the preview's match
points and samples), ``results`` (``compare_runs``), ``pictures`` (side by side, distance
plot), ``cli`` (the command).
"""
from sphgraph.runtime.compare.cli import add_parser, cmd_compare
from sphgraph.runtime.compare.fields import OccupancyGrid, field_distance, region_distance
from sphgraph.runtime.compare.pictures import BOTTOM_H, CBAR_W, LABEL_W, PANEL_W, TITLE_H, \
    plot_distance, side_by_side, side_by_side_size
from sphgraph.runtime.compare.reading import Frame, read_frames
from sphgraph.runtime.compare.results import DEFINITIONS, compare_runs, open_reference
from sphgraph.runtime.compare.scene import graph_spacing, nearest_spacing, run_spacing, tank_box

__all__ = ["compare_runs", "side_by_side", "side_by_side_size", "plot_distance",
           "OccupancyGrid", "field_distance", "region_distance", "run_spacing", "graph_spacing",
           "nearest_spacing", "tank_box", "read_frames", "Frame", "open_reference",
           "add_parser", "cmd_compare", "DEFINITIONS", "LABEL_W", "TITLE_H", "CBAR_W",
           "BOTTOM_H", "PANEL_W"]
