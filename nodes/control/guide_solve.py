"""The correction of guided matching on the guide grid (the derivation is in
docs/control.md, "Guided matching").

With phi, u = M / phi the preview's (LR) and the HR run's fields on the same grid
(:mod:`nodes.control.guide_grid`), e = phi_HR - phi_LR the occupancy error, W the region's
weight and S its support (:func:`guide_region.region_weights`):

* **Position term.** The least-kinetic-energy velocity g = grad psi that, added to the flow,
  removes W e at the rate 1 / tau_x (the continuity equation d phi / dt + div(phi u) = 0,
  linearised: the Benamou-Brenier form of optimal transport, one step):

      div(a grad psi) - (a / L^2) psi = W e / tau_x,    a = max((phi_HR + phi_LR) / 2, A_FLOOR)

  Neumann (no flux) at the grid's faces; the screening term a psi / L^2 keeps the transport
  within about L of the error and makes the system definite (the net excess of a region that
  holds only part of the fluid has nowhere to go in it). For HR fluid displaced rigidly by d
  from the preview's, e = -d . grad phi and g = -d / tau_x solves it exactly (for L much
  larger than the body): the body is carried back as a whole, with no compression of its
  interior (div g = (e / tau_x - g . grad a) / a = 0 where both fluids fill the cells). The
  mobility a is the mean of both fields, so the flux runs through either run's fluid: to first
  order in d the same as phi_HR, and for displacements near sigma it keeps the body rigid
  where phi_HR alone would drive the few HR particles at the trailing edge far too fast.
* **Velocity term.** The HR low-pass velocity relaxes toward the preview's plus g:

      dv(x) = beta [ W chi (u_LR - u_HR) + S g ](x),   beta = 1 - exp(-dt_u / tau_v)

  applied every update interval dt_u to every HR particle through trilinear interpolation of
  the grid field. It is smooth at the preview's scale, so HR's own motion finer than sigma,
  v_p - u_HR(x_p), is left as it was (Thuerey et al. 2009 apply their velocity force to the
  low-pass part for the same reason). chi = clamp(phi_LR / CHI_FULL, 0, 1): the preview's
  velocity is used only where the preview has fluid.

Solved by conjugate gradients with a Jacobi preconditioner (float32 fields, float64 dot
products), from zero every update; on the CPU by the native kernel (``native_guide.cpp``).
On a guide grid finer than the preview's spacing the solve runs on that grid coarsened by a
whole factor (:func:`coarsened_screened_poisson`: a and the source averaged over each coarse
cell, psi interpolated back trilinearly): psi is screened over L, many cells, and is smooth at
the scale of a coarse cell; the fields, the velocity term and the gradient stay on the fine
grid. On the obstacle dam break (docs/control.md) the solve at the preview's spacing keeps
the fine grid's closeness (2.10x against 2.12x) for an eighth of the cells.

Where the fluid is: outside the cells either run's fluid reaches (the preview frame's stored
box, the HR particles' reach) both fields are zero, so a has its floor and there is no source;
and the velocity change is needed only where the HR particles are. On the CPU the per-cell
passes visit those cells alone (:func:`guide_correction`); the solve still spans the whole
grid, since psi reaches beyond the fluid by about L.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from sphgraph.nodes.control.guide_block import Block
from sphgraph.nodes.control.guide_grid import PHI_FLOOR, GuideGrid, magnitude, native_kernels

A_FLOOR = 0.02        # mobility of empty cells, as a volume fraction
CHI_FULL = 0.5        # phi_LR at and above which the preview's velocity is used in full


@dataclass
class PoissonResult:
    psi: torch.Tensor        # (nx, ny, nz) float32
    iterations: int
    residual: float          # |r| / |b| at the end
    converged: bool


def _faces(a: torch.Tensor) -> list[torch.Tensor]:
    """Face mobilities (arithmetic means) between neighbouring cells, along each axis."""
    return [0.5 * (a.narrow(k, 1, a.shape[k] - 1) + a.narrow(k, 0, a.shape[k] - 1))
            for k in range(3)]


def screened_poisson(a: torch.Tensor, rhs: torch.Tensor, cell: float, length: float,
                     tolerance: float, max_iterations: int) -> PoissonResult:
    """psi with div(a grad psi) - (a / length^2) psi = rhs on the cell grid (Neumann at its
    faces), by preconditioned conjugate gradients on the SPD form -div(a grad) + a / L^2.

    On the CPU the whole solve is one call of the native kernel (``native_guide.cpp``: the
    same iteration, float32 rounding apart; 0.09 against 0.41 ms an iteration on the guide's
    30 000-cell grids, where each torch operation costs more in overhead than in arithmetic);
    elsewhere, with ``SPHGRAPH_NATIVE=0`` or without a compiler, :func:`screened_poisson_torch`."""
    ext = native_kernels() if a.device.type == "cpu" else None
    if ext is None:
        return screened_poisson_torch(a, rhs, cell, length, tolerance, max_iterations)
    psi, it, res = ext.screened_poisson(a.float().contiguous(), rhs.float().contiguous(),
                                        float(cell), float(length), float(tolerance),
                                        int(max_iterations))
    return PoissonResult(psi, it, res, res <= tolerance)


def screened_poisson_torch(a: torch.Tensor, rhs: torch.Tensor, cell: float, length: float,
                           tolerance: float, max_iterations: int) -> PoissonResult:
    """:func:`screened_poisson` as torch operations (any device; the native kernel's
    reference)."""
    a = a.float()
    b = -rhs.float()
    faces = _faces(a)
    kappa = a / (length * length)
    h2 = cell * cell
    diag = kappa.clone()
    for k, af in enumerate(faces):
        n = a.shape[k]
        diag.narrow(k, 0, n - 1).add_(af / h2)
        diag.narrow(k, 1, n - 1).add_(af / h2)

    def apply(p):
        out = kappa * p
        for k, af in enumerate(faces):
            n = p.shape[k]
            d = (p.narrow(k, 1, n - 1) - p.narrow(k, 0, n - 1)) * af / h2
            out.narrow(k, 0, n - 1).sub_(d)
            out.narrow(k, 1, n - 1).add_(d)
        return out

    x = torch.zeros_like(b)
    bnorm = math.sqrt(float((b * b).sum(dtype=torch.float64)))
    if bnorm == 0.0:
        return PoissonResult(x, 0, 0.0, True)
    r = b.clone()
    z = r / diag
    p = z.clone()
    rz = float((r * z).sum(dtype=torch.float64))
    it, res = 0, 1.0
    while it < max_iterations:
        ap = apply(p)
        alpha = rz / float((p * ap).sum(dtype=torch.float64))
        x.add_(p, alpha=alpha)
        r.sub_(ap, alpha=alpha)
        it += 1
        res = math.sqrt(float((r * r).sum(dtype=torch.float64))) / bnorm
        if res <= tolerance:
            break
        z = r / diag
        rz_new = float((r * z).sum(dtype=torch.float64))
        p = z + (rz_new / rz) * p
        rz = rz_new
    return PoissonResult(x, it, res, res <= tolerance)


def coarsened_screened_poisson(a: torch.Tensor, rhs: torch.Tensor, cell: float, factor: int,
                               length: float, tolerance: float,
                               max_iterations: int) -> PoissonResult:
    """:func:`screened_poisson` solved on the grid coarsened by ``factor`` (a whole number):
    ``a`` and ``rhs`` averaged over each coarse cell (a last, partial coarse cell over the
    fine cells it holds: the finite-volume form of both sides), psi interpolated trilinearly
    back to the fine cells' centres (exact for the cell-centred grids of a whole factor).
    ``factor`` 1 is :func:`screened_poisson` itself; it is at most the grid's smallest side."""
    factor = max(1, min(factor, *a.shape))
    if factor == 1:
        return screened_poisson(a, rhs, cell, length, tolerance, max_iterations)
    shape = a.shape

    def restrict(f):
        return F.avg_pool3d(f.float()[None, None], factor, ceil_mode=True)[0, 0].contiguous()

    sol = screened_poisson(restrict(a), restrict(rhs), cell * factor, length, tolerance,
                           max_iterations)
    psi = F.interpolate(sol.psi[None, None], scale_factor=factor, mode="trilinear",
                        align_corners=False)[0, 0]
    psi = psi[:shape[0], :shape[1], :shape[2]].contiguous()
    return PoissonResult(psi, sol.iterations, sol.residual, sol.converged)


def low_pass_velocity(f: torch.Tensor) -> torch.Tensor:
    """u = M / phi (3, nx, ny, nz) where phi >= PHI_FLOOR, else 0."""
    phi = f[0]
    return torch.where(phi >= PHI_FLOOR, f[1:] / phi.clamp_min(PHI_FLOOR), torch.zeros_like(f[1:]))


@dataclass
class GuideCorrection:
    dv: Block                 # (4, ...) the velocity change of one update [m/s], then S
    max_position_speed: float  # the largest |g| S [m/s] over dv's cells (g clamped, no beta)
    occupancy_error: float    # sum W |e| / sum W phi_LR
    velocity_error: float     # sum W chi phi_HR |u_LR - u_HR| / sum W chi phi_HR [m/s]
    iterations: int
    residual: float
    converged: bool


def sources_torch(lr: torch.Tensor, hr: torch.Tensor, w: torch.Tensor,
                  rate_x: float) -> tuple[torch.Tensor, torch.Tensor, list[float]]:
    """The position term's mobility a and source W e rate_x, and the log's sums
    (sum |W e|, sum W phi_LR, sum W chi phi_HR, sum W chi phi_HR |u_LR - u_HR|): the torch
    body of the native ``guide_sources``."""
    phi_lr, phi_hr = lr[0], hr[0]
    du = low_pass_velocity(lr) - low_pass_velocity(hr)
    chi = (phi_lr / CHI_FULL).clamp(0.0, 1.0)
    we = w * (phi_hr - phi_lr)
    wv = w * chi * phi_hr
    a = (0.5 * (phi_hr + phi_lr)).clamp_min(A_FLOOR)
    sums = [float(we.abs().sum()), float((w * phi_lr).sum()), float(wv.sum()),
            float((wv * magnitude(du, 0)).sum())]
    return a, we * rate_x, sums


def velocity_torch(grid: GuideGrid, lr: torch.Tensor, hr: torch.Tensor, w: torch.Tensor,
                   s: torch.Tensor, psi: torch.Tensor | None, beta: float,
                   max_speed: float) -> tuple[torch.Tensor, torch.Tensor]:
    """dv = beta [W chi (u_LR - u_HR) + S g] with g = grad psi clamped to ``max_speed`` (none
    without psi), and |g| S, over the whole grid: the torch body of the native
    ``guide_velocity``."""
    du = low_pass_velocity(lr) - low_pass_velocity(hr)
    chi = (lr[0] / CHI_FULL).clamp(0.0, 1.0)
    g = torch.zeros_like(du)
    if psi is not None:
        g = grid.gradient(psi).float()
        speed = magnitude(g, 0, keepdim=True)
        g = g * torch.where(speed > max_speed, max_speed / speed.clamp_min(1e-30),
                            torch.ones_like(speed))
    return beta * (w * chi * du + s * g), magnitude(g, 0) * s


def guide_correction(grid: GuideGrid, lr: Block, hr: Block, region: torch.Tensor,
                     beta: float, rate_x: float, length: float, max_speed: float,
                     tolerance: float, max_iterations: int,
                     coarsening: int = 1) -> GuideCorrection:
    """The grid correction of one update (module docstring). ``lr``: the preview's smoothed
    fields (:meth:`GuideTrack.at`); ``hr``: the HR run's (:meth:`GuideGrid.fields_block`);
    each a :class:`Block`, zero outside it; ``region``: (W, S); ``beta``: the velocity
    term's fraction for this update (0 .. 1); ``rate_x`` = 1 / tau_x [1/s] (0: no position
    term); ``max_speed`` clamps |g|; ``coarsening``: the position term's solve on the grid
    coarsened by this whole factor. The velocity change (and S) comes back over hr's block:
    the cells where the HR particles are.

    On the CPU three native calls (``native_guide.cpp``): the per-cell terms before the solve,
    averaged onto the solve's grid as they are made, over the cells either run's fluid
    reaches (a constant mobility and no source elsewhere); the solve; psi interpolated back,
    its gradient and the velocity change, over hr's block alone. The torch path
    (:func:`sources_torch`, :func:`coarsened_screened_poisson`, :func:`velocity_torch`, some
    forty tensor operations over the whole grid: 12 ms an update on the obstacle's 260 000
    cells) is their reference, float32 rounding apart (tests/test_native_guide.py)."""
    ext = native_kernels() if lr.values.device.type == "cpu" else None
    w, s = region[0].float().contiguous(), region[1].float().contiguous()
    factor = max(1, min(coarsening, *grid.shape))
    if ext is None:
        return _correction_torch(grid, lr, hr, w, s, beta, rate_x, length, max_speed, tolerance,
                                 max_iterations, factor)
    lv, ls = lr.values.float().contiguous(), list(lr.start)
    values, start = hr.values.float().contiguous(), list(hr.start)
    a, rhs, sums = ext.guide_sources(lv, ls, values, start, w, factor, float(rate_x), A_FLOOR,
                                     PHI_FLOOR, CHI_FULL)
    psi, it, res, conv = None, 0, 0.0, True
    if rate_x > 0:
        sol = screened_poisson(a, rhs, grid.cell * factor, length, tolerance, max_iterations)
        psi, it, res, conv = sol.psi, sol.iterations, sol.residual, sol.converged
    dv, largest = ext.guide_velocity(lv, ls, values, start, w, s,
                                     torch.empty(0) if psi is None else psi, factor,
                                     float(grid.cell), float(beta), float(max_speed),
                                     PHI_FLOOR, CHI_FULL)
    return GuideCorrection(Block(dv, hr.start), largest, *_ratios(sums), it, res, conv)


def _ratios(sums: list[float]) -> tuple[float, float]:
    """(occupancy error, velocity error) of the update's log from its four sums."""
    occ_sum, ref, wsum, verr_sum = sums
    return occ_sum / ref if ref > 0 else 0.0, verr_sum / wsum if wsum > 0 else 0.0


def _correction_torch(grid, lr, hr, w, s, beta, rate_x, length, max_speed, tolerance,
                      max_iterations, factor) -> GuideCorrection:
    """:func:`guide_correction` as torch operations over the whole grid (any device)."""
    lrw, hrw = lr.whole(grid.shape).float(), hr.whole(grid.shape).float()
    a, rhs, sums = sources_torch(lrw, hrw, w, rate_x)
    psi, it, res, conv = None, 0, 0.0, True
    if rate_x > 0:
        sol = coarsened_screened_poisson(a, rhs, grid.cell, factor, length, tolerance,
                                         max_iterations)
        psi, it, res, conv = sol.psi, sol.iterations, sol.residual, sol.converged
    dv, gs = velocity_torch(grid, lrw, hrw, w, s, psi, beta, max_speed)
    block = Block.crop(torch.cat([dv, s.unsqueeze(0)]), hr.start, hr.stop)
    inside = Block.crop(gs.unsqueeze(0), hr.start, hr.stop).values
    largest = float(inside.max()) if inside.numel() else 0.0
    return GuideCorrection(block, largest, *_ratios(sums), it, res, conv)
