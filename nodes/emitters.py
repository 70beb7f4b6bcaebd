"""Emitters: a fluid box, a sphere and a closed mesh on a (jittered) cubic lattice, and a merge.

One ``spacing`` sets the resolution; the kernel support is ``kernel_factor * spacing``. The
particle mass makes the summation density of a particle inside a perfect lattice equal the rest
density exactly:  m = rho0 / sum_k W(x_k)  over the lattice points x_k around a prototype
particle (Solenthaler & Pajarola 2009 use the same prototype idea for PCISPH's delta).
"""
from __future__ import annotations

import functools
import math
from dataclasses import replace
from typing import Literal

import torch
from pydantic import Field, model_validator

from sphgraph.graph import Node, NodeParams, Port
from sphgraph.nodes import meshes
from sphgraph.nodes.errors import NodeError
from sphgraph.nodes.kernels import lattice_offsets, poly6
from sphgraph.nodes.sizes import ParticleSize, Part, check_resolution, static_spacing
from sphgraph.nodes.types import FLOAT, PARTICLES, Particles, Vec3



@functools.lru_cache(maxsize=64)
def lattice_mass(spacing: float, support: float, rest_density: float,
                 stretch: Vec3 = (1.0, 1.0, 1.0)) -> float:
    """rho0 / sum_k W(x_k) over the lattice around a prototype particle; ``stretch``: the
    lattice's pitch per axis over the spacing (a box filled exactly, ``fill: exact``)."""
    g = lattice_offsets(spacing, math.ceil(support / (spacing * min(stretch))))
    if tuple(stretch) != (1.0, 1.0, 1.0):
        g = g * torch.tensor(stretch, dtype=torch.float64)
    return rest_density / float(poly6((g * g).sum(-1), support).sum())


def lattice_axis_count(a: float, b: float, spacing: float, fill: str = "lattice") -> int:
    """Lattice points along [a, b]: ``lattice``, the cells of the spacing that fit (rounding
    1e-6 up); ``exact``, the nearest whole number of cells (at least one), stretched to fit."""
    if fill == "exact":
        return max(1, round((b - a) / spacing))
    return max(0, int(math.floor((b - a) / spacing + 1e-6)))


def box_pitch(lo: Vec3, hi: Vec3, spacing: float, fill: str = "lattice") -> Vec3:
    """The lattice's pitch per axis over the spacing: 1 for ``lattice``; for ``exact`` the
    box's length over its cells (within half a spacing of 1 over the box's length)."""
    if fill != "exact":
        return (1.0, 1.0, 1.0)
    return tuple((b - a) / (lattice_axis_count(a, b, spacing, fill) * spacing)
                 for a, b in zip(lo, hi))


def pitch_cell(spacing: float, pitch: Vec3) -> float | None:
    """The side of the cube of fluid a particle of a lattice of this pitch (per axis, over the
    spacing) stands for, the cube root of its cell's volume; None on the cubic lattice (the
    spacing itself: ``Particles.cell``)."""
    if tuple(pitch) == (1.0, 1.0, 1.0):
        return None
    return spacing * math.prod(pitch) ** (1.0 / 3.0)


def lattice_in_box(lo: Vec3, hi: Vec3, spacing: float, fill: str = "lattice") -> torch.Tensor:
    """Cell-centred lattice in [lo, hi]: points lo + (k + 1/2) pitch (float64), the pitch the
    spacing (``lattice``: the box filled to whole cells) or the box's length over its nearest
    whole number of cells (``exact``: the box filled to its faces)."""
    axes = []
    for a, b, f in zip(lo, hi, box_pitch(lo, hi, spacing, fill)):
        n = lattice_axis_count(a, b, spacing, fill)
        axes.append(a + (torch.arange(n, dtype=torch.float64) + 0.5) * (spacing * f))
    if any(len(ax) == 0 for ax in axes):
        return torch.zeros((0, 3), dtype=torch.float64)
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


class EmitterParams(NodeParams):
    spacing: float = Field(0.01, gt=0, le=10, description="particle spacing [m] (resolution); "
                           "a connected 'spacing' input overrides it")
    jitter: float = Field(0.0, ge=0, le=0.5, description="random offset per coordinate, as a "
                          "fraction of the spacing (0 = perfect lattice)")
    velocity: Vec3 = Field((0.0, 0.0, 0.0), description="initial velocity [m/s]")
    rest_density: float = Field(1000.0, gt=0, description="rest density rho0 [kg/m^3]")
    kernel_factor: float = Field(2.0, ge=1.2, le=4.0, description="kernel support radius h "
                                 "in spacings")


class _Emitter(Node):
    inputs = {"spacing": Port(FLOAT, "overrides the spacing parameter", optional=True)}
    outputs = {"particles": Port(PARTICLES)}

    @staticmethod
    def count(params: EmitterParams, spacing: float) -> int:
        """How many particles ``points(spacing)`` makes, computed without making them."""
        raise NotImplementedError

    def points(self, spacing: float) -> torch.Tensor:
        raise NotImplementedError

    def corners(self) -> list[Vec3]:
        """Two opposite corners of the region the particles fill."""
        raise NotImplementedError

    def pitch(self, spacing: float) -> Vec3:
        """The lattice's pitch per axis over the spacing (1, 1, 1 but for an exactly filled
        box): the particle mass comes from a prototype on that lattice, and every particle
        stands for the volume pitch_x pitch_y pitch_z spacing^3."""
        return (1.0, 1.0, 1.0)

    def static(self, inputs):
        got = static_spacing(self.id, inputs, self.params.spacing)
        if got is None or not (got[0] > 0 and math.isfinite(got[0])):
            return {}
        s, origin = got
        part = Part(self.id, "fluid", self.count(self.params, s), "spacing", s, origin)
        return {"particles": ParticleSize(s, self.params.kernel_factor * s, (part,))}

    def run(self, ctx, spacing=None):
        params = self.params
        s = float(spacing) if spacing is not None else params.spacing
        if not (s > 0 and math.isfinite(s)):
            raise NodeError(self.id, f"spacing must be a finite number > 0 (got {s})", "spacing")
        ctx.reserve(self.id, "fluid", self.count(params, s), "spacing", s)
        check_resolution(self.id, self.corners(), s, "spacing")
        x = self.points(s)
        if params.jitter > 0 and len(x):
            gen = ctx.generator(self.id)
            x = x + (torch.rand(x.shape, generator=gen, dtype=torch.float64) * 2 - 1) \
                * params.jitter * s
        n = x.shape[0]
        support = params.kernel_factor * s
        pitch = tuple(self.pitch(s))
        dev, f32 = ctx.device, torch.float32
        return {"particles": Particles(
            x=x.to(device=dev, dtype=f32),
            v=torch.tensor(params.velocity, dtype=f32, device=dev).expand(n, 3).clone(),
            ids=torch.arange(n, dtype=torch.int64, device=dev),
            mass=lattice_mass(s, support, params.rest_density, pitch), spacing=s,
            support=support, cell=pitch_cell(s, pitch), rest_density=params.rest_density)}


class FluidBoxParams(EmitterParams):
    lo: Vec3 = Field((0.0, 0.0, 0.0), description="lower corner [m]")
    hi: Vec3 = Field((0.1, 0.1, 0.1), description="upper corner [m]")
    fill: Literal["lattice", "exact"] = Field(
        "lattice", description="lattice: the cubic lattice of the spacing, as many whole cells "
        "as fit (a spacing that does not divide the box fills a thinner box: up to one spacing "
        "short per axis); exact: per axis the nearest whole number of cells, stretched to the "
        "box's faces (by at most half a spacing over the box), the mass set for the rest "
        "density on that lattice, so that every resolution holds the box's water")

    @model_validator(mode="after")
    def _ordered(self):
        if any(b <= a for a, b in zip(self.lo, self.hi)):
            raise ValueError("hi must exceed lo on every axis")
        return self


class FluidBox(_Emitter):
    type_name = "emit.fluid_box"
    description = "A box of fluid on a (jittered) lattice"
    Params = FluidBoxParams

    @staticmethod
    def count(params, spacing):
        return math.prod(lattice_axis_count(a, b, spacing, params.fill)
                         for a, b in zip(params.lo, params.hi))

    def points(self, s):
        return lattice_in_box(self.params.lo, self.params.hi, s, self.params.fill)

    def pitch(self, spacing):
        return box_pitch(self.params.lo, self.params.hi, spacing, self.params.fill)

    def corners(self):
        return [self.params.lo, self.params.hi]


class SphereParams(EmitterParams):
    center: Vec3 = Field((0.0, 0.2, 0.0), description="centre [m]")
    radius: float = Field(0.05, gt=0, description="radius [m]")
    fill: Literal["volume", "inside"] = Field(
        "volume", description="volume: the round(4/3 pi r^3 / s^3) lattice points nearest the "
        "centre (the drop holds its true volume at any spacing); inside: every lattice point "
        "within the radius (a coarse lattice then holds up to 25% more or less water)")


# the same declaration as FluidBox's with the sphere's own count and points: boilerplate by
# design, the shape every emitter shares
class Sphere(_Emitter):
    type_name = "emit.sphere"
    description = "A sphere of fluid (a drop) on a (jittered) lattice"
    Params = SphereParams

    @staticmethod
    def count(params, spacing):
        return sphere_count(params.radius, spacing, params.fill)

    def points(self, s):
        return lattice_sphere(self.params.center, self.params.radius, s, self.params.fill)

    def corners(self):
        c, r = self.params.center, self.params.radius
        return [tuple(a - r for a in c), tuple(a + r for a in c)]


def sphere_count(radius: float, spacing: float, fill: str = "volume") -> int:
    """How many points ``lattice_sphere`` keeps, without making them: for ``volume`` the
    rounded volume (at most the whole lattice cube); for ``inside`` the lattice points within
    the radius, counted slab by slab (for radii beyond 2000 spacings, whose count is far past
    any memory, the volume instead)."""
    k = math.ceil(radius / spacing) + 1
    cube = (2 * k + 1) ** 3
    volume = round(4.0 / 3.0 * math.pi * (radius / spacing) ** 3)
    if fill != "inside":
        return min(volume, cube)
    if k > 2000:
        return volume
    j = torch.arange(-k, k + 1, dtype=torch.float64) * spacing
    jj = j * j
    plane = jj[:, None] + jj[None, :]
    limit = radius * radius * (1 + 1e-9)
    return int(sum(int((plane + float(a) <= limit).sum()) for a in jj))


def lattice_sphere(center: Vec3, radius: float, spacing: float,
                   fill: str = "volume") -> torch.Tensor:
    """Lattice points of a sphere, on a cubic lattice with a point at the centre.

    ``fill="inside"`` keeps every point within the radius; at 2.5 spacings per radius that is
    81 points for a volume of 65.4 spacings^3 (+24%). ``fill="volume"`` keeps the
    ``round(4/3 pi r^3 / s^3)`` points nearest the centre instead, so that every resolution
    holds the same water (mass and momentum match between a preview and its high-resolution
    run); the outermost shell is cut in lattice order, each point with its mirror image."""
    c, r = center, radius
    k = math.ceil(r / spacing) + 1
    offsets = lattice_offsets(spacing, k)
    x = offsets + torch.tensor(c, dtype=torch.float64)  # a lattice centred on the centre
    d2 = (offsets ** 2).sum(-1)
    if fill == "inside":
        return x[d2 <= r * r * (1 + 1e-9)]
    n = int(round(4.0 / 3.0 * math.pi * r ** 3 / spacing ** 3))
    key = torch.round(d2 / spacing ** 2 * 1e6)          # shells of equidistant points
    if n == 0:
        return x[:0]
    if n >= len(x):
        return x
    cut = torch.sort(key).values[n - 1]
    keep = key < cut
    shell = torch.nonzero(key == cut).flatten().tolist()
    # the lattice is symmetric about the centre: offset i mirrors to len - 1 - i. Take the cut
    # shell's points with their mirror images, so the drop's centroid stays at the centre.
    want = n - int(keep.sum())
    for i in shell:
        if want <= 0:
            break
        if keep[i]:
            continue
        keep[i] = True
        want -= 1
        mirror = len(x) - 1 - i
        if want > 0 and not keep[mirror]:
            keep[mirror] = True
            want -= 1
    return x[keep]


MAX_MESH_LATTICE = 50_000_000


def mesh_lattice(node_id: str, mesh, spacing: float, select, param: str = "spacing"):
    """The points of the cell-centred lattice over the mesh's bounding box (whole cells,
    centred on it: nodes/meshes.py) for which ``select(points)`` holds, built slab by slab of
    constant x (float64), so that the bounding box's lattice is never held whole."""
    lo, hi = meshes.centred_lattice_box(*meshes.bounds(mesh), spacing)
    n = [max(1, round((b - a) / spacing)) for a, b in zip(lo, hi)]
    if math.prod(n) > MAX_MESH_LATTICE:
        raise NodeError(node_id, f"{math.prod(n):.3g} lattice points in the mesh's bounding "
                        f"box at spacing {spacing:g}: too many to test (at most "
                        f"{MAX_MESH_LATTICE:.3g})", param)
    for i in range(n[0]):
        a = lo[0] + i * spacing
        slab = lattice_in_box((a, lo[1], lo[2]), (a + spacing, hi[1], hi[2]), spacing)
        yield slab[select(slab)]


class MeshEmitterParams(meshes.MeshParams, EmitterParams):
    pass


def _inside_mesh(node_id, params, spacing):
    """The mesh, what repair did, and the points of the lattice inside it (the sign of the
    mesh's distance grid of half a spacing, nodes/meshes.py)."""
    mesh, done, solid = meshes.load_solid(node_id, params, 0.5 * spacing, 2 * spacing)
    return mesh, done, mesh_lattice(node_id, mesh, spacing,
                                    lambda x: solid.signed_distance(x) < 0)


class MeshEmitter(_Emitter):
    type_name = "emit.mesh"
    description = "Fluid filling a closed mesh (OBJ, STL, PLY, glTF) on a (jittered) lattice"
    Params = MeshEmitterParams

    def count(self, params, spacing):
        """How many particles ``points(spacing)`` makes (an instance method: errors name the
        node), the lattice tested slab by slab, none of it kept."""
        return sum(len(p) for p in _inside_mesh(self.id, params, spacing)[2])

    def run(self, ctx, spacing=None):
        for line in meshes.load_mesh(self.id, self.params)[1]:
            ctx.warn(self.id, f"{self.params.file}: repaired: {line}")
        return super().run(ctx, spacing)

    def points(self, s):
        parts = list(_inside_mesh(self.id, self.params, s)[2])
        if not any(len(p) for p in parts):
            raise NodeError(self.id, f"{self.params.file}: no lattice point of spacing {s:g} "
                            "lies inside the mesh (it is thinner than the spacing)", "spacing")
        return torch.cat(parts)

    def corners(self):
        return list(meshes.bounds(meshes.load_mesh(self.id, self.params)[0]))

class Merge(Node):
    type_name = "particles.merge"
    description = "Joins particle sets of the same resolution into one"
    inputs = {"particles": Port(PARTICLES, multiple=True)}
    outputs = {"particles": Port(PARTICLES)}

    def static(self, inputs):
        sizes = inputs.get("particles")
        if not sizes:
            return {}
        parts = tuple(p for size in sizes for p in size.parts)
        return {"particles": ParticleSize(sizes[0].spacing, sizes[0].support, parts)}

    def run(self, ctx, particles):
        first = particles[0]
        for other in particles[1:]:
            for attr in ("spacing", "support", "rest_density", "mass", "cell_side"):
                a, b = getattr(first, attr), getattr(other, attr)
                if not math.isclose(a, b, rel_tol=1e-9):
                    raise NodeError(self.id, f"inputs differ in {attr} ({a} vs {b}); "
                                    "give every emitter the same spacing and material")
        x = torch.cat([p.x for p in particles])
        v = torch.cat([p.v for p in particles])
        ids = torch.arange(x.shape[0], dtype=torch.int64, device=x.device)
        return {"particles": replace(first, x=x, v=v, ids=ids)}
