"""Guided matching, ``control.guide`` (the method, its derivation and how to
set it: docs/control.md, "Guided matching").

The preview records its smoothed occupancy phi and momentum M on a grid over the match points'
spheres (``/guide``, :mod:`nodes.control.guide_track`). Every ``interval`` seconds of the HR run
this node puts the HR particles on the same grid and changes their velocities by the
correction of :mod:`nodes.control.guide_solve`: toward where the preview's fluid is (position
term, time constant ``position_time``) and toward the preview's low-pass velocity (velocity
term, time constant ``velocity_time``), smooth at the preview's scale, so HR's finer motion
survives, and weighted by the match points' weights, acting only inside their spheres.

It sits where the other matchers sit, after the integrator (``integrate.particles ->
guide.particles``, the next fluid state), so the next step's pressure solve sees the corrected
velocities: DFSPH's divergence-free solve and PCISPH's prediction remove what divergence the
correction has, WCSPH answers it through its equation of state. The correction is nearly
divergence-free by construction (docs/control.md), and gentle (a relaxation over time
constants much longer than a step), so none of them launches pressure waves.

Gains: the rates are ``gain`` / time constant, ramped in from 0 over ``ramp`` seconds after the
first guide frame; the position speed is clamped to ``max_speed``. ``gain: 0`` (or every
weight 0) leaves the particles untouched: the run is the uncontrolled one, bit for bit. Same
keyframe file, placement check and coverage rules as ``control.match``; a guide whose fluid
does not match this run's at the first update (another scene) is an error.
"""
from __future__ import annotations

import math
from dataclasses import replace

import torch
from pydantic import Field

from sphgraph.graph import Port
from sphgraph.nodes.control.controller import KeyframeController, KeyframeParams
from sphgraph.nodes.control.guide_grid import grid_threads
from sphgraph.nodes.control.guide_region import region_weights
from sphgraph.nodes.control.guide_solve import guide_correction
from sphgraph.nodes.control.guide_track import GuideTrack, track_from_guide_messages
from sphgraph.nodes.topics import GUIDE_TOPIC
from sphgraph.nodes.errors import NodeError
from sphgraph.nodes.schemas import scalar_series_schema
from sphgraph.nodes.types import PARTICLES, TIME_STEP, Particles, TimeStep

GUIDE_RESIDUALS = "sphgraph.control.GuideResiduals"
GUIDE_FIELDS = {
    "time": "number", "keyframe": "integer", "alpha": "number", "gain": "number",
    "occupancy_error": "number", "velocity_error": "number", "iterations": "integer",
    "converged": "boolean", "solver_residual": "number", "max_position_speed": "number",
    "particles_in_range": "integer", "max_dv": "number",
}
MISMATCH = 0.5   # occupancy error at the first update above which the guide is another scene's


class GuideParams(KeyframeParams):
    position_time: float | None = Field(0.1, gt=0, description="tau_x [s]: the occupancy "
                                        "error inside the region decays as exp(-t / tau_x) "
                                        "(null: no position term)")
    velocity_time: float = Field(0.025, ge=0, description="tau_v [s]: the HR low-pass velocity "
                                 "relaxes toward the preview's (plus the position term) as "
                                 "exp(-t / tau_v); 0 sets it at every update")
    gain: float = Field(1.0, ge=0, le=1, description="scales both rates (time constants / "
                        "gain); 0 = no control, the uncontrolled run bit for bit")
    interval: float = Field(0.005, gt=0, description="seconds between updates of the "
                            "correction (each applies what its interval asks for)")
    ramp: float = Field(0.05, ge=0, description="the gain ramps from 0 to 1 over this long "
                        "after the first guide frame [s]")
    max_speed: float = Field(1.0, gt=0, description="largest position-term speed [m/s]")
    reach: float | None = Field(None, gt=0, description="screening length L of the position "
                                "term: fluid is moved over about this distance [m] (default "
                                "10 guide smoothing lengths)")
    solve_cell: float | None = Field(None, gt=0, description="cell of the position term's "
                                     "Poisson solve [m]: the guide grid coarsened by the whole "
                                     "factor nearest solve_cell / guide cell, at least 1 "
                                     "(default: the preview's spacing)")
    solver_tolerance: float = Field(1e-2, gt=0, lt=1, description="relative residual of the "
                                    "position term's Poisson solve")
    solver_iterations: int = Field(200, ge=1, le=10_000, description="its CG iterations, at "
                                   "most")


class Guide(KeyframeController):
    type_name = "control.guide"
    description = "Guided matching: HR steered toward the preview's occupancy and low-pass " \
                  "velocity (docs/control.md)"
    inputs = {**KeyframeController.inputs,
              "dt": Port(TIME_STEP, "the step just taken (the solver's dt): when to update")}
    outputs = {"particles": Port(PARTICLES, "with corrected velocities")}
    Params = GuideParams

    def setup(self, ctx):
        self.guide: GuideTrack
        [(self.guide, release)] = self.read_keyframes(
            ctx, also=[(GUIDE_TOPIC, track_from_guide_messages, "guide frames")],
            attachments=GUIDE_TOPIC + "/", points_only=True)
        self.release_after = min(self.release_after, release)
        self.channel = ctx.output.channel("/control/residuals", GUIDE_RESIDUALS,
                                          scalar_series_schema(GUIDE_RESIDUALS, GUIDE_FIELDS))
        cell = self.guide.grid.cell
        self.coarsening = max(1, round((self.params.solve_cell or self.guide.spacing) / cell))
        self.region: torch.Tensor | None = None
        self.updates = 0
        self.last: dict | None = None

    def _off(self) -> bool:
        return self.params.gain == 0.0 or not bool((self.track.weight > 0).any())

    def _region(self, t: float, device) -> torch.Tensor:
        """(W, S) on the guide grid, from the match points in use at t (static points: once)."""
        tr = self.track
        if self.region is not None and not tr.advect:
            return self.region
        i = min(tr.bracket(t), len(tr.times) - 1)
        self.region = region_weights(self.guide.grid, tr.x[i].to(device, torch.float32),
                                     tr.radius.to(device), tr.weight.to(device))
        return self.region

    def run(self, ctx, particles: Particles, dt: TimeStep, points=None):
        if not self._checked:
            self._check_points(points)
        q, t = self.params, particles.time
        if self._off() or not self.controls(t):
            return {"particles": particles}
        passed = math.floor(t / q.interval + 1e-9) - math.floor((t - dt.dt) / q.interval + 1e-9)
        if passed <= 0:
            return {"particles": particles}
        with grid_threads(particles.x.device):
            return {"particles": self.update(particles, passed * q.interval)}

    def update(self, p: Particles, elapsed: float) -> Particles:
        """One update: the correction for ``elapsed`` seconds, applied to p's velocities."""
        q, t, grid = self.params, p.time, self.guide.grid
        ramp = 1.0 if q.ramp == 0 else min(max((t - self.guide.start) / q.ramp, 0.0), 1.0)
        g = q.gain * ramp
        beta = g if q.velocity_time == 0 else 1.0 - math.exp(-g * elapsed / q.velocity_time)
        # the rate that removes exactly 1 - exp(-elapsed g / tau_x) of the error in one interval
        rate_x = 0.0 if q.position_time is None else \
            -math.expm1(-g * elapsed / q.position_time) / elapsed
        try:
            lr, k, alpha = self.guide.at(t, p.x.device)     # frames are decoded when needed
        except ValueError as e:
            raise NodeError(self.id, f"{q.keyframes}: {e}", "keyframes") from None
        hr = grid.fields_block(p.x, p.v, p.cell_side)
        region = self._region(t, p.x.device)
        length = q.reach or 10.0 * grid.sigma
        c = guide_correction(grid, lr, hr, region, beta, rate_x, length, q.max_speed,
                             q.solver_tolerance, q.solver_iterations, self.coarsening)
        if self.updates == 0 and c.occupancy_error > MISMATCH:
            raise NodeError(self.id, f"{q.keyframes}: the preview's fluid and this run's differ "
                            f"by {c.occupancy_error:.2f} (occupancy, 0 = same, 2 = disjoint) in "
                            f"the match-point region at t = {t:.6g} s: a guide of another "
                            "scene?", "keyframes")
        v, in_range, max_dv = grid.apply_change(c.dv.values, p.x, p.v, c.dv.start)
        self.updates += 1
        self.last = {"time": t, "keyframe": k, "alpha": alpha, "gain": g,
                     "occupancy_error": c.occupancy_error, "velocity_error": c.velocity_error,
                     "iterations": c.iterations, "converged": c.converged,
                     "solver_residual": c.residual,
                     "max_position_speed": c.max_position_speed,
                     "particles_in_range": in_range, "max_dv": max_dv}
        self.channel.write(t, self.last)
        return replace(p, v=v)
