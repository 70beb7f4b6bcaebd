"""Per-pair geometry and reductions shared by every SPH sum over neighbours.

Performance notes (docs/performance.md has the measurements):

* ``pair_geometry`` stores offsets axis by axis: ``dx`` is a (P, 3) view of a contiguous (3, P)
  tensor (``dx.t()`` is contiguous). Same values as (P, 3) rows, several times cheaper arithmetic
  and distances on the CPU.
* The pair indices of the neighbour search are sorted by the receiving particle, so a sum over
  pairs is a segmented sum over contiguous runs (``torch.segment_reduce``: 3-8x faster on the CPU
  than ``index_add_``, no atomics on the GPU). Such an index travels as a ``nodes.rows.Rows``
  with its run offsets (``Neighbours.rows`` and ``.wall_rows``, built by the neighbour node);
  ``sum_to`` and ``blocked_sum`` take the fast path for a ``Rows``, the generic ``index_add_``
  for a plain index tensor.
* ``blocked_sum`` runs a pass block by block of rows, so that a block's temporaries stay in the
  cache (CPU) while each block's rows are summed exactly once: the results do not depend on the
  block size.
* A pair term is a :class:`PairBody`, declared once with both implementations: the torch
  arithmetic of one block and the name of the fused C++ kernel (``nodes.native_pairs``) that
  sums the same term, 3-5x faster per step on 2 cores. On the CPU ``pair_geometry`` and
  ``blocked_sum`` run the kernels; ``SPHGRAPH_NATIVE=0`` keeps the torch path.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch

from sphgraph.nodes import native_pairs
from sphgraph.nodes.errors import InputMismatch
from sphgraph.nodes.rows import Rows
from sphgraph.nodes.types import Boundary, Neighbours, Particles


@dataclass(frozen=True)
class PairBody:
    """One term of a pair sum, with both of its implementations.

    ``torch(*pair_args, *other_args)``: the term over one block of pairs, (p,) or (width, p);
    ``native``: the name of the kernel in ``nodes.native_pairs.KERNELS`` that sums the same
    term per row, with the same arithmetic (None: torch only)."""

    torch: Callable[..., torch.Tensor]
    native: str | None = None


@dataclass(frozen=True)
class PairScale:
    """A kernel factor s(r) per pair (grad W(dx) = s(|dx|) dx), with both implementations:
    ``torch(r, h)`` and ``native``, the rule's name in ``nodes.native_pairs.SCALES`` (the same
    arithmetic, one pass instead of five torch operations with their temporaries)."""

    torch: Callable[[torch.Tensor, float], torch.Tensor]
    native: str


def pair_scale(scale: PairScale, r: torch.Tensor, h: float,
               factor: float | None = None) -> torch.Tensor:
    """``factor * scale.torch(r, h)`` (``factor`` None: the factor alone), per pair; on the CPU
    with the native kernels on, in one native pass, bit for bit the same."""
    if r.device.type == "cpu" and r.numel() and native_on():
        out = native_pairs.scale(scale.native, r, h, factor)
        if out is not None:
            return out
    s = scale.torch(r, h)
    return s if factor is None else factor * s


def same_particles(p: Particles, nb: Neighbours, **fields: torch.Tensor | None) -> None:
    """InputMismatch unless the neighbours were searched over these particles and every
    per-particle field (density, pressure, ...) has one row per particle."""
    if nb.n is not None and nb.n != p.n:
        raise InputMismatch(f"its neighbours were searched over {nb.n} particles but its "
                            f"particles are {p.n}")
    for name, f in fields.items():
        if f is not None and f.dim() > 0 and f.shape[0] != p.n:
            raise InputMismatch(f"its {name} has {f.shape[0]} values but its particles are "
                                f"{p.n}")


def fluid_pairs(p: Particles, nb: Neighbours, x: torch.Tensor | None = None):
    """Offsets x_i - x_j (P, 3) and distances (P,) of the fluid-fluid pairs: the ones computed
    at search time, or recomputed at other positions ``x`` (PCISPH's predicted positions)."""
    same_particles(p, nb)
    if x is None:
        return nb.dx, nb.r
    return pair_geometry(x, nb.i, x, nb.j)


def boundary_pairs(p: Particles, b: Boundary, nb: Neighbours, x: torch.Tensor | None = None):
    """Offsets x_i - x_b (Q, 3) and distances (Q,) of the fluid-boundary pairs."""
    same_particles(p, nb)
    if nb.m is not None and nb.m != b.x.shape[0]:
        raise InputMismatch(f"its neighbours were searched against walls of {nb.m} samples but "
                            f"its boundary has {b.x.shape[0]}")
    if x is None:
        return nb.bdx, nb.br
    return pair_geometry(x, nb.bi, b.x, nb.bj, b.axes)


def axis_rows(t: torch.Tensor) -> torch.Tensor:
    """A (K, 3) tensor's (3, K) rows, contiguous (what the pair passes read vectors as). The
    same values as ``t.t().contiguous()``; on the CPU through numpy, whose transposing copy of a
    thin tensor is 5x faster than torch's (11 against 53 us at 7 000 rows, 2-core VM): the
    DFSPH iterations take a dozen of them per step. Only with the native kernels on (the CPU
    fast path): the pure torch path is the one CUDA runs, and stays the same on every device."""
    if t.device.type == "cpu" and native_on() and not t.requires_grad and t.dim() == 2 \
            and t.is_contiguous() and t.dtype in (torch.float32, torch.float64):
        return torch.from_numpy(t.numpy().T.copy())
    return t.t().contiguous()


def pair_geometry(xa: torch.Tensor, a: torch.Tensor, xb: torch.Tensor, b: torch.Tensor,
                  xb_axes: torch.Tensor | None = None):
    """dx = xa[a] - xb[b] (P, 3) and r = |dx| (P,). dx is stored axis by axis (a transposed
    (3, P) tensor seen as (P, 3): ``dx.t()`` is contiguous), which makes the per-pair arithmetic
    and the distances several times faster on the CPU than (P, 3) rows; the values are the same.
    ``xb_axes``: ``xb.t().contiguous()`` when the caller keeps it (the static wall samples,
    ``Boundary.axes``). On the CPU the native kernel (``nodes.native_pairs``) computes both in
    one pass.
    """
    if xa.device.type == "cpu" and native_on():
        out = native_pairs.geometry(xa, a, xb, b)
        if out is not None:
            return out
    xat = axis_rows(xa)                        # (3, N): per-axis rows, cheap gathers
    if xb is xa:
        xbt = xat
    else:
        xbt = axis_rows(xb) if xb_axes is None else xb_axes
    dxt = gather_rows(xat, a)
    dxt.sub_(gather_rows(xbt, b))
    r = torch.addcmul(torch.addcmul(dxt[0] * dxt[0], dxt[1], dxt[1]), dxt[2], dxt[2]).sqrt_()
    return dxt.t(), r


def gather(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """values[index] along the first axis (index_select: several times faster on the CPU than
    advanced indexing)."""
    return values.index_select(0, index)


def gather_rows(rows: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """rows[:, index] for (K, N) rows, one 1-D index_select per row (several times faster on
    the CPU than index_select along dim 1 for long indices)."""
    out = torch.empty((rows.shape[0], index.numel()), dtype=rows.dtype, device=rows.device)
    for k in range(rows.shape[0]):
        torch.index_select(rows[k], 0, index, out=out[k])
    return out


def _sorted(index: torch.Tensor | Rows, n: int) -> tuple[torch.Tensor, Rows | None]:
    """The index tensor, and its Rows when the fast path applies (sorted, n rows)."""
    if isinstance(index, Rows):
        return index.index, (index if index.n == n else None)
    return index, None


def sum_to(index: torch.Tensor | Rows, values: torch.Tensor, n: int) -> torch.Tensor:
    """out[k] = sum of values[p] over pairs p with index[p] == k (deterministic on the CPU).
    A ``Rows`` index (of n rows) sums contiguous runs; a plain index tensor uses index_add_."""
    index, rows = _sorted(index, n)
    if rows is not None and values.dim() in (1, 2) and values.is_floating_point() \
            and values.shape[0] == index.numel() and index.numel():
        offsets = rows.offsets
        if offsets.device == values.device:
            if values.dim() == 2 and not values.is_contiguous() and values.t().is_contiguous():
                # axis-by-axis (3, P) storage (pair_geometry): one segmented sum per axis
                return torch.stack([torch.segment_reduce(values[:, k], "sum", offsets=offsets,
                                                         unsafe=True)
                                    for k in range(values.shape[1])], 1)
            return torch.segment_reduce(values, "sum", offsets=offsets, axis=0, unsafe=True)
    out = torch.zeros((n,) + tuple(values.shape[1:]), dtype=values.dtype, device=values.device)
    return out.index_add_(0, index, values)


# -- blocked pair passes -----------------------------------------------------------------------

def blocked_sum(index: torch.Tensor | Rows, n: int, body: PairBody, pair_args, other_args,
                width: int | None):
    """sum_to(index, body.torch(*pair_args, *other_args), n), computed block by block.

    ``pair_args``: per-pair tensors, sliced along their last axis ((P,) or (K, P)) for each block;
    ``body.torch`` returns the block's values, (p,) when ``width`` is None, else (width, p) (axis
    by axis); the result is (n,) or (n, width). A ``Rows`` index is summed in blocks of rows
    (``Rows.blocks``); a plain index tensor in one block with index_add_. The arithmetic goes
    through torch.compile when SPHGRAPH_COMPILE is set.

    On the CPU, with a ``Rows`` index and a body that has a native kernel, one fused C++ loop
    over the rows computes the same sums (Adami's wall pressure also over its unsorted index,
    in pair order); ``SPHGRAPH_NATIVE=0`` or ``SPHGRAPH_COMPILE``: never."""
    index, rows = _sorted(index, n)
    if index.device.type == "cpu" and index.numel() and body.native is not None and native_on():
        out = native_pairs.row_sums(index, n, None if rows is None else rows.offsets,
                                    body.native, pair_args, other_args)
        if out is not None:
            return out
    fn = _maybe_compiled(body.torch)
    blocks = rows.blocks if rows is not None and index.numel() else None
    ref = pair_args[0]
    shape = (n,) if width is None else (width, n)
    if blocks is None:
        vals = fn(*pair_args, *other_args) if index.numel() else None
        out = torch.zeros(shape, dtype=ref.dtype, device=ref.device)
        if vals is not None:
            if width is None:
                out.index_add_(0, index, vals)
            else:
                out.index_add_(1, index, vals)
        return out if width is None else out.t().contiguous()
    out = torch.empty(shape, dtype=ref.dtype, device=ref.device)
    for k0, k1, p0, p1, loc in blocks:
        vals = fn(*(a[..., p0:p1] for a in pair_args), *other_args)
        if width is None:
            out[k0:k1] = torch.segment_reduce(vals, "sum", offsets=loc, unsafe=True)
        else:
            for c in range(width):
                out[c, k0:k1] = torch.segment_reduce(vals[c], "sum", offsets=loc, unsafe=True)
    return out if width is None else out.t().contiguous()


def native_on() -> bool:
    """The native kernels are on unless SPHGRAPH_NATIVE=0, or SPHGRAPH_COMPILE asks for the
    compiled torch path."""
    return native_pairs.enabled() and not compile_enabled()


# -- optional torch.compile of the per-block arithmetic ------------------------------------------

_COMPILED: dict = {}
_COMPILE_FAILED: set = set()


def compile_enabled() -> bool:
    """``SPHGRAPH_COMPILE=1`` (or true/yes/on) compiles the per-block arithmetic of the pair
    passes with ``torch.compile`` (inductor: C++/OpenMP on the CPU, Triton on CUDA) into one
    loop per pass. Off by default: a first compile takes tens of seconds (cached on disk by
    inductor afterwards), and on the 2-core CPU it measured no faster than the blocked eager
    passes (docs/performance.md). A failure (no compiler, an unsupported op or device) warns
    once and runs that pass eagerly from then on."""
    import os
    return os.environ.get("SPHGRAPH_COMPILE", "").strip().lower() in ("1", "true", "yes", "on")


def _maybe_compiled(body):
    if not compile_enabled() or body in _COMPILE_FAILED:
        return body
    c = _COMPILED.get(body)
    if c is None:
        compiled = torch.compile(body, dynamic=True)

        def c(*args):
            try:
                return compiled(*args)
            except Exception as e:     # no C++ compiler, unsupported op or device, ...
                import warnings
                _COMPILE_FAILED.add(body)
                msg = str(e).splitlines()[0] if str(e) else ""
                warnings.warn(f"sphgraph: torch.compile of {body.__name__} failed, running "
                              f"eager ({type(e).__name__}: {msg})")
                return body(*args)
        _COMPILED[body] = c
    return c
