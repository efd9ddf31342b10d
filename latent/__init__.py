"""Latent stage: encoders, clustering, and region construction over simulated states."""
