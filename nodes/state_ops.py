"""Whole-state operations of a step, over every particle at once: the symplectic Euler update
(nodes/integrators.py) and the maxima the step's checks read back (the CFL step's largest speed
and acceleration, nodes/timestep.py; the integrator's blow-up test; the Verlet list's
displacement, nodes/types.py).

Each is a short composition of tensor operations, which runs on any device and is the
reference. On the CPU, with the native kernels on (``SPHGRAPH_NATIVE`` not ``0``), float32 or
float64 contiguous (N, 3) tensors of one dtype, each is one native pass instead
(nodes/native_state.cpp, ``native_build.STATE_KERNELS``): the same values bit for bit
(tests/test_native_state.py), without the three to eight small operations, their temporaries
and the stacking of the maxima. A preview step of 2 465 particles took some 90 tensor
operations; these are about 25 of them (docs/benchmarks.md). Either way a call reads the host
once at most (``maxima``: one ``tolist``; the native pass returns the numbers).
"""
from __future__ import annotations

import torch

from sphgraph.nodes import native_pairs
from sphgraph.nodes.native_build import STATE_KERNELS


def _native(tensors):
    """The compiled kernels when every tensor is a contiguous CPU (N, 3) float32 / float64
    tensor of one dtype and shape, the native kernels on; else None (the composition runs)."""
    if not native_pairs.enabled() or not native_pairs.usable(tensors):
        return None
    first = tensors[0]
    if not first.is_floating_point() or any(
            t.dim() != 2 or t.shape != first.shape or t.shape[1] != 3 or not t.is_contiguous()
            or t.dtype != first.dtype for t in tensors):
        return None
    return STATE_KERNELS.module_or_warn("the torch path for the whole-state operations")


def maxima(norms: tuple[torch.Tensor, ...] = (), distance: tuple[torch.Tensor, torch.Tensor]
           | None = None, absolute: tuple[torch.Tensor, ...] = ()) -> list[float]:
    """The largest squared row norm of each tensor of ``norms`` (a speed^2, an acceleration^2),
    then the largest squared distance between the rows of ``distance``'s two tensors (a
    displacement^2), then the largest absolute value of each tensor of ``absolute``: one host
    read for all. A NaN anywhere gives NaN (as torch.max); every tensor (N, 3), N > 0."""
    distance = tuple(distance or ())
    tensors = [*norms, *distance, *absolute]
    ext = _native(tensors)
    if ext is not None:
        return ext.maxima(list(norms), *(distance or (None, None)), list(absolute))
    parts = [(t * t).sum(-1).max() for t in norms]
    if distance:
        parts.append(((distance[0] - distance[1]) ** 2).sum(-1).max())
    parts += [t.abs().max() for t in absolute]
    return torch.stack(parts).tolist()


def advance(x: torch.Tensor, v: torch.Tensor, a: torch.Tensor,
            dt: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Symplectic Euler: v' = v + dt a, x' = x + dt v'; returns (x', v')."""
    ext = _native((x, v, a))
    if ext is not None:
        return tuple(ext.advance(x, v, a, dt))
    v = v + dt * a
    return x + dt * v, v
