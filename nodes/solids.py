"""Solid shapes of a boundary: what the fluid may not enter, and how a particle is put back.

A :class:`~sphgraph.nodes.types.Boundary` is its samples (positions and psi, the part the SPH
sums see, nodes/boundary.py) plus a tuple of solids, the part the integrator sees: after each
position update every solid's ``collide`` puts a particle that has entered it back on its
surface and removes the velocity component into it, whatever the speed (the clamp does not
depend on dt). A solid declares:

* ``signed_distance(x)``: the distance of each point to the solid's surface, positive on the
  fluid side, negative inside the solid (used to drop a new solid's samples that fall inside
  another solid and to check that no fluid starts inside one);
* ``collide(x_old, x, v, margin)``: positions and velocities after the step with every particle
  kept ``margin`` outside the solid.

Shapes here: :class:`BoxContainer` (the tank: the fluid stays inside an axis-aligned box) and
:class:`BoxSolid` (an axis-aligned box obstacle the fluid stays out of). A mesh obstacle plugs
in as another subclass (signed distance, closest surface point and normal); the base class's
``collide`` projects by the signed distance along its gradient, which is exact for particles
that do not cross the solid in one step, and a subclass that can test the straight path of a
step (as :class:`BoxSolid` does) catches those too.

The boxes' collisions run on the CPU as native kernels (``native_solids.cpp``: one pass over
the particles, the torch bodies' arithmetic bit for bit; ``SPHGRAPH_NATIVE=0`` or no compiler:
the torch bodies, :func:`clamp_to_box_torch` and :meth:`BoxSolid.collide_torch`).
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import torch

from sphgraph.nodes import native_pairs
from sphgraph.nodes.native_build import SOLID_KERNELS

Vec3 = tuple[float, float, float]


class Solid:
    """A shape the fluid may not enter (see the module docstring)."""

    def signed_distance(self, x: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def closest(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(closest surface points, unit normals pointing to the fluid side), (N, 3) each."""
        raise NotImplementedError

    def collide(self, x_old: torch.Tensor, x: torch.Tensor, v: torch.Tensor, margin: float):
        """Every particle closer than ``margin`` to the solid (or inside it) is moved to
        ``margin`` outside along the normal; its velocity loses the component into the solid."""
        d = self.signed_distance(x)
        hit = d < margin
        if not bool(hit.any()):
            return x, v
        point, n = self.closest(x[hit])
        vn = (v[hit] * n).sum(-1, keepdim=True)
        x, v = x.clone(), v.clone()
        x[hit] = point + margin * n
        v[hit] = v[hit] - vn.clamp_max(0.0) * n
        return x, v


def _box_tensors(lo: Vec3, hi: Vec3, like: torch.Tensor, margin: float | None = None,
                 inward: bool = False):
    """The corners as tensors of ``like``'s dtype and device: as given (``margin`` None), or
    moved by ``margin`` by tensor arithmetic, outward (lo - margin, hi + margin) or ``inward``
    (lo + margin, hi - margin). Made once per box, margin (its sign too: -0.0 and 0.0 move a
    -0.0 corner differently), direction, dtype and device: two small tensors a step and solid
    saved; nothing writes into them."""
    key = None if margin is None else (float(margin), math.copysign(1.0, margin))
    return _corners(tuple(lo), tuple(hi), key, inward, like.dtype, like.device)


@functools.lru_cache(maxsize=64)
def _corners(lo: Vec3, hi: Vec3, margin: tuple[float, float] | None, inward: bool,
             dtype: torch.dtype, device: torch.device):
    lo_t = torch.tensor(lo, dtype=dtype, device=device)
    hi_t = torch.tensor(hi, dtype=dtype, device=device)
    if margin is None:
        return lo_t, hi_t
    m = margin[0]
    return (lo_t + m, hi_t - m) if inward else (lo_t - m, hi_t + m)


def native_kernels(*tensors: torch.Tensor):
    """The compiled box-collision kernels when ``tensors`` are CPU float32 or float64 tensors
    of one dtype and ``SPHGRAPH_NATIVE`` is not ``0``; else None (the torch bodies run)."""
    if not native_pairs.enabled() or not native_pairs.usable(tensors):
        return None
    return SOLID_KERNELS.module_or_warn("the torch path for the box collisions")


def clamp_to_box(x: torch.Tensor, v: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor):
    """Positions clamped into [lo, hi] axis by axis; the velocity component out of the box is
    removed on every clamped axis (the native kernel on the CPU)."""
    ext = native_kernels(x, v, lo, hi)
    if ext is not None:
        return tuple(ext.clamp_to_box(x, v, lo, hi))
    return clamp_to_box_torch(x, v, lo, hi)


def clamp_to_box_torch(x: torch.Tensor, v: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor):
    """:func:`clamp_to_box` by tensor operations (any device; the native kernel's reference)."""
    below, above = x < lo, x > hi
    x = torch.where(below, lo, torch.where(above, hi, x))
    v = torch.where(below, v.clamp_min(0.0), torch.where(above, v.clamp_max(0.0), v))
    return x, v


@dataclass(frozen=True)
class BoxContainer(Solid):
    """The inside of the box [lo, hi] is the fluid's: the tank's walls."""

    lo: Vec3
    hi: Vec3

    def signed_distance(self, x):
        lo, hi = _box_tensors(self.lo, self.hi, x)
        return torch.minimum(x - lo, hi - x).min(-1).values

    def collide(self, x_old, x, v, margin):
        return clamp_to_box(x, v, *_box_tensors(self.lo, self.hi, x, margin, inward=True))


@dataclass(frozen=True)
class BoxSolid(Solid):
    """An axis-aligned box [lo, hi] the fluid stays out of (an obstacle)."""

    lo: Vec3
    hi: Vec3

    def signed_distance(self, x):
        lo, hi = _box_tensors(self.lo, self.hi, x)
        q = torch.maximum(lo - x, x - hi)              # > 0 on the axes where x is outside
        outside = q.clamp_min(0.0).norm(dim=-1)
        inside = q.max(-1).values.clamp_max(0.0)       # <= 0: minus the depth below the surface
        return outside + inside

    def closest(self, x):
        """For points inside: the nearest face (its point and outward normal)."""
        lo, hi = _box_tensors(self.lo, self.hi, x)
        depth = torch.cat([x - lo, hi - x], -1)        # (N, 6): distance inside to each face
        face = depth.argmin(-1)
        axis, upper = face % 3, face >= 3
        point = x.clone()
        rows = torch.arange(x.shape[0], device=x.device)
        point[rows, axis] = torch.where(upper, hi[axis], lo[axis])
        n = torch.zeros_like(x)
        n[rows, axis] = torch.where(upper, 1.0, -1.0).to(x.dtype)
        return point, n

    def collide(self, x_old, x, v, margin):
        """Exact for any step length: a particle whose straight path x_old -> x enters the box
        (grown by ``margin``) stops where it enters, on that face, and loses its velocity
        component into the face (the slab test of Kay & Kajiya 1986, "Ray tracing complex
        scenes", SIGGRAPH). A particle already inside at x_old leaves by the nearest face. On
        the CPU the native kernel (the same arithmetic, bit for bit), else
        :meth:`collide_torch`."""
        lo, hi = _box_tensors(self.lo, self.hi, x, margin)
        ext = native_kernels(x, x_old, v)
        if ext is not None:
            return tuple(ext.box_solid_collide(x_old, x, v, lo, hi))
        return self._collide_torch(x_old, x, v, lo, hi)

    def collide_torch(self, x_old, x, v, margin):
        """:meth:`collide` by tensor operations (any device; the native kernel's reference)."""
        return self._collide_torch(x_old, x, v, *_box_tensors(self.lo, self.hi, x, margin))

    def _collide_torch(self, x_old, x, v, lo, hi):
        d = x - x_old
        inside_new = ((x > lo) & (x < hi)).all(-1)
        crosses = ((torch.minimum(x_old, x) < hi) & (torch.maximum(x_old, x) > lo)).all(-1)
        cand = inside_new | crosses
        if not bool(cand.any()):
            return x, v
        idx = cand.nonzero().squeeze(1)
        x0, dd, x1, vv = x_old[idx], d[idx], x[idx], v[idx]
        safe = torch.where(dd == 0, torch.ones_like(dd), dd)
        t_lo, t_hi = (lo - x0) / safe, (hi - x0) / safe
        t_near = torch.where(dd == 0, torch.full_like(dd, -torch.inf), torch.minimum(t_lo, t_hi))
        t_far = torch.where(dd == 0, torch.full_like(dd, torch.inf), torch.maximum(t_lo, t_hi))
        inside_old = ((x0 > lo) & (x0 < hi)).all(-1)
        # on an axis with no motion the path is inside the slab for all t, or never
        in_slab = ((x0 > lo) & (x0 < hi)) | (dd != 0)
        t_enter, axis = t_near.max(-1)
        t_exit = t_far.min(-1).values
        entered = (~inside_old) & in_slab.all(-1) & (t_enter < t_exit) & (t_enter >= 0) \
            & (t_enter <= 1)
        out_x, out_v = x1.clone(), vv.clone()
        if bool(entered.any()):
            e = entered.nonzero().squeeze(1)
            ax = axis[e]
            from_below = dd[e, ax] > 0                  # moving up the axis: met the lo face
            pos = x0[e] + t_enter[e].unsqueeze(-1) * dd[e]
            pos[torch.arange(e.numel(), device=x.device), ax] = torch.where(from_below, lo[ax],
                                                                            hi[ax])
            vel = vv[e].clone()
            r = torch.arange(e.numel(), device=x.device)
            va = vel[r, ax]
            vel[r, ax] = torch.where(from_below, va.clamp_max(0.0), va.clamp_min(0.0))
            out_x[e], out_v[e] = pos, vel
        stuck = inside_old & ((x1 > lo) & (x1 < hi)).all(-1)
        if bool(stuck.any()):
            s = stuck.nonzero().squeeze(1)
            point, n = BoxSolid(tuple(lo.tolist()), tuple(hi.tolist())).closest(x1[s])
            vn = (vv[s] * n).sum(-1, keepdim=True)
            out_x[s] = point
            out_v[s] = vv[s] - vn.clamp_max(0.0) * n
        x, v = x.clone(), v.clone()
        x[idx], v[idx] = out_x, out_v
        return x, v


class GridSolid(Solid):
    """A solid given by its signed distance sampled on a regular grid (a mesh obstacle: the
    values come from the exact distance to the mesh, nodes/meshes.py), read by trilinear
    interpolation; beyond the grid, the distance to the grid's box plus the smallest value on
    its faces (a lower bound of the distance to the solid, which lies inside the grid).

    ``collide`` is exact for any step length up to the grid's interpolation error, which the
    builder measures against the exact distance and passes as ``tolerance``: the particles kept
    ``margin + tolerance`` off the interpolated surface stay off the exact one. A particle whose
    straight path x_old -> x may meet the solid (the path is longer than its distance at x_old)
    is traced along it by sphere tracing (Hart 1996, "Sphere tracing: a geometric method for the
    antialiased ray tracing of implicit surfaces", The Visual Computer 12(10)): steps of the
    distance itself, which never cross the surface; where the path meets it the particle stops
    on the surface and loses its velocity component into it. Any particle then closer than the
    margin is moved out along the distance's gradient (the base class's projection, iterated).
    """

    def __init__(self, origin: Vec3, cell: float, values: torch.Tensor, tolerance: float = 0.0):
        self.origin, self.cell, self.tolerance = tuple(origin), float(cell), float(tolerance)
        self.values = values.to(torch.float64).contiguous()          # (nx, ny, nz)
        shape = self.values.shape
        self.hi = tuple(o + (n - 1) * self.cell for o, n in zip(self.origin, shape))
        faces = [self.values[0], self.values[-1], self.values[:, 0], self.values[:, -1],
                 self.values[:, :, 0], self.values[:, :, -1]]
        self.floor = float(min(float(f.min()) for f in faces))
        self._on = {}

    def _grid(self, like: torch.Tensor):
        key = (like.device, like.dtype)
        if key not in self._on:    # a per-device copy of constant data, not state
            self._on[key] = (self.values.to(device=like.device, dtype=like.dtype).reshape(-1),
                             *_box_tensors(self.origin, self.hi, like))
        return self._on[key]

    def signed_distance(self, x):
        flat, lo, hi = self._grid(x)
        nx, ny, nz = self.values.shape
        xc = torch.minimum(torch.maximum(x, lo), hi)
        u = (xc - lo) / self.cell
        top = torch.tensor([nx - 2, ny - 2, nz - 2], device=x.device)
        i0 = torch.minimum(u.floor().long(), top).clamp_min(0)
        f = (u - i0.to(u.dtype)).clamp(0.0, 1.0)
        out = torch.zeros(x.shape[0], dtype=x.dtype, device=x.device)
        for dx in (0, 1):
            wx = f[:, 0] if dx else 1 - f[:, 0]
            for dy in (0, 1):
                wy = f[:, 1] if dy else 1 - f[:, 1]
                for dz in (0, 1):
                    wz = f[:, 2] if dz else 1 - f[:, 2]
                    k = ((i0[:, 0] + dx) * ny + i0[:, 1] + dy) * nz + i0[:, 2] + dz
                    out = out + wx * wy * wz * flat[k]
        away = (x - xc).norm(dim=-1)
        return torch.where(away > 0, away + self.floor, out)

    def closest(self, x):
        """First-order closest points: x minus the distance along the normalised central-
        difference gradient (half a grid cell either side)."""
        h = 0.5 * self.cell
        eye = torch.eye(3, dtype=x.dtype, device=x.device) * h
        g = torch.stack([self.signed_distance(x + eye[a]) - self.signed_distance(x - eye[a])
                         for a in range(3)], -1)
        n = g / g.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        return x - self.signed_distance(x).unsqueeze(-1) * n, n

    def collide(self, x_old, x, v, margin):
        keep = margin + self.tolerance
        d_old = self.signed_distance(x_old)
        step = (x - x_old).norm(dim=-1)
        cand = (step > d_old - keep) & (step > 0)
        if bool(cand.any()):
            idx = cand.nonzero().squeeze(1)
            x, v = x.clone(), v.clone()
            x[idx], v[idx] = self._trace(x_old[idx], x[idx], v[idx], d_old[idx], keep)
        for _ in range(3):
            d = self.signed_distance(x)
            hit = d < keep * (1 - 1e-6)
            if not bool(hit.any()):
                break
            _, n = self.closest(x[hit])
            x, v = x.clone(), v.clone()
            x[hit] = x[hit] + (keep - d[hit]).unsqueeze(-1) * n
            vn = (v[hit] * n).sum(-1, keepdim=True)
            v[hit] = v[hit] - vn.clamp_max(0.0) * n
        return x, v

    def _trace(self, x0, x1, v, d0, keep, iterations: int = 48):
        """Sphere-trace x0 -> x1 against the level set ``keep / 2`` (the particles start
        at ``keep`` or more); returns positions stopped where they meet it, velocities without
        the component into the surface there."""
        seg = x1 - x0
        length = seg.norm(dim=-1).clamp_min(1e-30)
        t = torch.zeros_like(length)
        d = d0
        level = 0.5 * keep
        active = (d > level) & (t < 1)
        met = torch.zeros_like(active)
        for _ in range(iterations):
            if not bool(active.any()):
                break
            t = torch.where(active, t + (d - level).clamp_min(0.0) / length + 1e-12, t)
            p = x0 + t.clamp_max(1.0).unsqueeze(-1) * seg
            d = self.signed_distance(p)
            now = active & (t < 1) & (d <= level * 1.05)
            met |= now
            active &= (t < 1) & ~now
        if not bool(met.any()):
            return x1, v
        p = x0[met] + t[met].clamp_max(1.0).unsqueeze(-1) * seg[met]
        _, n = self.closest(p)
        vn = (v[met] * n).sum(-1, keepdim=True)
        x1, v = x1.clone(), v.clone()
        x1[met] = p + (keep - self.signed_distance(p)).unsqueeze(-1) * n
        v[met] = v[met] - vn.clamp_max(0.0) * n
        return x1, v
