"""Adaptive time step: the CFL condition with force and viscous limits, landing exactly on
requested times.

    dt = min( lambda d / max|v|,               CFL (d = particle spacing)
              lambda d / (c + max|v|),          acoustic CFL, weakly compressible solvers (c > 0)
              0.25 sqrt(d / max|a|),            force limit (Monaghan 1992, sec. 10.3)
              0.125 d^2 / nu,                   viscous limit
              max_dt )
then shortened so that t + dt never steps over ``next_stop`` (an output frame, a keyframe, the end):
within one dt it lands on it exactly; within two it takes half the remaining interval.
"""
from __future__ import annotations

import math

import torch
from pydantic import Field, model_validator

from sphgraph.graph import Node, NodeParams, Port
from sphgraph.nodes.errors import NumericalError
from sphgraph.nodes.state_ops import maxima
from sphgraph.nodes.types import FLOAT, PARTICLES, TIME_STEP, VECTOR_FIELD, Particles, TimeStep


class TimeStepParams(NodeParams):
    cfl: float = Field(0.4, gt=0, le=1.0, description="CFL factor lambda")
    max_dt: float = Field(5e-3, gt=0, description="largest step [s]")
    min_dt: float = Field(1e-8, gt=0, description="a step below this is a blow-up [s]")
    fixed_dt: float = Field(0.0, ge=0, description="if > 0, use this step [s] (benchmarks); "
                            "still shortened to land on requested times")
    nu: float = Field(0.0, ge=0, description="kinematic viscosity for the viscous limit [m^2/s]")

    @model_validator(mode="after")
    def _consistent(self):
        if 0 < self.fixed_dt < self.min_dt:
            raise ValueError(f"fixed_dt {self.fixed_dt:g} s is below min_dt {self.min_dt:g} s "
                             "(a step that small is treated as a blow-up)")
        if self.max_dt < self.min_dt:
            raise ValueError(f"max_dt {self.max_dt:g} s is below min_dt {self.min_dt:g} s")
        return self


def choose_dt(node_id: str, p: Particles, accel: torch.Tensor, params: TimeStepParams,
              next_stop: float, sound_speed: float = 0.0,
              limits: list[float] | None = None) -> TimeStep:
    """``limits``: the largest steps other nodes allow (a viscosity node's viscous limit)."""
    d = p.spacing
    if params.fixed_dt > 0:
        dt, limit = params.fixed_dt, "fixed_dt"
    else:
        if p.n:
            vmax2, amax2 = maxima(norms=(p.v, accel))     # one host read
        else:
            vmax2 = amax2 = 0.0
        vmax, amax = math.sqrt(max(vmax2, 0.0)), math.sqrt(max(amax2, 0.0))
        if not (math.isfinite(vmax) and math.isfinite(amax)):
            raise NumericalError(node_id, p.step, p.time, "non-finite velocity or acceleration")
        cands = {"max_dt": params.max_dt}
        if vmax > 0:
            cands["cfl"] = params.cfl * d / vmax
        if sound_speed > 0:
            cands["sound"] = params.cfl * d / (sound_speed + vmax)
        if amax > 0:
            cands["force"] = 0.25 * math.sqrt(d / amax)
        if params.nu > 0:
            cands["viscous"] = 0.125 * d * d / params.nu
        if limits:
            cands["viscous"] = min([cands.get("viscous", math.inf)] + [float(x) for x in limits])
        limit = min(cands, key=cands.get)
        dt = cands[limit]
        if dt < params.min_dt:
            raise NumericalError(node_id, p.step, p.time,
                                 f"time step collapsed to {dt:.3g} s ({limit} limit); "
                                 "the flow is out of control")
    remaining = next_stop - p.time
    if remaining <= dt * (1.0 + 1e-9):
        return TimeStep(dt=remaining, limit="event", target=next_stop)
    if remaining < 2.0 * dt:
        return TimeStep(dt=0.5 * remaining, limit=limit)
    return TimeStep(dt=dt, limit=limit)


class CflTimeStep(Node):
    type_name = "timestep.cfl"
    description = "CFL-adaptive time step (for graphs that wire a solver by hand)"
    inputs = {"particles": Port(PARTICLES), "accel": Port(VECTOR_FIELD, multiple=True),
              "dt_limit": Port(FLOAT, "largest steps other nodes allow (a viscosity node's) [s]",
                               optional=True, multiple=True)}
    outputs = {"dt": Port(TIME_STEP)}

    class Params(TimeStepParams):
        sound_speed: float = Field(0.0, ge=0, description="speed of sound for the acoustic "
                                   "limit of weakly compressible solvers [m/s]; 0 = none")

    def run(self, ctx, particles, accel, dt_limit=None):
        a = sum(accel) if accel else torch.zeros_like(particles.x)
        return {"dt": choose_dt(self.id, particles, a, self.params, ctx.next_stop,
                                self.params.sound_speed, dt_limit)}
