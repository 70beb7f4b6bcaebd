"""Python's cyclic garbage collector during the step loop: what exists when the loop starts is
frozen out of its scans.

A step makes and drops thousands of Python objects (tensors, the particles' dataclasses, the
nodes' output dicts, a recorder's messages), so the collector runs often, and now and then a
full pass walks every tracked object of the process: torch's and the other libraries'
modules, the graph, a guided run's keyframes, some 200 000 objects. Measured on the obstacle
dam break's preview (0-0.6 s, 2-core AMD EPYC VM): one full pass inside the loop, 0.12 s of a
2.0 s run. ``gc.freeze()`` moves every object alive when the loop starts to a permanent
generation that no pass visits (the standard library's advice for long-lived processes);
garbage made during the loop is collected as before, and the loop's end unfreezes what it
froze.

What the freeze holds back: reference cycles that are already garbage when the loop starts
are freed only after it. The young generations are collected just before freezing (a fraction
of a millisecond), which takes the set-up's own cycles; a cycle that reached the oldest
generation would have waited for the next full pass anyway (a full collection before the
freeze would cost what the freeze saves: 0.17 s).

The freeze is process-wide, so it is taken on the main thread only: a run started on another
thread (the studio's first frame) leaves the collector alone, and no run unfreezes another's.
In a process that is frozen already (a studio job forked from its warm launcher, which froze
its imports, ``runtime/studio/warm_start.py``; or a caller's own freeze) the run's set-up is
frozen on top, and left frozen at the end: the collector can only unfreeze everything, which
is not the run's to undo. ``SPHGRAPH_GC_FREEZE=0`` leaves the collector as it is.
"""
from __future__ import annotations

import contextlib
import gc
import os
import threading
from typing import Iterator


@contextlib.contextmanager
def frozen_heap() -> Iterator[None]:
    """Freeze the objects alive now out of the collector's passes until the block ends (module
    docstring); where something was frozen before, the block's end leaves it all frozen. Off
    the main thread or with the collector disabled it does nothing."""
    if os.environ.get("SPHGRAPH_GC_FREEZE", "1") == "0" or not gc.isenabled() \
            or threading.current_thread() is not threading.main_thread():
        yield
        return
    frozen_before = gc.get_freeze_count() > 0
    gc.collect(1)
    gc.freeze()
    try:
        yield
    finally:
        if not frozen_before:
            gc.unfreeze()
