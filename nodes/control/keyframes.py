"""Keyframes: what the preview records on MCAP topic ``/keyframes`` and the HR run reads back.

One message (schema ``sphgraph.control.Keyframe``, JSON) per recorded LR step::

    {"time": t, "step": n, "count": K,
     "x": [[x, y, z], ...], "radius": [...], "weight": [...],
     "d1": [[...], ...], "d2": [[...], ...], "sparse": [false, ...], "sigma_factor": 0.5,
     "advect": false}

A :class:`KeyframeTrack` holds a whole file's keyframes as tensors, for the matcher and blender.
"""
from __future__ import annotations

import bisect
import functools
import math
from dataclasses import dataclass, replace

import torch

from sphgraph.nodes.control.points import MatchPoints
from sphgraph.nodes.control.sampling import Samples

KEYFRAME_SCHEMA_NAME = "sphgraph.control.Keyframe"

_VEC3_LIST = {"type": "array", "items": {"type": "array", "items": {"type": "number"},
                                         "minItems": 3, "maxItems": 3}}
_NUM_LIST = {"type": "array", "items": {"type": "number"}}

KEYFRAME_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": KEYFRAME_SCHEMA_NAME,
    "description": "Match-point samples of one low-resolution step (docs/control.md)",
    "type": "object",
    "properties": {
        "time": {"type": "number", "description": "simulated time [s]"},
        "step": {"type": "integer", "description": "LR step index"},
        "count": {"type": "integer", "description": "number of match points K"},
        "x": {**_VEC3_LIST, "description": "match point centres [m]"},
        "radius": {**_NUM_LIST, "description": "support radii R [m]"},
        "weight": {**_NUM_LIST, "description": "gains m in [0, 1]"},
        "sigma_factor": {"type": "number", "description": "sigma = sigma_factor * R"},
        "advect": {"type": "boolean", "description": "the points move with D1"},
        "centroid": {**_VEC3_LIST, "description": "sum G (x - x_i) / sum G: where the sampled "
                     "fluid sits relative to each point [m]"},
        "d1": {**_VEC3_LIST, "description": "velocity samples D1 [m/s] (eq 10)"},
        "d2": {**_VEC3_LIST, "description": "angular samples D2 [m^2/s] (eq 11)"},
        "sparse": {"type": "array", "items": {"type": "boolean"},
                   "description": "sparse samples (eq 13), ignored when matching"},
    },
    "required": ["time", "step", "count", "x", "radius", "weight", "d1", "d2", "sparse"],
}


def keyframe_message(time: float, step: int, points: MatchPoints, s: Samples) -> dict:
    """The /keyframes message of samples s at the points; the tensors as they are (the MCAP
    writer's JSON writes them from their buffers, as their ``tolist`` would read)."""
    return {"time": time, "step": step, "count": points.k, "x": points.x,
            "radius": points.radius, "weight": points.weight,
            "sigma_factor": points.sigma_factor, "d1": s.d1, "d2": s.d2,
            "sparse": s.sparse, "advect": points.advect, "centroid": s.centroid}


@dataclass(frozen=True)
class KeyframeTrack:
    """Every keyframe of a preview: times (T,), x/d1/d2 (T, K, 3) float64, sparse (T, K);
    d1, d2 and sparse None in a track of the points alone (:func:`points_track`)."""

    times: torch.Tensor
    x: torch.Tensor
    d1: torch.Tensor | None
    d2: torch.Tensor | None
    sparse: torch.Tensor | None
    radius: torch.Tensor     # (K,) float32
    weight: torch.Tensor     # (K,) float32
    sigma_factor: float
    advect: bool = False
    centroid: torch.Tensor | None = None   # (T, K, 3), when the keyframes carry it

    @property
    def k(self) -> int:
        return int(self.radius.shape[0])

    @property
    def start(self) -> float:
        return float(self.times[0])

    @property
    def end(self) -> float:
        return float(self.times[-1])

    def tol(self, t: float) -> float:
        return 1e-9 * max(1.0, abs(t))

    @functools.cached_property
    def _times(self) -> list[float]:
        """The times as Python floats: the per-step lookups below bisect them without tensors."""
        return self.times.tolist()

    def index_at(self, t: float) -> int | None:
        """The keyframe recorded at time t (within rounding), or None."""
        i = bisect.bisect_left(self._times, t - self.tol(t))
        if i < len(self._times) and abs(self._times[i] - t) <= self.tol(t):
            return i
        return None

    def next_time(self, t: float) -> float:
        """The first keyframe time after t (inf after the last)."""
        i = bisect.bisect_right(self._times, t + self.tol(t))
        return self._times[i] if i < len(self._times) else math.inf

    def bracket(self, t: float) -> int:
        """k with t_{k-1} < t <= t_k (0 when t <= t_0); len(times) when t is past the end."""
        return bisect.bisect_left(self._times, t - self.tol(t))

    def points_at(self, i: int, device) -> MatchPoints:
        return MatchPoints(self.x[i].to(device, torch.float32), self.radius.to(device),
                           self.weight.to(device), self.sigma_factor)


def track_from_messages(messages: list[tuple[float, dict]]) -> KeyframeTrack:
    """Build a track from decoded ``/keyframes`` messages (ValueError naming the first bad one)."""
    if not messages:
        raise ValueError("no keyframes (topic /keyframes is empty or missing)")
    first = messages[0][1]
    if not isinstance(first, dict):
        raise ValueError("keyframe 0: malformed (not a JSON object)")
    k = int(first.get("count", -1))
    radius, weight = first.get("radius"), first.get("weight")
    times, xs, d1s, d2s, sparse, cents = [], [], [], [], [], []
    for n, (_, m) in enumerate(messages):
        try:
            if int(m["count"]) != k or m["radius"] != radius or m["weight"] != weight:
                raise ValueError("its match points differ from those of the first keyframe")
            times.append(float(m["time"]))
            xs.append(m["x"] if k else [])
            d1s.append(m["d1"] if k else [])
            d2s.append(m["d2"] if k else [])
            sparse.append(m["sparse"] if k else [])
            cents.append(m.get("centroid") if k else [])
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"keyframe {n}: malformed ({e})") from None
    t = torch.tensor(times, dtype=torch.float64)
    if len(t) > 1 and not bool((t[1:] > t[:-1]).all()):
        raise ValueError("keyframe times are not increasing")

    def vec(rows):
        return torch.tensor(rows, dtype=torch.float64).reshape(len(times), k, 3)
    return KeyframeTrack(times=t, x=vec(xs), d1=vec(d1s), d2=vec(d2s),
                         sparse=torch.tensor(sparse, dtype=torch.bool).reshape(len(times), k),
                         radius=torch.tensor(radius, dtype=torch.float32).reshape(k),
                         weight=torch.tensor(weight, dtype=torch.float32).reshape(k),
                         sigma_factor=float(first.get("sigma_factor", 0.5)),
                         advect=bool(first.get("advect", False)),
                         centroid=(vec(cents) if all(c is not None for c in cents) else None))


class AdvectedPoints(Exception):
    """Raised by :func:`points_track` when the keyframes' points move: their positions are in
    every keyframe, which must then be read whole."""


def points_track(messages: list[tuple[float, dict | None]]) -> KeyframeTrack:
    """A track of static match points from the first keyframe, with every keyframe's time
    (the later ones undecoded, None: ``RunContext.read_log``'s ``first_only``) and no samples
    (d1, d2, sparse and centroid None): what guided matching reads of the keyframes, without
    the JSON of their samples (0.04-0.06 s of the obstacle dam break's guided run).
    :class:`AdvectedPoints` when the points move; ValueError as :func:`track_from_messages`."""
    if not messages:
        raise ValueError("no keyframes (topic /keyframes is empty or missing)")
    first = messages[0][1]
    if not isinstance(first, dict) or bool(first.get("advect", False)):
        raise AdvectedPoints
    one = track_from_messages(messages[:1])
    times = torch.tensor([float(one.times[0]), *(t for t, _ in messages[1:])],
                         dtype=torch.float64)
    if len(times) > 1 and not bool((times[1:] > times[:-1]).all()):
        raise ValueError("keyframe times are not increasing")
    return replace(one, times=times, x=one.x.expand(len(times), -1, -1), d1=None, d2=None,
                   sparse=None, centroid=None)
