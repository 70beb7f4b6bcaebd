"""Pictures of a comparison: frames of the preview and the HR runs side by side, and the
distance over time."""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from sphgraph.runtime.compare.matching import read_keyframes
from sphgraph.runtime.compare.reading import Frame, frame_times, iter_frames, open_run
from sphgraph.runtime.compare.scene import StoredScene, run_spacing
from sphgraph.runtime.errors import CommandError

# the side-by-side layout [px]: row labels, column titles, colour bar, bottom margin, panel
LABEL_W, TITLE_H, CBAR_W, BOTTOM_H, PANEL_W = 90, 40, 100, 12, 320


def _panel_size(aspect: float) -> tuple[int, int]:
    height = int(round(PANEL_W * min(max(aspect, 0.5), 2.0) / 2.0)) * 2
    return PANEL_W, height


def side_by_side_size(rows: int, cols: int, aspect: float) -> tuple[int, int]:
    """(width, height) in pixels of a side-by-side grid of ``rows`` x ``cols`` panels."""
    pw, ph = _panel_size(aspect)
    return LABEL_W + cols * pw + CBAR_W, TITLE_H + rows * ph + BOTTOM_H


def _pick_times(common: list[int], times: Sequence[float] | None, n_default: int = 4) -> list[int]:
    if not common:
        raise CommandError("no frame time common to every run")
    if not times:
        idx = np.unique(np.linspace(0, len(common) - 1, min(n_default, len(common))).round())
        return [common[int(i)] for i in idx]
    picked = []
    arr = np.asarray(common, dtype=np.float64) / 1e9
    for t in times:
        if not math.isfinite(t):
            raise CommandError(f"--times: {t} is not a time")
        i = int(np.argmin(np.abs(arr - t)))
        if abs(arr[i] - t) > max(float(np.median(np.diff(arr))) if len(arr) > 1 else 0.0, 1e-6):
            raise CommandError(f"--times: no common frame near t = {t:g} s (common frames "
                               f"{arr[0]:.6g}..{arr[-1]:.6g} s)")
        picked.append(common[i])
    return picked


def side_by_side(lr_path, hr_paths: Mapping[str, Any], times: Sequence[float] | None,
                 out_png, *, view: str = "iso", lr_label: str = "LR preview") -> dict[str, Any]:
    """Write a PNG grid: columns ``lr_label`` then each HR run (its label), rows ``times`` (the
    nearest common frame time each, at most one frame interval away, else CommandError;
    default: 4 evenly spaced common frames).  Particles are
    coloured by speed on one scale (colour bar on the right), match points (LR keyframes or
    /match_points at or before each time) are drawn as circles in every panel
    (:func:`runtime.render.sphere_style`), box obstacles as dark wire frames, the camera is
    fixed from the LR graph's tank (else from the particles' bounding box)."""
    from sphgraph.runtime.render import VIEWS, Scene, box_corners, draw_box, draw_particles, \
        draw_spheres, new_figure, setup_axes, speed_scale, sphere_style
    if view not in VIEWS:
        raise CommandError(f"unknown view {view!r} (choose from {', '.join(VIEWS)})")
    labels = [lr_label] + [str(k) for k in hr_paths]
    logs = [open_run(lr_path)] + [open_run(p) for p in hr_paths.values()]
    ns_sets = []
    for log in logs:
        ns_sets.append({int(round(t * 1e9)) for t in frame_times(log)})
    common = sorted(set.intersection(*ns_sets))
    pick = _pick_times(common, times)
    wanted = set(pick)
    data: list[dict[int, Frame]] = [{f.ns: f for f in iter_frames(log, wanted)} for log in logs]
    spacings = [run_spacing(log, next(iter(d.values()), None))[0] for log, d in zip(logs, data)]
    keyframes = read_keyframes(logs[0])
    stored = StoredScene.read(logs[0].graph)
    box, obstacles = stored.tank(), stored.obstacles()
    if box is None:
        allx = np.concatenate([f.x for d in data for f in d.values()])
        box = (allx.min(0), allx.max(0))
    vmax = max([speed_scale(f.speed) for d in data for f in d.values() if f.speed is not None]
               + [0.0])
    scene = Scene(view, box[0], box[1], vmax, spacings[0])
    rows, cols = len(pick), len(logs)
    pw, ph = _panel_size(scene.aspect)
    width, height = side_by_side_size(rows, cols, scene.aspect)
    fig = new_figure(width, height)
    mappable = None
    times_s = [ns / 1e9 for ns in pick]
    kt = np.asarray([kf.time for kf in keyframes])
    for r, ns in enumerate(pick):
        t = ns / 1e9
        kf = None
        if len(kt):
            j = int(np.searchsorted(kt, t + 1e-9, side="right")) - 1
            kf = keyframes[max(j, 0)] if j >= 0 else None
        for c in range(cols):
            x0 = (LABEL_W + c * pw) / width
            y0 = 1.0 - (TITLE_H + (r + 1) * ph) / height
            ax = fig.add_axes((x0, y0, pw / width, ph / height))
            setup_axes(ax, scene)
            for lo, hi in obstacles:        # solid boxes: dark edges, behind the fluid
                draw_box(ax, scene, box_corners(lo, hi), color="0.35", lw=0.9, zorder=0.6)
            f = data[c].get(ns)
            if f is not None:
                mappable = draw_particles(ax, scene, f.x, f.speed, spacings[c])
            if kf is not None:
                draw_spheres(ax, scene, kf.x, 2 * kf.radius, **sphere_style(len(kf.x)))
            if r == 0:
                ax.set_title(labels[c], fontsize=12)
            if c == 0:
                fig.text(4 / width, y0 + 0.5 * ph / height, f"t = {t:.3f} s", fontsize=11,
                         va="center", ha="left", rotation=90)
    if mappable is not None:
        cax = fig.add_axes(((LABEL_W + cols * pw + 20) / width, (BOTTOM_H + 0.15 * rows * ph)
                            / height, 18 / width, 0.7 * rows * ph / height))
        fig.colorbar(mappable, cax=cax, label="speed [m/s]")
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=fig.dpi)
    return {"path": str(out), "size": [width, height], "panel": [pw, ph], "rows": rows,
            "cols": cols, "times": times_s, "labels": labels}


def plot_distance(result: Mapping[str, Any], out_png) -> str:
    """Distance over time (and the match velocity error, when known), one line per HR run."""
    from sphgraph.runtime.render import new_figure
    runs = result["runs"]
    with_v = any(r.get("match_velocity_error") is not None for r in runs.values())
    fig = new_figure(960, 720 if with_v else 420)
    axes = fig.subplots(2 if with_v else 1, 1, squeeze=False)[:, 0]
    for label, r in runs.items():
        s = r["distance_series"]
        axes[0].plot(s["time"], [np.nan if v is None else v for v in s["value"]], marker=".",
                     label=f"{label} (mean {r['distance']:.3g})" if r["distance"] is not None
                     else label)
        if with_v:
            s = r["match_velocity_error_series"]
            axes[1].plot(s["time"], [np.nan if v is None else v for v in s["value"]],
                         marker=".", label=label)
    axes[0].set_ylabel("distance to the preview")
    axes[0].set_title("sum |phi_LR - phi_HR| / sum phi_LR  (smoothed occupancy, "
                      f"sigma = {result['grid']['sigma']:.3g} m)", fontsize=10)
    if with_v:
        axes[1].set_ylabel("match-point |D1_HR - D1_LR| [m/s]")
    for ax in axes:
        ax.set_xlabel("simulated time [s]")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize="small")
        ax.set_ylim(bottom=0)
    fig.tight_layout()
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=fig.dpi)
    return str(out)
