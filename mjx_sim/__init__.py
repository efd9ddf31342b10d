"""Simulation: scene, actions, rollout engines, depth camera and the interaction dataset."""

from mjx_sim import xla_flags as _xla_flags  # noqa: F401  (must run before jax is imported)
