"""DFSPH's two velocity solvers (Bender & Koschier 2017, Algorithms 2 and 3), each a relaxed
projected Jacobi iteration on kappa = p / rho over the per-pair factors of one step
(:class:`sphgraph.nodes.dfsph.PairGradients`), and the guard that stops a diverging iteration
at its best iterate (:class:`Best`). The relaxation, the clamp and the time stepping are
explained in :mod:`sphgraph.nodes.dfsph`, whose node runs these two.

On the CPU with the native kernels each solve is one call (``PairGradients.solve``, the loop
below in C++ with the same fused iterations, bit for bit); elsewhere the loop runs here, one
fused or composed ``residual`` and ``update`` per iteration.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from sphgraph.nodes.solvers import compression_errors
from sphgraph.nodes.types import Particles

if TYPE_CHECKING:
    from sphgraph.nodes.dfsph import PairGradients

DIVERGING = 8.0      # a residual max this many times the first one read: the Jacobi iteration
                     # is diverging (a mode with omega alpha A above 2), so it stops


class Best:
    """The iterate with the lowest mean residual a relaxed Jacobi solve has read, and whether
    the iteration diverges: a particle whose alpha overestimates its density response (few
    neighbours, one almost on top of it: :mod:`sphgraph.nodes.dfsph`) grows by a constant factor per
    iteration (3.5x measured, the splash preview at 4 ms steps), until NaN. A diverging solve
    stops at its best iterate instead; the next step starts from the velocities that gives."""

    def __init__(self):
        self.first, self.err, self.state = None, None, None

    def read(self, err: tuple[float, float], *state) -> bool:
        """Note this iterate; True when the iteration diverges."""
        self.first = err if self.first is None else self.first
        if self.err is None or err[0] < self.err[0]:
            self.err, self.state = err, state
        if DIVERGING is None:        # the guard off (tests: what it guards against)
            return False
        return not err[1] <= DIVERGING * self.first[1]       # NaN too


def solve_divergence(p: Particles, rho: torch.Tensor, grads: PairGradients, alpha: torch.Tensor,
                     dt: float, eta_v: float, max_iterations: int, omega: float):
    """The divergence-free solver (Bender & Koschier 2017, Alg. 2), relaxed projected
    Jacobi: r = dt Drho/Dt(v), kappa_v <- max(kappa_v + omega alpha r / dt^2, 0),
    v = v_n + dt a_p(kappa_v rho), until mean max(r, 0) / rho0 < eta_v.
    Returns (v, iterations, error before, error after), errors as (mean, max) of
    max(r, 0) / rho0."""
    rho0 = p.rest_density
    gain = grads.gain(alpha, omega, dt)
    no_head = torch.zeros_like(p.x)          # Adami extrapolation of kappa_v, no gravity head
    solved = grads.solve(gain, rho, no_head, p.v, dt, False, eta_v, 0, max_iterations,
                         DIVERGING)
    if solved is not None:
        v, _, k, first, err = solved
        return v, k, first, err
    kappa_v = torch.zeros_like(rho)
    v, k, best = p.v, 0, Best()
    while True:
        r = grads.residual(v, rho, dt, density=False)
        err = compression_errors(r, rho0)
        if best.read(err, v):
            return best.state[0], k, best.first, best.err
        if err[0] < eta_v or k >= max_iterations:
            return v, k, best.first, err
        v, kappa_v = grads.update(kappa_v, gain, r, rho, no_head, p.v, dt)
        k += 1


def solve_density(p: Particles, rho: torch.Tensor, grads: PairGradients, alpha: torch.Tensor,
                  dt: float, v_base: torch.Tensor, a_np: torch.Tensor, eta: float,
                  min_iterations: int, max_iterations: int, omega: float):
    """The constant-density solver (Bender & Koschier 2017, Alg. 3, eq. 12), relaxed projected
    Jacobi: r = rho + dt Drho/Dt(v*) - rho0, kappa <- max(kappa + omega alpha r / dt^2, 0),
    v* = v_base + dt a_p(kappa rho) (Adami wall pressure with a_np), until
    mean max(r, 0) / rho0 < eta after at least ``min_iterations``.
    Returns (v*, kappa, iterations, (mean, max) error)."""
    rho0 = p.rest_density
    gain = grads.gain(alpha, omega, dt)
    solved = grads.solve(gain, rho, a_np, v_base, dt, True, eta,
                         min(min_iterations, max_iterations), max_iterations, DIVERGING)
    if solved is not None:
        v, kappa, k, _, err = solved
        return v, kappa, k, err
    kappa = torch.zeros_like(rho)
    v, k, best = v_base, 0, Best()
    while True:
        r = grads.residual(v, rho, dt, density=True)
        if k >= min(min_iterations, max_iterations):   # read (a host sync) where it can stop
            err = compression_errors(r, rho0)
            if best.read(err, v, kappa):
                return *best.state, k, best.err
            if k >= max_iterations or err[0] < eta:
                return v, kappa, k, err
        v, kappa = grads.update(kappa, gain, r, rho, a_np, v_base, dt)
        k += 1

