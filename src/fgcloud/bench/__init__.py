"""Benchmarks behind `fgcloud benchmark`: real data, a peer in the same run, medians."""
