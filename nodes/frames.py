"""Output frames at a fixed rate: the times a sink wants the stepper to land on."""
from __future__ import annotations

import math

from pydantic import Field

from sphgraph.graph import NodeParams


class LandingParams(NodeParams):
    """The ``land`` switch of a node that samples at a rate (the probes, the keyframe
    recorder): whether the run takes extra steps to sample at exactly k / rate."""

    land: bool = Field(True, description="land a step on every sample time (false: sample at "
                       "the first step at or after each time, with that step's time: the run "
                       "takes no extra steps for this node; what a preview wants)")


class FrameClock:
    """Frames at t_k = k / rate. ``due(t)`` is true once per frame when the state's time is
    that frame's time; ``next_event(t)`` is the next frame time after t. With ``land`` false
    the clock asks for no landing (``next_event`` is infinite) and ``due(t)`` is true at the
    first time at or after each frame time (a step that passes several takes one frame)."""

    def __init__(self, rate: float, land: bool = True):
        self.rate = rate
        self.land = land
        self.next_index = 0

    def time_of(self, k: int) -> float:
        return k / self.rate

    def _tol(self, t: float) -> float:
        return 1e-9 * max(1.0, abs(t))

    def due(self, t: float) -> bool:
        tk = self.time_of(self.next_index)
        if t + self._tol(t) < tk:
            return False
        # the stepper lands on next_event, so t is tk; a late t skips the frames it passed
        self.next_index = math.floor(t * self.rate + 1e-6) + 1
        return True

    def next_event(self, t: float) -> float:
        if not self.land:
            return math.inf
        k = max(self.next_index, math.floor(t * self.rate + 1e-6) + 1)
        return self.time_of(k)


class FramedSink:
    """Mixed into a sink node that writes at a frame rate: its ``setup`` sets ``self.clock``
    (a :class:`FrameClock`), its ``run`` writes when ``self.clock.due(t)``, and the scheduler
    lands a step on every frame time (``next_event``) unless the clock's ``land`` is false."""

    clock: FrameClock

    def next_event(self, t: float) -> float:
        return self.clock.next_event(t)
