"""Density by summation (Mueller et al. 2003, eq. 3), with the boundary contribution of
Akinci et al. (2012, eq. 6):

    rho_i = m W(0) + sum_j m W(x_i - x_j) + sum_b psi_b W(x_i - x_b)

One pass over the pairs in cache-sized blocks of rows (``nodes.pairs.blocked_sum``).
"""
from __future__ import annotations

import torch

from sphgraph.graph import Node, NodeParams, Port
from sphgraph.nodes import triton_pairs
from sphgraph.nodes.kernels import poly6_coefficient, poly6_zero
from sphgraph.nodes.pairs import PairBody, blocked_sum, boundary_pairs, fluid_pairs
from sphgraph.nodes.types import BOUNDARY, NEIGHBOURS, PARTICLES, SCALAR_FIELD, Boundary, \
    Neighbours, Particles


def _poly6_body(r: torch.Tensor, h: float, c: float) -> torch.Tensor:
    """c (h^2 - r^2)^3 for r < h, else 0, over one block of pairs (c = m 315 / (64 pi h^9):
    m W_poly6)."""
    d = (h * h - r * r).clamp_min(0.0)
    return d * d * d * c


def _wall_poly6_body(r: torch.Tensor, bj: torch.Tensor, psi: torch.Tensor, h: float,
                     c: float) -> torch.Tensor:
    d = (h * h - r * r).clamp_min(0.0)
    return d * d * d * psi.index_select(0, bj) * c


POLY6 = PairBody(_poly6_body, native="poly6")
WALL_POLY6 = PairBody(_wall_poly6_body, native="wall_poly6")

def summation_density(p: Particles, nb: Neighbours, boundary: Boundary | None,
                      x: torch.Tensor | None = None) -> torch.Tensor:
    """rho (N,) at positions ``x`` (default: the particles' own; PCISPH passes predicted ones)."""
    h = p.support
    c = poly6_coefficient(h)
    _, r = fluid_pairs(p, nb, x)
    triton = triton_pairs.enabled(r.device)       # opt-in (SPHGRAPH_TRITON): nodes/triton_pairs
    if triton:
        rho = triton_pairs.poly6_row_sums(nb.rows.offsets, r, h, p.mass * c)
    else:
        rho = blocked_sum(nb.rows, p.n, POLY6, (r,), (h, p.mass * c), None)
    rho = rho + p.mass * poly6_zero(h)
    if boundary is not None and nb.bi.numel():
        _, rb = boundary_pairs(p, boundary, nb, x)
        if triton:
            rho = rho + triton_pairs.wall_poly6_row_sums(nb.wall_rows.offsets, rb, nb.bj,
                                                         boundary.psi, h, c)
        else:
            rho = rho + blocked_sum(nb.wall_rows, p.n, WALL_POLY6, (rb, nb.bj),
                                    (boundary.psi, h, c), None)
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
