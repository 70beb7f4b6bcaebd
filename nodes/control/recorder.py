"""The keyframe recorder of the preview: samples every match point (eqs 10-13) and writes one
keyframe per LR step (or at ``rate`` keyframes per simulated second) on ``/keyframes``; the
match points as ``foxglove.SceneUpdate`` spheres on ``/match_points`` at ``fps``.

With ``advect: true`` on the points, the recorder also moves them with their sampled velocity,
x_i(t + dt) = x_i(t) + dt D1_i(t) (sparse points stay put), and outputs them: wire that output
as the next value of a graph state, e.g. ``"state": {"points": {"init": "place.points",
"next": "record.points"}}``, and the recorder's ``points`` input from ``state.points``.

With ``guide: true`` (the default) it also records, at ``guide_rate`` frames per simulated
second, what guided matching (``control.guide``) needs: the preview's smoothed occupancy and
momentum on a grid over the match points' spheres, on ``/guide`` (:mod:`nodes.control.guide_track`;
the grid of :mod:`nodes.control.guide_grid`, cut at the tank's walls when the ``boundary``
input is wired). Guide frames are taken at the first step at or after each guide time, with
that step's time: the HR run interpolates between them, so the preview takes no extra steps.
"""
from __future__ import annotations

import torch
from pydantic import Field

from sphgraph.graph import Node, Port
from sphgraph.nodes.control.guide_grid import grid_threads
from sphgraph.nodes.control.guide_region import region_grid
from sphgraph.nodes.control.guide_track import (ATTACHMENT_MEDIA_TYPE, GUIDE_SCHEMA,
                                                GUIDE_SCHEMA_NAME, guide_record)
from sphgraph.nodes.control.keyframes import KEYFRAME_SCHEMA, KEYFRAME_SCHEMA_NAME, \
    keyframe_message
from sphgraph.nodes.control.points import MATCH_POINTS, MatchPoints
from sphgraph.nodes.control.sampling import C1_DEFAULT, C2_DEFAULT, sample_points
from sphgraph.nodes.errors import NodeError
from sphgraph.nodes.frames import FrameClock, LandingParams
from sphgraph.nodes.schemas import SCENEUPDATE_SCHEMA, scene_update_of_spheres, \
    sphere_primitives
from sphgraph.nodes.topics import GUIDE_TOPIC, KEYFRAME_TOPIC, MATCH_POINTS_TOPIC
from sphgraph.nodes.types import BOUNDARY, PARTICLES, TIME_STEP, Boundary, Particles, TimeStep


class RecorderParams(LandingParams):
    rate: float = Field(0.0, ge=0, le=100_000, description="keyframes per simulated second; "
                        "0 = one per LR step (the thesis). A rate makes the HR run land on "
                        "fewer times: see docs/control.md")
    land: bool = Field(True, description="land a step on every keyframe time of 'rate' (false: "
                       "a keyframe at the first step at or after each, with that step's time; "
                       "the HR runs land on the recorded times). Nothing to land on at rate 0")
    fps: float = Field(30.0, gt=0, le=10_000, description="/match_points frames per second")
    c1: float = Field(C1_DEFAULT, ge=0, description="sparse if max G < c1 (eq 13)")
    c2: float = Field(C2_DEFAULT, gt=0, le=1, description="sparse if max G / sum G > c2 (eq 13)")
    guide: bool = Field(True, description="also record /guide: the occupancy and momentum "
                        "fields guided matching (control.guide) steers toward")
    guide_rate: float = Field(100.0, gt=0, le=10_000, description="guide frames per simulated "
                              "second (the HR run interpolates between them)")
    guide_cell: float | None = Field(None, gt=0, description="guide grid cell [m] (default: "
                                     "the preview's particle spacing)")
    guide_sigma: float | None = Field(None, gt=0, description="Gaussian smoothing of the guide "
                                      "fields [m] (default: the preview's particle spacing): "
                                      "the scale below which HR keeps its own detail")


# a node's declaration (type, ports, params): the shape every node shares, boilerplate by design
class KeyframeRecorder(Node):
    type_name = "control.record"
    description = "Samples match points in the preview; /keyframes and /match_points"
    inputs = {"particles": Port(PARTICLES), "points": Port(MATCH_POINTS),
              "dt": Port(TIME_STEP, "the step about to be taken (advected points)",
                         optional=True),
              "boundary": Port(BOUNDARY, "the tank: the guide grid stops at its walls and "
                               "particles' cubes are kept inside them", optional=True)}
    outputs = {"points": Port(MATCH_POINTS, "the points at t + dt (moved if advect)")}
    Params = RecorderParams
    is_sink = True

    def setup(self, ctx):
        self.keyframes = ctx.output.channel(KEYFRAME_TOPIC, KEYFRAME_SCHEMA_NAME, KEYFRAME_SCHEMA)
        self.spheres = ctx.output.channel(MATCH_POINTS_TOPIC, "foxglove.SceneUpdate",
                                          SCENEUPDATE_SCHEMA)
        self.clock = FrameClock(self.params.rate, self.params.land) if self.params.rate > 0 \
            else None
        self.sphere_clock = FrameClock(self.params.fps, land=False)     # at the steps it meets
        self.recorded = 0
        self.guide = None
        if self.params.guide:
            self.output = ctx.output
            self.guide = ctx.output.channel(GUIDE_TOPIC, GUIDE_SCHEMA_NAME, GUIDE_SCHEMA)
            self.guide_clock = FrameClock(self.params.guide_rate, land=False)
        self.grid = None
        self.guided = 0
        self._spheres = None     # (centres, radii, their versions, the sphere list) last drawn

    def next_event(self, t):
        return self.clock.next_event(t) if self.clock else float("inf")

    def run(self, ctx, particles: Particles, points: MatchPoints, dt: TimeStep | None = None,
            boundary: Boundary | None = None):
        t = particles.time
        if points.advect and particles.step > points.steps:      # not fed back by the state
            raise NodeError(self.id, "advect: true needs the match points as graph state: "
                            "\"state\": {\"points\": {\"init\": \"<placement>.points\", \"next\": "
                            f"\"{self.id}.points\"}} and the 'points' input from state.points",
                            "points")
        if points.advect and dt is None:
            raise NodeError(self.id, "advect: true needs the 'dt' input (the solver's dt)", "dt")
        due = self.clock.due(t) if self.clock else True
        advect = points.advect and ctx.phase == "step"   # the observe pass moves nothing on
        out = points
        if due or advect:
            s = sample_points(points, particles.x, particles.v, self.params.c1, self.params.c2)
            if due:
                self.keyframes.write(t, keyframe_message(t, particles.step, points, s))
                self.recorded += 1
            if advect:
                move = s.d1.masked_fill(s.sparse.unsqueeze(-1), 0.0)
                out = points.moved(points.x + dt.dt * move.to(points.x.dtype))
        if self.guide is not None and points.k and self.guide_clock.due(t):
            self._record_guide(particles, points, boundary)
        if self.sphere_clock.due(t):
            self.spheres.write(t, scene_update_of_spheres(t, "match_points",
                                                          self._sphere_list(points)))
        return {"points": out}

    def _sphere_list(self, points: MatchPoints) -> list:
        """The /match_points spheres of ``points``, built again only when their centres or
        radii are other tensors or were written since (advected points move every step; fixed
        ones are drawn from the same list every frame)."""
        x, r = points.x, points.radius
        if x.is_inference() or r.is_inference():        # no version counter to tell by
            return sphere_primitives(x, 2.0 * r)
        key = (x._version, r._version)
        kept = self._spheres
        if kept is None or kept[0] is not x or kept[1] is not r or kept[2] != key:
            kept = self._spheres = (x, r, key, sphere_primitives(x, 2.0 * r))
        return kept[3]

    def _record_guide(self, p: Particles, points: MatchPoints, boundary: Boundary | None) -> None:
        params = self.params
        if self.grid is None:
            walls = None if boundary is None else (tuple(boundary.lo), tuple(boundary.hi))
            if points.advect and walls is None:
                raise NodeError(self.id, "guide: true with advected match points needs the "
                                "'boundary' input (the guide grid then covers the tank)",
                                "boundary")
            cell = params.guide_cell or p.spacing
            sigma = params.guide_sigma or p.spacing
            if points.advect:
                lo = torch.tensor(walls[0], dtype=torch.float32)
                hi = torch.tensor(walls[1], dtype=torch.float32)
                x, r = torch.stack([lo, hi]), torch.zeros(2)
            else:
                x, r = points.x.cpu(), points.radius.cpu()
            self.grid = region_grid(x, r, cell, sigma, walls)
            if self.grid.cells > 50_000_000:
                raise NodeError(self.id, f"the guide grid would have {self.grid.cells} cells; "
                                "use a larger guide_cell", "guide_cell")
        with grid_threads(p.x.device):
            f = self.grid.fields_block(p.x, p.v, p.cell_side)
        name = f"{GUIDE_TOPIC}/{self.id}/{self.guided}"     # unique per recorder and frame
        message, values = guide_record(p.time, p.step, p.spacing, self.grid, f, name)
        # the values first: a file cut after the message holds them whole
        self.output.attachment(name, values, p.time, ATTACHMENT_MEDIA_TYPE)
        self.guide.write(p.time, message)
        self.guided += 1
