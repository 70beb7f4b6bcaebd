"""``sphgraph compare LR.mcap HR.mcap``: how far a high-resolution run is from its preview."""
from __future__ import annotations


def add_parser(sub) -> None:
    p = sub.add_parser("compare", help="distance of HR runs from their LR preview")
    p.set_defaults(func=lambda args: (print("not yet"), 0)[1])
