"""Host synchronisations per step, counted (runtime/host_sync.py) on the path CUDA runs: pure
torch (SPHGRAPH_NATIVE=0) with the torch cell-list search.

* the counter against a hand-counted oracle: every kind of read and data-dependent size it
  knows, and look-alikes that do not synchronise;
* per solver, per node and per step of the low dam break: the pair passes (density, viscosity,
  gravity) none; the integrator one (its blow-up check); the neighbour list one (its Verlet
  check) on steps that keep the list, at most 14 on a rebuild (the cell list reads its sizes;
  then the density pass builds the row blocks, at most 4), and once per run 2 more, where a
  rebuild first searches the walls at h and builds their cached index (``Boundary.index``,
  built at its first use); WCSPH one (the time step); PCISPH
  and DFSPH one for the time step plus one per convergence test they can stop at (PCISPH:
  iterations - min + 1; DFSPH: divergence iterations + 1, density iterations - min + 1); never
  more (the first step may add 4: the prototype particle's gradient sums and the pressure
  gradient's lattice normalisation, cached per resolution, so a test run alone pays them and
  one after another scene's test may not).
"""
from __future__ import annotations

import pytest
import torch

from sphgraph.runtime.bench.common import DAM_BREAK, prepare_scene
from sphgraph.runtime.host_sync import HostSyncCounter
from sphgraph.runtime.session import run_graph


def test_counter_counts_reads_and_data_dependent_sizes_only():
    t = torch.arange(6.0)
    with HostSyncCounter() as sync:
        t.sum().item()                      # 1
        t.tolist()                          # 2
        bool(t.max() > 0)                   # 3
        _ = t[t > 2]                        # 4 (boolean mask)
        torch.nonzero(t)                    # 5
        torch.where(t > 2)                  # 6 (one argument: nonzero)
        float(t[0])                         # 7
        torch.repeat_interleave(t, 2)       # 8 (output size from the data)
        # look-alikes that do not synchronise
        torch.where(t > 2, t, -t)
        torch.repeat_interleave(t, 2, output_size=12)
        _ = t[1:3] + t.index_select(0, torch.tensor([0, 2]))
        t.clamp_min(1.0).mul_(2.0)
    assert sync.count == 8
    assert sum(sync.by_site().values()) == 8
    assert all("test_host_sync.py" in site for site in sync.by_site())


REBUILD_SYNCS = 14
WALL_INDEX_SYNCS = 2
ROWS_SYNCS = 4
ONCE_SYNCS = 4


class PerNode:
    """Syncs made by each node in each step: the counter's total between consecutive hooks."""

    def __init__(self, sync: HostSyncCounter):
        self.sync, self.mark, self.steps = sync, 0, []
        self.current: dict[str, int] | None = None

    def on_node(self, node_id, node, outputs, phase, inputs):
        n = self.sync.count - self.mark
        self.mark = self.sync.count
        if phase != "step":
            return
        if self.current is None or node_id in self.current:
            self.current = {}
            self.steps.append(self.current)
        self.current[node_id] = n
        if type(node).type_name.startswith("solver."):
            last = getattr(getattr(node, "stats", None), "last", None)
            self.current["_iterations"] = last["iterations"] if last else 0
            self.current["_divergence"] = getattr(node, "divergence_iterations", -1)


@pytest.mark.parametrize("solver", ["wcsph", "pcisph", "dfsph"])
def test_host_syncs_per_step_are_bounded(monkeypatch, solver):
    monkeypatch.setenv("SPHGRAPH_NATIVE", "0")
    prep = prepare_scene(DAM_BREAK, solver, ["res.level=low", "neighbours.backend=cell_list"])
    prep.graph.run.end_time = 0.002 if solver == "wcsph" else 0.015
    q = prep.plan.graph.nodes["solver"].params
    with HostSyncCounter() as sync:
        rec = PerNode(sync)
        run_graph(None, prepared=prep, progress=False, on_node=rec.on_node, device="cpu")
    assert len(rec.steps) >= 8
    wall_index_built = [n for n, s in enumerate(rec.steps) if s["neighbours"] > REBUILD_SYNCS]
    assert len(wall_index_built) <= 1, rec.steps       # built once, then kept
    for n, s in enumerate(rec.steps):
        once = ONCE_SYNCS if n == 0 else 0      # the prototype particle's sums, then cached
        rebuild = s["neighbours"] > 1
        # a rebuild of the cell list reads its sizes (cells, pairs), and the first pair pass
        # after it builds the row blocks (nodes/rows.py); a kept list is one check
        walls = WALL_INDEX_SYNCS if n in wall_index_built else 0
        assert s["neighbours"] <= (REBUILD_SYNCS + walls if rebuild else 1), s
        assert s["density"] <= (ROWS_SYNCS if rebuild else 0), s
        for nid in ("gravity", "viscosity"):
            assert s.get(nid, 0) == 0, (nid, s)
        assert s["integrate"] <= 1, s
        if solver == "wcsph":
            assert s["solver"] <= once + 1, s
        elif solver == "pcisph":
            assert s["solver"] <= once + 1 + s["_iterations"] - q.min_iterations + 1, s
        else:
            div = s["_divergence"] + 1 if q.divergence else 0
            assert s["solver"] <= once + 1 + div + s["_iterations"] - q.min_iterations + 1, s
    assert sum(s["neighbours"] == 1 for s in rec.steps) >= 1      # the list was kept at times
