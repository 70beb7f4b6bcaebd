"""Pure graph machinery: file models, node base, registry, validation and execution plans.

Nothing here knows about SPH. ``nodes`` builds on this package; ``runtime`` runs what it plans.
"""
from graph.errors import GraphError, Problem
from graph.model import EdgeSpec, GraphFile, NodeSpec, StateSpec
from graph.node import Node, NodeParams, Port
from graph.registry import Registry

__all__ = [
    "EdgeSpec", "GraphError", "GraphFile", "Node", "NodeParams", "NodeSpec", "Port",
    "Problem", "Registry", "StateSpec",
]
