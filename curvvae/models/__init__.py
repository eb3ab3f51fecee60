"""The model families' networks: the VAEs (vae.py, fused.py) and the PCA baseline (pca.py)."""

LATENT_DIM = 3  # every family's latent dimension unless told otherwise: the paper's
