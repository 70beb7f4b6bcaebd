"""The interfaces through which nodes write logs; ``runtime`` implements them.

A node never opens files itself: it asks the run context for a channel or a table::

    ch = ctx.output.channel("/particles", schema_name="foxglove.PointCloud",
                            schema=POINTCLOUD_SCHEMA)
    ch.write(t, message_dict)
    table = ctx.output.table("front.csv", ["time", "x_front"])
    table.append([t, x])

Without ``--out`` the runtime hands out outputs that discard everything. Nodes that read a
previous run's log (the matcher reads the preview's keyframes) call ``ctx.read_topic`` (or
``ctx.read_topics``, several topics in one pass).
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

    def attachment(self, name: str, data: bytes, time: float, media_type: str) -> None:
        """Embed binary ``data`` (an MCAP attachment) under ``name`` at simulated ``time``: for
        bulk values a JSON message refers to by name (the guide's frames)."""


class RunContext(Protocol):
    """What every node's ``setup``/``run``/``finish`` receives."""

    device: Any          # torch.device
    seed: int
    output: RunOutput
    next_stop: float     # the next time the stepper must land on exactly
    end_time: float
    step: int            # index of the step being computed, from 0
    phase: str           # "once" (before the first step), "step", or "observe" (after the
                         # last step: sinks see the final state; outputs are carried nowhere)

    def generator(self, node_id: str) -> Any:
        """A torch.Generator seeded from the run seed and the node id."""

    def read_topic(self, path: str, topic: str) -> tuple[list[tuple[float, Any]], str | None]:
        """The decoded JSON messages ``(log time [s], message)`` of ``topic`` in the MCAP file
        at ``path``, up to its last complete chunk, and a one-line note saying what was
        recovered when the file is damaged (None when it is complete). Raises ValueError with a
        one-line message when the file is missing or not MCAP."""

    def read_topics(self, path: str, topics: Sequence[str]
                    ) -> tuple[dict[str, list[tuple[float, Any]]], str | None]:
        """:meth:`read_topic` for several topics in one pass over the file: their messages by
        topic (an empty list for a topic the file lacks) and the damage note."""

    def read_log(self, path: str, topics: Sequence[str], attachments: str | None,
                 first_only: Sequence[str] = ()
                 ) -> tuple[dict[str, list[tuple[float, Any]]], dict[str, bytes], str | None]:
        """:meth:`read_topics` and, in the same pass, the data of every whole attachment whose
        name starts with ``attachments`` (None: none), by name. The messages of the topics in
        ``first_only`` after their first are not decoded: None, with their log times."""

    def reserve(self, node_id: str, kind: str, count: int, param: str, spacing: float) -> None:
        """Called before a node creates ``count`` particles (``kind`` "fluid") or wall samples
        ("wall"): raises NodeError naming ``param`` when the run's particles would pass its
        ``run.max_particles`` or not fit in the device's free memory."""

    def warn(self, node_id: str, message: str) -> None:
        """Tell the user something they should know (printed on stderr and kept in
        ``ctx.warnings``): a documented choice the node made, e.g. using a truncated preview."""
