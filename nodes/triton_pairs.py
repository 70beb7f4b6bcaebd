"""Pair sums as Triton kernels, for the CUDA path (docs/performance.md, "Triton kernels").

The CPU fast path runs the pair sums as C++ kernels (:mod:`nodes.native_pairs`); on CUDA the
torch path runs each sum as a gather, a few elementwise passes and a segmented reduction. These
kernels do one sum in one pass over the receiving particles' rows, as the C++ kernels do: one
program per row, walking its run of the (row-sorted) pair list in blocks of ``BLOCK`` pairs.

What is here: the summation density's two sums (:mod:`nodes.density`: the fluid pairs' poly6
and the walls' psi-weighted poly6), the fluid pairs' pressure acceleration
(:func:`nodes.forces.pressure_acceleration`; its wall terms stay torch) and DFSPH's density rate
by the continuity equation, fluid and wall pairs (:mod:`nodes.dfsph`, the sum its Jacobi
iterations evaluate most often). They are written for
Triton's interpreter too (``TRITON_INTERPRET=1``), which runs them on CPU tensors: the tests
compare them there with the torch path (float32 rounding apart: the sums run in another
order). They run only when asked for, ``SPHGRAPH_TRITON=1`` on a CUDA device (no GPU was
available to validate them against the torch path on a device; ``bench/gpu_check.sh`` is
where that check goes), or ``SPHGRAPH_TRITON=interpret`` anywhere, through the interpreter
(slow: for tests).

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
    def poly6_rows(offsets, r, bj, psi, out, h2, c, WALL: tl.constexpr, BLOCK: tl.constexpr):
        # out[i] = c sum over row i's pairs of (h^2 - r^2)^3, r < h (nodes.density._poly6_body),
        # each wall pair weighed by its sample's psi_b with WALL (_wall_poly6_body)
        i = tl.program_id(0)
        start = tl.load(offsets + i)
        end = tl.load(offsets + i + 1)
        acc = tl.zeros([BLOCK], dtype=tl.float32)
        for k in range(start, end, BLOCK):
            at = k + tl.arange(0, BLOCK)
            inside = at < end
            rk = tl.load(r + at, mask=inside, other=0.0)
            d = tl.maximum(h2 - rk * rk, 0.0)
            term = d * d * d
            if WALL:
                b = tl.load(bj + at, mask=inside, other=0)
                term = term * tl.load(psi + b, mask=inside, other=0.0)
            acc += tl.where(inside, term, 0.0)
        tl.store(out + i, tl.sum(acc, axis=0) * c)

    @triton.jit
    def pressure_rows(offsets, j, dxt, stride, r, dpi, out, h, cs, floor, BLOCK: tl.constexpr):
        # out[i] = sum over row i's pairs of cs (dpi_i + dpi_j) (h - r)^2 / max(r, floor) dx_ij
        # (nodes.forces._pressure_body: cs = -m * the spiky gradient's factor)
        i = tl.program_id(0)
        start = tl.load(offsets + i)
        end = tl.load(offsets + i + 1)
        di = tl.load(dpi + i)
        ax = tl.zeros([BLOCK], dtype=tl.float32)
        ay = tl.zeros([BLOCK], dtype=tl.float32)
        az = tl.zeros([BLOCK], dtype=tl.float32)
        for k in range(start, end, BLOCK):
            at = k + tl.arange(0, BLOCK)
            inside = at < end
            rk = tl.load(r + at, mask=inside, other=h)
            jk = tl.load(j + at, mask=inside, other=0)
            q = tl.maximum(h - rk, 0.0)
            coef = (di + tl.load(dpi + jk, mask=inside, other=0.0)) * (q * q * cs) \
                / tl.maximum(rk, floor)
            coef = tl.where(inside, coef, 0.0)
            ax += coef * tl.load(dxt + at, mask=inside, other=0.0)
            ay += coef * tl.load(dxt + stride + at, mask=inside, other=0.0)
            az += coef * tl.load(dxt + 2 * stride + at, mask=inside, other=0.0)
        tl.store(out + 3 * i, tl.sum(ax, axis=0))
        tl.store(out + 3 * i + 1, tl.sum(ay, axis=0))
        tl.store(out + 3 * i + 2, tl.sum(az, axis=0))

    @triton.jit
    def continuity_rows(offsets, j, dxt, stride, c, vt, vstride, out, WALL: tl.constexpr,
                        BLOCK: tl.constexpr):
        # out[i] = sum over row i's pairs of c_ij (v_i - v_j) . dx_ij (nodes.dfsph.
        # _continuity_body), or with WALL c_ib v_i . dx_ib (the wall samples at rest)
        i = tl.program_id(0)
        start = tl.load(offsets + i)
        end = tl.load(offsets + i + 1)
        vx = tl.load(vt + i)
        vy = tl.load(vt + vstride + i)
        vz = tl.load(vt + 2 * vstride + i)
        acc = tl.zeros([BLOCK], dtype=tl.float32)
        for k in range(start, end, BLOCK):
            at = k + tl.arange(0, BLOCK)
            inside = at < end
            ux, uy, uz = vx, vy, vz
            if not WALL:
                jk = tl.load(j + at, mask=inside, other=0)
                ux = vx - tl.load(vt + jk, mask=inside, other=0.0)
                uy = vy - tl.load(vt + vstride + jk, mask=inside, other=0.0)
                uz = vz - tl.load(vt + 2 * vstride + jk, mask=inside, other=0.0)
            dot = ux * tl.load(dxt + at, mask=inside, other=0.0) \
                + uy * tl.load(dxt + stride + at, mask=inside, other=0.0) \
                + uz * tl.load(dxt + 2 * stride + at, mask=inside, other=0.0)
            acc += tl.where(inside, tl.load(c + at, mask=inside, other=0.0) * dot, 0.0)
        tl.store(out + i, tl.sum(acc, axis=0))

    return poly6_rows, pressure_rows, continuity_rows


def _poly6(offsets: torch.Tensor, r: torch.Tensor, bj: torch.Tensor | None,
           psi: torch.Tensor | None, h: float, c: float) -> torch.Tensor:
    n = offsets.numel() - 1
    out = torch.empty(n, dtype=torch.float32, device=offsets.device)
    if n:
        wall = bj is not None
        r = r.float().contiguous()
        kernel = _kernels(mode() == "interpret")[0]
        kernel[(n,)](offsets.contiguous(), r, bj.contiguous() if wall else r,
                     psi.float().contiguous() if wall else r, out, float(h * h), float(c),
                     WALL=wall, BLOCK=BLOCK)
    return out


def poly6_row_sums(offsets: torch.Tensor, r: torch.Tensor, h: float, c: float) -> torch.Tensor:
    """(n,) c sum_j (h^2 - r_ij^2)^3 over each row's pairs (``offsets``: (n + 1,) the rows'
    runs in the row-sorted pair list; ``r``: (P,) float32 distances)."""
    return _poly6(offsets, r, None, None, h, c)


def wall_poly6_row_sums(offsets: torch.Tensor, r: torch.Tensor, bj: torch.Tensor,
                        psi: torch.Tensor, h: float, c: float) -> torch.Tensor:
    """(n,) c sum_b (h^2 - r_ib^2)^3 psi_b over each row's wall pairs."""
    return _poly6(offsets, r, bj, psi, h, c)


def pressure_row_sums(offsets: torch.Tensor, j: torch.Tensor, dx: torch.Tensor, r: torch.Tensor,
                      dpi: torch.Tensor, h: float, c: float, floor: float) -> torch.Tensor:
    """(n, 3) sum_j c (dpi_i + dpi_j) gradW_spiky(dx_ij) over each row's fluid pairs, with
    gradW_spiky(dx) = (h - r)^2 / max(r, floor) dx times the kernel's factor folded into ``c``
    (``dx``: (P, 3), any strides; ``dpi``: p / rho^2 with the gradient's normalisation)."""
    kernel = _kernels(mode() == "interpret")[1]
    n = offsets.numel() - 1
    out = torch.empty((n, 3), dtype=torch.float32, device=offsets.device)
    if n:
        dxt = dx.t().float().contiguous()            # (3, P): one row per axis
        kernel[(n,)](offsets.contiguous(), j.contiguous(), dxt, dxt.shape[1],
                     r.float().contiguous(), dpi.float().contiguous(), out, float(h), float(c),
                     float(floor), BLOCK=BLOCK)
    return out


def continuity_row_sums(offsets: torch.Tensor, j: torch.Tensor | None, dx: torch.Tensor,
                        c: torch.Tensor, vt: torch.Tensor) -> torch.Tensor:
    """(n,) sum_j c_ij (v_i - v_j) . dx_ij over each row's fluid pairs, or with ``j`` None
    sum_b c_ib v_i . dx_ib over its wall pairs (``dx``: (P, 3), any strides; ``c``: (P,) the
    pair's m gradW / |dx| factor; ``vt``: (3, n) velocities as rows)."""
    kernel = _kernels(mode() == "interpret")[2]
    n = offsets.numel() - 1
    out = torch.empty(n, dtype=torch.float32, device=offsets.device)
    if n:
        dxt = dx.t().float().contiguous()
        vt = vt.float().contiguous()
        wall = j is None
        c = c.float().contiguous()
        kernel[(n,)](offsets.contiguous(), c if wall else j.contiguous(), dxt, dxt.shape[1], c,
                     vt, vt.shape[1], out, WALL=wall, BLOCK=BLOCK)
    return out
