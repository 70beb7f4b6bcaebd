"""Match-point samples (docs/control.md, "Samples"; thesis eqs 10-13).

Over the particles within R_i of match point i, with the Gaussian weight
G_i(x) = exp(-|x - x_i|^2 / sigma_i^2) (sigma_i = R_i / 2 by default; the thesis writes
exp(-r |x_i - x|^2), i.e. r = 1 / sigma^2):

    D1_i = sum G_i(x) v(x) / sum G_i(x)                        (eq 10, velocity)
    D2_i = sum G_i(x) cross(v(x), x - x_i) / sum G_i(x)       (eq 11, angular sample)

A sample is sparse (eq 13), and ignored when matching, if max G_i < c1 or
max G_i / sum G_i > c2 (defaults c1 = 1e-5, c2 = 0.4): too few particles, or one dominates.

The (match point, particle) pairs come from the exact cell-list search of ``nodes.search``
(native on the CPU when it builds, else the torch cell list; particles binned once, match
points as queries): O(N + K m) for K points with m particles each.
Sums are accumulated in float64. On the CPU the per-point sums run as one native pass over
the pairs (``native_match.cpp``, bit for bit the torch body here: :func:`native_kernels`).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from sphgraph.nodes import native_pairs
from sphgraph.nodes.control.points import MatchPoints
from sphgraph.nodes.native_build import MATCH_KERNELS
from sphgraph.nodes.pairs import gather, sum_to
from sphgraph.nodes.search import auto_backend, radius_pairs

C1_DEFAULT, C2_DEFAULT = 1e-5, 0.4


@dataclass(frozen=True)
class PointPairs:
    """The particles p within R_k of match point k: ``r = x_p - x_k`` and ``g = G_k(x_p)``."""

    k: torch.Tensor      # (P,) int64 match point index
    p: torch.Tensor      # (P,) int64 particle index
    r: torch.Tensor      # (P, 3) float64 offsets
    g: torch.Tensor      # (P,) float64 Gaussian weights
    points: int          # K
    particles: int       # N
    offsets: torch.Tensor  # (K + 1,) int64: point k's pairs are [offsets[k], offsets[k + 1])


@dataclass(frozen=True)
class Samples:
    d1: torch.Tensor     # (K, 3) float64 [m/s]
    d2: torch.Tensor     # (K, 3) float64 [m^2/s]
    sum_g: torch.Tensor  # (K,) float64
    max_g: torch.Tensor  # (K,) float64
    count: torch.Tensor  # (K,) int64 particles within R
    sparse: torch.Tensor  # (K,) bool
    centroid: torch.Tensor  # (K, 3) float64 sum G r / sum G: where the sampled fluid sits [m]


def point_pairs(centres: torch.Tensor, radius: torch.Tensor, sigma: torch.Tensor,
                x: torch.Tensor) -> PointPairs:
    """Pairs (k, p) with |x_p - centres_k| < radius_k, with their offsets and Gaussian weights."""
    k_count, n = int(centres.shape[0]), int(x.shape[0])
    if k_count == 0 or n == 0:
        e = torch.zeros(0, dtype=torch.int64, device=x.device)
        z = torch.zeros(0, dtype=torch.float64, device=x.device)
        offsets = torch.zeros(k_count + 1, dtype=torch.int64, device=x.device)
        return PointPairs(e, e.clone(), z.reshape(0, 3), z, k_count, n, offsets)
    # sorted by k (the search's contract), which the filter below keeps
    k, p = radius_pairs(centres.to(x.dtype), x, float(radius.max()),
                        backend=auto_backend(x.device)[0])
    r = gather(x, p).double() - gather(centres, k).double()
    d2 = (r * r).sum(-1)
    inside = d2 < gather(radius, k).double() ** 2
    k, p, r, d2 = k[inside], p[inside], r[inside], d2[inside]
    g = torch.exp(-d2 / gather(sigma, k).double() ** 2)
    offsets = torch.zeros(k_count + 1, dtype=torch.int64, device=x.device)
    torch.cumsum(torch.bincount(k, minlength=k_count), 0, out=offsets[1:])
    return PointPairs(k, p, r, g, k_count, n, offsets)


def native_kernels(pp: PointPairs):
    """The compiled match-point kernels (``native_match.cpp``) for pairs on the CPU, else None
    (another device, ``SPHGRAPH_NATIVE=0``, or no build: then one warning, once)."""
    if pp.g.device.type != "cpu" or not native_pairs.enabled():
        return None
    return MATCH_KERNELS.module_or_warn("the torch path for the match-point sums")


def sample_sums(pp: PointPairs, v: torch.Tensor) -> torch.Tensor:
    """(K, 11) per point: sum G, max G (at least 0), sum G v, sum G cross(v, r), sum G r.
    On the CPU one native pass; else (and as its reference) :func:`sample_sums_torch`."""
    ext = native_kernels(pp)
    if ext is None or v.device.type != "cpu" or v.dtype not in (torch.float32, torch.float64):
        return sample_sums_torch(pp, v)
    return ext.sample_sums(pp.offsets, pp.k, pp.p, pp.r, pp.g, v.contiguous())


def sample_sums_torch(pp: PointPairs, v: torch.Tensor) -> torch.Tensor:
    """:func:`sample_sums` as tensor operations (any device)."""
    kk = pp.points
    max_g = torch.zeros(kk, dtype=torch.float64, device=v.device)
    if pp.k.numel():
        max_g = max_g.scatter_reduce(0, pp.k, pp.g, reduce="amax", include_self=True)
    return torch.cat([sum_to(pp.k, pp.g, kk).unsqueeze(-1), max_g.unsqueeze(-1),
                      *moments_torch(pp, v), sum_to(pp.k, pp.g.unsqueeze(-1) * pp.r, kk)], -1)


def moments(pp: PointPairs, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(sum G v, sum G cross(v, r)) per match point, (K, 3) each, of the velocities v (N, 3)."""
    if native_kernels(pp) is None:
        return moments_torch(pp, v)
    s = sample_sums(pp, v)
    return s[:, 2:5], s[:, 5:8]


def moments_torch(pp: PointPairs, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`moments` as tensor operations (any device)."""
    gv = gather(v, pp.p).double()
    g = pp.g.unsqueeze(-1)
    return (sum_to(pp.k, g * gv, pp.points), sum_to(pp.k, g * cross(gv, pp.r), pp.points))


def cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """a x b of (P, 3) vectors, written out: each component a_j b_k - a_k b_j as two products
    and a difference, the same on every device and in the native kernels
    (torch.linalg.cross fuses a multiply-add where the CPU has FMA, and not elsewhere)."""
    return torch.stack([a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1],
                        a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
                        a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]], -1)


def sample(pp: PointPairs, v: torch.Tensor, c1: float = C1_DEFAULT,
           c2: float = C2_DEFAULT) -> Samples:
    """D1, D2 and the sparsity flags of every match point (eqs 10-13). A match point with no
    particle in range is sparse with D1 = D2 = 0."""
    s = sample_sums(pp, v)
    sum_g, max_g = s[:, 0], s[:, 1]
    denom = sum_g.clamp_min(1e-300).unsqueeze(-1)
    sparse = (max_g < c1) | (max_g > c2 * sum_g)
    return Samples(d1=s[:, 2:5] / denom, d2=s[:, 5:8] / denom, sum_g=sum_g, max_g=max_g,
                   count=pp.offsets.diff(), sparse=sparse, centroid=s[:, 8:11] / denom)


def sample_points(points: MatchPoints, x: torch.Tensor, v: torch.Tensor,
                  c1: float = C1_DEFAULT, c2: float = C2_DEFAULT) -> Samples:
    """Samples of ``points`` in the particle cloud (x, v)."""
    return sample(point_pairs(points.x, points.radius, points.sigma, x), v, c1, c2)
