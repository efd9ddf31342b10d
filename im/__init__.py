"""Intrinsic-motivation stage: forward models, learning progress, and the exploration scan."""
