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
kernel (spiky): the density change that a pressure change causes goes through both. For a full
lattice sum_j gradW_ij = 0, so delta = 1 / (beta sum_j gradW_ij . gradW'_ij).

The walls are handled exactly as in WCSPH: Akinci psi contributions to the density and to the
pressure force, plus the Adami wall pressure extrapolated with a_np (``accel=``).
The step has no acoustic limit: dt is the CFL condition on the spacing with the force limit.
"""
from __future__ import annotations

import math

import torch
from pydantic import Field

from graph import Node
from nodes.density import summation_density
from nodes.forces import pressure_acceleration
from nodes.kernels import spiky_grad_scale
from nodes.solvers import SOLVER_INPUTS, SOLVER_OUTPUTS, SolverStats, density_errors, total
from nodes.timestep import TimeStepParams, choose_dt
from nodes.types import Particles


def poly6_grad_scale(r: torch.Tensor, h: float) -> torch.Tensor:
    """s(r) with grad W_poly6(dx) = s(|dx|) dx (Mueller et al. 2003, gradient of eq. 20):
    grad W = -945 / (32 pi h^9) (h^2 - r^2)^2 dx."""
    c = -945.0 / (32.0 * math.pi * h ** 9)
    d = (h * h - r * r).clamp_min(0.0)
    return c * d * d


def prototype_gradient_sums(spacing: float, support: float) -> tuple[float, float]:
    """(|sum_j gradW_ij . sum_j gradW'_ij|, sum_j gradW_ij . gradW'_ij) over a prototype particle's
    full neighbourhood: the cubic lattice of the spacing, within the kernel support."""
    k = math.ceil(support / spacing)
    ax = torch.arange(-k, k + 1, dtype=torch.float64) * spacing
    dx = torch.stack(torch.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)
    r = dx.norm(dim=-1)
    keep = (r > 0) & (r < support)
    dx, r = dx[keep], r[keep]
    g = dx * poly6_grad_scale(r, support).unsqueeze(-1)
    gs = dx * spiky_grad_scale(r, support).unsqueeze(-1)
    return float(g.sum(0) @ gs.sum(0)), float((g * gs).sum())


def pcisph_delta(p: Particles, dt: float) -> float:
    """The scaling factor delta of eq. 8 for this resolution and step."""
    sum_dot, dot_sum = prototype_gradient_sums(p.spacing, p.support)
    beta = dt * dt * p.mass * p.mass * 2.0 / (p.rest_density * p.rest_density)
    return -1.0 / (beta * (-sum_dot - dot_sum))


class PcisphParams(TimeStepParams):
    cfl: float = Field(0.4, gt=0, le=1.0, description="CFL factor lambda in dt <= lambda d / max|v| "
                       "(no acoustic limit)")
    max_dt: float = Field(2e-3, gt=0, description="largest step [s]")
    eta: float = Field(0.01, gt=0, lt=1, description="density error tolerance: the iteration "
                       "stops when the MEAN over all particles of max(rho* - rho0, 0) / rho0 is "
                       "under eta (the max is computed and logged, not tested)")
    min_iterations: int = Field(3, ge=1, le=1000, description="iterations at least")
    max_iterations: int = Field(50, ge=1, le=1000, description="iterations at most (the step "
                                "goes on with the error reached, logged on /solver/stats)")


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

    def run(self, ctx, particles, neighbours, density, accel, boundary=None):
        q, p, nb = self.params, particles, neighbours
        if q.min_iterations > q.max_iterations:
            raise ValueError(f"{self.id}: min_iterations > max_iterations")
        rho0 = p.rest_density
        a_np = total(accel, p.x)
        dt = choose_dt(self.id, p, a_np, q, ctx.next_stop)
        delta = pcisph_delta(p, dt.dt)
        pressure = torch.zeros_like(density)
        a_p = torch.zeros_like(p.x)
        k, mean, mx = 0, math.inf, math.inf
        while k < q.max_iterations:
            v_star = p.v + dt.dt * (a_np + a_p)
            x_star = p.x + dt.dt * v_star
            rho_star = summation_density(p, nb, boundary, x=x_star)
            mean, mx = density_errors(rho_star, rho0)
            if k >= q.min_iterations and mean < q.eta:
                break
            pressure = (pressure + delta * (rho_star - rho0)).clamp_min(0.0)
            a_p = pressure_acceleration(p, nb, boundary, density, pressure, accel=a_np)
            k += 1
        self.stats.write(p.time, k, mean, mx, dt.dt)
        return {"accel": a_np + a_p, "pressure": pressure, "dt": dt}
