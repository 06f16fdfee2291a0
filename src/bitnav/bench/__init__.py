"""Benchmarks: every figure is a ratio against the obvious alternative, measured in one run."""
