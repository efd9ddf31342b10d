"""Benchmarks: suites of timing scripts run by `python -m benchmarks` (see __main__)."""
