"""Native neighbour search backend: a C++ / OpenMP counting-sort cell list (``backend="native"``).

``radius_pairs_native(query, source, radius)`` has exactly the contract of
``nodes.search.radius_pairs``: int64 ``(i, j)``, (i, j) a pair iff
``((query[i] - source[j]) ** 2).sum(-1) < radius ** 2`` in the input dtype (the sum taken as
``(dx*dx + dy*dy) + dz*dz``, the order of torch's ``sum`` over three elements, without fused
multiply-adds), sorted by i then j, ``source=None`` a self search without i == j; bit for bit the
pairs of the ``brute`` and ``cell_list`` backends. float32 and float64 CPU tensors; queries may
lie anywhere (far away, huge coordinates), any size including empty. The algorithm is described
at the top of ``native_cell_list.cpp``: cells r'/2 wide, fine along the largest axis, sources
counting-sorted, queries scanned in cell order in blocks on torch's OpenMP threads
(``torch.set_num_threads``), each query's short list sorted, one prefix sum and a parallel
copy into the output. Deterministic (independent of the thread count); memory linear in the
number of points and pairs; 32-bit indices inside while they fit.

The extension is compiled once, at first use, by ``torch.utils.cpp_extension.load`` from the
``native_cell_list.cpp`` shipped next to this file (a C++ compiler and ``ninja`` are needed;
``ninja`` is a dependency of the package) and cached in torch's extensions directory
(``$TORCH_EXTENSIONS_DIR``, default ``~/.cache/torch_extensions``); later processes load the
cached build in well under a second. :func:`native_available` says whether it builds; when it
does not, selecting the backend raises :class:`NativeUnavailableError` (a ``ValueError``) with
the reason in one line.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from sphgraph.nodes.native_build import NEIGHBOUR_SEARCH
from sphgraph.nodes.search.contract import check_finite, check_inputs, empty_pairs

__all__ = ["NativeUnavailableError", "SearchRows", "native_available", "radius_pairs_native",
           "radius_rows_native"]

EXTENSION = NEIGHBOUR_SEARCH      # the compiled native_cell_list.cpp (nodes.native_build)

# the most points searched with 32-bit indices inside: int32 with a margin, so that the scan's
# index arithmetic (candidates taken 8 at a time past a cell's end) cannot overflow
NARROW_MAX = 2**31 - 1025


class NativeUnavailableError(ValueError):
    """The native backend cannot serve this search: it could not be built or loaded on this
    machine, or the input is on another device or of another dtype than it supports."""


def _extension():
    """The compiled module, built on first use; raises :class:`NativeUnavailableError`."""
    EXTENSION.load()
    if EXTENSION.error is not None:
        raise NativeUnavailableError(f"neighbour search: the native backend is unavailable "
                                     f"({EXTENSION.error}); use backend cell_list")
    return EXTENSION.module


def native_available() -> tuple[bool, str]:
    """``(True, "")`` if the extension builds and loads (building it now if needed), else
    ``(False, reason)``."""
    try:
        _extension()
        return True, ""
    except NativeUnavailableError:
        return False, EXTENSION.error


def radius_pairs_native(query: torch.Tensor, source: torch.Tensor | None, radius: float, *,
                        wide_index: bool | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact fixed-radius pairs by the native cell list; same contract as
    ``nodes.search.radius_pairs``. CPU tensors, float32 or float64.

    ``wide_index`` (a test knob): int64 indices inside (True) or int32 (False, only valid below
    NARROW_MAX points); None picks int32 whenever it fits. Both give the same pairs.
    """
    found = radius_rows_native(query, source, radius, geometry=False, wide_index=wide_index)
    return found.i, found.j


@dataclass(frozen=True)
class SearchRows:
    """What :func:`radius_rows_native` finds: the pairs ``i``, ``j`` (sorted by i, then j), the
    run offsets of i (``offsets[k]`` .. ``offsets[k + 1]``: query k's pairs; (N + 1,) int64),
    and with ``geometry`` the pairs' ``dx`` (P, 3), a view of (3, P) rows, and ``r`` (P,): the
    values of ``nodes.pairs.pair_geometry`` bit for bit; else None."""

    i: torch.Tensor
    j: torch.Tensor
    offsets: torch.Tensor
    dx: torch.Tensor | None
    r: torch.Tensor | None


def radius_rows_native(query: torch.Tensor, source: torch.Tensor | None, radius: float, *,
                       geometry: bool = True, wide_index: bool | None = None) -> SearchRows:
    """The pairs of :func:`radius_pairs_native` with their row offsets and (``geometry``) their
    geometry at these positions, made in the search's own output pass: the neighbour node
    needs all three, and one pass over the pairs instead of three saves the memory traffic."""
    r = check_inputs(query, source, radius, check_finite_positions=False)   # finiteness: in C++
    if query.device.type != "cpu":
        raise NativeUnavailableError(f"neighbour search: the native backend runs on the CPU only "
                                     f"(query is on {query.device}); use backend cell_list")
    if query.dtype not in (torch.float32, torch.float64):
        raise NativeUnavailableError(f"neighbour search: the native backend takes float32 or "
                                     f"float64 (got {query.dtype}); use backend cell_list")
    ext = _extension()
    self_search = source is None
    q = query.contiguous()
    s = q if self_search else source.contiguous()
    wide = max(q.shape[0], s.shape[0]) > NARROW_MAX
    if wide_index is not None:
        if not wide_index and wide:
            raise ValueError(f"native cell list: more than {NARROW_MAX} points need wide_index")
        wide = bool(wide_index)
    i, j, status, offsets, dxt, dist = ext.radius_rows(q, s, self_search, r, wide, geometry)
    if status:
        name, x = ("query", query) if status == 1 else ("source", source)
        check_finite(name, x)
        raise AssertionError("native cell list reported non-finite positions")   # unreachable
    if i.numel() == 0:
        i, j = empty_pairs(query.device)
    return SearchRows(i, j, offsets, dxt.t() if geometry else None, dist if geometry else None)
