"""The run context handed to every node (implements ``nodes.io.RunContext``)."""
from __future__ import annotations

import gc
import hashlib
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import torch

from sphgraph.nodes.io import RunOutput
from sphgraph.runtime.sizes import DEFAULT_MAX_PARTICLES


@dataclass
class Context:
    device: torch.device
    seed: int
    output: RunOutput
    end_time: float
    next_stop: float = math.inf
    step: int = 0
    phase: str = "step"      # "once", "step" or "observe" (runtime.scheduler sets it)
    warnings: list[str] = field(default_factory=list)
    max_particles: int = DEFAULT_MAX_PARTICLES
    _generators: dict[str, torch.Generator] = field(default_factory=dict)
    _reserved: dict[str, int] = field(default_factory=lambda: {"fluid": 0, "wall": 0})
    _free: int | None = None

    def reserve(self, node_id: str, kind: str, count: int, param: str, spacing: float) -> None:
        """See ``nodes.io.RunContext.reserve``: the run's particles so far plus ``count``,
        against the cap and the memory that was free when the first node reserved."""
        from sphgraph.nodes.errors import NodeError
        from sphgraph.runtime.sizes import free_memory, over_budget
        if self._free is None:
            self._free = free_memory(self.device) or 0
        wanted = dict(self._reserved)
        wanted[kind] += int(count)
        why = over_budget(wanted["fluid"], wanted["wall"], self.device, self.max_particles,
                          free=self._free or None)
        if why is not None:
            what = "fluid particles" if kind == "fluid" else "wall samples"
            raise NodeError(node_id, f"{count:,} {what} at spacing {spacing:.4g} m: {why}", param)
        self._reserved = wanted

    def read_topic(self, path: str, topic: str):
        """See ``nodes.io.RunContext.read_topic``: recovers what a damaged file still holds."""
        messages, damage = self.read_topics(path, [topic])
        return messages[topic], damage

    def read_topics(self, path: str, topics):
        """See ``nodes.io.RunContext.read_topics``: one scan of the file for all of them."""
        messages, _, damage = self.read_log(path, topics, None)
        return messages, damage

    def read_log(self, path: str, topics, attachments: str | None, first_only=()):
        """See ``nodes.io.RunContext.read_log``."""
        from sphgraph.runtime.mcap_read import recover_messages
        from sphgraph.runtime.outdir import lock_holder
        topics = list(topics)
        rec = recover_messages(path, topics, attachments=attachments, first_only=first_only)
        messages: dict[str, list] = {t: [] for t in topics}
        collecting = gc.isenabled()
        gc.disable()    # decoded JSON holds no cycles: no collections while the log is read
        try:
            for topic, t, msg in rec:
                messages[topic].append((t, msg))
        finally:
            if collecting:
                gc.enable()
        if not rec.report.damaged:
            return messages, rec.attachments, None
        holder = lock_holder(Path(path))
        still = f"; it is still being written by another run ({holder})" if holder else ""
        return messages, rec.attachments, rec.report.describe() + still

    def warn(self, node_id: str, message: str) -> None:
        line = f"node '{node_id}': {message}"
        self.warnings.append(line)
        print(f"warning: {line}", file=sys.stderr)

    def generator(self, node_id: str) -> torch.Generator:
        """A CPU generator seeded from (run seed, node id): adding a node elsewhere in the graph
        does not change another node's random numbers. Draw on the CPU, then move: the same
        seed gives the same values on every device."""
        if node_id not in self._generators:
            digest = hashlib.sha256(f"{self.seed}:{node_id}".encode()).digest()
            g = torch.Generator(device="cpu")
            g.manual_seed(int.from_bytes(digest[:8], "little") & ((1 << 63) - 1))
            self._generators[node_id] = g
        return self._generators[node_id]
