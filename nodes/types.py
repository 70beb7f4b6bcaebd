"""The values that flow along edges, and their port type names.

Modelled on warp.sim: static set-up (a tank's boundary samples) is separate from the
time-varying fluid state, which is replaced, never mutated, from one step to the next.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import cached_property
from typing import Any

import torch

from sphgraph.nodes.rows import Rows
from sphgraph.nodes.state_ops import maxima

# Port type names (graph/ compares them as plain strings)
PARTICLES = "Particles"
BOUNDARY = "Boundary"
NEIGHBOURS = "Neighbours"
SCALAR_FIELD = "ScalarField"   # one float per fluid particle, shape (N,)
VECTOR_FIELD = "VectorField"   # one 3-vector per fluid particle, shape (N, 3)
FLOAT = "Float"
TIME_STEP = "TimeStep"
NEIGHBOUR_LIST = "NeighbourList"

Vec3 = tuple[float, float, float]   # a 3-vector parameter of a node (a corner, a velocity)


@dataclass(frozen=True)
class Particles:
    """Fluid particles at one instant.

    ``support`` is the kernel support radius h (kernels vanish beyond it); ``spacing`` the
    initial inter-particle distance that sets the resolution; ``mass`` the mass of every particle.
    ``ids`` is a persistent id per particle, so outputs stay consistent if particles are reordered.
    """

    x: torch.Tensor          # (N, 3) float32 positions [m]
    v: torch.Tensor          # (N, 3) float32 velocities [m/s]
    ids: torch.Tensor        # (N,) int64 persistent ids
    mass: float              # [kg]
    spacing: float           # [m]
    support: float           # kernel support radius h [m]
    rest_density: float      # [kg/m^3]
    time: float = 0.0        # simulated time [s]
    step: int = 0
    cell: float | None = None  # side of the cube of fluid a particle stands for [m]: None on a
                               # cubic lattice (the spacing); an exactly filled box's stretched
                               # cell's volume, cubic-rooted (nodes/emitters.py, fill: exact)

    @property
    def n(self) -> int:
        return int(self.x.shape[0])

    @property
    def cell_side(self) -> float:
        """The side of the cube of fluid each particle stands for (its rest volume's cube
        root): the spacing, or ``cell`` when the emitter set one."""
        return self.spacing if self.cell is None else self.cell

    @property
    def device(self) -> torch.device:
        return self.x.device

    def advanced(self, x: torch.Tensor, v: torch.Tensor, dt: float) -> "Particles":
        return replace(self, x=x, v=v, time=self.time + dt, step=self.step + 1)


@dataclass(frozen=True)
class Boundary:
    """Static boundary: the tank's walls and any obstacles, as boundary samples and solids.

    ``x``/``psi``: the samples every SPH sum sees, psi being each sample's density contribution
    rho0 * V_b (Akinci et al. 2012, eq. 4 and 5); ``solids``: the shapes the integrator keeps
    the fluid out of (nodes/solids.py: the tank's box, obstacles, ...); ``lo``/``hi``: the
    inner faces of the tank's walls (the domain); ``psi_no_slip``: psi on the samples of walls
    with friction, 0 elsewhere (the viscosity node's wall term acts there, nodes/forces.py).
    """

    x: torch.Tensor          # (M, 3) float32
    psi: torch.Tensor        # (M,) float32 [kg]
    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    support: float | None = None   # the kernel support the walls are searched at (``index``)
    solids: tuple = ()       # nodes.solids.Solid, in the order the integrator applies them
    psi_no_slip: Any = None  # (M,) float32: psi of the samples of no-slip walls, 0 on free-slip
                             # ones; None: free slip everywhere

    @cached_property
    def index(self):
        """The cell-list index of x for ``support`` (nodes.search.CellIndex; None without a
        support), built at its first use and kept: the walls never move. Only the cell-list
        search asks for it (it queries the walls every step); the native search keeps its own
        sorted walls, so a CPU run never pays for this one (5-11 ms a preview otherwise)."""
        if self.support is None:
            return None
        from sphgraph.nodes.search import build_index
        return build_index(self.x, self.support)

    @cached_property
    def axes(self) -> torch.Tensor:
        """x as (3, M) rows, ``x.t().contiguous()`` (the pair geometry's gathers), computed
        once: the walls never move."""
        return self.x.t().contiguous()


@dataclass(frozen=True)
class Neighbours:
    """Fixed-radius neighbour pairs, sorted by the receiving particle ``i``.

    Fluid-fluid pairs exclude i == j and hold both (i, j) and (j, i). Fluid-boundary pairs map
    fluid ``i`` to boundary ``j``. ``radius`` is the kernel support h: every pair closer than h
    is present. With a Verlet skin the list may also hold pairs up to ``cutoff`` (>= radius;
    h <= r < cutoff), which add exact zeros to any kernel sum since every kernel vanishes for
    r >= h; a consumer that needs the pairs within h alone selects ``r < radius``.
    The pair geometry at the current positions is computed once per step (also when a Verlet
    list is reused) and shared by every sum over neighbours: ``dx = x_i - x_j``, ``r = |dx|``
    (and ``bdx``, ``br`` to walls). The neighbour node stores ``dx`` axis by axis: a (P, 3) view
    of a contiguous (3, P) tensor (``dx.t()`` is contiguous; nodes.pairs.pair_geometry).
    The receiving indices come as :class:`nodes.rows.Rows` (``rows``: ``i``, ``wall_rows``:
    ``bi``), which carry their run offsets for the segmented sums of ``nodes.pairs``.
    """

    rows: Rows               # i: (P,) int64, sorted, n rows (one per fluid particle)
    j: torch.Tensor          # (P,) int64
    wall_rows: Rows          # bi: (Q,) int64 fluid index, sorted
    bj: torch.Tensor         # (Q,) int64 boundary index
    radius: float
    dx: torch.Tensor         # (P, 3) float32
    r: torch.Tensor          # (P,) float32
    bdx: torch.Tensor        # (Q, 3) float32
    br: torch.Tensor         # (Q,) float32
    cutoff: float | None = None   # radius the list was searched with (None: ``radius``)
    n: int | None = None          # fluid particles the pairs index (None: not recorded)
    m: int | None = None          # boundary samples the wall pairs index

    @property
    def i(self) -> torch.Tensor:
        return self.rows.index

    @property
    def bi(self) -> torch.Tensor:
        return self.wall_rows.index

    @property
    def pairs(self) -> int:
        return int(self.i.numel())


@dataclass(frozen=True, eq=False)
class NeighbourList:
    """A Verlet neighbour list as a value, carried from step to step as declared graph state
    (JAX-MD's ``NeighborList`` is the model: the pairs, the reference positions they were
    searched at, and a rebuild flag; nodes/neighbours.py has the rule).

    The pairs were searched within ``cutoff = support + skin`` at ``reference_x``; they hold
    every pair within ``support`` for as long as no particle has moved ``skin / 2`` from its
    reference position (:meth:`holds`). ``rebuilt``: this step searched (False: the list of
    an earlier step was reused); ``builds`` and ``reuses`` count both since the first step.
    ``walls``: the cell index of the wall samples at the cutoff, when the search built one (the
    walls never move: kept from list to list while the boundary is the same)."""

    rows: Rows                       # fluid-fluid pairs: receiving i, sorted
    j: torch.Tensor
    wall_rows: Rows                  # fluid-wall pairs: receiving fluid index, sorted
    bj: torch.Tensor
    reference_x: torch.Tensor | None  # (N, 3) positions at the search (None: not kept)
    ids: torch.Tensor
    support: float                   # kernel support h [m]
    skin: float                      # [m]
    boundary: Boundary | None
    walls: Any = None                # nodes.search.CellIndex of the wall samples at the cutoff
    rebuilt: bool = True
    builds: int = 1
    reuses: int = 0
    age: int = 0                     # steps this list was reused since its own search

    @property
    def cutoff(self) -> float:
        return self.support + self.skin

    def comparable(self, p: Particles, boundary: Boundary | None) -> bool:
        """Whether ``p`` are the particles this list was searched over (count, ids, device,
        dtype), with the same support and boundary and the reference positions kept."""
        x0 = self.reference_x
        if x0 is None or self.support != p.support or self.boundary is not boundary \
                or x0.shape[0] != p.n or x0.device != p.x.device or x0.dtype != p.x.dtype:
            return False
        return self.ids is p.ids or torch.equal(self.ids, p.ids)

    def displacement(self, p: Particles) -> tuple[float, float] | None:
        """(the largest distance a particle of ``p`` moved since the search, the rounding
        margin of that comparison), or None when the positions are not finite. ``p`` must be
        :meth:`comparable`. One host sync."""
        if p.n == 0:
            return 0.0, 0.0
        d2, big = maxima(distance=(p.x, self.reference_x), absolute=(p.x,))  # one host sync
        if not (math.isfinite(d2) and math.isfinite(big)):
            return None                  # let the search report the bad positions
        # rounding margin: the float32 distances of the build and of now are each off by a few
        # ulps of the coordinates
        return math.sqrt(d2), 16.0 * torch.finfo(p.x.dtype).eps * (big + p.support + self.skin)

    def holds(self, p: Particles, boundary: Boundary | None, skin: float,
              moved: tuple[float, float] | None = None) -> bool:
        """Whether the list still holds every pair within the support of ``p``: searched with
        this ``skin`` over the same particles (:meth:`comparable`), and no particle moved half
        the skin (less a rounding margin) since the search. ``moved``: this list's
        :meth:`displacement` for ``p`` when the caller has it (``p`` then known comparable),
        else both are checked here (one host sync)."""
        if skin <= 0 or self.skin != skin:
            return False
        if moved is None:
            if not self.comparable(p, boundary):
                return False
            moved = self.displacement(p)
        return moved is not None and moved[0] < 0.5 * skin - moved[1]

    def reused(self) -> NeighbourList:
        """This list, for one more step."""
        return replace(self, rebuilt=False, reuses=self.reuses + 1, age=self.age + 1)


@dataclass(frozen=True)
class TimeStep:
    """The step size chosen for this step and what limited it."""

    dt: float
    limit: str               # "cfl", "force", "viscous", "sound", "max_dt", "fixed_dt", "event"
    target: float | None = None  # set when the step lands exactly on a requested time
