"""Experiments stage: configs, sweeps, statistics, and figures."""
