"""``compare_runs``: the distance and the match-point velocity error of HR runs from their
preview, as a JSON-ready dict (layout and definitions: ``runtime.compare``'s docstring)."""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

from sphgraph.nodes.topics import PARTICLES_TOPIC
from sphgraph.runtime.compare.fields import OccupancyGrid, field_distance, region_distance
from sphgraph.runtime.compare.matching import Keyframe, Matcher, read_keyframes
from sphgraph.runtime.compare.reading import Frame, iter_frames, open_run, run_path
from sphgraph.runtime.compare.scene import recorder_thresholds, run_particle_volume, \
    run_spacing, tank_box
from sphgraph.runtime.errors import CommandError

DEFINITIONS = {
    "distance": "mean over common frame times of sum_g |phi_LR - phi_HR| / sum_g phi_LR, "
                "phi = sum_p C_p * K_sigma (C_p: the cube of side s, the run's spacing, centred "
                "on particle p; K_sigma: a normalised Gaussian of standard deviation sigma) on "
                "a common grid over the tank",
    "distance_growth": "mean over common frame times of distance_t - distance_0: what the "
                       "motion adds to the distance of the two discretisations of the initial "
                       "fluid (distance_initial), which no control can change",
    "distance_in_match_points": "the distance restricted to the grid cells inside the match "
                                "points (of the keyframe in use at each frame): sum over those "
                                "cells of |phi_LR - phi_HR| / sum of phi_LR, mean over frames "
                                "where the preview has fluid there",
    "match_velocity_error": "mean over common frame times of the mean over match points not "
                            "sparse in either run of |D1_HR - D1_LR| [m/s] (D1: eq 10 velocity "
                            "sample; LR from the keyframe at that time, else sampled from the "
                            "LR frame)",
}


def _finite(v: float) -> float | None:
    return float(v) if v is not None and math.isfinite(v) else None


def _series(times: list[float], values: list[float]) -> dict[str, list]:
    return {"time": [float(t) for t in times], "value": [_finite(v) for v in values]}


def _mean(values: list[float]) -> float | None:
    good = [v for v in values if v is not None and math.isfinite(v)]
    return float(np.mean(good)) if good else None


class Reference:
    """The LR run, read once: frames, spacing, grid, match-point samples."""

    def __init__(self, path, sigma, cell, device):
        self.log = open_run(path)
        self.path = self.log.path
        self.frames = {f.ns: f for f in iter_frames(self.log)}
        if not self.frames:
            raise CommandError(f"{self.path}: no frame on {PARTICLES_TOPIC}")
        first = self.frames[min(self.frames)]
        self.spacing, self.spacing_source = run_spacing(self.log, first)
        self.sigma = float(sigma) if sigma else self.spacing
        box = tank_box(self.log.graph)
        if box is not None:
            lo, hi = box
            self.domain_source = "tank"
        else:
            allx = np.concatenate([f.x for f in self.frames.values()] or [np.zeros((1, 3))])
            lo, hi = allx.min(0).astype(np.float64), allx.max(0).astype(np.float64)
            ext = np.maximum(hi - lo, self.sigma)
            lo, hi = lo - 0.05 * ext, hi + 0.05 * ext
            self.domain_source = "bounding box"
        self.tank = (lo, hi) if box is not None else None
        self.walls = self.tank     # cubes kept inside the tank's walls (compare_runs: walls=)
        self.grid = OccupancyGrid(lo, hi, self.sigma,
                                  cell or 0.5 * min(self.sigma, self.spacing), device)
        self.keyframes = read_keyframes(self.log)
        c1, c2 = recorder_thresholds(self.log.graph)
        self.matcher = Matcher(self.keyframes, c1, c2, device) if self.keyframes else None
        self._refs: dict[int, Any] = {}
        self._phi: dict[int, torch.Tensor] = {}
        self._masks: dict[tuple, torch.Tensor] = {}
        self.volume_mode = "spacing"
        self.deposit = "cube"
        self.volume = run_particle_volume(self.log, self.spacing)
        self.total_volume = len(first.x) * self.volume

    def lookup(self, ns: int) -> int | None:
        for d in (0, -1, 1):
            if ns + d in self.frames:
                return ns + d
        return None

    def phi(self, ns: int) -> torch.Tensor:
        if ns not in self._phi:
            if len(self._phi) > 64:
                self._phi.clear()
            self._phi[ns] = self.field(self.frames[ns].x, self.volume)
        return self._phi[ns]

    def match_mask(self, kf: Keyframe) -> torch.Tensor:
        """The grid cells inside the match points of keyframe ``kf`` (cached by position)."""
        key = (np.asarray(kf.x, np.float64).tobytes(), np.asarray(kf.radius).tobytes())
        if key not in self._masks:
            if len(self._masks) > 16:
                self._masks.clear()
            self._masks[key] = self.grid.ball_mask(kf.x, kf.radius)
        return self._masks[key]

    def distance_to(self, ns: int, x, volume: float) -> float:
        """distance_t of particles at ``x`` (N, 3), each of ``volume``, from the preview's
        frame at log time ``ns`` (one of ``frames``)."""
        return field_distance(self.phi(ns), self.field(x, volume))

    def field(self, x, volume: float) -> torch.Tensor:
        """phi of particles at ``x``, each of ``volume``, as every run's field is made."""
        return self.grid.field(x, volume, self.width(volume), self.walls)

    def width(self, volume: float) -> float:
        """The side of the cube a particle of ``volume`` is deposited as (0: a point)."""
        return volume ** (1.0 / 3.0) if self.deposit == "cube" else 0.0

    def reference(self, ns: int):
        if self.matcher is None:
            return None
        if ns not in self._refs:
            self._refs[ns] = self.matcher.reference(self.frames[ns])
        return self._refs[ns]

    def describe(self) -> dict[str, Any]:
        return {"path": str(self.path), "spacing": self.spacing, "volume": self.volume_mode,
                "deposit": self.deposit, "walls": "clip" if self.walls is not None else "none",
                "spacing_source": self.spacing_source,
                "particles": len(self.frames[min(self.frames)].x), "frames": len(self.frames),
                "match_points": self.matcher.k if self.matcher else 0,
                "keyframes": sum(kf.d1 is not None for kf in self.keyframes)}


def open_reference(lr_path, sigma: float | None = None, cell: float | None = None,
                   device: Any = "cpu") -> Reference:
    """The preview read once, as ``compare_runs`` reads it: ``frames`` ({log ns: Frame}),
    ``spacing``, ``grid``, ``lookup(ns)`` (the preview's frame within 1 ns, or None) and
    ``distance_to(ns, x, volume)`` for any particle set (cube deposit, the default)."""
    return Reference(run_path(lr_path), sigma, cell, device)


def compare_one(ref: Reference, path) -> dict[str, Any]:
    log = ref.log if Path(path) == ref.path else open_run(path)
    first: Frame | None = None
    times, dist, vtimes, verr, mtimes, mdist = [], [], [], [], [], []
    n_frames = samples = 0
    source = {"keyframe": 0, "sampled": 0}
    has_velocity = True
    spacing = source_s = None
    for f in iter_frames(log):
        n_frames += 1
        if first is None:
            first = f
            spacing, source_s = run_spacing(log, f)
            vol = run_particle_volume(log, spacing)
            if ref.volume_mode == "equal" and len(f.x):
                vol = ref.total_volume / len(f.x)
        ns = ref.lookup(f.ns)
        if ns is None:
            continue
        times.append(ref.frames[ns].time)
        phi = ref.field(f.x, vol)
        dist.append(field_distance(ref.phi(ns), phi))
        hit = ref.matcher.at(ref.frames[ns].time) if ref.matcher is not None else None
        if hit is not None:
            d = region_distance(ref.phi(ns), phi, ref.match_mask(hit[0]))
            if math.isfinite(d):
                mtimes.append(ref.frames[ns].time)
                mdist.append(d)
        r = ref.reference(ns)
        if r is None:
            continue
        if f.v is None:
            has_velocity = False
            continue
        d1_lr, sparse_lr, exact = r
        kf, _ = ref.matcher.at(ref.frames[ns].time)
        d1_hr, sparse_hr = ref.matcher.sample(kf, f)
        ok = ~np.asarray(sparse_lr, dtype=bool) & ~sparse_hr
        source["keyframe" if exact else "sampled"] += 1
        vtimes.append(ref.frames[ns].time)
        if ok.any():
            e = np.linalg.norm(d1_hr[ok] - np.asarray(d1_lr)[ok], axis=1)
            verr.append(float(e.mean()))
            samples += int(ok.sum())
        else:
            verr.append(math.nan)
    if n_frames == 0:
        raise CommandError(f"{log.path}: no frame on {PARTICLES_TOPIC}")
    if not times:
        raise CommandError(f"{log.path}: no frame time in common with {ref.path} "
                           f"(frames at {_time_range(ref.frames)} vs this run's)")
    good = [d for d in dist if math.isfinite(d)]
    return {
        "path": str(log.path), "complete": log.complete, "spacing": spacing,
        "spacing_source": source_s,
        "particles": len(first.x), "frames": n_frames, "common_frames": len(times),
        "distance": _mean(dist), "distance_max": max(good) if good else None,
        "distance_final": _finite(dist[-1]),
        # the part of the distance the run's motion adds to the first common frame's, which is
        # the two discretisations of the same initial fluid and no control can change
        "distance_initial": _finite(dist[0]),
        "distance_growth": (_mean([d - dist[0] for d in dist])
                            if math.isfinite(dist[0]) else None),
        "distance_series": _series(times, dist),
        "distance_in_match_points": _mean(mdist) if mdist else None,
        "distance_in_match_points_series": _series(mtimes, mdist),
        "match_velocity_error": _mean(verr) if ref.matcher is not None and has_velocity else None,
        "match_velocity_error_series": _series(vtimes, verr),
        "match_samples": samples, "match_source": source,
        **({} if has_velocity else {"note": "no vx, vy, vz on /particles: no velocity error"}),
    }


def _time_range(frames: Mapping[int, Frame]) -> str:
    ts = sorted(frames)
    return f"{ts[0] / 1e9:.6g}..{ts[-1] / 1e9:.6g} s" if ts else "none"


def compare_runs(lr_path, hr_paths: Mapping[str, Any], *, sigma: float | None = None,
                 cell: float | None = None, volume: str = "spacing", deposit: str = "cube",
                 walls: str = "clip", device: Any = "cpu",
                 self_check: bool = True) -> dict[str, Any]:
    """Distance and match-point velocity error of every HR run from the LR preview (see the
    module docstring for the result's layout and the definitions).  ``sigma``: smoothing
    width [m] (default the LR spacing); ``cell``: grid cell [m] (default sigma / 2);
    ``volume``: "spacing" (V = s^3 per particle) or "equal" (every HR particle carries
    N_LR s_LR^3 / N_HR, from the first frames: both fields then hold the same volume, which
    leaves out a difference of total fluid volume between the runs' emitters); ``walls``:
    "clip" (a cube reaching through a wall of the preview's tank is moved inside it) or
    "none"."""
    if not hr_paths:
        raise CommandError("give at least one HR run to compare with the preview")
    if volume not in ("spacing", "equal"):
        raise CommandError(f"volume must be 'spacing' or 'equal', got {volume!r}")
    if deposit not in ("cube", "point"):
        raise CommandError(f"deposit must be 'cube' or 'point', got {deposit!r}")
    if walls not in ("clip", "none"):
        raise CommandError(f"walls must be 'clip' or 'none', got {walls!r}")
    ref = Reference(lr_path, sigma, cell, device)
    ref.volume_mode = volume
    ref.deposit = deposit
    ref.walls = ref.tank if walls == "clip" else None
    runs = {str(label): compare_one(ref, run_path(p)) for label, p in hr_paths.items()}
    out: dict[str, Any] = {"lr": ref.describe(),
                           "grid": {**ref.grid.describe(), "domain_source": ref.domain_source},
                           "runs": runs}
    if self_check:
        s = compare_one(ref, ref.path)
        out["self_check"] = {"distance": s["distance"],
                             "match_velocity_error": s["match_velocity_error"]}
    out["definitions"] = DEFINITIONS
    return out
