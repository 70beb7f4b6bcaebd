"""Small builders shared by the tests: real nodes without a scheduler, graph files flattened
to edit, and polls for a running run's log or any condition."""
import json
import subprocess
import time
from pathlib import Path

import pytest
import torch

from sphgraph.graph.loader import load_graph

from sphgraph.nodes.boundary import BoxTank
from sphgraph.nodes.emitters import FluidBox
from sphgraph.nodes.neighbours import NeighbourSearch
from sphgraph.runtime.context import Context
from sphgraph.runtime.mcap_output import NullOutput


def ctx(seed=0):
    return Context(device=torch.device("cpu"), seed=seed, output=NullOutput(), end_time=1.0)


def fluid_box(lo, hi, spacing, **kw):
    node = FluidBox("box", FluidBox.Params(lo=lo, hi=hi, spacing=spacing, **kw))
    return node.run(ctx())["particles"]


def tank(particles, lo, hi):
    return BoxTank("tank", BoxTank.Params(lo=lo, hi=hi)).run(ctx(), particles)["boundary"]


def neighbours(particles, boundary=None, backend="cell_list"):
    node = NeighbourSearch("nb", NeighbourSearch.Params(backend=backend))
    return node.run(ctx(), particles, boundary)["neighbours"]


def built(extension):
    """The compiled module of a native extension (``native_build.Extension``), built now if
    needed; fails the test, naming the extension and why, where it cannot be built (the
    native kernels' tests compare against it, so a missing build is a failure, not a skip)."""
    extension.load()
    assert extension.module is not None, f"{extension.what}: {extension.error}"
    return extension.module


def bits(t: torch.Tensor) -> torch.Tensor:
    """A float32 / float64 tensor's bit patterns (int32 / int64): equal only where every value,
    the sign of a zero too, is the same."""
    return t.view(torch.int32 if t.dtype == torch.float32 else torch.int64)


def wait_until(cond, timeout: float = 120.0) -> bool:
    """Poll ``cond()`` every 50 ms until it holds (True) or ``timeout`` seconds pass (False)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.05)
    return False


def wait_for_chunks(proc: subprocess.Popen, path: Path, n: int, deadline_s: float = 120.0) -> int:
    """Poll until the file a running subprocess writes has n complete chunks; returns how many
    messages they hold (fails the test if the run ends first or the deadline passes)."""
    from sphgraph.runtime.mcap_read import McapReadError, recover_messages
    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        if proc.poll() is not None:
            pytest.fail(f"run ended early (rc {proc.returncode}): {proc.stderr.read()[-2000:]}")
        if path.exists():
            try:
                rec = recover_messages(path)
                count = sum(1 for _ in rec.raw())
                if rec.report.chunks >= n:
                    return count
            except McapReadError:
                pass
        time.sleep(0.1)
    proc.kill()
    pytest.fail(f"no {n} chunks in {path} after {deadline_s} s")


def resolved(path) -> dict:
    """A graph file flattened (every ``extends`` followed) as plain JSON data, to edit."""
    return json.loads(load_graph(path).to_json())
