"""CurvVAE: learning from demonstration with a curvature-regularised VAE.

The library side of the project: demonstration data (reader, synthetic
generator, cleaning), the CurvVAE / beta-VAE / PCA model families, training,
evaluation and self-describing artifacts.
"""

__version__ = "0.1.0"
# what every `curvvae` command exits with on bad input, after printing `error: <what was wrong>`
EXIT_USAGE = 2
