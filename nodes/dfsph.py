"""Divergence-free SPH (Bender & Koschier 2015, "Divergence-Free Smoothed Particle
Hydrodynamics", SCA; 2017, "Divergence-Free SPH for Incompressible and Viscous Fluids", IEEE TVCG
23(3), Algorithms 1-3): two velocity solvers per step that share one per-particle factor alpha_i.

Pressure as a velocity correction (2017, eqs. 9 and 12). With kappa_i = p_i / rho_i, the
pressure force of nodes/forces.py changes the velocities by

    v_i <- v_i + dt a_p(p = kappa rho),
    a_p_i = - sum_j m (kappa_i/rho_i + kappa_j/rho_j) grad'W_ij
            - sum_b psi_b kappa_i/rho_i grad'W_ib   (+ the Adami wall pressure)

and the density by the continuity equation (the exact time derivative of the summation density)

    Drho_i/Dt = sum_j m (v_i - v_j) . gradW_ij + sum_b psi_b v_i . gradW_ib.

gradW is the density kernel's gradient (poly6), grad'W the pressure force's (spiky). Keeping only
particle i's own kappa, a change kappa_i changes rho_i by -dt^2 kappa_i / alpha_i with

    alpha_i = rho_i / ( sum_k m grad'W_ik . sum_k m gradW_ik + sum_j m^2 grad'W_ij . gradW_ij )
                                                              (2017, eq. 11, the mixed-kernel form)

where k runs over fluid neighbours and wall samples (psi_b for m: the walls receive no velocity,
so they appear in the first product only). The denominator is floored at 0.1 of the prototype
particle's (a full lattice neighbourhood, as PCISPH's delta): alpha is at most 10x a full
neighbourhood's. Where the gradient sums cancel (fluid and wall samples around the particle)
and it has few fluid neighbours, or one of them almost on top of it (the poly6 gradient
vanishes at r = 0, the pressure force's spiky gradient does not), the denominator, the
particle's own density response to its pressure, is tiny while its pressure still pushes its
neighbours with the full spiky gradient: the Jacobi row is far from diagonally dominant. With
the former floor (1e-3) such a particle took an alpha 800x the prototype's and one Jacobi
update of the divergence solve gave its neighbour 52 m/s (SPHERIC Test 2, docs/solvers.md).

The two solvers (the paper's Algorithms 2 and 3), each a projected Jacobi iteration on kappa:

    divergence-free:  r = dt Drho/Dt(v),             kappa_v <- max(kappa_v + omega alpha r/dt^2, 0)
                      v = v_n + dt a_p(kappa_v rho),  until mean max(r, 0) / rho0 < eta_v
    constant-density: r = rho + dt Drho/Dt(v*) - rho0, kappa <- max(kappa + omega alpha r/dt^2, 0)
                      v* = v_div + dt a_np + dt a_p(kappa rho), until mean max(r, 0)/rho0 < eta

Two departures from the paper's update kappa_i = max(r_i, 0) alpha_i / dt^2, both measured
(docs/solvers.md): (1) the relaxation omega (default 0.5, the value IISPH relaxes its Jacobi
iteration with, Ihmsen et al. 2014): for this kernel pair at h = 2 d the iteration matrix alpha A
has eigenvalues up to about 3.2 (lattice and settled column alike), so omega = 1 diverges for the
stiffest modes and omega must stay under 2 / 3.2; (2) the clamp acts on the accumulated kappa (no
tension at the free surface) instead of on each increment, so that an overshoot is taken back by
the next iteration (PCISPH clamps its accumulated pressure the same way). With omega = 1 and
increments clamped (the paper's form) the hydrostatic column never came to rest.

Time stepping. The node runs at the start of a step, after the neighbour search and density at
the new positions, which is where the paper's divergence solve (end of its step, after the
positions update and the new alpha) falls: here it is the first stage, and its velocity is the
one the step continues with. The integrator then applies v* and x + dt v*, so accel =
(v* - v_n) / dt. dt is this step's (the CFL condition with the force limit, no acoustic limit,
shortened to land on ctx.next_stop); the divergence solve does not depend on it (kappa_v scales as
1/dt and is applied over dt).

Walls as in WCSPH and PCISPH: Akinci psi samples in the density, the continuity equation, alpha
and the pressure force, plus the Adami wall pressure extrapolated from the fluid with the
non-pressure acceleration (``accel=a_np``) in the constant-density solver; the divergence solver's
wall pressure is the extrapolated kappa alone (an impulse has no hydrostatic head).

Logged on /solver/stats: the constant-density solver's iterations and the mean / max of
max(r_i, 0) / rho0 it ends with (its own convergence measure, the first-order prediction of the
density at the end of the step).
"""
from __future__ import annotations

import functools

import torch
from pydantic import Field

from sphgraph.graph import Node
from sphgraph.nodes import native_pairs, triton_pairs
from sphgraph.nodes.dfsph_jacobi import solve_density, solve_divergence
from sphgraph.nodes.forces import pressure_acceleration, pressure_scales
from sphgraph.nodes.kernels import poly6_coefficient, poly6_grad_scale, spiky_grad_scale, \
    spiky_gradient_normalisation
from sphgraph.nodes.pairs import PairBody, PairScale, axis_rows, blocked_sum, gather, \
    native_on, pair_scale
from sphgraph.nodes.pcisph import prototype_gradient_sums
from sphgraph.nodes.solvers import SOLVER_INPUTS, SOLVER_OUTPUTS, IterativeSolverParams, \
    SolverStats, total
from sphgraph.nodes.timestep import choose_dt
from sphgraph.nodes.types import Boundary, Neighbours, Particles

ALPHA_FLOOR = 0.1    # denominator floor of alpha, relative to the prototype particle's


@functools.lru_cache(maxsize=16)
def prototype_denominator(spacing: float, support: float, mass: float) -> float:
    """The denominator of alpha for a particle with a full lattice neighbourhood:
    m^2 sum_j grad'W_ij . gradW_ij (its gradient sums vanish)."""
    sum_dot, dot_sum = prototype_gradient_sums(spacing, support)
    return mass * mass * (sum_dot + dot_sum)


def _continuity_body(dxt, c, i, j, vt):
    """c_ij (v_i - v_j) . dx_ij, c_ij = m gradW_ij / dx_ij (poly6)."""
    return c * ((vt[0].index_select(0, i) - vt[0].index_select(0, j)) * dxt[0]
                + (vt[1].index_select(0, i) - vt[1].index_select(0, j)) * dxt[1]
                + (vt[2].index_select(0, i) - vt[2].index_select(0, j)) * dxt[2])


def _continuity_wall_body(dxt, c, bi, vt):
    """c_ib v_i . dx_ib, c_ib = psi_b gradW_ib / dx_ib (the wall samples are at rest)."""
    return c * (vt[0].index_select(0, bi) * dxt[0] + vt[1].index_select(0, bi) * dxt[1]
                + vt[2].index_select(0, bi) * dxt[2])


def _alpha_sums_body(dxt, c1, c2, r):
    """(dx c1, dx c2, c1 c2 r^2) per pair: alpha's gradient sums and its diagonal term."""
    return torch.stack([dxt[0] * c1, dxt[1] * c1, dxt[2] * c1, dxt[0] * c2, dxt[1] * c2,
                        dxt[2] * c2, c1 * c2 * r * r])


ALPHA_SUMS = PairBody(_alpha_sums_body, native="alpha_sums")
# the continuity equation's two terms, with their native kernels (nodes.native_pairs)
CONTINUITY = PairBody(_continuity_body, native="continuity")
CONTINUITY_WALL = PairBody(_continuity_wall_body, native="continuity_wall")
# the per-pair gradient factors of alpha and the continuity equation
POLY6_GRAD = PairScale(poly6_grad_scale, native="poly6_grad")
SPIKY_GRAD = PairScale(spiky_grad_scale, native="spiky_grad")


def fused_kernels(p: Particles):
    """The native pair kernels for the fused iterations (``PairGradients.residual``,
    ``.update``), or None where the composition of tensor operations runs: off the CPU, with
    the native kernels off (``SPHGRAPH_NATIVE=0``, ``SPHGRAPH_COMPILE``), with the Triton
    kernels opted in, for a dtype the kernels do not take, or without a build."""
    x = p.x
    if x.device.type != "cpu" or not native_on() or triton_pairs.enabled(x.device) \
            or x.dtype not in (torch.float32, torch.float64):
        return None
    return native_pairs.extension()


class PairGradients:
    """The per-pair factors of one step, shared by alpha and every continuity evaluation:
    m gradW_ij = cp_ij dx_ij (poly6) and psi_b gradW_ib = cb_ib dx_ib, the offsets by axis;
    and the pressure force's spiky scales (``scales``), shared by every pressure pass."""

    def __init__(self, p: Particles, nb: Neighbours, boundary: Boundary | None):
        h = p.support
        self.p, self.nb, self.boundary = p, nb, boundary
        self.scales = pressure_scales(p, nb, boundary)
        self.dx = nb.dx.t()               # (3, P): the search stores offsets axis by axis
        self.cp = pair_scale(POLY6_GRAD, nb.r, h, p.mass)
        self.walls = boundary is not None and nb.bi.numel() > 0
        if self.walls:
            self.psi = gather(boundary.psi, nb.bj)
            self.bdx = nb.bdx.t()
            self.cb = self.psi * pair_scale(POLY6_GRAD, nb.br, h)
        self.fused = fused_kernels(p)
        if self.walls and boundary.psi.dtype != p.x.dtype:
            self.fused = None
        self._accel, self._accel_version, self._accel_rows = None, -1, None
        self._gain = None
        self.whole = True          # a whole solve in one native call where it can (``solve``)

    def gain(self, alpha: torch.Tensor, omega: float, dt: float) -> torch.Tensor:
        """The Jacobi gain omega alpha / dt^2 of both solves, computed once a step (the same
        tensor for the same alpha, omega and dt)."""
        cached = self._gain
        if cached is None or cached[0] is not alpha or cached[1:3] != (omega, dt):
            self._gain = cached = (alpha, omega, dt, omega * alpha / (dt * dt))
        return cached[3]

    def _fused(self, *tensors: torch.Tensor):
        """The fused kernels when every tensor is a CPU tensor of the particles' dtype (else
        None: the composition serves, as native_pairs.row_sums falls back for mixed dtypes)."""
        if self.fused is None:
            return None
        dtype = self.p.x.dtype
        if any(t.device.type != "cpu" or t.dtype != dtype for t in tensors):
            return None
        return self.fused

    def residual(self, v: torch.Tensor, rho: torch.Tensor, dt: float,
                 density: bool) -> torch.Tensor:
        """The solvers' residual at velocities v: rho + dt Drho/Dt - rho0 (``density``), else
        dt Drho/Dt. On the CPU one native call (``native_pairs.cpp``, ``dfsph_residual``: the
        same operations in the same order as this composition, bit for bit)."""
        fused = self._fused(v, rho)
        if fused is None:
            rate = dt * self.density_rate(v)
            return rho + rate - self.p.rest_density if density else rate
        nb = self.nb
        woff, bdx, cb = self._wall_args()[:3]
        return fused.dfsph_residual(nb.rows.offsets, self.dx, self.cp, nb.j, woff, bdx, cb,
                                    axis_rows(v), rho, dt, self.p.rest_density, density)

    def update(self, kappa: torch.Tensor, gain: torch.Tensor, r: torch.Tensor,
               rho: torch.Tensor, accel: torch.Tensor, v_base: torch.Tensor, dt: float):
        """One Jacobi update: kappa' = max(kappa + gain r, 0) and the velocities
        v_base + dt a_p(kappa' rho), Adami's wall pressure extrapolated with ``accel``; returns
        (v, kappa'). On the CPU one native call (``native_pairs.cpp``, ``dfsph_update``: bit
        for bit this composition); its rows of ``accel`` are kept while the same tensor comes
        back unwritten (a solve passes one to every iteration)."""
        p, nb = self.p, self.nb
        fused = None if accel is None else self._fused(kappa, gain, r, rho, accel, v_base)
        if fused is None:           # (accel None: Akinci's wall term alone, as the composition)
            kappa = (kappa + gain * r).clamp_min(0.0)
            a = pressure_acceleration(p, nb, self.boundary, rho, kappa * rho, accel=accel,
                                      scales=self.scales)
            return v_base + dt * a, kappa
        version = -1 if accel.is_inference() else accel._version   # no counter: no reuse
        if accel is not self._accel or version < 0 or version != self._accel_version:
            self._accel, self._accel_version = accel, version
            self._accel_rows = axis_rows(accel)          # the same rows every iteration
        woff, bdx, cb, bs, br, bi, bj, psi = self._wall_args()
        v, kappa = fused.dfsph_update(
            nb.rows.offsets, self.dx, self.scales[0], nb.j, woff, bdx, bs, br, bi, bj, psi,
            kappa, gain, r, rho, self._accel_rows, v_base, *self._update_constants(), dt)
        return v, kappa

    def _update_constants(self) -> tuple[float, float, float, float, float]:
        """The scalars of ``dfsph_update``: the spiky normalisation k (as in
        pressure_acceleration), -m, k / rho0^2 (Adami's wall term), h^2 and the poly6
        coefficient (the wall pressure's weights)."""
        p = self.p
        h, rho0 = p.support, p.rest_density
        k = spiky_gradient_normalisation(p.spacing, h)
        return k, -p.mass, k / (rho0 * rho0), h * h, poly6_coefficient(h)

    def solve(self, gain: torch.Tensor, rho: torch.Tensor, accel: torch.Tensor,
              v_base: torch.Tensor, dt: float, density: bool, eta: float, check_from: int,
              max_iterations: int, diverging: float | None):
        """A whole solve (:func:`solve_divergence`'s loop, or :func:`solve_density`'s with
        ``density``), starting from and updating around ``v_base``, in one native call
        (``native_pairs.cpp``, ``dfsph_solve``: the loop with the fused ``residual`` and
        ``update``, bit for bit); None where the loop runs here (off the CPU, no build, or
        ``whole`` off: the tests' per-iteration reference).
        Returns (v, kappa, iterations, first (mean, max) error, last (mean, max) error)."""
        fused = self._fused(gain, rho, accel, v_base) if self.whole else None
        if fused is None:
            return None
        nb = self.nb
        woff, bdx, cb, bs, br, bi, bj, psi = self._wall_args()
        v, kappa, iterations, f0, f1, e0, e1 = fused.dfsph_solve(
            nb.rows.offsets, self.dx, self.cp, self.scales[0], nb.j, woff, bdx, cb, bs, br, bi,
            bj, psi, gain, rho, axis_rows(accel), v_base, *self._update_constants(), dt,
            self.p.rest_density, density, eta, check_from, max_iterations, diverging)
        return v, kappa, iterations, (f0, f1), (e0, e1)

    def _wall_args(self):
        """(wall row offsets, offsets by axis, continuity factors, spiky scales, distances,
        fluid and wall indices, psi per sample) of the wall pairs; empty without them."""
        nb = self.nb
        if not self.walls:
            e, ei = nb.r[:0], nb.j[:0]
            return ei, self.dx[:, :0], e, e, e, ei, ei, e
        return (nb.wall_rows.offsets, self.bdx, self.cb, self.scales[1], nb.br, nb.bi, nb.bj,
                self.boundary.psi)

    def density_rate(self, v: torch.Tensor) -> torch.Tensor:
        """Drho_i/Dt = sum_j m (v_i - v_j) . gradW_ij + sum_b psi_b v_i . gradW_ib."""
        nb, n = self.nb, self.p.n
        vt = axis_rows(v)
        if triton_pairs.enabled(v.device):      # opt-in (SPHGRAPH_TRITON): nodes/triton_pairs
            d = triton_pairs.continuity_row_sums(nb.rows.offsets, nb.j, nb.dx, self.cp, vt)
            if self.walls:
                d = d + triton_pairs.continuity_row_sums(nb.wall_rows.offsets, None, nb.bdx,
                                                         self.cb, vt)
            return d
        d = blocked_sum(nb.rows, n, CONTINUITY, (nb.dx.t(), self.cp, nb.i, nb.j), (vt,), None)
        if self.walls:
            d = d + blocked_sum(nb.wall_rows, n, CONTINUITY_WALL, (nb.bdx.t(), self.cb, nb.bi),
                                (vt,), None)
        return d

    def alpha(self, rho: torch.Tensor) -> torch.Tensor:
        """alpha_i (eq. 11). On the CPU one native call (``native_pairs.cpp``, ``dfsph_alpha``:
        the spiky factors, the row sums and the quotient of this composition, bit for bit)."""
        p, nb, n, h = self.p, self.nb, self.p.n, self.p.support
        kn = spiky_gradient_normalisation(p.spacing, h)   # as in the pressure force
        floor = ALPHA_FLOOR * prototype_denominator(p.spacing, p.support, p.mass)
        fused = self._fused(rho)
        if fused is not None:
            _, c, eps = native_pairs.SCALES[SPIKY_GRAD.native](h)
            woff, bdx, cb = self._wall_args()[:3]
            br, psi = (nb.br, self.psi) if self.walls else (nb.r[:0], nb.r[:0])
            return fused.dfsph_alpha(nb.rows.offsets, self.dx, nb.r, self.cp, woff, bdx, br, cb,
                                     psi, rho, h, c, eps, p.mass * kn, kn, floor)
        cs = pair_scale(SPIKY_GRAD, nb.r, h, p.mass * kn)   # m grad'W_ij = cs dx_ij
        # per row: sum m gradW (3), sum m grad'W (3), sum m^2 gradW . grad'W
        s = blocked_sum(nb.rows, n, ALPHA_SUMS, (nb.dx.t(), self.cp, cs, nb.r), (), 7)
        sp, ss, diag = [s[:, 0], s[:, 1], s[:, 2]], [s[:, 3], s[:, 4], s[:, 5]], s[:, 6]
        if self.walls:
            cbs = self.psi * kn * pair_scale(SPIKY_GRAD, nb.br, h)
            w = blocked_sum(nb.wall_rows, n, ALPHA_SUMS, (nb.bdx.t(), self.cb, cbs, nb.br), (),
                            7)
            sp = [a + w[:, k] for k, a in enumerate(sp)]
            ss = [a + w[:, 3 + k] for k, a in enumerate(ss)]
        den = sp[0] * ss[0] + sp[1] * ss[1] + sp[2] * ss[2] + diag
        return rho / den.clamp_min(floor)


def dfsph_alpha(p: Particles, nb: Neighbours, boundary: Boundary | None,
                rho: torch.Tensor) -> torch.Tensor:
    """alpha_i of Bender & Koschier 2017, eq. 11, with the poly6 (density) and spiky (pressure)
    gradients and the wall samples (psi_b) in the gradient sums; floored denominator."""
    return PairGradients(p, nb, boundary).alpha(rho)


def density_rate(p: Particles, nb: Neighbours, boundary: Boundary | None,
                 v: torch.Tensor) -> torch.Tensor:
    """Drho_i/Dt by the continuity equation with the density kernel's gradient (Bender & Koschier
    2017, sec. 3; the exact time derivative of the summation density of nodes/density.py):
    sum_j m (v_i - v_j) . gradW_ij + sum_b psi_b v_i . gradW_ib."""
    return PairGradients(p, nb, boundary).density_rate(v)


class DfsphParams(IterativeSolverParams):
    eta: float = Field(0.01, gt=0, lt=1, description="density tolerance: the constant-density "
                       "solver stops when the MEAN over all particles of max(rho* - rho0, 0) / "
                       "rho0 (rho* = rho + dt Drho/Dt, the paper's prediction) is under eta; the "
                       "max is logged, not tested")
    eta_v: float = Field(0.001, gt=0, lt=1, description="divergence tolerance: the "
                         "divergence-free solver stops when the MEAN of dt max(Drho/Dt, 0) / rho0 "
                         "is under eta_v (0.1 %, SPlisHSPlasH's default)")
    omega: float = Field(0.5, gt=0, le=1.0, description="Jacobi relaxation of both solvers (the "
                         "paper's 1 diverges for this kernel pair; keep it under 0.6)")
    min_iterations: int = Field(2, ge=1, le=1000, description="density iterations at least")
    divergence: bool = Field(True, description="run the divergence-free solver (off: the "
                             "constant-density solver alone)")
    max_divergence_iterations: int = Field(50, ge=1, le=1000, description="divergence-free "
                                           "iterations at most")


# a node's declaration (type, ports, params): the shape every node shares, boilerplate by design
class DfsphSolver(Node):
    """DFSPH (Bender & Koschier 2017): divergence-free and constant-density velocity solvers
    sharing the factor alpha_i (eq. 11), relaxed projected Jacobi on kappa = p / rho."""

    type_name = "solver.dfsph"
    description = "Divergence-free SPH: divergence and constant-density solvers with alpha_i"
    inputs = SOLVER_INPUTS
    outputs = SOLVER_OUTPUTS
    Params = DfsphParams

    def setup(self, ctx):
        self.stats = SolverStats(ctx)
        self.divergence_iterations = 0
        self.divergence_error = (0.0, 0.0)   # mean dt max(Drho/Dt, 0) / rho0 before, after

    def run(self, ctx, particles, neighbours, density, accel, boundary=None, dt_limit=None):
        params, p, nb = self.params, particles, neighbours
        a_np = total(accel, p.x)
        step = choose_dt(self.id, p, a_np, params, ctx.next_stop, limits=dt_limit)
        dt = step.dt
        grads = PairGradients(p, nb, boundary)
        alpha = grads.alpha(density)
        # 1. divergence-free solver on the velocities the step starts with
        v, kv = p.v, 0
        if params.divergence and p.n:
            v, kv, before, after = solve_divergence(p, density, grads, alpha, dt,
                                                    params.eta_v, params.max_divergence_iterations,
                                                    params.omega)
            self.divergence_error = (before[0], after[0])
        self.divergence_iterations = kv
        # 2. non-pressure forces, 3. constant-density solver
        v, kappa, k, (mean, mx) = solve_density(p, density, grads, alpha, dt,
                                                v + dt * a_np, a_np, params.eta,
                                                params.min_iterations, params.max_iterations,
                                                params.omega)
        self.stats.write(p.time, k, mean, mx, dt)
        return {"accel": (v - p.v) / dt, "pressure": kappa * density, "dt": step}
