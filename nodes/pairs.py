"""Per-pair geometry and reductions shared by every SPH sum over neighbours."""
from __future__ import annotations

import torch

from nodes.types import Boundary, Neighbours, Particles


def fluid_pairs(p: Particles, nb: Neighbours, x: torch.Tensor | None = None):
    """Offsets x_i - x_j (P, 3) and distances (P,) of the fluid-fluid pairs: the ones computed
    at search time, or recomputed at other positions ``x`` (PCISPH's predicted positions)."""
    if x is None:
        return nb.dx, nb.r
    dx = gather(x, nb.i) - gather(x, nb.j)
    return dx, dx.norm(dim=-1)


def boundary_pairs(p: Particles, b: Boundary, nb: Neighbours, x: torch.Tensor | None = None):
    """Offsets x_i - x_b (Q, 3) and distances (Q,) of the fluid-boundary pairs."""
    if x is None:
        return nb.bdx, nb.br
    dx = gather(x, nb.bi) - gather(b.x, nb.bj)
    return dx, dx.norm(dim=-1)


def gather(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """values[index] along the first axis (index_select: several times faster on the CPU than
    advanced indexing)."""
    return values.index_select(0, index)


def sum_to(index: torch.Tensor, values: torch.Tensor, n: int) -> torch.Tensor:
    """out[k] = sum of values[p] over pairs p with index[p] == k (deterministic on the CPU)."""
    out = torch.zeros((n,) + tuple(values.shape[1:]), dtype=values.dtype, device=values.device)
    return out.index_add_(0, index, values)
