"""Predictive-corrective incompressible SPH (Solenthaler & Pajarola 2009, "Predictive-Corrective
Incompressible SPH", SIGGRAPH; Algorithm 1 and eq. 8).

Each step, with the non-pressure acceleration a_np and the step's dt:

    p_i = 0, a_p = 0
    repeat
        v*_i = v_i + dt (a_np_i + a_p_i),   x*_i = x_i + dt v*_i       (the integrator's own update)
        rho*_i = summation density at x*  (same neighbour list, pairs recomputed at x*)
        p_i   <- max(p_i + delta (rho*_i - rho0), 0)                     (clamp: free surface)
        a_p_i  = pressure acceleration of p at the current positions     (nodes/forces.py)
    until  mean_i max(rho*_i - rho0, 0) / rho0 < eta  and  k >= min_iterations,  or k = max

The scaling factor (eq. 8) comes from a prototype particle with a full neighbourhood, the
lattice of the particle spacing within the kernel support:

    delta = -1 / (beta (-sum_j gradW_ij . sum_j gradW'_ij - sum_j gradW_ij . gradW'_ij)),
    beta  = dt^2 m^2 2 / rho0^2

with gradW the gradient of the density kernel (poly6) and gradW' that of the pressure force's
kernel (spiky, lattice-normalised as in nodes/forces.py): the density change that a pressure
change causes goes through both. For a full lattice sum_j gradW_ij = 0, so
delta = 1 / (beta sum_j gradW_ij . gradW'_ij).

The walls are handled exactly as in WCSPH: Akinci psi contributions to the density and to the
pressure force, plus the Adami wall pressure extrapolated with a_np (``accel=``).
The step has no acoustic limit: dt is the CFL condition on the spacing with the force limit.
"""
from __future__ import annotations

import functools
import math

import torch
from pydantic import Field

from sphgraph.graph import Node
from sphgraph.nodes.density import summation_density
from sphgraph.nodes.forces import pressure_acceleration, pressure_scales
from sphgraph.nodes.kernels import lattice_offsets, poly6_grad_scale, spiky_grad_scale, \
    spiky_gradient_normalisation
from sphgraph.nodes.solvers import SOLVER_INPUTS, SOLVER_OUTPUTS, IterativeSolverParams, \
    SolverStats, density_errors, total
from sphgraph.nodes.timestep import choose_dt
from sphgraph.nodes.types import Particles


@functools.lru_cache(maxsize=16)
def prototype_gradient_sums(spacing: float, support: float) -> tuple[float, float]:
    """(|sum_j gradW_ij . sum_j gradW'_ij|, sum_j gradW_ij . gradW'_ij) over a prototype particle's
    full neighbourhood: the cubic lattice of the spacing, within the kernel support."""
    dx = lattice_offsets(spacing, math.ceil(support / spacing))
    r = dx.norm(dim=-1)
    keep = (r > 0) & (r < support)
    dx, r = dx[keep], r[keep]
    g = dx * poly6_grad_scale(r, support).unsqueeze(-1)
    gs = dx * (spiky_grad_scale(r, support)
               * spiky_gradient_normalisation(spacing, support)).unsqueeze(-1)
    return float(g.sum(0) @ gs.sum(0)), float((g * gs).sum())


def pcisph_delta(p: Particles, dt: float) -> float:
    """The scaling factor delta of eq. 8 for this resolution and step."""
    sum_dot, dot_sum = prototype_gradient_sums(p.spacing, p.support)
    beta = dt * dt * p.mass * p.mass * 2.0 / (p.rest_density * p.rest_density)
    return -1.0 / (beta * (-sum_dot - dot_sum))


def predicted_density(p: Particles, nb, boundary, a_np, a_p, dt: float):
    """v* = v + dt (a_np + a_p), x* = x + dt v* (the integrator's update); the summation density
    at x* with the step's neighbour list."""
    x_star = p.x + dt * (p.v + dt * (a_np + a_p))
    return summation_density(p, nb, boundary, x=x_star)


class PcisphParams(IterativeSolverParams):
    eta: float = Field(0.01, gt=0, lt=1, description="density error tolerance: the iteration "
                       "stops when the MEAN over all particles of max(rho* - rho0, 0) / rho0 is "
                       "under eta (the max is computed and logged, not tested)")


# a node's declaration (type, ports, params): the shape every node shares, boilerplate by design
class PcisphSolver(Node):
    """PCISPH (Solenthaler & Pajarola 2009): pressure corrected iteratively until the predicted
    density error is under eta."""

    type_name = "solver.pcisph"
    description = "Predictive-corrective incompressible SPH: iterate pressure to a density error"
    inputs = SOLVER_INPUTS
    outputs = SOLVER_OUTPUTS
    Params = PcisphParams

    def setup(self, ctx):
        self.stats = SolverStats(ctx)

    def run(self, ctx, particles, neighbours, density, accel, boundary=None, dt_limit=None):
        params, p, nb = self.params, particles, neighbours
        rho0 = p.rest_density
        a_np = total(accel, p.x)
        dt = choose_dt(self.id, p, a_np, params, ctx.next_stop, limits=dt_limit)
        delta = pcisph_delta(p, dt.dt)
        pressure = torch.zeros_like(density)
        a_p = torch.zeros_like(p.x)
        rho_star = predicted_density(p, nb, boundary, a_np, a_p, dt.dt)
        scales = pressure_scales(p, nb, boundary)     # the same geometry in every pass
        k = 0
        while True:
            # the error is read (one host sync) only where it can stop the loop
            if k >= min(params.min_iterations, params.max_iterations):
                mean, mx = density_errors(rho_star, rho0)
                if k >= params.max_iterations or mean < params.eta:
                    break
            pressure = (pressure + delta * (rho_star - rho0)).clamp_min(0.0)
            a_p = pressure_acceleration(p, nb, boundary, density, pressure, accel=a_np,
                                        scales=scales)
            rho_star = predicted_density(p, nb, boundary, a_np, a_p, dt.dt)
            k += 1
        self.stats.write(p.time, k, mean, mx, dt.dt)
        return {"accel": a_np + a_p, "pressure": pressure, "dt": dt}
