"""The match points' region on the guide grid (docs/control.md, "Guided matching"): the grid
over their spheres (:func:`region_grid`, which the preview records on) and the weights W and
S with which the correction acts in it (:func:`region_weights`)."""
from __future__ import annotations

import math

import torch

from sphgraph.nodes.control.guide_grid import TRUNCATE, GuideGrid, native_kernels


def region_grid(x: torch.Tensor, radius: torch.Tensor, cell: float, sigma: float,
                walls=None) -> GuideGrid:
    """The grid over the match points' spheres, padded by the Gaussian's reach (3 sigma) and a
    cell, and cut at the tank's walls when they are known."""
    lo = (x.double() - radius.double().unsqueeze(-1)).min(0).values - (TRUNCATE * sigma + cell)
    hi = (x.double() + radius.double().unsqueeze(-1)).max(0).values + (TRUNCATE * sigma + cell)
    if walls is not None:
        lo = torch.maximum(lo, torch.tensor(walls[0], dtype=torch.float64))
        hi = torch.minimum(hi, torch.tensor(walls[1], dtype=torch.float64))
    shape = tuple(max(2, int(math.ceil(float(b - a) / cell - 1e-9))) for a, b in zip(lo, hi))
    return GuideGrid(tuple(float(a) for a in lo), cell, shape, sigma,
                     None if walls is None else (tuple(map(float, walls[0])),
                                                 tuple(map(float, walls[1]))))


def region_weights(grid: GuideGrid, x: torch.Tensor, radius: torch.Tensor,
                   weight: torch.Tensor) -> torch.Tensor:
    """(2, nx, ny, nz): W, the largest weight m_i of the match points whose sphere holds the
    cell centre, and S, the same with every weight 1 (where control may act at all). Both fall
    smoothly to 0 over the last min(cell, R_i / 2) of each sphere's radius (smoothstep), so the
    correction has no step at the region's edge. On the CPU by the native kernel (one pass
    over each point's box of cells: 0.2 s -> about 10 ms for the obstacle's 262 000 cells and
    hundreds of overlapping points), else :func:`region_weights_torch`."""
    ext = native_kernels() if x.device.type == "cpu" else None
    if ext is None:
        return region_weights_torch(grid, x, radius, weight)
    return ext.region_weights(x.float().contiguous(), radius.float().contiguous(),
                              weight.float().contiguous(), list(grid.lo), float(grid.cell),
                              list(grid.shape))


def region_weights_torch(grid: GuideGrid, x: torch.Tensor, radius: torch.Tensor,
                         weight: torch.Tensor) -> torch.Tensor:
    """:func:`region_weights` by a radius search (any device; the native kernel's
    reference)."""
    from sphgraph.nodes.control.sampling import point_pairs
    c = grid.centres(x.device)
    pp = point_pairs(x, radius, radius, c)              # (point k, cell p) within R_k
    out = torch.zeros((2, grid.cells), dtype=torch.float64, device=x.device)
    if pp.k.numel():
        r = pp.r.norm(dim=-1)
        rk = radius.double()[pp.k]
        band = torch.clamp(rk * 0.5, max=grid.cell)
        b = ((rk - r) / band).clamp(0.0, 1.0)
        b = b * b * (3.0 - 2.0 * b)
        out[0].scatter_reduce_(0, pp.p, b * weight.double()[pp.k], reduce="amax")
        out[1].scatter_reduce_(0, pp.p, b * (weight.double()[pp.k] > 0), reduce="amax")
    return out.reshape(2, *grid.shape).float()
