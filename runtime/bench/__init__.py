"""``sphgraph bench``: accuracy, throughput, scaling and neighbour-search benchmarks."""
