"""Boundaries: a box tank and box obstacles, as dummy boundary particles plus solid shapes.

The walls continue the fluid's lattice outward (Adami, Hu & Adams 2012, "dummy particles"):
``layers`` = ceil(h / spacing) layers of samples at lo - (k + 1/2) s, so that a fluid particle
at a wall has the full neighbourhood of an interior one. Each sample's density contribution is
psi_b = rho0 V_b, V_b being its lattice cell volume (the fluid's m / rho0 when the tank size is a
multiple of the spacing), so a lattice at rest has rho = rho0 up to the walls. In the momentum
equation they push with the fluid particle's own pressure (Akinci et al. 2012, see nodes/forces.py).
An obstacle is sampled the same way, inward: the lattice cells of the box that lie within
``layers`` cells of its surface. Every boundary node outputs one ``Boundary``: an obstacle node
takes the boundary built so far and returns it with its samples and its solid added
(``add_solid``, the one place a new shape joins a boundary: a mesh sampler plugs in there).
Fluid is also kept out of every solid by the integrator, whatever its speed (nodes/solids.py).
"""
from __future__ import annotations

import math
from dataclasses import replace

import torch
from pydantic import Field, model_validator

from sphgraph.graph import Node, NodeParams, Port
from sphgraph.nodes import meshes
from sphgraph.nodes.emitters import lattice_mass, mesh_lattice
from sphgraph.nodes.errors import NodeError
from sphgraph.nodes.meshes import MeshParams
from sphgraph.nodes.sizes import BoundarySize, Part, check_resolution
from sphgraph.nodes.solids import BoxContainer, BoxSolid, GridSolid, Solid
from sphgraph.nodes.types import BOUNDARY, PARTICLES, Boundary, Particles, Vec3



def box_shell_cells(lo: Vec3, hi: Vec3, spacing: float) -> list[int]:
    """Cells per axis of a box's wall lattice: round(L / spacing), at least one."""
    return [max(1, round((b - a) / spacing)) for a, b in zip(lo, hi)]


def box_shell_count(lo: Vec3, hi: Vec3, spacing: float, layers: int) -> int:
    """How many samples ``box_shell_samples`` makes, without making them."""
    n = box_shell_cells(lo, hi, spacing)
    return math.prod(c + 2 * layers for c in n) - math.prod(n)


def box_shell_samples(lo: Vec3, hi: Vec3, spacing: float, layers: int):
    """Lattice points of ``layers`` cells outside the box [lo, hi] (float64), and the cell
    volume. Each axis is divided into round(L / spacing) cells so that the lattice fits."""
    axes, steps = [], []
    for a, b, n in zip(lo, hi, box_shell_cells(lo, hi, spacing)):
        s = (b - a) / n
        k = torch.arange(-layers, n + layers, dtype=torch.float64)
        axes.append((a + (k + 0.5) * s, n))
        steps.append(s)
    grids = torch.meshgrid(*(torch.arange(len(c)) for c, _ in axes), indexing="ij")
    idx = torch.stack(grids, -1).reshape(-1, 3) - layers
    top = torch.tensor([n for _, n in axes])
    outside = ((idx < 0) | (idx >= top)).any(-1)
    idx = idx[outside] + layers
    x = torch.stack([axes[d][0][idx[:, d]] for d in range(3)], -1)
    return x, steps[0] * steps[1] * steps[2]


class BoxTankParams(NodeParams):
    lo: Vec3 = Field((0.0, 0.0, 0.0), description="inner lower corner (floor, left, back) [m]")
    hi: Vec3 = Field((1.0, 1.0, 1.0), description="inner upper corner (the lid) [m]")
    layers: int | None = Field(None, ge=1, le=8, description="wall thickness in samples "
                               "(default: enough to cover the kernel support)")
    no_slip: bool = Field(False, description="walls with friction: the viscosity node's wall "
                          "term acts on these samples (false: free slip)")

    @model_validator(mode="after")
    def _ordered(self):
        if any(b <= a for a, b in zip(self.lo, self.hi)):
            raise ValueError("hi must exceed lo on every axis")
        return self


def _layers(params: BoxTankParams, spacing: float, support: float) -> int:
    return params.layers or math.ceil(support / spacing - 1e-9)


class BoxTank(Node):
    type_name = "boundary.box_tank"
    description = "Closed box tank with walls of dummy boundary particles"
    inputs = {"particles": Port(PARTICLES, "the fluid, for its spacing, support and density")}
    outputs = {"boundary": Port(BOUNDARY)}
    Params = BoxTankParams

    @staticmethod
    def count(params: BoxTankParams, spacing: float, support: float) -> int:
        """How many wall samples ``run`` makes for fluid of this spacing and support."""
        return box_shell_count(params.lo, params.hi, spacing, _layers(params, spacing, support))

    def static(self, inputs):
        fluid = inputs.get("particles")
        if fluid is None:
            return {}
        part = Part(self.id, "wall", self.count(self.params, fluid.spacing, fluid.support), "hi",
                    fluid.spacing, "the fluid's spacing")
        return {"boundary": BoundarySize((part,))}

    def run(self, ctx, particles: Particles):
        params = self.params
        s = particles.spacing
        extent = [b - a for a, b in zip(params.lo, params.hi)]
        if min(extent) < 2 * s:
            raise NodeError(self.id, f"tank is thinner than two particle spacings "
                            f"({min(extent):.3g} m)", "hi")
        layers = _layers(params, s, particles.support)
        ctx.reserve(self.id, "wall", box_shell_count(params.lo, params.hi, s, layers), "hi", s)
        check_resolution(self.id, [params.lo, params.hi], s, "lo")
        xb, volume = box_shell_samples(params.lo, params.hi, s, layers)
        xb = xb.to(device=ctx.device, dtype=torch.float32)
        psi = torch.full((xb.shape[0],), particles.rest_density * volume * lattice_scale(
            particles), dtype=torch.float32, device=ctx.device)
        solid = BoxContainer(tuple(params.lo), tuple(params.hi))
        x = particles.x
        if x.numel():
            lo = torch.tensor(params.lo, device=x.device, dtype=x.dtype)
            hi = torch.tensor(params.hi, device=x.device, dtype=x.dtype)
            out = ((x < lo) | (x > hi)).any(-1)
            if bool(out.any()):
                k = int(out.nonzero()[0])
                raise NodeError(self.id, f"{int(out.sum())} fluid particles start outside the "
                                f"tank (first at {x[k].tolist()})", "lo")
        return {"boundary": Boundary(x=xb, psi=psi, lo=tuple(params.lo), hi=tuple(params.hi),
                                     support=particles.support, solids=(solid,),
                                     psi_no_slip=psi if params.no_slip else None)}


def lattice_scale(p: Particles) -> float:
    """m / (rho0 s^3) of the cubic lattice of the fluid's spacing: the emitters' mass makes a
    lattice sum exactly rho0, so a wall sample of the same cell volume must carry the same
    correction (the cubic lattice's, also when the fluid's box was filled exactly, ``fill:
    exact``, and its mass is that of a stretched lattice)."""
    return lattice_mass(p.spacing, p.support, p.rest_density) / (p.rest_density
                                                                 * p.spacing ** 3)


def box_solid_samples(lo: Vec3, hi: Vec3, spacing: float, layers: int):
    """Lattice points of the cells of the box [lo, hi] within ``layers`` cells of its surface
    (float64), and the cell volume; each axis divided into round(L / spacing) cells, as the
    tank's walls are."""
    axes, steps = [], []
    for a, b in zip(lo, hi):
        n = max(1, round((b - a) / spacing))
        s = (b - a) / n
        axes.append((a + (torch.arange(n, dtype=torch.float64) + 0.5) * s, n))
        steps.append(s)
    grids = torch.meshgrid(*(torch.arange(n) for _, n in axes), indexing="ij")
    idx = torch.stack(grids, -1).reshape(-1, 3)
    top = torch.tensor([n for _, n in axes])
    shell = ((idx < layers) | (idx >= top - layers)).any(-1)
    idx = idx[shell]
    x = torch.stack([axes[d][0][idx[:, d]] for d in range(3)], -1)
    return x, steps[0] * steps[1] * steps[2]


def add_solid(node_id: str, boundary: Boundary, particles: Particles, samples: torch.Tensor,
              volume: float | torch.Tensor, solid: Solid, param: str,
              no_slip: bool = False) -> Boundary:
    """``boundary`` with a new solid: its samples (float64 positions, cell volume or volumes)
    join the boundary's, but those inside a solid already there (the walls of an obstacle that
    overlaps another); psi = rho0 V lattice_scale as for the walls; ``no_slip``: whether they
    are walls with friction. A fluid particle that starts inside the new solid is an error
    naming the node and ``param``."""
    x = particles.x
    if x.numel():
        inside = solid.signed_distance(x.double()) < 0
        if bool(inside.any()):
            k = int(inside.nonzero()[0])
            raise NodeError(node_id, f"{int(inside.sum())} fluid particles start inside the "
                            f"obstacle (first at {x[k].tolist()})", param)
    keep = torch.ones(samples.shape[0], dtype=torch.bool)
    for other in boundary.solids:
        if not isinstance(other, BoxContainer):
            keep &= other.signed_distance(samples) >= 0
    samples = samples[keep]
    vol = volume[keep] if isinstance(volume, torch.Tensor) else volume
    xb = samples.to(device=boundary.x.device, dtype=boundary.x.dtype)
    psi = (torch.as_tensor(vol, dtype=torch.float64) * particles.rest_density
           * lattice_scale(particles)).to(dtype=boundary.psi.dtype, device=boundary.x.device)
    psi = psi.expand(xb.shape[0]) if psi.dim() == 0 else psi
    x_all = torch.cat([boundary.x, xb])
    friction = boundary.psi_no_slip
    if no_slip or friction is not None:
        old = torch.zeros_like(boundary.psi) if friction is None else friction
        friction = torch.cat([old, psi if no_slip else torch.zeros_like(psi)])
    return replace(boundary, x=x_all, psi=torch.cat([boundary.psi, psi]),
                   support=particles.support, solids=boundary.solids + (solid,),
                   psi_no_slip=friction)


# the tank's fields again only for the obstacle's own descriptions (the schema and the studio
# show them): declaration boilerplate no helper would shorten
class BoxObstacleParams(BoxTankParams):
    lo: Vec3 = Field((0.0, 0.0, 0.0), description="lower corner of the obstacle [m]")
    hi: Vec3 = Field((0.1, 0.1, 0.1), description="upper corner of the obstacle [m]")
    layers: int | None = Field(None, ge=1, le=8, description="depth of the sampled shell in "
                               "samples (default: enough to cover the kernel support)")
    no_slip: bool = Field(False, description="faces with friction: the viscosity node's wall "
                          "term acts on these samples (false: free slip)")


class BoxObstacle(Node):
    type_name = "boundary.box_obstacle"
    description = "Adds a solid box the fluid flows around to a boundary (chain several)"
    inputs = {"boundary": Port(BOUNDARY, "the boundary so far (a tank, other obstacles)"),
              "particles": Port(PARTICLES, "the fluid, for its spacing, support and density")}
    outputs = {"boundary": Port(BOUNDARY, "the same boundary with this obstacle added")}
    Params = BoxObstacleParams
    size_param = "hi"         # the parameter a size error names

    @staticmethod
    def count(params: BoxObstacleParams, spacing: float, support: float) -> int:
        """How many samples ``run`` makes at most (before those inside another solid go)."""
        n = box_shell_cells(params.lo, params.hi, spacing)
        inner = [max(0, c - 2 * _layers(params, spacing, support)) for c in n]
        return math.prod(n) - math.prod(inner)

    def static(self, inputs):
        fluid, walls = inputs.get("particles"), inputs.get("boundary")
        if fluid is None:
            return {}
        part = Part(self.id, "wall", self.count(self.params, fluid.spacing, fluid.support),
                    self.size_param, fluid.spacing, "the fluid's spacing")
        return {"boundary": BoundarySize((walls.parts if walls is not None else ()) + (part,))}

    def run(self, ctx, boundary: Boundary, particles: Particles):
        params = self.params
        s = particles.spacing
        ctx.reserve(self.id, "wall", self.count(params, s, particles.support), "hi", s)
        if any(b - a < s for a, b in zip(params.lo, params.hi)):
            raise NodeError(self.id, f"obstacle is thinner than one particle spacing ({s:g} "
                            "m): the fluid would see no solid", "hi")
        inside_tank = all(bl <= a and b <= bh for a, b, bl, bh in
                          zip(params.lo, params.hi, boundary.lo, boundary.hi))
        if not inside_tank:
            raise NodeError(self.id, f"obstacle {list(params.lo)}..{list(params.hi)} is not "
                            f"inside the tank {list(boundary.lo)}..{list(boundary.hi)}", "lo")
        layers = _layers(params, s, particles.support)
        xb, volume = box_solid_samples(params.lo, params.hi, s, layers)
        solid = BoxSolid(tuple(params.lo), tuple(params.hi))
        return {"boundary": add_solid(self.id, boundary, particles, xb, volume, solid, "lo",
                                      params.no_slip)}


class MeshObstacleParams(MeshParams):
    layers: int | None = Field(None, ge=1, le=8, description="depth of the sampled shell in "
                               "samples (default: enough to cover the kernel support)")
    no_slip: bool = Field(False, description="faces with friction: the viscosity node's wall "
                          "term acts on these samples (false: free slip)")
    grid: float = Field(0.5, ge=0.1, le=1.0, description="cell of the signed-distance grid "
                        "the integrator's collision reads, in particle spacings")


def _shell(solid: GridSolid, spacing: float, layers: int):
    """Which points lie within ``layers`` spacings below the solid's surface."""
    def select(x):
        d = solid.signed_distance(x)
        return (d < 0) & (d >= -layers * spacing)
    return select


def mesh_shell_samples(node_id: str, mesh, solid: GridSolid, spacing: float,
                       layers: int) -> torch.Tensor:
    """Samples ``layers`` deep inside the mesh's surface (float64): the cells of a lattice of
    the spacing whose centres lie within ``layers`` spacings below the surface, each moved
    along the distance's gradient to the depth (k + 1/2) spacing of its layer k, as the walls'
    layers lie (``box_shell_samples``); one sample per cell, so each stands for the cell volume
    spacing^3 and the shell holds the fluid's lattice density."""
    x = torch.cat(list(mesh_lattice(node_id, mesh, spacing, _shell(solid, spacing, layers),
                                    "file")))
    depth = (-solid.signed_distance(x)).clamp_min(0.0)
    target = (torch.floor(depth / spacing).clamp_max(layers - 1) + 0.5) * spacing
    for _ in range(3):    # Newton steps onto the level set -target
        d = solid.signed_distance(x)
        _, n = solid.closest(x)
        x = x - (d + target).unsqueeze(-1) * n
    return x


class MeshObstacle(BoxObstacle):
    type_name = "boundary.mesh_obstacle"
    description = ("Adds a solid closed mesh (OBJ, STL, PLY, glTF) the fluid flows around to a "
                   "boundary (chain several)")
    Params = MeshObstacleParams
    size_param = "file"

    def _solid(self, params, spacing, support):
        return meshes.load_solid(self.id, params, params.grid * spacing, 2 * support)

    def count(self, params, spacing, support):
        """How many samples ``run`` makes at most (before those inside another solid go)."""
        mesh, _, solid = self._solid(params, spacing, support)
        layers = _layers(params, spacing, support)
        return sum(len(p) for p in mesh_lattice(self.id, mesh, spacing,
                                                _shell(solid, spacing, layers), "file"))

    def run(self, ctx, boundary: Boundary, particles: Particles):
        params = self.params
        s = particles.spacing
        ctx.reserve(self.id, "wall", self.count(params, s, particles.support), "file", s)
        mesh, repaired, solid = self._solid(params, s, particles.support)
        for line in repaired:
            ctx.warn(self.id, f"{params.file}: repaired: {line}")
        lo, hi = meshes.bounds(mesh)
        if min(b - a for a, b in zip(lo, hi)) < s:
            raise NodeError(self.id, f"{params.file}: the mesh is thinner than one particle "
                            f"spacing ({s:g} m): the fluid would see no solid", "scale")
        if not all(bl <= a and b <= bh for a, b, bl, bh in zip(lo, hi, boundary.lo, boundary.hi)):
            raise NodeError(self.id, f"{params.file}: the placed mesh {[round(a, 6) for a in lo]}.."
                            f"{[round(b, 6) for b in hi]} is not inside the tank "
                            f"{list(boundary.lo)}..{list(boundary.hi)}", "translate")
        xb = mesh_shell_samples(self.id, mesh, solid, s, _layers(params, s, particles.support))
        return {"boundary": add_solid(self.id, boundary, particles, xb, s ** 3, solid, "file",
                                      params.no_slip)}
