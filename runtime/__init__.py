"""sphgraph runtime: runs graphs, writes and reads run outputs."""
