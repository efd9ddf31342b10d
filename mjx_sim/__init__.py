"""Simulation: scene, actions, rollout engines, depth camera and the interaction dataset."""
