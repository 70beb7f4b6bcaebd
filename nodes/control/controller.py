"""What every HR controller shares (standard, blended and guided matching): the preview's
keyframe file, its coverage of the run, and the check that the graph's match points are the
preview's (docs/control.md, "Keyframe files the run cannot use").

A controller sits after the integrator (``integrate.particles -> match.particles``; the
corrected particles are the next fluid state) and reads ``/keyframes`` from the MCAP file named
by ``keyframes``:

* keyframes that end before the HR run: an error (``coverage: error``) or, with
  ``coverage: release``, control stops after the last one, with a warning;
* a truncated or corrupt preview: used up to its last complete chunk, with a warning;
* match points that differ from the graph's: an error naming the node's ``points`` input.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Literal

from pydantic import Field

from sphgraph.graph import Node, NodeParams, Port
from sphgraph.nodes.control.keyframes import (AdvectedPoints, KeyframeTrack, points_track,
                                              track_from_messages)
from sphgraph.nodes.topics import KEYFRAME_TOPIC
from sphgraph.nodes.control.points import MATCH_POINTS, MatchPoints
from sphgraph.nodes.errors import NodeError
from sphgraph.nodes.types import PARTICLES


class KeyframeParams(NodeParams):
    keyframes: str = Field(..., min_length=1, description="the preview's run.mcap (its "
                           "/keyframes topic); relative paths are from the working directory")
    coverage: Literal["error", "release"] = Field(
        "error", description="keyframes ending before the run: error, or release control "
        "after the last keyframe (logged)")
    point_tolerance: float = Field(1e-6, ge=0, description="the graph's match points must equal "
                                   "the keyframes' within this [m]")


class KeyframeController(Node):
    inputs = {"particles": Port(PARTICLES, "the state after the SPH step"),
              "points": Port(MATCH_POINTS, "the graph's match points, checked against the "
                             "keyframes' (leave unconnected to take them from the file)",
                             optional=True)}
    outputs = {"particles": Port(PARTICLES, "with corrected velocities")}
    Params = KeyframeParams

    def read_topics(self, ctx, wanted, attachments: str | None = None, first_only=()):
        """For each ``(topic, parse, what)`` of ``wanted``: ``parse`` of the decoded messages of
        ``topic`` in the keyframe file and the release time after which control stops
        (coverage, damage: module docstring); a NodeError naming ``keyframes`` when the file
        cannot be read. The file is read once (the preview's log holds its particles too).
        With ``attachments`` (a name prefix) every ``parse`` also gets the file's attachments
        of that prefix, by name; the topics in ``first_only`` come with their messages after
        the first undecoded (``RunContext.read_log``)."""
        path = Path(self.params.keyframes)
        topics = [w[0] for w in wanted]
        try:
            messages, attached, damage = ctx.read_log(str(path), topics, attachments, first_only)
            tracks = [parse(messages[topic]) if attachments is None else
                      parse(messages[topic], attached) for topic, parse, _ in wanted]
        except ValueError as e:  # the reader's errors name the file already
            text = str(e) if str(e).startswith(str(path)) else f"{path}: {e}"
            raise NodeError(self.id, text, "keyframes") from None
        return [self._coverage(ctx, track, damage, what)
                for track, (_, _, what) in zip(tracks, wanted)]

    def _coverage(self, ctx, track, damage: str | None, what: str):
        """(track, release time): when control stops, from the track's end, the file's damage
        and ``coverage`` (module docstring)."""
        q = self.params
        path = Path(q.keyframes)
        start, end = float(track.times[0]), float(track.times[-1])
        count = len(track.times)
        tol = 1e-9 * max(1.0, abs(ctx.end_time))
        if damage is not None:
            ctx.warn(self.id, f"using the {count} {what} of a damaged preview, up to "
                     f"t = {end:.6g} s; control stops after it ({damage})")
            return track, end
        if end < ctx.end_time - tol:
            if q.coverage == "error":
                raise NodeError(self.id, f"{path}: {what} cover t = {start:.6g} .. "
                                f"{end:.6g} s but this run ends at {ctx.end_time:.6g} s; "
                                f"run the preview longer, use --until {end:.6g}, or set "
                                "coverage=release", "keyframes")
            ctx.warn(self.id, f"{what} end at t = {end:.6g} s, before the run "
                     f"({ctx.end_time:.6g} s): control is released after it (coverage=release)")
            return track, end
        return track, math.inf

    def read_keyframes(self, ctx, also=(), attachments: str | None = None,
                       points_only: bool = False) -> list:
        """Read the keyframes (``self.track``, ``self.release_after``) and, in the same pass
        over the file, the ``(topic, parse, what)`` of ``also``: their (track, release); with
        ``attachments``, each of those ``parse`` gets the attachments too (:meth:`read_topics`).
        ``points_only``: the keyframes' points and times alone (:func:`points_track`; read
        whole when the points move)."""
        self.track: KeyframeTrack
        make = points_track if points_only else track_from_messages
        keyframes = make if attachments is None else (lambda messages, _: make(messages))
        try:
            (self.track, self.release_after), *others = self.read_topics(
                ctx, [(KEYFRAME_TOPIC, keyframes, "keyframes"), *also], attachments,
                (KEYFRAME_TOPIC,) if points_only else ())
        except AdvectedPoints:
            return self.read_keyframes(ctx, also, attachments)
        self._checked = False
        return others

    # -- checks -------------------------------------------------------------------------------
    def _check_points(self, points: MatchPoints | None) -> None:
        self._checked = True
        if points is None:
            return
        tr, q = self.track, self.params
        where = f"{q.keyframes}: "
        if points.k != tr.k:
            raise NodeError(self.id, f"{where}the keyframes hold {tr.k} match points, the graph "
                            f"{points.k}: the preview was made with other match points", "points")
        if points.k == 0:
            return
        x0 = tr.x[0].to(points.x.device)
        dx = float((points.x.double() - x0).abs().max())
        dr = float((points.radius.cpu() - tr.radius).abs().max())
        dw = float((points.weight.cpu() - tr.weight).abs().max())
        if dx > q.point_tolerance or dr > q.point_tolerance or dw > 1e-6:
            raise NodeError(self.id, f"{where}the graph's match points differ from the "
                            f"keyframes' (position by {dx:.3g} m, radius by {dr:.3g} m, weight by "
                            f"{dw:.3g}): a keyframe file of another scene or placement?", "points")

    def controls(self, t: float) -> bool:
        return self.track.k > 0 and t <= self.release_after + self.track.tol(t)
