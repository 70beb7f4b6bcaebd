"""Accelerations from the SPH momentum equation, one function and one node per term.

* pressure, symmetric form (Monaghan 1992, eq. 3.3) with the spiky gradient (Mueller 2003, eq. 21):
      a_i = - sum_j m (p_i / rho_i^2 + p_j / rho_j^2) grad W_ij
            - sum_b psi_b p_i / rho_i^2 grad W_ib          (boundary samples, Akinci et al.
                                                             2012, eq. 9)
  The wall term keeps Akinci's factor 1: full pressure mirroring (factor 2) is not the gradient
  of the density's energy and made a resting column gain energy until it boiled.
* viscosity, Laplacian form (Mueller 2003, eq. 14):
      a_i = mu / rho_i sum_j m (v_j - v_i) / rho_j lap W_ij
* artificial viscosity in kinematic form (Monaghan 2005, eq. 6.9 with d = 3):
      a_i = 2 (d + 2) nu sum_j m / rho_j (v_ij . x_ij) / (|x_ij|^2 + 0.01 h^2) grad W_ij
* gravity: a_i = g
"""
from __future__ import annotations

import torch
from pydantic import Field

from graph import Node, NodeParams, Port
from nodes.kernels import poly6, spiky_grad_scale, viscosity_laplacian
from nodes.pairs import boundary_pairs, fluid_pairs, gather, sum_to
from nodes.types import BOUNDARY, NEIGHBOURS, PARTICLES, SCALAR_FIELD, VECTOR_FIELD, Boundary, \
    Neighbours, Particles

Vec3 = tuple[float, float, float]


def wall_pressure(p: Particles, nb: Neighbours, boundary: Boundary, pressure: torch.Tensor,
                  rho: torch.Tensor, accel: torch.Tensor) -> torch.Tensor:
    """Pressure of each wall sample, extrapolated from the fluid around it (Adami, Hu & Adams
    2012, eq. 27): p_b = (sum_f p_f W_bf + sum_f rho_f (a_f . (x_b - x_f)) W_bf) / sum_f W_bf,
    with a_f the fluid's non-pressure acceleration (gravity, for a fluid at rest)."""
    m = boundary.x.shape[0]
    w = poly6(nb.br * nb.br, p.support)
    head = (gather(accel, nb.bi) * (-nb.bdx)).sum(-1) * gather(rho, nb.bi)
    num = sum_to(nb.bj, (gather(pressure, nb.bi) + head) * w, m)
    den = sum_to(nb.bj, w, m)
    return (num / den.clamp_min(1e-30)).clamp_min(0.0)


def pressure_acceleration(p: Particles, nb: Neighbours, boundary: Boundary | None,
                          rho: torch.Tensor, pressure: torch.Tensor,
                          x: torch.Tensor | None = None,
                          accel: torch.Tensor | None = None) -> torch.Tensor:
    h = p.support
    dpi = pressure / (rho * rho)
    dx, r = fluid_pairs(p, nb, x)
    coef = -p.mass * (gather(dpi, nb.i) + gather(dpi, nb.j)) * spiky_grad_scale(r, h)
    a = sum_to(nb.i, dx * coef.unsqueeze(-1), p.n)
    if boundary is not None and nb.bi.numel():
        dxb, rb = boundary_pairs(p, boundary, nb, x)
        dpb = gather(dpi, nb.bi)
        if accel is not None:
            pb = wall_pressure(p, nb, boundary, pressure, rho, accel)
            dpb = dpb + gather(pb, nb.bj) / (p.rest_density * p.rest_density)
        cb = -gather(boundary.psi, nb.bj) * dpb * spiky_grad_scale(rb, h)
        a = a + sum_to(nb.bi, dxb * cb.unsqueeze(-1), p.n)
    return a


def laplacian_viscosity(p: Particles, nb: Neighbours, rho: torch.Tensor, mu: float) -> torch.Tensor:
    _, r = fluid_pairs(p, nb)
    w = p.mass / gather(rho, nb.j) * viscosity_laplacian(r, p.support)
    dv = gather(p.v, nb.j) - gather(p.v, nb.i)
    a = sum_to(nb.i, w.unsqueeze(-1) * dv, p.n)
    return a * (mu / rho).unsqueeze(-1)


def artificial_viscosity(p: Particles, nb: Neighbours, boundary: Boundary | None,
                         rho: torch.Tensor, nu: float, nu_boundary: float) -> torch.Tensor:
    h = p.support
    dx, r = fluid_pairs(p, nb)
    vdotx = ((gather(p.v, nb.i) - gather(p.v, nb.j)) * dx).sum(-1)
    coef = (10.0 * nu * p.mass) / gather(rho, nb.j) * vdotx / (r * r + 0.01 * h * h)
    a = sum_to(nb.i, dx * (coef * spiky_grad_scale(r, h)).unsqueeze(-1), p.n)
    if boundary is not None and nu_boundary > 0 and nb.bi.numel():
        dxb, rb = boundary_pairs(p, boundary, nb)
        vdotxb = (gather(p.v, nb.bi) * dxb).sum(-1)
        cb = (10.0 * nu_boundary / p.rest_density) * gather(boundary.psi, nb.bj) * vdotxb / (
            rb * rb + 0.01 * h * h)
        a = a + sum_to(nb.bi, dxb * (cb * spiky_grad_scale(rb, h)).unsqueeze(-1), p.n)
    return a


class PressureForce(Node):
    type_name = "force.pressure"
    description = "Pressure acceleration, symmetric spiky-gradient form, Akinci boundary term"
    inputs = {"particles": Port(PARTICLES), "neighbours": Port(NEIGHBOURS),
              "density": Port(SCALAR_FIELD), "pressure": Port(SCALAR_FIELD),
              "boundary": Port(BOUNDARY, optional=True)}
    outputs = {"accel": Port(VECTOR_FIELD, "[m/s^2]")}

    def run(self, ctx, particles, neighbours, density, pressure, boundary=None):
        return {"accel": pressure_acceleration(particles, neighbours, boundary, density, pressure)}


class LaplacianViscosityParams(NodeParams):
    mu: float = Field(0.05, ge=0, le=1e4, description="dynamic viscosity [Pa s]")


class LaplacianViscosity(Node):
    type_name = "force.viscosity_laplacian"
    description = "Viscosity with the Laplacian of the viscosity kernel (Mueller 2003, eq. 14)"
    inputs = {"particles": Port(PARTICLES), "neighbours": Port(NEIGHBOURS),
              "density": Port(SCALAR_FIELD)}
    outputs = {"accel": Port(VECTOR_FIELD)}
    Params = LaplacianViscosityParams

    def run(self, ctx, particles, neighbours, density):
        return {"accel": laplacian_viscosity(particles, neighbours, density, self.params.mu)}


class ArtificialViscosityParams(NodeParams):
    nu: float = Field(1e-4, ge=0, le=10, description="kinematic viscosity [m^2/s] "
                      "(water is 1e-6; SPH needs more for stability at coarse spacing)")
    boundary_nu: float = Field(0.0, ge=0, le=10, description="kinematic viscosity against the "
                               "walls [m^2/s]; 0 = free slip")


class ArtificialViscosity(Node):
    type_name = "force.viscosity_artificial"
    description = "Artificial viscosity in kinematic form (Monaghan 2005, eq. 6.9)"
    inputs = {"particles": Port(PARTICLES), "neighbours": Port(NEIGHBOURS),
              "density": Port(SCALAR_FIELD), "boundary": Port(BOUNDARY, optional=True)}
    outputs = {"accel": Port(VECTOR_FIELD)}
    Params = ArtificialViscosityParams

    def run(self, ctx, particles, neighbours, density, boundary=None):
        q = self.params
        return {"accel": artificial_viscosity(particles, neighbours, boundary, density, q.nu,
                                              q.boundary_nu)}


class GravityParams(NodeParams):
    g: Vec3 = Field((0.0, -9.81, 0.0), description="gravitational acceleration [m/s^2]")


class Gravity(Node):
    type_name = "force.gravity"
    description = "Uniform gravity"
    inputs = {"particles": Port(PARTICLES)}
    outputs = {"accel": Port(VECTOR_FIELD)}
    Params = GravityParams

    def run(self, ctx, particles):
        g = torch.tensor(self.params.g, dtype=particles.x.dtype, device=particles.device)
        return {"accel": g.expand(particles.n, 3)}
