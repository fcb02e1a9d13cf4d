"""Benchmarks run by ``imr bench``; they print figures and are recorded in docs/benchmarks.md."""
