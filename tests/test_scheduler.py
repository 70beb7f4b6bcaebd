"""runtime.scheduler: the phases of a run and the on_node hook (toy nodes, no SPH).

A clock state advances by 0.25 s a step; a sink reads it. The phase each node sees in
``ctx.phase`` is the one the hook reports, the once-nodes run in "once", the step nodes every
step in "step", and the observe pass shows the sink the final state in "observe"."""
from dataclasses import dataclass

import torch

from sphgraph.graph import Node, Port, Registry
from sphgraph.graph.loader import graph_from_dict
from sphgraph.graph.plan import make_plan
from sphgraph.graph.validate import validate
from sphgraph.runtime.context import Context
from sphgraph.runtime.mcap_output import NullOutput
from sphgraph.runtime.scheduler import PHASES, Scheduler


@dataclass(frozen=True)
class Clock:
    time: float


class Start(Node):
    type_name = "toy.start"
    outputs = {"clock": Port("Clock")}

    def run(self, ctx):
        self.seen = [*getattr(self, "seen", []), ctx.phase]
        return {"clock": Clock(0.0)}


class Tick(Node):
    type_name = "toy.tick"
    inputs = {"clock": Port("Clock")}
    outputs = {"clock": Port("Clock")}

    def run(self, ctx, clock):
        self.seen = [*getattr(self, "seen", []), ctx.phase]
        return {"clock": Clock(clock.time + 0.25)}


class Look(Node):
    type_name = "toy.look"
    inputs = {"clock": Port("Clock")}
    is_sink = True

    def run(self, ctx, clock):
        self.seen = [*getattr(self, "seen", []), (ctx.phase, clock.time)]
        return {}


def clock_plan(sink: str, sink_type: type):
    """The toy clock graph (start, tick as its state) with one sink ``sink`` that reads it."""
    spec = graph_from_dict({
        "nodes": [{"id": "start", "type": "toy.start"}, {"id": "tick", "type": "toy.tick"},
                  {"id": sink, "type": sink_type.type_name}],
        "edges": [{"from": "state.clock", "to": "tick.clock"},
                  {"from": "state.clock", "to": f"{sink}.clock"}],
        "state": {"clock": {"init": "start.clock", "next": "tick.clock"}}})
    return make_plan(validate(spec, Registry([Start, Tick, sink_type])))


def test_phases_and_the_on_node_hook():
    plan = clock_plan("look", Look)
    ctx = Context(device=torch.device("cpu"), seed=0, output=NullOutput(), end_time=1.0)
    calls = []

    def hook(node_id, node, outputs, phase, inputs):
        assert phase == ctx.phase and node is plan.graph.nodes[node_id]
        calls.append((node_id, phase, sorted(inputs), sorted(outputs)))

    result = Scheduler(plan, ctx, on_node=hook).run()
    assert result.steps == 4 and result.time == 1.0
    assert calls[0] == ("start", "once", [], ["clock"])
    steps = calls[1:-1]
    assert steps == [("look", "step", ["clock"], []), ("tick", "step", ["clock"], ["clock"])] * 4
    assert calls[-1] == ("look", "observe", ["clock"], [])
    nodes = plan.graph.nodes
    assert nodes["start"].seen == ["once"] and nodes["tick"].seen == ["step"] * 4
    # the sink saw each step's state, then the final state once more, in the observe pass
    assert nodes["look"].seen == [("step", 0.0), ("step", 0.25), ("step", 0.5),
                                  ("step", 0.75), ("observe", 1.0)]
    assert {phase for _, phase, _, _ in calls} == set(PHASES)


def test_an_end_a_fraction_of_a_nanosecond_past_a_frame_takes_no_sub_ns_step(tmp_path):
    """An end time read back from a log (whole nanoseconds) lands a fraction of a ns after the
    frame time k / fps it stands for: the run ends on the frame instead of taking a 4e-10 s
    step, which DFSPH's 1 / dt^2 pressure turned into a blow-up (a 990 fps preview re-run)."""
    from sphgraph.runtime.session import run_graph
    from tests.conftest import ROOT
    fps, k = 990.0, 10
    frame = k / fps
    dts = []

    def on_node(nid, node, out, phase, kwargs):
        if phase == "step" and "dt" in out:
            dts.append(out["dt"].dt)
    res = run_graph(ROOT / "graphs" / "dam_break_dfsph.json", [f"particles.fps={fps}"],
                    out=tmp_path / "r", until=frame + 4e-10, progress=False, on_node=on_node)
    assert res.steps == len(dts) > k // 5
    assert min(dts) >= 1e-8
    assert abs(res.time - frame) < 1e-12


class Cycle(Node):
    """Makes a reference cycle each step, collects, and notes whether the collector holds
    frozen objects then and whether the previous step's cycle is gone."""
    type_name = "toy.cycle"
    inputs = {"clock": Port("Clock")}
    is_sink = True

    def run(self, ctx, clock):
        import gc
        import weakref

        class Ring:
            pass
        gc.collect()
        self.freed = [*getattr(self, "freed", []),
                      all(r() is None for r in getattr(self, "rings", []))]
        a, b = Ring(), Ring()
        a.other, b.other = b, a
        self.rings = [*getattr(self, "rings", []), weakref.ref(a)]
        self.frozen = [*getattr(self, "frozen", []), (ctx.phase, gc.get_freeze_count() > 0)]
        self.counts = [*getattr(self, "counts", []), gc.get_freeze_count()]
        return {}


def _cycle_run(end_time=1.0):
    plan = clock_plan("ring", Cycle)
    Scheduler(plan, Context(device=torch.device("cpu"), seed=0, output=NullOutput(),
                            end_time=end_time)).run()
    return plan.graph.nodes["ring"]


def test_the_step_loop_freezes_what_lives_before_it_and_still_collects_its_garbage(
        monkeypatch):
    """During the step phase the objects alive before it are frozen out of the garbage
    collector's passes (runtime.collector), and unfrozen after; a reference cycle made in a
    step is collected in the next (it is not frozen); SPHGRAPH_GC_FREEZE=0, or a run on
    another thread than the main one, leaves the collector alone."""
    import gc
    import threading
    assert gc.get_freeze_count() == 0
    ring = _cycle_run()
    assert ring.frozen == [("step", True)] * 4 + [("observe", False)]
    assert ring.freed == [True] * 5           # each step's cycle gone by the next call
    assert gc.get_freeze_count() == 0
    monkeypatch.setenv("SPHGRAPH_GC_FREEZE", "0")
    assert _cycle_run().frozen == [("step", False)] * 4 + [("observe", False)]
    monkeypatch.delenv("SPHGRAPH_GC_FREEZE")
    seen = {}
    worker = threading.Thread(target=lambda: seen.update(ring=_cycle_run()))
    worker.start()
    worker.join()
    assert seen["ring"].frozen == [("step", False)] * 4 + [("observe", False)]


def test_a_run_in_a_frozen_process_freezes_its_set_up_on_top_and_leaves_it_frozen():
    """A process frozen before the run (a studio job forked from its warm launcher): the
    run's set-up objects are frozen too during its steps (not scanned by full passes), and the
    end leaves everything frozen, since the collector cannot unfreeze only the run's part."""
    import gc
    gc.collect()
    gc.freeze()
    try:
        before = gc.get_freeze_count()
        ring = _cycle_run()
        assert all(c > before for c in ring.counts[:4])      # the set-up joined the freeze
        assert ring.freed == [True] * 5                      # the steps' garbage still goes
        assert gc.get_freeze_count() > 0                     # and nothing was unfrozen
    finally:
        gc.unfreeze()
