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
froze. Nothing stays alive longer than it would: what was alive at the start is held by the
run (its nodes, their inputs, the imported modules) until the loop ends anyway.

``SPHGRAPH_GC_FREEZE=0`` leaves the collector as it is.
"""
from __future__ import annotations

import contextlib
import gc
import os
from typing import Iterator


@contextlib.contextmanager
def frozen_heap() -> Iterator[None]:
    """Freeze the objects alive now out of the collector's passes until the block ends (module
    docstring). With the collector disabled, or inside another freeze, it does nothing."""
    if os.environ.get("SPHGRAPH_GC_FREEZE", "1") == "0" or not gc.isenabled() \
            or gc.get_freeze_count() > 0:
        yield
        return
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()
