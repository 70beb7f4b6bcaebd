"""SPH smoothing kernels of Mueller, Charypar & Gross (2003), support radius h.

* poly6 (eq. 20):          W(r)     = 315 / (64 pi h^9) (h^2 - r^2)^3
* spiky gradient (eq. 21): grad W   = -45 / (pi h^6) (h - r)^2 r/|r|
* viscosity Laplacian (eq. 22): lap W = 45 / (pi h^6) (h - r)
All vanish for r >= h. Each integrates to the value its use needs: int W dV = 1 and
int lap W_visc dV over the ball = (flux of grad W_visc) is positive; see tests/test_kernels.py.
Inputs are squared distances or offset vectors, so that pairs are never normalised twice.
"""
from __future__ import annotations

import math

import torch


def poly6(r2: torch.Tensor, h: float) -> torch.Tensor:
    """W_poly6 from squared distances r2 (any shape)."""
    c = 315.0 / (64.0 * math.pi * h ** 9)
    d = (h * h - r2).clamp_min(0.0)
    return c * d * d * d


def poly6_grad_scale(r: torch.Tensor, h: float) -> torch.Tensor:
    """s(r) with grad W_poly6(dx) = s(|dx|) dx (Mueller et al. 2003, gradient of eq. 20):
    grad W = -945 / (32 pi h^9) (h^2 - r^2)^2 dx."""
    c = -945.0 / (32.0 * math.pi * h ** 9)
    d = (h * h - r * r).clamp_min(0.0)
    return c * d * d


def poly6_zero(h: float) -> float:
    """W_poly6(0): a particle's own contribution to its density."""
    return 315.0 / (64.0 * math.pi * h ** 3)


def spiky_grad_scale(r: torch.Tensor, h: float) -> torch.Tensor:
    """s(r) with grad W_spiky(dx) = s(|dx|) dx: one float per pair, so that sums over pairs
    scale the offsets once (zero at r = 0 and r >= h)."""
    c = -45.0 / (math.pi * h ** 6)
    q = (h - r).clamp_min(0.0)
    return c * q * q / r.clamp_min(1e-12 * h)


def spiky_grad(dx: torch.Tensor, r: torch.Tensor, h: float) -> torch.Tensor:
    """grad W_spiky at offsets dx = x_i - x_j (P, 3) with distances r (P,). Zero at r = 0."""
    return dx * spiky_grad_scale(r, h).unsqueeze(-1)


def viscosity_laplacian(r: torch.Tensor, h: float) -> torch.Tensor:
    """Laplacian of W_viscosity at distances r (any shape)."""
    c = 45.0 / (math.pi * h ** 6)
    return c * (h - r).clamp_min(0.0)
