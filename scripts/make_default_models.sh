#!/usr/bin/env bash
# Reproduce the default artifacts shipped in curvvae/default_models/ (served by the model server
# on a fresh clone): the README's pipeline on the default synthetic set (12 subjects, seed 0),
# CurvVAE + beta-VAE (3000 batches, seed 0) and PCA, then copy the three artifact folders and store
# in each model.json the latents whose start pose tilts the prongs 30, 45 and 60 deg off vertical
# (tilt_latents; what the robot demo executes).
#   --metadata-only: keep the shipped weights and only redo the latent search (seconds, no training)
set -euo pipefail
cd "$(dirname "$0")/.."
out=runs/default-models
if [ "${1:-}" != "--metadata-only" ]; then
    .venv/bin/curvvae pipeline --out "$out" --subjects 12 --data-seed 0 --seed 0 --batches 3000 --quiet
    for m in curvvae betavae pca; do
        rm -rf "curvvae/default_models/$m"
        mkdir -p curvvae/default_models
        cp -r "$out/models/$m" "curvvae/default_models/$m"
    done
fi
for m in curvvae betavae pca; do
    # exits non-zero (and stores nothing) if a tilt cannot be reached: then the script fails here
    .venv/bin/curvvae latent-search "curvvae/default_models/$m" --tilt 30 45 60 --store
done
echo "default models written to curvvae/default_models/"
