"""Symplectic Euler with a boundary that nothing crosses.

    v(t + dt) = v(t) + dt a(t)
    x(t + dt) = x(t) + dt v(t + dt)

then every solid of the boundary (nodes/solids.py: the tank, obstacles) puts back each particle
that has entered it, on its surface, without the velocity component into it (no penetration at
any speed: the clamp does not depend on dt). A NaN, an Inf or a speed above ``max_speed`` stops
the run here, before any output sees it.
"""
from __future__ import annotations

import math
from dataclasses import replace

import torch
from pydantic import Field

from sphgraph.graph import Node, NodeParams, Port
from sphgraph.nodes.errors import InputMismatch, NumericalError
from sphgraph.nodes.state_ops import advance, maxima
from sphgraph.nodes.types import BOUNDARY, PARTICLES, TIME_STEP, VECTOR_FIELD, Boundary, \
    Particles, TimeStep


_HINT = ("a shorter step (cfl, fixed_dt, max_dt; for a viscous fluid the solver's nu) or a "
         "less violent scene may hold it")


def _where(p: Particles, mask: torch.Tensor) -> str:
    """'particle id K at (x, y, z)' for the first particle of ``mask`` (at the step's start)."""
    k = int(mask.nonzero()[0])
    pos = ", ".join(f"{c:.4g}" for c in p.x[k].tolist())
    return f"particle id {int(p.ids[k])} at ({pos})"


class IntegratorParams(NodeParams):
    max_speed: float = Field(50.0, gt=0, description="a faster particle is a blow-up [m/s]")
    wall_margin: float = Field(0.01, ge=0, lt=0.5, description="particles are kept this "
                               "fraction of the spacing away from the walls and obstacles")


# a node's declaration (type, ports, params): the shape every node shares, boilerplate by design
class SymplecticEuler(Node):
    type_name = "integrate.symplectic_euler"
    description = "Symplectic Euler step with tank containment and blow-up detection"
    inputs = {"particles": Port(PARTICLES), "accel": Port(VECTOR_FIELD),
              "dt": Port(TIME_STEP), "boundary": Port(BOUNDARY, optional=True)}
    outputs = {"particles": Port(PARTICLES, "the state at t + dt")}
    Params = IntegratorParams

    def run(self, ctx, particles: Particles, accel, dt: TimeStep, boundary: Boundary | None = None):
        p = particles
        if tuple(accel.shape) != tuple(p.v.shape):
            raise InputMismatch(f"its accel has {accel.shape[0]} rows but its particles are "
                                f"{p.n}")
        x, v = advance(p.x, p.v, accel, dt.dt)
        if boundary is not None:
            m = self.params.wall_margin * p.spacing
            for solid in boundary.solids:
                x, v = solid.collide(p.x, x, v, m)
        if p.n:
            vmax2, xmax = maxima(norms=(v,), absolute=(x,))
            if not (math.isfinite(vmax2) and math.isfinite(xmax)):
                bad = ~(torch.isfinite(x).all(-1) & torch.isfinite(v).all(-1))
                raise NumericalError(self.id, p.step + 1, p.time + dt.dt,
                                     f"NaN or Inf in positions or velocities of "
                                     f"{int(bad.sum())} particle(s), first {_where(p, bad)}; "
                                     f"{_HINT}")
            if vmax2 > self.params.max_speed ** 2:
                fast = (v * v).sum(-1) > self.params.max_speed ** 2
                raise NumericalError(self.id, p.step + 1, p.time + dt.dt,
                                     f"speed {math.sqrt(vmax2):.3g} m/s exceeds max_speed "
                                     f"{self.params.max_speed:g} m/s (runaway velocity) for "
                                     f"{int(fast.sum())} particle(s), first {_where(p, fast)} "
                                     f"(dt = {dt.dt:.3g} s, {dt.limit} limit); {_HINT}")
        out = p.advanced(x, v, dt.dt)
        if dt.target is not None:
            out = replace(out, time=dt.target)  # land exactly, without rounding drift
        return {"particles": out}
