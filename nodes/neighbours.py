"""Neighbour search node: fixed-radius pairs for the kernel support h, with a Verlet skin.

Backends (``nodes.search``): ``auto`` (the default: ``native`` on the CPU when it builds, else
``cell_list``; the two give the same pairs bit for bit, so the choice never changes a result),
``cell_list`` (counting sort by cell, scan of the 27 neighbouring cells, pure torch, every
device), ``native`` (the same idea in C++ / OpenMP, CPU only, compiled once at first use, 3x
faster than cell_list at 100k points; the walls are searched with ``radius_pairs`` against the
static samples; it also returns the pairs' row offsets and their geometry, dx and r, made in
its output pass, the values ``pair_geometry``'s native kernel gives: 1-2.5 % of a step,
docs/benchmarks.md),
``cluster`` (torch-cluster's radius search; on CUDA it is brute force and it truncates at
``max_neighbors``, which here is an error, never silent), ``brute``.

Verlet skin (``skin`` > 0, a fraction of h): the list is searched with radius h (1 + skin) and
kept for as many steps as it stays complete. It is rebuilt as soon as any particle has moved more
than half the skin, ``skin h / 2`` (less a rounding margin), since the last build: two particles
then closer than h now were closer than h + skin at the build, so every pair within h is in the
list (Verlet 1967; Allen & Tildesley, sec. 5.3). It is also rebuilt when the particle set changes
(count, ids, device) or the boundary does. Pair geometry (dx, r) is recomputed every step at the
current positions, so the pairs within h and their geometry are exactly those of a search every
step; the extra pairs (h <= r < h (1 + skin)) contribute exact zeros to every sum, because every
kernel here vanishes for r >= h (nodes/kernels.py). ``skin = 0`` searches every step.

The skin pays where a particle moves a small fraction of h per step, so a list lasts several
steps: WCSPH's acoustic steps, and the incompressible solvers' steps while the flow is slow (a
dam break's first 0.1 s from rest: DFSPH and PCISPH 1.05-1.3x slower without it). In a fast
flow their CFL steps move the fastest particle lambda d = 0.4 spacings = 0.2 h a step, four
times the rebuild distance of a 0.1 h skin: the list is rebuilt nearly every step and its extra
pairs (1.33x at 0.1 h) are paid in every iteration of the pressure solve (1.2-1.7x slower
steps). So the skin adapts (``adaptive``, on by default): at each search the node takes the
largest distance a particle moved per step under the last list (its displacement over its
steps; the positions of a search are kept even without the skin) and searches with the skin
only if ``MIN_STEPS`` steps of that motion fit in half the skin, else within h alone, for one
step (:func:`skin_to_use`). The choice follows the positions alone, so a run is as
deterministic as before. DFSPH's and WCSPH's results are the same bit for bit at any skin
(their sums gain exact zeros; a pair within an ulp of h, which the search at h leaves out and
a kernel may weigh by a rounding residue, is the one exception in principle: every shipped
WCSPH and DFSPH graph gave the same bits); PCISPH's are not (its predicted densities see the
extra pairs that come within h at the predicted positions).

The list is a value, ``nodes.types.NeighbourList`` (JAX-MD's ``NeighborList`` is the model),
carried from step to step as declared graph state: the node reads the last step's list on its
optional ``verlet`` input and returns this step's on its ``verlet`` output, wired as::

    "edges": [{"from": "state.verlet", "to": "neighbours.verlet"}, ...],
    "state": {"verlet": {"next": "neighbours.verlet"}}

(no ``init``: there is no list before the first step). Without that wiring the node searches
every step, and says so once (at the second step) when ``skin`` > 0.

References: L. Verlet, "Computer 'experiments' on classical fluids. I.", Phys. Rev. 159, 98
(1967); M. P. Allen and D. J. Tildesley, "Computer Simulation of Liquids", Oxford 1987,
sec. 5.3; S. Schoenholz and E. D. Cubuk, "JAX MD: a framework for differentiable physics",
NeurIPS 2020 (the neighbour list as a value with an update and an overflow flag).
"""
from __future__ import annotations

from typing import Literal

import torch
from pydantic import Field

from sphgraph.graph import Node, NodeParams, Port
from sphgraph.nodes.errors import NodeError
from sphgraph.nodes.pairs import native_on, pair_geometry
from sphgraph.nodes.rows import Rows
from sphgraph.nodes.search import NeighbourOverflowError, auto_backend, build_index, query_index, \
    radius_pairs
from sphgraph.nodes.search.native import NativeUnavailableError, SearchRows, radius_rows_native
from sphgraph.nodes.types import BOUNDARY, NEIGHBOUR_LIST, NEIGHBOURS, PARTICLES, Boundary, \
    NeighbourList, Neighbours, Particles


class NeighbourParams(NodeParams):
    backend: Literal["auto", "cell_list", "native", "cluster", "brute"] = Field(
        "auto", description="search algorithm; auto: native on the CPU when it builds (the "
        "same pairs as cell_list, faster), else cell_list")
    max_neighbors: int = Field(256, ge=1, le=100_000, description="capacity per particle of "
                               "the cluster backend (reaching it is an error)")
    skin: float = Field(0.1, ge=0.0, le=1.0, description="Verlet skin as a fraction of the "
                        "kernel support h: pairs are searched within h (1 + skin) and the list "
                        "is reused until some particle has moved skin h / 2 (exact); 0 = "
                        "search every step")
    adaptive: bool = Field(True, description="search within h alone while the flow outruns "
                           "the skin (two steps of the last list's motion per step do not fit "
                           "in half the skin), with the skin again once they do")


class NeighbourSearch(Node):
    type_name = "neighbours.search"
    description = "Exact fixed-radius neighbour pairs (fluid-fluid and fluid-boundary), " \
                  "Verlet skin"
    inputs = {"particles": Port(PARTICLES), "boundary": Port(BOUNDARY, optional=True),
              "verlet": Port(NEIGHBOUR_LIST, "the list of the last step (wire state.verlet); "
                             "none at the first step", optional=True)}
    outputs = {"neighbours": Port(NEIGHBOURS),
               "verlet": Port(NEIGHBOUR_LIST, "this step's list, for the next step: the next "
                              "value of a state without init")}
    Params = NeighbourParams

    def setup(self, ctx):
        self.backend = self._resolve(ctx, ctx.device)   # what "auto" means on this device

    def run(self, ctx, particles: Particles, boundary: Boundary | None = None,
            verlet: NeighbourList | None = None):
        if not hasattr(self, "backend"):
            self.setup(ctx)
        h = particles.support
        skin = self.params.skin * h
        use = skin
        moved = None
        if verlet is not None and skin > 0 and verlet.comparable(particles, boundary):
            moved = verlet.displacement(particles)
        found = None                                # the pairs' geometry, if the search made it
        if moved is not None and verlet.holds(particles, boundary, skin, moved):
            nl = verlet.reused()                    # every pair within h is still in it
        else:
            if verlet is None and skin > 0 and ctx.step == 1 and ctx.phase == "step":
                ctx.warn(self.id, "the Verlet list is not carried from step to step, so it is "
                         "searched every step: wire state.verlet -> this node's 'verlet' input "
                         f"and {{\"verlet\": {{\"next\": \"{self.id}.verlet\"}}}} under state")
            if moved is not None and self.params.adaptive:
                use = skin_to_use(skin, moved[0] / (verlet.age + 1))
            nl, found = self._search(particles, boundary, use, verlet, keep_x=skin > 0)
        nb = with_geometry(particles.x, boundary, nl.rows, nl.j, nl.wall_rows, nl.bj, h,
                           cutoff=h + nl.skin, found=found)
        return {"neighbours": nb, "verlet": nl}

    def _resolve(self, ctx, device: torch.device) -> str:
        """The backend to search with: the parameter, or for ``auto`` native on the CPU when
        it builds (compiling it now, once per machine, when it is not cached), else cell_list
        with a one-line warning saying why."""
        if self.params.backend != "auto":
            return self.params.backend
        backend, reason = auto_backend(device)
        if reason:
            ctx.warn(self.id, f"the native neighbour search is unavailable ({reason}); "
                     "searching with cell_list (the same pairs, slower)")
        return backend

    def _search(self, particles: Particles, boundary: Boundary | None, skin: float,
                last: NeighbourList | None, keep_x: bool):
        """A new list within h + skin, and the pairs' geometry (dx, r, wall dx, wall r) when
        the search made it on the way (the native backend), else None. ``keep_x``: keep the
        positions of the search (to tell at the next step how far the particles moved:
        whenever the node has a skin, even if this search has none)."""
        if self.backend == "native":
            return self._search_native(particles, boundary, skin, last, keep_x)
        return self._search_pairs(particles, boundary, skin, last, keep_x), None

    def _search_native(self, particles: Particles, boundary: Boundary | None, skin: float,
                       last: NeighbourList | None, keep_x: bool):
        """The native search: pairs, row offsets and geometry from one pass each for the fluid
        and the walls (the walls' sorted side kept by the extension between steps). With the
        native kernels off (``SPHGRAPH_NATIVE=0``, ``SPHGRAPH_COMPILE``) the geometry is left
        to ``pair_geometry``'s torch path, as every other pair quantity then is."""
        x, radius = particles.x, particles.support + skin
        geometry = native_on()
        try:
            own = radius_rows_native(x, None, radius, geometry=geometry)
            wall = None if boundary is None else radius_rows_native(x, boundary.x, radius,
                                                                     geometry=geometry)
        except NativeUnavailableError as e:
            raise NodeError(self.id, str(e), "backend") from None
        except ValueError as e:  # positions the search cannot bin (coordinates too large)
            raise NodeError(self.id, str(e)) from None
        if wall is None:
            none = torch.zeros(0, dtype=torch.int64, device=x.device)
            wall = SearchRows(none, none, torch.zeros(particles.n + 1, dtype=torch.int64,
                                                      device=x.device), *no_wall_geometry(x))
        nl = self._list(particles, boundary, skin, last, keep_x,
                        Rows.with_offsets(own.i, particles.n, own.offsets), own.j,
                        Rows.with_offsets(wall.i, particles.n, wall.offsets), wall.j, None)
        return nl, ((own.dx, own.r, wall.dx, wall.r) if geometry else None)

    def _search_pairs(self, particles: Particles, boundary: Boundary | None, skin: float,
                      last: NeighbourList | None, keep_x: bool) -> NeighbourList:
        """The other backends: the pairs alone; the wall index of ``last`` serves again for
        the same boundary and radius (cell_list)."""
        x, radius = particles.x, particles.support + skin
        params, backend = self.params, self.backend
        walls = None
        try:
            i, j = radius_pairs(x, None, radius, backend=backend,
                                max_neighbors=params.max_neighbors)
            if boundary is not None and backend == "cell_list":
                walls = self._wall_index(boundary, radius, last)
                bi, bj = query_index(walls, x)
            elif boundary is not None:
                bi, bj = radius_pairs(x, boundary.x, radius, backend=backend,
                                      max_neighbors=params.max_neighbors)
            else:
                bi = bj = torch.zeros(0, dtype=torch.int64, device=particles.device)
        except NeighbourOverflowError as e:
            raise NodeError(self.id, str(e), "max_neighbors") from None
        except (ImportError, NativeUnavailableError) as e:
            raise NodeError(self.id, str(e), "backend") from None
        except ValueError as e:  # positions the search cannot bin (coordinates too large)
            raise NodeError(self.id, str(e)) from None
        return self._list(particles, boundary, skin, last, keep_x, Rows(i, particles.n), j,
                          Rows(bi, particles.n), bj, walls)

    @staticmethod
    def _list(particles: Particles, boundary: Boundary | None, skin: float,
              last: NeighbourList | None, keep_x: bool, rows: Rows, j, wall_rows: Rows, bj,
              walls) -> NeighbourList:
        return NeighbourList(
            rows=rows, j=j, wall_rows=wall_rows, bj=bj,
            reference_x=particles.x.clone() if keep_x else None, ids=particles.ids,
            support=particles.support, skin=skin, boundary=boundary, walls=walls,
            builds=1 if last is None else last.builds + 1,
            reuses=0 if last is None else last.reuses)

    @staticmethod
    def _wall_index(boundary: Boundary, radius: float, last: NeighbourList | None):
        """The boundary's own index when its radius is the one searched, else the last list's
        (the walls never move) or one built now."""
        if boundary.support == radius:
            return boundary.index
        if last is not None and last.boundary is boundary and last.walls is not None \
                and last.walls.radius == radius:
            return last.walls
        return build_index(boundary.x, radius)


MIN_STEPS = 2   # the skin is used when this many steps of the flow's motion fit in half of
                # it (the rebuild distance): the list is then reused at least once, with a
                # margin for a flow that speeds up. A list with the skin costs (1 + skin)^3
                # the pairs in every pair pass of every step it serves, and an incompressible
                # solver makes many (docs/benchmarks.md: at 0.2 h a step a 0.1 h skin made
                # DFSPH and PCISPH steps 1.2-1.7x slower)


def skin_to_use(skin: float, motion: float) -> float:
    """The skin of the next search [m]: ``skin`` when ``MIN_STEPS`` steps of ``motion`` (the
    largest distance a particle moved in one step, the last list's mean over its steps) fit
    within ``skin / 2``, the distance at which a list is rebuilt; else 0 (a search within h,
    for one step)."""
    return skin if MIN_STEPS * motion <= 0.5 * skin else 0.0


def with_geometry(x: torch.Tensor, boundary: Boundary | None, rows: Rows, j, wall_rows: Rows, bj,
                  radius: float, cutoff: float | None = None, found=None) -> Neighbours:
    """Neighbours with the pair geometry at positions ``x``. ``rows``, ``wall_rows``: the
    sorted receiving indices of the fluid and wall pairs; ``radius``: the kernel support;
    ``cutoff`` (default ``radius``): the radius the pairs were searched with (a Verlet list);
    ``found``: (dx, r, wall dx, wall r) when the search made them at these positions (the
    values :func:`pair_geometry` gives, so it is not run again)."""
    if found is not None:
        dx, r, bdx, br = found
        if r.shape != rows.index.shape or br.shape != wall_rows.index.shape:
            raise ValueError(f"with_geometry: the geometry given is of {r.numel()} and "
                             f"{br.numel()} pairs, the rows of {rows.index.numel()} and "
                             f"{wall_rows.index.numel()}")
    else:
        dx, r = pair_geometry(x, rows.index, x, j)
        bdx, br = no_wall_geometry(x) if boundary is None else \
            pair_geometry(x, wall_rows.index, boundary.x, bj, boundary.axes)
    return Neighbours(rows=rows, j=j, wall_rows=wall_rows, bj=bj, radius=radius, dx=dx, r=r,
                      bdx=bdx, br=br, cutoff=radius if cutoff is None else cutoff, n=x.shape[0],
                      m=0 if boundary is None else boundary.x.shape[0])


def no_wall_geometry(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The geometry of no wall pairs: dx (0, 3) and r (0,)."""
    return (torch.zeros((0, 3), dtype=x.dtype, device=x.device),
            torch.zeros(0, dtype=x.dtype, device=x.device))
