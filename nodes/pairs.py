"""Per-pair geometry and reductions shared by every SPH sum over neighbours."""
from __future__ import annotations

import torch

from nodes.types import Boundary, Neighbours, Particles


def fluid_pairs(p: Particles, nb: Neighbours) -> tuple[torch.Tensor, torch.Tensor]:
    """Offsets x_i - x_j (P, 3) and distances (P,) of the fluid-fluid pairs."""
    dx = p.x[nb.i] - p.x[nb.j]
    return dx, dx.norm(dim=-1)


def boundary_pairs(p: Particles, b: Boundary, nb: Neighbours) -> tuple[torch.Tensor, torch.Tensor]:
    """Offsets x_i - x_b (Q, 3) and distances (Q,) of the fluid-boundary pairs."""
    dx = p.x[nb.bi] - b.x[nb.bj]
    return dx, dx.norm(dim=-1)


def sum_to(index: torch.Tensor, values: torch.Tensor, n: int) -> torch.Tensor:
    """out[k] = sum of values[p] over pairs p with index[p] == k (deterministic on the CPU)."""
    out = torch.zeros((n,) + tuple(values.shape[1:]), dtype=values.dtype, device=values.device)
    return out.index_add_(0, index, values)
