"""Benchmarks, by name. The tabletop is the embedded default."""
