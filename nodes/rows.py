"""A pair index sorted by its receiving particle, as a value: the rows of a sparse matrix.

The neighbour search returns its pairs sorted by the receiving particle ``i``, so the pairs of
particle k are one contiguous run, ``[offsets[k], offsets[k + 1])`` (compressed sparse rows).
:class:`Rows` carries the index with its row count and computes, once per index and only when
asked, the run offsets and the row blocks of the blocked pair passes (``nodes.pairs``); it
travels inside ``Neighbours``, so a Verlet list kept for several steps computes them once.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import torch

BLOCK_PAIRS = 1 << 15   # CPU: pairs per block, so that a block's per-pair temporaries stay in
                        # the L2 cache (measured: 1.5x faster than one pass at 59k particles)
BLOCK_PAIRS_GPU = 1 << 22   # GPU: few large blocks (kernel launches), temporaries bounded


@dataclass(frozen=True, eq=False)
class Rows:
    """``index`` (P,) int64, sorted non-decreasing, values in [0, n); never changed in place.

    ``offsets`` and ``blocks`` are functions of the index alone, computed on first use and kept
    with it (the value is immutable, so they never go stale)."""

    index: torch.Tensor
    n: int

    def __post_init__(self):
        if self.index.dim() != 1 or self.index.dtype != torch.int64:
            raise ValueError(f"Rows: the index must be 1-D int64, got {self.index.dtype} of "
                             f"shape {tuple(self.index.shape)}")

    @classmethod
    def with_offsets(cls, index: torch.Tensor, n: int, offsets: torch.Tensor) -> "Rows":
        """Rows whose offsets are already known (the native search makes them as it writes the
        pairs): the same value as computing them, without the pass over the index."""
        if offsets.shape != (n + 1,) or offsets.dtype != torch.int64 \
                or offsets.device != index.device:
            raise ValueError(f"Rows: offsets must be ({n + 1},) int64 on {index.device}, got "
                             f"{offsets.dtype} of shape {tuple(offsets.shape)} on "
                             f"{offsets.device}")
        if offsets.device.type == "cpu" and int(offsets[-1]) != index.numel():
            raise ValueError(f"Rows: offsets end at {int(offsets[-1])}, the index holds "
                             f"{index.numel()} pairs")
        rows = cls(index, n)
        rows.__dict__["offsets"] = offsets      # what the cached property would compute
        return rows

    @cached_property
    def offsets(self) -> torch.Tensor:
        """(n + 1,) start of each row's run; ``offsets[n]`` is P. On the CPU one native pass
        over the index (nodes.native_pairs.row_offsets), else a binary search per row."""
        from sphgraph.nodes import native_pairs     # the native kernels need nothing of Rows
        out = native_pairs.row_offsets(self.index, self.n)
        if out is not None:
            return out
        bounds = torch.arange(self.n + 1, dtype=self.index.dtype, device=self.index.device)
        return torch.searchsorted(self.index, bounds)

    @cached_property
    def blocks(self) -> list[tuple[int, int, int, int, torch.Tensor]]:
        """Blocks of consecutive rows ``(k0, k1, p0, p1, offsets)`` covering rows [0, n) with
        about BLOCK_PAIRS pairs each: rows k0..k1-1 receive exactly the pairs p0..p1-1, and
        ``offsets`` (k1 - k0 + 1,) are their run offsets within the block (one host sync)."""
        off = self.offsets
        total = self.index.numel()
        size = BLOCK_PAIRS if self.index.device.type == "cpu" else BLOCK_PAIRS_GPU
        starts = torch.arange(0, total, size, dtype=off.dtype, device=off.device)
        rows = torch.searchsorted(off, starts, right=True) - 1        # row holding that pair
        ks = sorted(set([0, self.n] + rows.clamp(0, self.n).tolist()))
        ps = off[torch.tensor(ks, device=off.device)].tolist()
        return [(k0, k1, p0, p1, off[k0:k1 + 1] - p0)
                for k0, k1, p0, p1 in zip(ks[:-1], ks[1:], ps[:-1], ps[1:])]
