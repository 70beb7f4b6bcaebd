"""Native CPU fast path of the pair passes: fused C++ kernels of the blocked pair sums.

``nodes.pairs.blocked_sum(index, n, body, pair_args, other_args, width)`` sums a pair term
(``nodes.pairs.PairBody``) over the pairs of an index sorted by receiving particle. A term
declares the name of its kernel here (:data:`KERNELS`: density, pressure with both wall terms,
Adami's wall pressure, artificial and Laplacian viscosity, DFSPH's continuity rate and alpha);
that C++ kernel in ``native_pairs.cpp`` computes each row's sum directly, one loop over the CSR rows
(``nodes.rows.Rows.offsets``) on torch's OpenMP threads, without per-pair temporaries;
``pair_geometry`` gets a fused gather + distance. The per-pair arithmetic
follows the torch body operation by operation and each row is summed in pair order, built
without fused multiply-adds: the sums are the torch path's bit for bit (tests/test_native_pairs.py,
float32 and float64). Adami's wall pressure, summed over wall samples that the fluid-wall pairs
are not sorted by, runs one serial pass in pair order (index_add_'s order, bit for bit too). The
distances are the correctly rounded sqrt((dx^2 + dy^2) + dz^2), the search's own sum: within
2 ulp of torch's (its addcmul fuses, its AVX-512 sqrt is not correctly rounded).

Used when the extension builds, the tensors are float32/float64 on the CPU, the index is
sorted (a ``Rows``), ``SPHGRAPH_NATIVE`` is not ``0`` and ``SPHGRAPH_COMPILE`` is not set;
anything else runs the torch path unchanged. The extension is compiled at first use
(``nodes.native_build.PAIR_KERNELS``: a C++ compiler and ``ninja``; cached in torch's
extensions directory), as the native neighbour search is; a failure warns once, in one line,
and the torch path runs from then on. This module needs nothing of sphgraph but the build
helper: the pair terms name their kernel, nothing here names a pair term.
"""
from __future__ import annotations

import os

import torch

from sphgraph.nodes.kernels import RADIUS_FLOOR, poly6_gradient_coefficient, \
    spiky_gradient_coefficient
from sphgraph.nodes.native_build import PAIR_KERNELS

EXTENSION = PAIR_KERNELS     # the compiled native_pairs.cpp


def enabled() -> bool:
    """False when ``SPHGRAPH_NATIVE=0`` (or false/no/off): the torch path everywhere."""
    return os.environ.get("SPHGRAPH_NATIVE", "").strip().lower() not in ("0", "false", "no", "off")


def extension():
    """The compiled module (built on first use), or None when it cannot be built: then one
    warning, once, and None from then on."""
    return EXTENSION.module_or_warn("the torch path")


def usable(tensors) -> bool:
    """Every tensor on the CPU, the floats all float32 or all float64, the others int64: what
    the native kernels take."""
    dtypes = set()
    for t in tensors:
        if t.device.type != "cpu" or not (t.is_floating_point() or t.dtype == torch.int64):
            return False
        if t.is_floating_point():
            dtypes.add(t.dtype)
    return len(dtypes) == 1 and dtypes <= {torch.float32, torch.float64}


def _self(t: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """A pair's receiving index that is the sorted index itself: empty (the kernel uses the
    row, one array read less)."""
    return t[:0] if t is index else t


def _spiky_consts(h: float | None):
    """The constants of ``nodes.forces._spiky`` (from nodes/kernels.py) and whether the pair
    argument ``r`` is the spiky scale itself (``h`` None: ``nodes.forces.pressure_scales``)."""
    if h is None:
        return 0.0, 0.0, 0.0, True
    return h, spiky_gradient_coefficient(h), RADIUS_FLOOR * h, False


# Each wrapper takes (ext, offsets, index, *pair_args, *other_args) as the body gets them.

def _poly6(ext, off, index, r, h, c):
    return ext.poly6(off, r, h * h, c)


def _wall_poly6(ext, off, index, r, bj, psi, h, c):
    return ext.wall_poly6(off, r, bj, psi, h * h, c)


def _pressure(ext, off, index, dxt, r, i, j, dpi, h, c):
    return ext.pressure(off, dxt, r, _self(i, index), j, dpi, *_spiky_consts(h), c)


def _pressure_wall(ext, off, index, dxt, r, bi, bj, dpi, psi, h):
    return ext.pressure_wall(off, dxt, r, _self(bi, index), bj, dpi, psi, r[:0], 0.0,
                             *_spiky_consts(h))


def _pressure_wall_adami(ext, off, index, dxt, r, bi, bj, dpi, psi, pb, h, inv_rho0_sq):
    return ext.pressure_wall(off, dxt, r, _self(bi, index), bj, dpi, psi, pb, inv_rho0_sq,
                             *_spiky_consts(h))


def _wall_pressure(ext, off, index, dxt, r, bi, pressure, rho, at, h, c, n):
    if off is None:      # index (the wall samples) not sorted: one pass in pair order
        return ext.wall_pressure_scatter(dxt, r, bi, index, pressure, rho, at, n, h * h, c)
    return ext.wall_pressure(off, dxt, r, _self(bi, index), pressure, rho, at, h * h, c)


def _artificial(ext, off, index, dxt, r, i, j, vt, rho, h, c):
    return ext.artificial(off, dxt, r, _self(i, index), j, vt, rho, *_spiky_consts(h)[:3],
                          0.01 * h * h, c)


def _artificial_wall(ext, off, index, dxt, r, bi, bj, vt, psi, h, c):
    return ext.artificial_wall(off, dxt, r, _self(bi, index), bj, vt, psi, *_spiky_consts(h)[:3],
                               0.01 * h * h, c)


def _laplacian(ext, off, index, r, i, j, vt, rho, h, c):
    return ext.laplacian(off, r, _self(i, index), j, vt, rho, h, c)


def _continuity(ext, off, index, dxt, c, i, j, vt):
    return ext.continuity(off, dxt, c, _self(i, index), j, vt, False)


def _continuity_wall(ext, off, index, dxt, c, bi, vt):
    return ext.continuity(off, dxt, c, _self(bi, index), bi[:0], vt, True)


def _alpha_sums(ext, off, index, dxt, c1, c2, r):
    return ext.alpha_sums(off, dxt, c1, c2, r)


KERNELS = {      # the names pair terms give (nodes.pairs.PairBody.native) -> wrapper
    "poly6": _poly6,
    "wall_poly6": _wall_poly6,
    "pressure": _pressure,
    "pressure_wall": _pressure_wall,
    "pressure_wall_adami": _pressure_wall_adami,
    "wall_pressure": _wall_pressure,
    "artificial": _artificial,
    "artificial_wall": _artificial_wall,
    "laplacian": _laplacian,
    "continuity": _continuity,
    "continuity_wall": _continuity_wall,
    "alpha_sums": _alpha_sums,
}
SCATTER = {"wall_pressure"}   # kernels that also take an index not sorted (and n)


def row_sums(index: torch.Tensor, n: int, offsets: torch.Tensor | None, kernel: str, pair_args,
             other_args):
    """The native ``blocked_sum`` of the term whose kernel is ``kernel``: (n,) or (n, width), or
    None when this call is not for the native path (no extension, another device or dtype).
    ``offsets``: the sorted index's row offsets, or None for an index that is not sorted
    (native only for the kernels in SCATTER). Raises KeyError for an unknown kernel name."""
    wrapper = KERNELS[kernel]
    if offsets is None and kernel not in SCATTER:
        return None
    if kernel in SCATTER:
        other_args = (*other_args, n)
    tensors = [t for t in (index, *pair_args, *other_args) if isinstance(t, torch.Tensor)]
    if offsets is not None:
        tensors.append(offsets)
    if not usable(tensors) or index.dim() != 1 \
            or any(a.shape[-1] != index.numel() for a in pair_args):
        return None
    ext = extension()
    if ext is None:
        return None
    return wrapper(ext, offsets, index, *pair_args, *other_args)


SCALES = {      # the names per-pair factors give (nodes.pairs.PairScale.native) -> (rule, c, eps)
    "poly6_grad": lambda h: (0, poly6_gradient_coefficient(h), 0.0),     # c d d
    "spiky_grad": lambda h: (1, spiky_gradient_coefficient(h), RADIUS_FLOOR * h),  # c q q / r
    "spiky": lambda h: (2, spiky_gradient_coefficient(h), RADIUS_FLOOR * h),       # q q c / r
}


def scale(name: str, r: torch.Tensor, h: float, factor: float | None):
    """The native ``pairs.pair_scale`` of the rule ``name``: (P,), or None when this call is not
    for the native path. Raises KeyError for an unknown name."""
    rule, c, eps = SCALES[name](h)
    if not usable((r,)) or r.dim() != 1 or not r.is_floating_point():
        return None
    ext = extension()
    if ext is None:
        return None
    return ext.pair_scale(r, rule, h, c, eps, factor is not None,
                          1.0 if factor is None else factor)


def row_offsets(index: torch.Tensor, n: int) -> torch.Tensor | None:
    """The run offsets of a sorted CPU int64 index (``nodes.rows.Rows.offsets``) in one native
    pass, the same as ``torch.searchsorted(index, arange(n + 1))``; None when this call is not
    for the native path (``SPHGRAPH_NATIVE=0``, another device, no extension) or the index is
    not sorted and in [0, n). Integers only, so ``SPHGRAPH_COMPILE`` (which keeps the pair sums'
    arithmetic in torch) does not turn it off."""
    if not enabled() or index.device.type != "cpu" or index.dtype != torch.int64 \
            or index.dim() != 1:
        return None
    ext = extension()
    if ext is None:
        return None
    out = ext.row_offsets(index, n)
    return out if out.numel() == n + 1 else None


def geometry(xa: torch.Tensor, a: torch.Tensor, xb: torch.Tensor, b: torch.Tensor):
    """Native ``pair_geometry``: (dx as a (P, 3) view of (3, P) rows, r), or None."""
    if not usable((xa, a, xb, b)) or xa.dim() != 2 or xb.dim() != 2 or a.shape != b.shape \
            or a.dim() != 1:
        return None
    ext = extension()
    if ext is None:
        return None
    dxt, r = ext.geometry(xa.contiguous(), a, xb.contiguous(), b)
    return dxt.t(), r
