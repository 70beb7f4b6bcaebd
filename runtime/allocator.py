"""The C allocator's settings for a run: large blocks served from the heap and kept there.

torch allocates CPU tensors with malloc. glibc serves a block above its mmap threshold (128 KiB
at first, raised as such blocks are freed) with a fresh mapping and unmaps it on free, so a
step that makes and drops megabytes of temporaries (the neighbour pairs, every kernel's output)
pays a page fault for each 4 KiB page of them, every step. With the threshold at 1 GiB and the
heap never trimmed, freed blocks are reused instead. Measured on the obstacle dam break's HR
run (20 026 particles, 0-0.6 s, 2-core AMD EPYC VM, docs/benchmarks.md): 4.6-4.7 s and 75 000
to 106 000 page faults as glibc leaves it, 4.0-4.3 s and 64 000-67 000 faults tuned; the
largest resident set 10 % larger (what was freed stays mapped for the next step).

``SPHGRAPH_MALLOC_TUNE=0`` leaves the allocator as it is. Elsewhere than glibc it does nothing.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import os

M_TRIM_THRESHOLD = -1    # mallopt's parameters (malloc.h)
M_MMAP_THRESHOLD = -3
THRESHOLD = 1 << 30      # bytes: above any one tensor of a run this machine holds

_tuned: bool | None = None   # the process's allocator: tuned once (None: not tried yet)


def tune_allocator() -> bool:
    """Set glibc's mmap and trim thresholds (module docstring) once per process; True when
    they are set."""
    global _tuned
    if _tuned is not None:
        return _tuned
    _tuned = False
    if os.environ.get("SPHGRAPH_MALLOC_TUNE", "1") == "0":
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False     # not glibc: nothing to tune
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    # the trim threshold only after the mmap threshold was taken: set alone, it turns glibc's
    # dynamic mmap threshold off and every block above 128 KiB is mapped afresh (measured:
    # 1.25 million page faults and 5.6 s for the obstacle's HR run instead of 4.6 s)
    _tuned = bool(mallopt(M_MMAP_THRESHOLD, THRESHOLD)) and bool(
        mallopt(M_TRIM_THRESHOLD, THRESHOLD))
    return _tuned
