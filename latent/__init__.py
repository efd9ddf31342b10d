"""Latent stage: encoders, clustering, and region construction over simulated states.

cae: the object encoder, a convolutional autoencoder giving each distinct depth image its 8-D
  code (I_enc). checkpoint: orbax save/restore of pytrees with JSON metadata.
"""
