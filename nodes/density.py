"""Density by summation (Mueller et al. 2003, eq. 3), with the boundary contribution of
Akinci et al. (2012, eq. 6):

    rho_i = m W(0) + sum_j m W(x_i - x_j) + sum_b psi_b W(x_i - x_b)
"""
from __future__ import annotations

import torch

from graph import Node, NodeParams, Port
from nodes.kernels import poly6, poly6_zero
from nodes.pairs import boundary_pairs, fluid_pairs, gather, sum_to
from nodes.types import BOUNDARY, NEIGHBOURS, PARTICLES, SCALAR_FIELD, Boundary, Neighbours, \
    Particles


def summation_density(p: Particles, nb: Neighbours, boundary: Boundary | None,
                      x: torch.Tensor | None = None) -> torch.Tensor:
    """rho (N,) at positions ``x`` (default: the particles' own; PCISPH passes predicted ones)."""
    h = p.support
    _, r = fluid_pairs(p, nb, x)
    rho = sum_to(nb.i, p.mass * poly6(r * r, h), p.n) + p.mass * poly6_zero(h)
    if boundary is not None and nb.bi.numel():
        _, rb = boundary_pairs(p, boundary, nb, x)
        rho = rho + sum_to(nb.bi, gather(boundary.psi, nb.bj) * poly6(rb * rb, h), p.n)
    return rho


class DensitySummation(Node):
    type_name = "density.summation"
    description = "Density by poly6 summation over neighbours and boundary samples"
    inputs = {
        "particles": Port(PARTICLES),
        "neighbours": Port(NEIGHBOURS),
        "boundary": Port(BOUNDARY, "boundary samples that add to the density", optional=True),
    }
    outputs = {"density": Port(SCALAR_FIELD, "rho_i [kg/m^3]")}
    Params = NodeParams

    def run(self, ctx, particles, neighbours, boundary=None):
        return {"density": summation_density(particles, neighbours, boundary)}
