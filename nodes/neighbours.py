"""Neighbour search node: exact fixed-radius pairs within the kernel support.

Backends (``nodes.search``): ``cell_list`` (default on every device: counting sort by cell, scan
of the 27 neighbouring cells), ``cluster`` (torch-cluster's radius search; on CUDA it is brute
force and it truncates at ``max_neighbors``, which here is an error, never silent), ``brute``.
"""
from __future__ import annotations

from typing import Literal

import torch
from pydantic import Field

from graph import Node, NodeParams, Port
from nodes.errors import NodeError
from nodes.pairs import gather
from nodes.search import NeighbourOverflowError, query_index, radius_pairs
from nodes.types import BOUNDARY, NEIGHBOURS, PARTICLES, Boundary, Neighbours, Particles


class NeighbourParams(NodeParams):
    backend: Literal["cell_list", "cluster", "brute"] = Field(
        "cell_list", description="search algorithm")
    max_neighbors: int = Field(256, ge=1, le=100_000, description="capacity per particle of "
                               "the cluster backend (reaching it is an error)")


class NeighbourSearch(Node):
    type_name = "neighbours.search"
    description = "Exact fixed-radius neighbour pairs (fluid-fluid and fluid-boundary)"
    inputs = {"particles": Port(PARTICLES), "boundary": Port(BOUNDARY, optional=True)}
    outputs = {"neighbours": Port(NEIGHBOURS)}
    Params = NeighbourParams

    def run(self, ctx, particles: Particles, boundary: Boundary | None = None):
        q, h = self.params, particles.support
        try:
            i, j = radius_pairs(particles.x, None, h, backend=q.backend,
                                max_neighbors=q.max_neighbors)
            if boundary is not None and q.backend == "cell_list" and boundary.index is not None \
                    and boundary.index.radius == h:
                bi, bj = query_index(boundary.index, particles.x)
            elif boundary is not None:
                bi, bj = radius_pairs(particles.x, boundary.x, h, backend=q.backend,
                                      max_neighbors=q.max_neighbors)
            else:
                bi = bj = torch.zeros(0, dtype=torch.int64, device=particles.device)
        except NeighbourOverflowError as e:
            raise NodeError(self.id, str(e), "max_neighbors") from None
        except ImportError as e:
            raise NodeError(self.id, str(e), "backend") from None
        return {"neighbours": with_geometry(particles.x, boundary, i, j, bi, bj, h)}


def with_geometry(x: torch.Tensor, boundary: Boundary | None, i, j, bi, bj,
                  radius: float) -> Neighbours:
    dx = gather(x, i) - gather(x, j)
    if boundary is not None:
        bdx = gather(x, bi) - gather(boundary.x, bj)
    else:
        bdx = torch.zeros((0, 3), dtype=x.dtype, device=x.device)
    return Neighbours(i=i, j=j, bi=bi, bj=bj, radius=radius, dx=dx, r=dx.norm(dim=-1),
                      bdx=bdx, br=bdx.norm(dim=-1))
