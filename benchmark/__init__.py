"""Benchmark tooling: run grids of training runs, report on them, and time the scripts."""
