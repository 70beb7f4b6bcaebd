"""Accelerations from the SPH momentum equation, one function and one node per term.

* pressure, symmetric form (Monaghan 1992, eq. 3.3) with the spiky gradient (Mueller 2003, eq. 21):
      a_i = - sum_j m (p_i / rho_i^2 + p_j / rho_j^2) grad W_ij
            - sum_b psi_b p_i / rho_i^2 grad W_ib          (boundary samples, Akinci et al.
                                                             2012, eq. 9)
  with grad W normalised on the particles' lattice (nodes/kernels.py,
  ``spiky_gradient_normalisation``: 1 / 0.947 at h = 2 spacings), so that the force of a
  linear pressure field is exact on the lattice and a resting column holds at rho0 g (H - y).
  The wall term keeps Akinci's factor 1: full pressure mirroring (factor 2) is not the gradient
  of the density's energy and made a resting column gain energy until it boiled.
* viscosity, Laplacian form (Mueller 2003, eq. 14):
      a_i = mu / rho_i sum_j m (v_j - v_i) / rho_j lap W_ij
* artificial viscosity in kinematic form (Monaghan 2005, eq. 6.9 with d = 3):
      a_i = 2 (d + 2) nu sum_j m / rho_j (v_ij . x_ij) / (|x_ij|^2 + 0.01 h^2) grad W_ij
  and the same term against the samples of no-slip walls, which are at rest (v_b = 0: the
  wall friction of Morris, Fox & Zhu 1997, J. Comput. Phys. 136, 214-226, in Monaghan's form,
  as DualSPHysics applies its viscosity between fluid and boundary particles):
      a_i += 2 (d + 2) nu_b sum_b psi_b / rho0 (v_i . x_ib) / (|x_ib|^2 + 0.01 h^2) grad W_ib
* gravity: a_i = g
"""
from __future__ import annotations

import functools
import math

import torch
from pydantic import Field

from sphgraph.graph import Node, NodeParams, Port
from sphgraph.nodes import triton_pairs
from sphgraph.nodes.errors import InputMismatch
from sphgraph.nodes.kernels import RADIUS_FLOOR, poly6_coefficient, spiky_gradient_coefficient, \
    spiky_gradient_normalisation, viscosity_laplacian_coefficient
from sphgraph.nodes.pairs import PairBody, PairScale, axis_rows, blocked_sum, boundary_pairs, \
    fluid_pairs, pair_scale, same_particles
from sphgraph.nodes.types import BOUNDARY, FLOAT, NEIGHBOURS, PARTICLES, SCALAR_FIELD, \
    VECTOR_FIELD, Boundary, Neighbours, Particles, Vec3


# -- per-block arithmetic of the pair passes (nodes.pairs.blocked_sum) ----------------------------
# Offsets come axis by axis, dxt (3, p), and vectors per particle as rows, vt (3, n).

def _spiky(r: torch.Tensor, h: float) -> torch.Tensor:
    """spiky_grad_scale written out (one expression, so that torch.compile fuses it)."""
    q = (h - r).clamp_min(0.0)
    return q * q * spiky_gradient_coefficient(h) / r.clamp_min(RADIUS_FLOOR * h)


def _rows(vt: torch.Tensor, i: torch.Tensor):
    return [vt[k].index_select(0, i) for k in range(3)]


def _dot(a, dxt: torch.Tensor) -> torch.Tensor:
    return a[0] * dxt[0] + a[1] * dxt[1] + a[2] * dxt[2]


def _spiky_or_scale(r: torch.Tensor, h: float | None) -> torch.Tensor:
    """The pair's spiky gradient scale: computed from r, or ``r`` itself when ``h`` is None (a
    scale the solver computed once for the step's geometry, ``pressure_scales``)."""
    return r if h is None else _spiky(r, h)


def _pressure_body(dxt, r, i, j, dpi, h: float | None, c: float):
    """c (dpi_i + dpi_j) gradW_spiky(dx_ij), c = -m."""
    coef = (dpi.index_select(0, i) + dpi.index_select(0, j)) * _spiky_or_scale(r, h) * c
    return dxt * coef


def _pressure_wall_body(dxt, r, bi, bj, dpi, psi, h: float | None):
    """-psi_b dpi_i gradW_spiky(dx_ib) (Akinci's wall term)."""
    coef = dpi.index_select(0, bi) * psi.index_select(0, bj) * _spiky_or_scale(r, h)
    return dxt * (-coef)


def _pressure_wall_adami_body(dxt, r, bi, bj, dpi, psi, pb, h: float | None,
                              inv_rho0_sq: float):
    """-psi_b (dpi_i + p_b / rho0^2) gradW_spiky(dx_ib)."""
    dp = dpi.index_select(0, bi) + pb.index_select(0, bj) * inv_rho0_sq
    coef = dp * psi.index_select(0, bj) * _spiky_or_scale(r, h)
    return dxt * (-coef)


def _wall_pressure_body(dxt, r, bi, pressure, rho, at, h: float, c: float):
    """(p_f W_bf - rho_f (a_f . dx_fb) W_bf, W_bf) per fluid-wall pair: numerator and weight of
    Adami's extrapolation (W: poly6, c = 315 / (64 pi h^9))."""
    d = (h * h - r * r).clamp_min(0.0)
    w = d * d * d * c
    head = _dot(_rows(at, bi), dxt) * rho.index_select(0, bi)
    return torch.stack([(pressure.index_select(0, bi) - head) * w, w])


def _artificial_body(dxt, r, i, j, vt, rho, h: float, c: float):
    """c / rho_j (v_ij . x_ij) / (r^2 + 0.01 h^2) gradW_spiky, c = 10 nu m."""
    vi, vj = _rows(vt, i), _rows(vt, j)
    vdotx = (vi[0] - vj[0]) * dxt[0] + (vi[1] - vj[1]) * dxt[1] + (vi[2] - vj[2]) * dxt[2]
    coef = vdotx * _spiky(r, h) / (rho.index_select(0, j) * (r * r + 0.01 * h * h)) * c
    return dxt * coef


def _artificial_wall_body(dxt, r, bi, bj, vt, psi, h: float, c: float):
    vdotx = _dot(_rows(vt, bi), dxt)
    coef = psi.index_select(0, bj) * vdotx / (r * r + 0.01 * h * h) * _spiky(r, h) * c
    return dxt * coef


def _laplacian_body(r, i, j, vt, rho, h: float, c: float):
    """m / rho_j lap W_visc(r) (v_j - v_i), c = m 45 / (pi h^6)."""
    w = (h - r).clamp_min(0.0) * c / rho.index_select(0, j)
    vi, vj = _rows(vt, i), _rows(vt, j)
    return torch.stack([(vj[k] - vi[k]) * w for k in range(3)])


# each term once, with the native kernel that sums it (nodes.native_pairs)
PRESSURE = PairBody(_pressure_body, native="pressure")
PRESSURE_WALL = PairBody(_pressure_wall_body, native="pressure_wall")
PRESSURE_WALL_ADAMI = PairBody(_pressure_wall_adami_body, native="pressure_wall_adami")
WALL_PRESSURE = PairBody(_wall_pressure_body, native="wall_pressure")
ARTIFICIAL = PairBody(_artificial_body, native="artificial")
ARTIFICIAL_WALL = PairBody(_artificial_wall_body, native="artificial_wall")
LAPLACIAN = PairBody(_laplacian_body, native="laplacian")
SPIKY = PairScale(_spiky, native="spiky")      # the pressure passes' per-pair scale


def _axes(t: torch.Tensor) -> torch.Tensor:
    """(P, 3) offsets as (3, P) rows (a view for pair_geometry's storage)."""
    return t.t()


# -- the public functions -------------------------------------------------------------------------

def wall_pressure(p: Particles, nb: Neighbours, boundary: Boundary, pressure: torch.Tensor,
                  rho: torch.Tensor, accel: torch.Tensor) -> torch.Tensor:
    """Pressure of each wall sample, extrapolated from the fluid around it (Adami, Hu & Adams
    2012, eq. 27): p_b = (sum_f p_f W_bf + sum_f rho_f (a_f . (x_b - x_f)) W_bf) / sum_f W_bf,
    with a_f the fluid's non-pressure acceleration (gravity, for a fluid at rest)."""
    m = boundary.x.shape[0]
    nd = blocked_sum(nb.bj, m, WALL_PRESSURE, (_axes(nb.bdx), nb.br, nb.bi),
                     (pressure, rho, axis_rows(accel), p.support,
                      poly6_coefficient(p.support)), 2)
    return (nd[:, 0] / nd[:, 1].clamp_min(1e-30)).clamp_min(0.0)


def pressure_scales(p: Particles, nb: Neighbours, boundary: Boundary | None):
    """The spiky gradient scale of every fluid pair and wall pair at the step's geometry, for
    a solver that evaluates the pressure force several times in one step (PCISPH, DFSPH):
    ``pressure_acceleration(..., scales=...)`` then reads them instead of computing them in
    every pass, with the same values (the sums are the same bit for bit)."""
    h = p.support
    walls = boundary is not None and nb.bi.numel() > 0
    return pair_scale(SPIKY, nb.r, h), (pair_scale(SPIKY, nb.br, h) if walls else None)


def pressure_acceleration(p: Particles, nb: Neighbours, boundary: Boundary | None,
                          rho: torch.Tensor, pressure: torch.Tensor,
                          x: torch.Tensor | None = None,
                          accel: torch.Tensor | None = None, scales=None) -> torch.Tensor:
    """``scales``: ``pressure_scales(p, nb, boundary)`` of this step (only at the step's own
    positions, ``x`` None)."""
    same_particles(p, nb, density=rho, pressure=pressure, accel=accel)
    if scales is not None and x is not None:
        raise ValueError("pressure_acceleration: scales hold the step's geometry, not x's")
    h = p.support
    k = spiky_gradient_normalisation(p.spacing, h)
    dpi = pressure * k / (rho * rho)
    dx, r = fluid_pairs(p, nb, x)
    if triton_pairs.enabled(r.device):       # opt-in (SPHGRAPH_TRITON): nodes/triton_pairs
        a = triton_pairs.pressure_row_sums(nb.rows.offsets, nb.j, dx, r, dpi, h,
                                           -p.mass * spiky_gradient_coefficient(h),
                                           RADIUS_FLOOR * h)
    else:
        sr, sh = (r, h) if scales is None else (scales[0], None)
        a = blocked_sum(nb.rows, p.n, PRESSURE, (_axes(dx), sr, nb.i, nb.j), (dpi, sh, -p.mass),
                        3)
    if boundary is not None and nb.bi.numel():
        dxb, rb = boundary_pairs(p, boundary, nb, x)
        sr, sh = (rb, h) if scales is None or scales[1] is None else (scales[1], None)
        pair_args = (_axes(dxb), sr, nb.bi, nb.bj)
        if accel is not None:
            pb = wall_pressure(p, nb, boundary, pressure, rho, accel)
            a = a + blocked_sum(nb.wall_rows, p.n, PRESSURE_WALL_ADAMI, pair_args,
                                (dpi, boundary.psi, pb, sh,
                                 k / (p.rest_density * p.rest_density)), 3)
        else:
            a = a + blocked_sum(nb.wall_rows, p.n, PRESSURE_WALL, pair_args,
                                (dpi, boundary.psi, sh), 3)
    return a


def laplacian_viscosity(p: Particles, nb: Neighbours, rho: torch.Tensor, mu: float) -> torch.Tensor:
    same_particles(p, nb, density=rho)
    _, r = fluid_pairs(p, nb)
    c = p.mass * viscosity_laplacian_coefficient(p.support)
    a = blocked_sum(nb.rows, p.n, LAPLACIAN, (r, nb.i, nb.j),
                    (axis_rows(p.v), rho, p.support, c), 3)
    return a * (mu / rho).unsqueeze(-1)


def artificial_viscosity(p: Particles, nb: Neighbours, boundary: Boundary | None,
                         rho: torch.Tensor, nu: float, nu_boundary: float | None) -> torch.Tensor:
    """``nu_boundary``: the wall term's viscosity on every sample; None: ``nu`` on the samples
    of no-slip walls (``boundary.psi_no_slip``), none on free-slip ones."""
    same_particles(p, nb, density=rho)
    h = p.support
    dx, r = fluid_pairs(p, nb)
    vt = axis_rows(p.v)
    a = blocked_sum(nb.rows, p.n, ARTIFICIAL, (_axes(dx), r, nb.i, nb.j),
                    (vt, rho, h, 10.0 * nu * p.mass), 3)
    psi, nu_b = wall_friction(boundary, nu, nu_boundary)
    if psi is not None and nu_b > 0 and nb.bi.numel():
        dxb, rb = boundary_pairs(p, boundary, nb)
        a = a + blocked_sum(nb.wall_rows, p.n, ARTIFICIAL_WALL, (_axes(dxb), rb, nb.bi, nb.bj),
                            (vt, psi, h, 10.0 * nu_b / p.rest_density), 3)
    return a


def wall_friction(boundary: Boundary | None, nu: float, nu_boundary: float | None):
    """(psi of the samples the wall term acts on, zero elsewhere; its viscosity), or
    (None, 0) when no sample has friction."""
    if boundary is None:
        return None, 0.0
    if nu_boundary is not None:
        return boundary.psi, nu_boundary
    if boundary.psi_no_slip is None:
        return None, 0.0
    return boundary.psi_no_slip, nu


def total(accels: list[torch.Tensor] | None, like: torch.Tensor) -> torch.Tensor:
    """The sum of several accelerations in the order given (zero for none)."""
    out = torch.zeros_like(like)
    for a in accels or []:
        if tuple(a.shape) != tuple(like.shape):
            raise InputMismatch(f"an accel input has {a.shape[0]} rows but its particles are "
                                f"{like.shape[0]}")
        out = out + a
    return out


class PressureForce(Node):
    """The pressure term alone, for graphs that compose a solver from nodes (eos.* ->
    force.pressure -> timestep.cfl is solver.wcsph, tests/data/wcsph_composed.json)."""

    type_name = "force.pressure"
    description = "Pressure acceleration, symmetric spiky-gradient form, Akinci boundary term " \
                  "(Adami wall pressure when the other accelerations are wired)"
    inputs = {"particles": Port(PARTICLES), "neighbours": Port(NEIGHBOURS),
              "density": Port(SCALAR_FIELD), "pressure": Port(SCALAR_FIELD),
              "boundary": Port(BOUNDARY, optional=True),
              "accel": Port(VECTOR_FIELD, "the non-pressure accelerations (gravity, viscosity): "
                            "wired, the walls take Adami's extrapolated pressure and 'total' is "
                            "their sum plus this term", optional=True, multiple=True)}
    outputs = {"accel": Port(VECTOR_FIELD, "the pressure acceleration [m/s^2]"),
               "total": Port(VECTOR_FIELD, "the wired accelerations plus the pressure "
                             "acceleration (what a solver gives the integrator) [m/s^2]")}

    def run(self, ctx, particles, neighbours, density, pressure, boundary=None, accel=None):
        a_np = total(accel, particles.x) if accel else None
        a_p = pressure_acceleration(particles, neighbours, boundary, density, pressure,
                                    accel=a_np)
        return {"accel": a_p, "total": a_p if a_np is None else a_np + a_p}


VISCOSITY_OUTPUTS = {
    "accel": Port(VECTOR_FIELD),
    "dt_limit": Port(FLOAT, "the viscous step limit 0.125 d^2 / nu [s]: wire it to the solver's "
                     "dt_limit so that the adaptive step holds at any viscosity"),
}


def viscous_dt_limit(spacing: float, nu: float) -> float:
    """Largest stable step of explicit viscosity, 0.125 d^2 / nu (Monaghan 1992, sec. 10.3)."""
    return 0.125 * spacing * spacing / nu if nu > 0 else math.inf


class LaplacianViscosityParams(NodeParams):
    mu: float = Field(0.05, ge=0, le=1e4, description="dynamic viscosity [Pa s]")


class LaplacianViscosity(Node):
    type_name = "force.viscosity_laplacian"
    description = "Viscosity with the Laplacian of the viscosity kernel (Mueller 2003, eq. 14)"
    inputs = {"particles": Port(PARTICLES), "neighbours": Port(NEIGHBOURS),
              "density": Port(SCALAR_FIELD)}
    outputs = VISCOSITY_OUTPUTS
    Params = LaplacianViscosityParams

    def run(self, ctx, particles, neighbours, density):
        nu = self.params.mu / particles.rest_density
        return {"accel": laplacian_viscosity(particles, neighbours, density, self.params.mu),
                "dt_limit": viscous_dt_limit(particles.spacing, nu)}


class ArtificialViscosityParams(NodeParams):
    nu: float = Field(1e-4, ge=0, le=10, description="kinematic viscosity [m^2/s] "
                      "(water is 1e-6; SPH needs more for stability at coarse spacing)")
    boundary_nu: float | None = Field(None, ge=0, le=10, description="kinematic viscosity "
                                      "against every wall sample [m^2/s]; default: nu at the "
                                      "walls the boundary marks no_slip, none at free-slip ones")


# a node's declaration (type, ports, params): the shape every node shares, boilerplate by design
class ArtificialViscosity(Node):
    type_name = "force.viscosity_artificial"
    description = "Artificial viscosity in kinematic form (Monaghan 2005, eq. 6.9)"
    inputs = {"particles": Port(PARTICLES), "neighbours": Port(NEIGHBOURS),
              "density": Port(SCALAR_FIELD), "boundary": Port(BOUNDARY, optional=True)}
    outputs = VISCOSITY_OUTPUTS
    Params = ArtificialViscosityParams

    def run(self, ctx, particles, neighbours, density, boundary=None):
        params = self.params
        return {"accel": artificial_viscosity(particles, neighbours, boundary, density, params.nu,
                                              params.boundary_nu),
                "dt_limit": viscous_dt_limit(particles.spacing,
                                             max(params.nu, params.boundary_nu or 0.0))}


class GravityParams(NodeParams):
    g: Vec3 = Field((0.0, -9.81, 0.0), description="gravitational acceleration [m/s^2]")


class Gravity(Node):
    type_name = "force.gravity"
    description = "Uniform gravity"
    inputs = {"particles": Port(PARTICLES)}
    outputs = {"accel": Port(VECTOR_FIELD)}
    Params = GravityParams

    def run(self, ctx, particles):
        g = _constant_vector(tuple(self.params.g), particles.x.dtype, particles.device)
        return {"accel": g.expand(particles.n, 3)}


@functools.lru_cache(maxsize=16)
def _constant_vector(g: tuple[float, float, float], dtype: torch.dtype,
                     device: torch.device) -> torch.Tensor:
    """A constant (3,) tensor, made once per value, dtype and device (read, never written)."""
    return torch.tensor(g, dtype=dtype, device=device)
