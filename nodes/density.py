"""Density by summation (Mueller et al. 2003, eq. 3), with the boundary contribution of
Akinci et al. (2012, eq. 6):

    rho_i = m W(0) + sum_j m W(x_i - x_j) + sum_b psi_b W(x_i - x_b)
"""
from __future__ import annotations

import torch

from graph import Node, NodeParams, Port
from nodes.kernels import poly6, poly6_zero
from nodes.pairs import sum_to
from nodes.types import BOUNDARY, NEIGHBOURS, PARTICLES, SCALAR_FIELD, Boundary, Neighbours, \
    Particles


def summation_density(p: Particles, nb: Neighbours, boundary: Boundary | None,
                      x: torch.Tensor | None = None) -> torch.Tensor:
    """rho (N,) at positions ``x`` (default: the particles' own; PCISPH passes predicted ones)."""
    x = p.x if x is None else x
    h = p.support
    r2 = ((x[nb.i] - x[nb.j]) ** 2).sum(-1)
    rho = sum_to(nb.i, p.mass * poly6(r2, h), p.n) + p.mass * poly6_zero(h)
    if boundary is not None and nb.bi.numel():
        rb2 = ((x[nb.bi] - boundary.x[nb.bj]) ** 2).sum(-1)
        rho = rho + sum_to(nb.bi, boundary.psi[nb.bj] * poly6(rb2, h), p.n)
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
