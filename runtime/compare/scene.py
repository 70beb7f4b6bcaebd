"""What ``sphgraph compare`` reads from a run's stored graph, through the graph model: the
stored JSON is parsed as a graph file (``graph.loader``), its nodes are made typed node
instances by the registry (``graph.validate.instantiate``: every parameter range-checked, with
its type's default when the file leaves it out), and the nodes are found by their class (the
tank, the emitters, the spacing parameter, the recorder), not by type names. A stored graph
that cannot be read, or a node whose type or parameters are not valid here, tells nothing:
the readers then fall back (the spacing from the particles, the domain from their extent)."""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np
import torch

from sphgraph.graph.errors import GraphError
from sphgraph.graph.loader import graph_from_dict
from sphgraph.graph.node import Node
from sphgraph.graph.validate import instantiate
from sphgraph.nodes.boundary import BoxObstacle, BoxTank
from sphgraph.nodes.control.recorder import KeyframeRecorder
from sphgraph.nodes.emitters import EmitterParams, pitch_cell
from sphgraph.nodes.params import Resolution
from sphgraph.runtime.compare.reading import Frame
from sphgraph.runtime.errors import CommandError


@functools.lru_cache(maxsize=1)
def _registry():
    from sphgraph.runtime.session import default_registry
    return default_registry()


@dataclass
class StoredScene:
    nodes: dict[str, Node]     # the valid nodes, by id, in file order
    feeds: dict[str, str]      # 'node.port' input -> the 'node.port' an edge feeds it from

    @classmethod
    def read(cls, graph: Mapping[str, Any] | None) -> "StoredScene":
        if not isinstance(graph, Mapping):
            return cls({}, {})
        try:
            spec = graph_from_dict(dict(graph), "stored graph")
        except GraphError:
            return cls({}, {})
        nodes, _, _ = instantiate(spec, _registry())
        return cls(nodes, {e.to: e.from_ for e in spec.edges})

    def of_class(self, kind: type) -> list[Node]:
        return [n for n in self.nodes.values() if isinstance(n, kind)]

    def emitters(self) -> list[tuple[Node, float]] | None:
        """Each emitter with its spacing: its ``spacing`` parameter, or what the
        ``param.resolution`` node wired to its ``spacing`` input gives; None when a spacing
        cannot be told (the input fed by another kind of node)."""
        found = []
        for nid, n in self.nodes.items():
            if not isinstance(n.params, EmitterParams):
                continue
            src = self.feeds.get(f"{nid}.spacing")
            if src is None:
                value = n.params.spacing
            else:
                source = self.nodes.get(src.partition(".")[0])
                if not isinstance(source, Resolution):
                    return None
                value = source.run(None)[src.partition(".")[2]]   # a pure function of params
            found.append((n, float(value)))
        return found

    def spacing(self) -> float | None:
        """The emitters' spacing (the smallest when several); None when it cannot be told (no
        emitter, or a spacing input fed by another kind of node)."""
        found = self.emitters()
        return min(s for _, s in found) if found else None

    def particle_volume(self) -> float | None:
        """The volume of fluid a particle stands for: what the emitters fill (per emitter its
        count times its lattice cell, :func:`nodes.emitters.pitch_cell` cubed: s^3 on a cubic
        lattice, the box over its cells for an exactly filled box) over their particle count;
        None when it cannot be told."""
        found = self.emitters()
        if not found:
            return None
        cells = [pitch_cell(s, node.pitch(s)) for node, s in found]
        if all(c is None for c in cells):
            return min(s for _, s in found) ** 3
        try:
            counts = [type(node).count(node.params, s) for node, s in found]
        except Exception:       # noqa: BLE001 (e.g. a mesh file not found here): cannot tell
            return None
        total = sum(n * (s if c is None else c) ** 3
                    for n, c, (_, s) in zip(counts, cells, found))
        return total / sum(counts) if sum(counts) else None

    def tank(self) -> tuple[list[float], list[float]] | None:
        """(lo, hi) of the first box tank."""
        tanks = self.of_class(BoxTank)
        if not tanks:
            return None
        q = tanks[0].params
        return [float(a) for a in q.lo], [float(b) for b in q.hi]

    def obstacles(self) -> list[tuple[list[float], list[float]]]:
        """(lo, hi) of every box obstacle."""
        return [([float(a) for a in n.params.lo], [float(b) for b in n.params.hi])
                for n in self.of_class(BoxObstacle)]

    def recorder_thresholds(self) -> tuple[float | None, float | None]:
        """The recorder's sparsity thresholds (c1, c2 of eq 13), None without a recorder."""
        recorders = self.of_class(KeyframeRecorder)
        return (recorders[0].params.c1, recorders[0].params.c2) if recorders else (None, None)


def graph_spacing(graph: Mapping[str, Any] | None) -> float | None:
    """The particle spacing of a stored graph (:meth:`StoredScene.spacing`)."""
    return StoredScene.read(graph).spacing()


def tank_box(graph: Mapping[str, Any] | None) -> tuple[list[float], list[float]] | None:
    """(lo, hi) of the stored graph's box tank, or None."""
    return StoredScene.read(graph).tank()


def recorder_thresholds(graph: Mapping[str, Any] | None) -> tuple[float | None, float | None]:
    """(c1, c2) of the stored graph's keyframe recorder, (None, None) without one."""
    return StoredScene.read(graph).recorder_thresholds()


def nearest_spacing(x: np.ndarray, sample: int = 2000) -> float | None:
    """Median nearest-neighbour distance of (up to ``sample``) particles of ``x``."""
    n = len(x)
    if n < 2:
        return None
    xt = torch.from_numpy(np.asarray(x, dtype=np.float64))
    gen = torch.Generator().manual_seed(0)
    q = xt[torch.randperm(n, generator=gen)[:sample]]
    best = []
    for chunk in q.split(256):
        d = torch.cdist(chunk, xt)
        d[d <= 1e-12] = math.inf
        best.append(d.min(1).values)
    b = torch.cat(best)
    b = b[torch.isfinite(b)]
    return float(b.median()) if len(b) else None


def run_particle_volume(log, spacing: float) -> float:
    """The volume a particle of a run stands for (:meth:`StoredScene.particle_volume`), the
    spacing cubed when the stored graph cannot tell."""
    v = StoredScene.read(log.graph).particle_volume()
    return v if v is not None and v > 0 else spacing ** 3


def run_spacing(log, first: Frame | None) -> tuple[float, str]:
    """(spacing [m], "graph" | "nearest-neighbour") of a run."""
    s = graph_spacing(log.graph)
    if s is not None:
        return s, "graph"
    s = nearest_spacing(first.x) if first is not None else None
    if s is None or not s > 0:
        raise CommandError(f"{log.path}: cannot tell the particle spacing (no emitter in the "
                           "stored graph, fewer than two particles)")
    return s, "nearest-neighbour"

