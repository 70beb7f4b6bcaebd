"""SPH node types. Each module holds one stage family; each node cites the equation it
implements. Nodes log through the interfaces of ``nodes.io``; they know nothing of scheduling."""
