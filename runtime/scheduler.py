"""The scheduler loop: once-nodes, then the step nodes until the clock reaches the end time,
then one observe pass so that sinks see the final state.

warp.sim-style: nodes are pure functions of their inputs; all that crosses a step is the graph's
declared state, which the loop replaces after every step.

Phases. ``ctx.phase`` says which pass is running, for the nodes and for the hooks:

* ``"once"``: the nodes that do not depend on state, one time before the first step;
* ``"step"``: the step nodes, once per step (``ctx.step`` is the step's index from 0);
* ``"observe"``: after the last step, the observe nodes of the plan (``graph.plan``) once more on
  the final state, so that sinks see it; what they output is not carried anywhere.

Hooks. ``on_step(t, steps, dt)`` after each step; ``on_node(node_id, node, outputs, phase,
inputs)`` after each node ran, in every phase, with the values it was given and returned (the
benchmarks read values there instead of wrapping nodes).
"""
from __future__ import annotations

import contextlib
import math
import time
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Any, Callable, Iterator

import torch

from sphgraph.graph.model import STATE_NODE
from sphgraph.graph.plan import Plan
from sphgraph.graph.validate import Ref
from sphgraph.nodes.errors import InputMismatch, NodeError, NumericalError, OutputConflict
from sphgraph.runtime.collector import frozen_heap
from sphgraph.runtime.context import Context
from sphgraph.runtime.devices import synchronize
from sphgraph.runtime.errors import InternalError, ResourceError


# what nodes raise on purpose; anything else escaping a node is a defect (InternalError)
_EXPECTED = (NodeError, NumericalError, ResourceError)


@contextlib.contextmanager
def _named(nid: str, node) -> Iterator[None]:
    """Name the node in what it raises: a mismatch of its inputs or a conflict of its outputs
    becomes a NodeError; an unexpected exception an InternalError."""
    try:
        yield
    except InputMismatch as e:
        raise NodeError(nid, f"{e}: wire its inputs from the same particles") from None
    except OutputConflict as e:
        raise NodeError(nid, str(e)) from None
    except _EXPECTED:
        raise
    except Exception as e:
        if _out_of_memory(e):
            raise ResourceError(f"node '{nid}': out of memory ({type(e).__name__}: "
                                f"{str(e).strip()[:200]}); make the spacing coarser or lower "
                                "run.max_particles") from e
        raise InternalError(nid, type(node).type_name, e) from e


def _out_of_memory(e: BaseException) -> bool:
    oom = getattr(torch, "OutOfMemoryError", ())
    return isinstance(e, MemoryError) or (oom and isinstance(e, oom)) or (
        isinstance(e, RuntimeError) and "can't allocate memory" in str(e))


END_TOLERANCE_S = 1e-9   # [s] the run ends this close to its end time (the logs store whole ns)
PHASES = ("once", "step", "observe")

NodeHook = Callable[[str, Any, dict, str, dict], None]


@dataclass
class RunResult:
    steps: int
    time: float
    wall_s: float
    state: dict[str, Any]
    node_seconds: dict[str, float] = field(default_factory=dict)
    node_calls: dict[str, int] = field(default_factory=dict)


class Scheduler:
    def __init__(self, plan: Plan, ctx: Context, profile: bool = False,
                 on_step: Callable[[float, int, float], None] | None = None,
                 on_node: NodeHook | None = None, max_steps: int | None = None):
        self.plan, self.ctx, self.profile, self.on_step = plan, ctx, profile, on_step
        self.on_node = on_node
        self.max_steps = max_steps   # stop after this many steps, before the end time
        self.graph = plan.graph
        self.kept = [n for n in plan.once + plan.step]
        self.node_seconds: dict[str, float] = defaultdict(float)
        self.node_calls: dict[str, int] = defaultdict(int)
        self._nodes = [self.graph.nodes[n] for n in self.kept]

    # -- values ------------------------------------------------------------------------------
    def _lookup(self, ref: Ref, values: dict, state: dict) -> Any:
        if ref.node == STATE_NODE:
            return state[ref.port]
        try:
            return values[ref.node][ref.port]
        except KeyError:
            raise NodeError(ref.node, f"did not produce its output '{ref.port}'") from None

    def _call(self, nid: str, values: dict, state: dict) -> None:
        node = self.graph.nodes[nid]
        kwargs = {}
        for port, refs in self.graph.inputs[nid].items():
            kwargs[port] = ([self._lookup(r, values, state) for r in refs]
                            if isinstance(refs, list) else self._lookup(refs, values, state))
        if self.profile:
            synchronize(self.ctx.device)
            t0 = time.perf_counter()
        with _named(nid, node):
            out = node.run(self.ctx, **kwargs) or {}
        if self.profile:
            synchronize(self.ctx.device)
            self.node_seconds[nid] += time.perf_counter() - t0
        self.node_calls[nid] += 1
        values[nid] = out
        if self.on_node is not None:
            self.on_node(nid, node, out, self.ctx.phase, kwargs)

    def _clock(self, state: dict) -> float:
        name = self.graph.clock
        return float(getattr(state[name], "time", 0.0)) if name else 0.0

    # -- the loop ----------------------------------------------------------------------------
    def run(self) -> RunResult:
        ctx, g = self.ctx, self.graph
        t_start = time.perf_counter()
        for nid in self.kept:
            with _named(nid, g.nodes[nid]):
                g.nodes[nid].setup(ctx)
        values: dict[str, dict[str, Any]] = {}
        ctx.phase = "once"
        for nid in self.plan.once:
            self._call(nid, values, {})
        state = {name: None if init is None else self._lookup(init, values, {})
                 for name, (init, _) in g.state.items()}
        t = self._clock(state)
        # the end is reached within a nanosecond (the logs' time resolution): an end time a
        # fraction of a nanosecond past the last landing (a frame time k / fps against an
        # end read back from a log in whole nanoseconds) would otherwise force a sub-ns step,
        # which an incompressible solver's 1 / dt^2 pressure turns into a blow-up
        tol = max(1e-12 * max(1.0, ctx.end_time), END_TOLERANCE_S)
        if self.plan.step and not g.state:
            raise NodeError(self.plan.step[0], "runs every step but the graph declares no state")
        ctx.phase = "step"
        # what is alive now stays out of the garbage collector's passes (runtime.collector)
        with frozen_heap():
            state, t, steps = self._loop(state, values, t, tol)
        ctx.next_stop = math.inf
        ctx.phase = "observe"
        observe_values = dict(values)
        for nid in self.plan.observe:
            self._call(nid, observe_values, state)
        return RunResult(steps=steps, time=t, wall_s=time.perf_counter() - t_start, state=state,
                         node_seconds=dict(self.node_seconds), node_calls=dict(self.node_calls))

    def _loop(self, state: dict, values: dict, t: float,
              tol: float) -> tuple[dict, float, int]:
        """The step phase: every step node once a step until the clock reaches the end time
        (or ``max_steps``), the graph's state replaced after each; the last state, its time and
        the steps taken."""
        ctx, g, steps = self.ctx, self.graph, 0
        while self.plan.step and t < ctx.end_time - tol and \
                (self.max_steps is None or steps < self.max_steps):
            ctx.step = steps
            ctx.next_stop = min([ctx.end_time] + [n.next_event(t) for n in self._nodes])
            step_values = dict(values)
            for nid in self.plan.step:
                self._call(nid, step_values, state)
            state = {name: self._lookup(nxt, step_values, state)
                     for name, (_, nxt) in g.state.items()}
            t_new = self._clock(state)
            if not t_new > t:
                raise NodeError(g.clock or "?", f"the clock did not advance at step {steps} "
                                f"(t = {t:.6g} s)")
            steps += 1
            if self.on_step:
                self.on_step(t_new, steps, t_new - t)
            t = t_new
        return state, t, steps

    def finish(self) -> None:
        """Always called (also after an error): nodes flush what they hold."""
        for nid in self.kept:
            try:
                self.graph.nodes[nid].finish(self.ctx)
            except Exception:  # a failing finish must not hide the original error
                pass

