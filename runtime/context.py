"""The run context handed to every node (implements ``nodes.io.RunContext``)."""
from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field

import torch

from nodes.io import RunOutput


@dataclass
class Context:
    device: torch.device
    seed: int
    output: RunOutput
    end_time: float
    next_stop: float = math.inf
    step: int = 0
    _generators: dict[str, torch.Generator] = field(default_factory=dict)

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
