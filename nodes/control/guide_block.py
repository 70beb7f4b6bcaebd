"""Fields over a box of a guide grid's cells: what guided matching computes where the fluid
is rather than over the whole grid (nodes/control/guide_grid.py, guide_solve.py)."""
from __future__ import annotations

from dataclasses import dataclass

import torch

Cells = tuple[int, int, int]


@dataclass(frozen=True)
class Block:
    """Fields (C, n0, n1, n2) over the cells ``start`` .. ``start`` + (n0, n1, n2) of a grid,
    zero at every other cell: what the guide computes where the fluid is, rather than over the
    whole grid."""

    values: torch.Tensor
    start: Cells = (0, 0, 0)

    @property
    def stop(self) -> Cells:
        return tuple(a + n for a, n in zip(self.start, self.values.shape[1:]))

    def whole(self, shape) -> torch.Tensor:
        """The fields over the whole grid of ``shape`` (C, nx, ny, nz)."""
        if tuple(self.values.shape[1:]) == tuple(shape):
            return self.values
        out = self.values.new_zeros((self.values.shape[0], *shape))
        (i, j, k), (a, b, c) = self.start, self.stop
        out[:, i:a, j:b, k:c] = self.values
        return out

    @staticmethod
    def crop(f: torch.Tensor, start: Cells, stop: Cells) -> "Block":
        """The block of whole-grid fields f (C, nx, ny, nz) over start .. stop."""
        (i, j, k), (a, b, c) = start, stop
        return Block(f[:, i:a, j:b, k:c].contiguous(), tuple(start))


def hull(*boxes: tuple[Cells, Cells]) -> tuple[Cells, Cells]:
    """The smallest (start, stop) holding every (start, stop) given (empty ones skipped)."""
    kept = [b for b in boxes if all(s < e for s, e in zip(*b))] or boxes[:1]
    return (tuple(min(b[0][a] for b in kept) for a in range(3)),
            tuple(max(b[1][a] for b in kept) for a in range(3)))
