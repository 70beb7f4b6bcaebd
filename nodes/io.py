"""The interfaces through which nodes write logs; ``runtime`` implements them.

A node never opens files itself: it asks the run context for a channel or a table::

    ch = ctx.output.channel("/particles", schema_name="foxglove.PointCloud",
                            schema=POINTCLOUD_SCHEMA)
    ch.write(t, message_dict)
    table = ctx.output.table("front.csv", ["time", "x_front"])
    table.append([t, x])

Without ``--out`` the runtime hands out outputs that discard everything.
"""
from __future__ import annotations

from typing import Any, Protocol, Sequence


class Channel(Protocol):
    def write(self, time: float, message: dict[str, Any]) -> None:
        """Log one JSON-serialisable message at simulated ``time`` [s]."""


class Table(Protocol):
    def append(self, row: Sequence[float]) -> None:
        """Append one row to a CSV table."""


class RunOutput(Protocol):
    def channel(self, topic: str, schema_name: str, schema: dict[str, Any]) -> Channel: ...

    def table(self, name: str, columns: Sequence[str]) -> Table: ...


class RunContext(Protocol):
    """What every node's ``setup``/``run``/``finish`` receives."""

    device: Any          # torch.device
    seed: int
    output: RunOutput
    next_stop: float     # the next time the stepper must land on exactly
    end_time: float

    def generator(self, node_id: str) -> Any:
        """A torch.Generator seeded from the run seed and the node id."""
