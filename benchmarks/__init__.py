"""Benchmarks: ``python -m benchmarks.<name> [--quick]`` prints a table, then one JSON line of figures."""
