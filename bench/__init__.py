"""Benchmarks: quality against artist weights, speed and memory per stage."""
