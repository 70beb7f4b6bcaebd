"""The minimum-norm velocity correction that makes HR samples match their goals (derivation in
docs/control.md).

For the active match points k (weight > 0, not sparse in the preview or in HR) the goals are
D1*_k = D1'_k + m_k (D1_k - D1'_k) and D2*_k likewise (D = preview, D' = HR). Samples are linear
in the velocities, so with S_k = sum_p G_kp and r_kp = x_p - x_k the constraints on a correction
dv are

    sum_p G_kp dv_p            = S_k (D1*_k - D1'_k)
    sum_p G_kp cross(dv_p, r_kp) = S_k (D2*_k - D2'_k)

The correction of least sum_p |dv_p|^2 satisfying them is, by Lagrange multipliers (lambda_k,
mu_k) per point,

    dv_p = sum_k G_kp (lambda_k + cross(r_kp, mu_k))

a weighted translation plus rotation about each match point. For one isolated point the
multipliers solve the 6x6 system B_k y_k = b_k, B_k = sum_p G_kp^2 [[I, [r]x], [-[r]x, |r|^2 I -
r r^T]] (the second block is the weighted second-moment (inertia) tensor of the offsets), and
the D1 part alone reduces to dv_p = Delta1 G_p sum G / sum G^2. Overlapping points couple
through shared particles: the multipliers of all points solve A y = b with A symmetric positive
(semi-)definite, by conjugate gradients preconditioned with the blocks B_k^-1 (regularised:
see :func:`block_inverses`). Without overlap the first iteration is exact; with overlap it
iterates until both residuals are under the tolerance or ``max_iterations`` is reached.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from sphgraph.nodes.control.sampling import PointPairs, cross, moments, native_kernels
from sphgraph.nodes.pairs import gather, sum_to


@dataclass
class CorrectionResult:
    dv: torch.Tensor           # (N, 3) float64 correction (zero outside every match point)
    iterations: int
    residual_d1: float         # max_k |D1* - D1'| after correcting [m/s] (model value)
    residual_d2: float         # max_k |D2* - D2'| / R_k after correcting [m/s]
    converged: bool


def _skew(w: torch.Tensor) -> torch.Tensor:
    """[w]x with [w]x u = cross(w, u), for (K, 3) -> (K, 3, 3)."""
    z = torch.zeros_like(w[:, 0])
    return torch.stack([torch.stack([z, -w[:, 2], w[:, 1]], -1),
                        torch.stack([w[:, 2], z, -w[:, 0]], -1),
                        torch.stack([-w[:, 1], w[:, 0], z], -1)], -2)


RTOL = 0.05  # rotations a neighbourhood resists less than RTOL * W0 R^2 are left free


def block_inverses(pp: PointPairs, radius: torch.Tensor) -> torch.Tensor:
    """Regularised inverses of the per-point 6x6 blocks B_k = [[W0 I, C], [C^T, J]] (K, 6, 6).

    By the Schur complement: the translation (the D1 constraint) is always fitted exactly;
    the rotation is fitted through S = J - C^T C / W0, the weighted inertia tensor about the
    neighbourhood's centroid, in the directions where S exceeds RTOL * W0 R^2 (a full sphere
    has about W0 R^2 / 4). A neighbourhood with all its particles on one side, or nearly
    collinear, then gets no rotation it cannot carry: fitting D2 exactly there would kick a
    few edge particles by metres per second."""
    kk = pp.points
    sums = block_sums(pp)
    w0, w1, m = sums[:, 0].clamp_min(1e-300), sums[:, 1:4], sums[:, 4:].reshape(kk, 3, 3)
    eye = torch.eye(3, dtype=torch.float64, device=pp.g.device).expand(kk, 3, 3)
    inertia = m.diagonal(dim1=-2, dim2=-1).sum(-1).view(-1, 1, 1) * eye - m
    c = _skew(w1)                                           # upper-right block, C^T = -C
    a_inv = (1.0 / w0).view(-1, 1, 1) * eye
    schur = inertia + torch.bmm(c, c) / w0.view(-1, 1, 1)   # J - C^T A^-1 C
    floor = (RTOL * w0 * radius.double() ** 2).view(-1, 1)
    evals, evecs = torch.linalg.eigh(schur)
    keep = evals > floor
    s_inv = torch.einsum("kij,kj,klj->kil", evecs,
                         torch.where(keep, 1.0 / evals.clamp_min(1e-300), 0.0), evecs)
    ac = torch.bmm(a_inv, c)                                # A^-1 C
    top_right = -torch.bmm(ac, s_inv)
    top_left = a_inv + torch.bmm(torch.bmm(ac, s_inv), ac.transpose(1, 2))
    return torch.cat([torch.cat([top_left, top_right], -1),
                      torch.cat([top_right.transpose(1, 2), s_inv], -1)], -2)


def block_sums(pp: PointPairs) -> torch.Tensor:
    """(K, 13) per point: sum G^2, sum G^2 r (3), sum G^2 r r^T (9, row-major). On the CPU one
    native pass (``native_match.cpp``, bit for bit), else :func:`block_sums_torch`."""
    ext = native_kernels(pp)
    if ext is None:
        return block_sums_torch(pp)
    return ext.block_sums(pp.offsets, pp.k, pp.p, pp.r, pp.g)


def block_sums_torch(pp: PointPairs) -> torch.Tensor:
    """:func:`block_sums` as tensor operations (any device)."""
    kk = pp.points
    g2 = pp.g * pp.g
    m = sum_to(pp.k, g2.view(-1, 1, 1) * pp.r.unsqueeze(-1) * pp.r.unsqueeze(-2), kk)
    return torch.cat([sum_to(pp.k, g2, kk).unsqueeze(-1),
                      sum_to(pp.k, g2.unsqueeze(-1) * pp.r, kk), m.reshape(kk, 9)], -1)


def spread(pp: PointPairs, y: torch.Tensor) -> torch.Tensor:
    """dv (N, 3) of the multipliers y (K, 6): dv_p = sum_k G_kp (lambda_k + cross(r_kp, mu_k)).
    On the CPU one native pass (``native_match.cpp``, bit for bit), else
    :func:`spread_torch`."""
    ext = native_kernels(pp)
    if ext is None or y.device.type != "cpu":
        return spread_torch(pp, y)
    # float64 as the torch body promotes y against G and r (the same values)
    return ext.spread(pp.offsets, pp.k, pp.p, pp.r, pp.g, y.double().contiguous(), pp.particles)


def spread_torch(pp: PointPairs, y: torch.Tensor) -> torch.Tensor:
    """:func:`spread` as tensor operations (any device)."""
    lam, mu = gather(y[:, :3], pp.k), gather(y[:, 3:], pp.k)
    u = pp.g.unsqueeze(-1) * (lam + cross(pp.r, mu))
    return sum_to(pp.p, u, pp.particles)


def constraints(pp: PointPairs, dv: torch.Tensor) -> torch.Tensor:
    """(sum G dv, sum G cross(dv, r)) per point, (K, 6)."""
    m1, m2 = moments(pp, dv)
    return torch.cat([m1, m2], -1)


def min_norm_correction(pp: PointPairs, sum_g: torch.Tensor, delta1: torch.Tensor,
                        delta2: torch.Tensor, active: torch.Tensor, radius: torch.Tensor,
                        tolerance: float, max_iterations: int) -> CorrectionResult:
    """The least-norm dv giving every active point its sample change (delta1, delta2) (K, 3):
    preconditioned conjugate gradients on the multipliers (see the module docstring)."""
    n, kk = pp.particles, pp.points
    dev = pp.g.device
    zero = torch.zeros((n, 3), dtype=torch.float64, device=dev)
    if kk == 0 or not bool(active.any()):
        return CorrectionResult(zero, 0, 0.0, 0.0, True)
    act = active.to(torch.float64).unsqueeze(-1)
    s = sum_g.unsqueeze(-1)
    b = act * s * torch.cat([delta1, delta2], -1)
    scale = torch.cat([s.expand(kk, 3), s * radius.double().unsqueeze(-1).expand(kk, 3)], -1)
    scale = scale.clamp_min(1e-300)
    pinv = block_inverses(pp, radius)
    ext = native_kernels(pp)
    if ext is not None:       # the same loop in one native call (float64 rounding apart)
        y, it, r1, r2 = ext.min_norm_cg(pp.offsets, pp.k, pp.p, pp.r, pp.g, pinv.contiguous(),
                                        b.contiguous(), act.reshape(-1).contiguous(),
                                        scale.contiguous(), n, float(tolerance),
                                        int(max_iterations))
        dv = spread(pp, act * y)
        return CorrectionResult(dv, it, r1, r2, max(r1, r2) <= tolerance)
    return _cg_torch(pp, b, act, scale, pinv, tolerance, max_iterations)


def _cg_torch(pp: PointPairs, b: torch.Tensor, act: torch.Tensor, scale: torch.Tensor,
              pinv: torch.Tensor, tolerance: float, max_iterations: int) -> CorrectionResult:
    """The conjugate-gradient loop of :func:`min_norm_correction` as tensor operations (any
    device; the native ``min_norm_cg``'s reference)."""
    kk, dev = pp.points, pp.g.device

    def apply(y):
        return act * constraints(pp, spread(pp, act * y))

    def precondition(res):
        return act * torch.bmm(pinv, res.unsqueeze(-1)).squeeze(-1)

    def residuals(res):
        e = (res / scale).reshape(kk, 2, 3).norm(dim=-1) * act
        return e.max(0).values.tolist()

    y = torch.zeros((kk, 6), dtype=torch.float64, device=dev)
    res = b.clone()
    z = precondition(res)
    d = z.clone()
    rz = rz0 = float((res * z).sum())
    r1, r2 = residuals(res)
    it = 0
    # stop at the tolerance, or when nothing the regularised blocks can fit is left
    while it < max_iterations and max(r1, r2) > tolerance and rz > 1e-24 * rz0:
        ad = apply(d)
        dad = float((d * ad).sum())
        if not dad > 0.0:
            break
        alpha = rz / dad
        y = y + alpha * d
        res = res - alpha * ad
        it += 1
        r1, r2 = residuals(res)
        z = precondition(res)
        rz_new = float((res * z).sum())
        d = z + (rz_new / rz) * d
        rz = rz_new
    dv = spread(pp, act * y)
    return CorrectionResult(dv, it, r1, r2, max(r1, r2) <= tolerance)
