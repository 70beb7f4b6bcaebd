"""Spatial ordering of particles: a permutation that sorts them along a Z-order (Morton) curve
of cells, so that particles close in space are close in memory.

``zorder_permutation(x, cell)`` gives the permutation; ``reorder(particles, perm)`` applies it
to a ``Particles`` state (positions, velocities and the persistent ``ids`` together). Outputs
that must not depend on the memory order use the ids: the particle output writes every frame
in id order (nodes/outputs.py).

Measured on the 2-core CPU (docs/performance.md): at 7k and 59k particles the per-particle
arrays fit in the cache, and a fully shuffled order cost no more per step than the emitter's
lattice order, so no scene reorders by default.
"""
from __future__ import annotations

from dataclasses import replace

import torch

__all__ = ["zorder_permutation", "reorder"]


def _spread(v: torch.Tensor) -> torch.Tensor:
    """The low 21 bits of v (int64) spread to every third bit."""
    v = v & 0x1FFFFF
    v = (v | (v << 32)) & 0x1F00000000FFFF
    v = (v | (v << 16)) & 0x1F0000FF0000FF
    v = (v | (v << 8)) & 0x100F00F00F00F00F
    v = (v | (v << 4)) & 0x10C30C30C30C30C3
    v = (v | (v << 2)) & 0x1249249249249249
    return v


def zorder_permutation(x: torch.Tensor, cell: float) -> torch.Tensor:
    """int64 permutation sorting the points ``x`` (N, 3) by the Morton code of their cells of
    size ``cell`` (relative to the points' minimum; 2^21 cells per axis at most, coarser cells
    beyond). Stable: points of one cell keep their order."""
    if x.shape[0] == 0:
        return torch.zeros(0, dtype=torch.int64, device=x.device)
    lo = x.min(0).values
    c = ((x - lo) / cell).floor().to(torch.int64)
    top = int(c.max())
    if top >= 1 << 21:
        c = c >> (top.bit_length() - 21)
    code = _spread(c[:, 0]) | (_spread(c[:, 1]) << 1) | (_spread(c[:, 2]) << 2)
    return torch.sort(code, stable=True).indices


def reorder(particles, perm: torch.Tensor):
    """``particles`` with every per-particle array permuted by ``perm`` (ids included)."""
    return replace(particles, x=particles.x.index_select(0, perm).contiguous(),
                   v=particles.v.index_select(0, perm).contiguous(),
                   ids=particles.ids.index_select(0, perm))
