"""Benchmarks: scripts that print tables (python bench/NAME.py)."""
