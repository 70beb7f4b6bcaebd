"""Pair sums as Triton kernels, for the CUDA path (docs/performance.md, "Triton kernels").

The CPU fast path runs the pair sums as C++ kernels (:mod:`nodes.native_pairs`); on CUDA the
torch path runs each sum as a gather, a few elementwise passes and a segmented reduction. These
kernels do one sum in one pass over the receiving particles' rows, as the C++ kernels do: one
program per row, walking its run of the (row-sorted) pair list in blocks of ``BLOCK`` pairs.

What is here: the summation density's two sums (:mod:`nodes.density`: the fluid pairs' poly6
and the walls' psi-weighted poly6). They are written for Triton's interpreter too
(``TRITON_INTERPRET=1``), which runs them on CPU tensors: the tests compare them there with
the torch path (float32 rounding apart: the sums run in another order). They run only when
asked for, ``SPHGRAPH_TRITON=1`` on a CUDA device (no GPU was available to validate them
against the torch path on a device; ``bench/gpu_check.sh`` is where that check goes), or
``SPHGRAPH_TRITON=interpret`` anywhere, through the interpreter (slow: for tests).

Triton is an optional dependency (the extra ``triton``); without it nothing here is used.
"""
from __future__ import annotations

import functools
import importlib.util
import os
import sys

import torch

BLOCK = 32          # pairs a program reads at a time (a row holds about 30 to 60)
tl = None           # triton.language, imported with the first kernel (an optional dependency)


def mode() -> str | None:
    """``"cuda"``, ``"interpret"`` or None (off), from ``SPHGRAPH_TRITON``."""
    value = os.environ.get("SPHGRAPH_TRITON", "0").strip().lower()
    if value in ("", "0", "off", "no"):
        return None
    if value == "interpret":
        return "interpret"
    return "cuda"


def enabled(device: torch.device) -> bool:
    """Whether the density sums run as Triton kernels on ``device`` (never without Triton)."""
    m = mode()
    if m is None or (m == "cuda" and torch.device(device).type != "cuda"):
        return False
    return importlib.util.find_spec("triton") is not None


@functools.lru_cache(maxsize=2)
def _kernels(interpret: bool):
    """The jitted kernels; Triton reads ``TRITON_INTERPRET`` when a kernel is defined, so the
    interpreter's are defined with it set."""
    global tl   # the kernels name Triton's language as a module global: the interpreter
    if interpret:  # patches it in their globals
        if "triton" in sys.modules and os.environ.get("TRITON_INTERPRET") != "1":
            # Triton's own jitted helpers (tl.sum's combine) were compiled for the device
            raise RuntimeError("SPHGRAPH_TRITON=interpret: Triton was imported before; set "
                               "TRITON_INTERPRET=1 before anything imports it")
        os.environ["TRITON_INTERPRET"] = "1"
    import triton
    import triton.language
    tl = triton.language

    @triton.jit
    def poly6_rows(offsets, r, out, h2, c, BLOCK: tl.constexpr):
        # out[i] = c sum over row i's pairs of (h^2 - r^2)^3, r < h (nodes.density._poly6_body)
        i = tl.program_id(0)
        start = tl.load(offsets + i)
        end = tl.load(offsets + i + 1)
        acc = tl.zeros([BLOCK], dtype=tl.float32)
        for k in range(start, end, BLOCK):
            at = k + tl.arange(0, BLOCK)
            inside = at < end
            rk = tl.load(r + at, mask=inside, other=0.0)
            d = tl.maximum(h2 - rk * rk, 0.0)
            acc += tl.where(inside, d * d * d, 0.0)
        tl.store(out + i, tl.sum(acc, axis=0) * c)

    @triton.jit
    def wall_poly6_rows(offsets, r, bj, psi, out, h2, c, BLOCK: tl.constexpr):
        # out[i] = c sum over row i's wall pairs of (h^2 - r^2)^3 psi_b (_wall_poly6_body)
        i = tl.program_id(0)
        start = tl.load(offsets + i)
        end = tl.load(offsets + i + 1)
        acc = tl.zeros([BLOCK], dtype=tl.float32)
        for k in range(start, end, BLOCK):
            at = k + tl.arange(0, BLOCK)
            inside = at < end
            rk = tl.load(r + at, mask=inside, other=0.0)
            b = tl.load(bj + at, mask=inside, other=0)
            w = tl.load(psi + b, mask=inside, other=0.0)
            d = tl.maximum(h2 - rk * rk, 0.0)
            acc += tl.where(inside, d * d * d * w, 0.0)
        tl.store(out + i, tl.sum(acc, axis=0) * c)

    return poly6_rows, wall_poly6_rows


def _launch(kernel, n: int, offsets: torch.Tensor, *args) -> torch.Tensor:
    out = torch.empty(n, dtype=torch.float32, device=offsets.device)
    if n:
        kernel[(n,)](offsets.contiguous(), *args[:-2], out, *args[-2:], BLOCK=BLOCK)
    return out


def poly6_row_sums(offsets: torch.Tensor, r: torch.Tensor, h: float, c: float) -> torch.Tensor:
    """(n,) c sum_j (h^2 - r_ij^2)^3 over each row's pairs (``offsets``: (n + 1,) the rows'
    runs in the row-sorted pair list; ``r``: (P,) float32 distances)."""
    kernel = _kernels(mode() == "interpret")[0]
    return _launch(kernel, offsets.numel() - 1, offsets, r.float().contiguous(),
                   float(h * h), float(c))


def wall_poly6_row_sums(offsets: torch.Tensor, r: torch.Tensor, bj: torch.Tensor,
                        psi: torch.Tensor, h: float, c: float) -> torch.Tensor:
    """(n,) c sum_b (h^2 - r_ib^2)^3 psi_b over each row's wall pairs."""
    kernel = _kernels(mode() == "interpret")[1]
    return _launch(kernel, offsets.numel() - 1, offsets, r.float().contiguous(),
                   bj.contiguous(), psi.float().contiguous(), float(h * h), float(c))
