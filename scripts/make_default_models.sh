#!/usr/bin/env bash
# Reproduce the default artifacts shipped in curvvae/default_models/ (served by the model server
# on a fresh clone): the README's pipeline on the default synthetic set (12 subjects, seed 0),
# CurvVAE + beta-VAE (3000 batches, seed 0) and PCA, then copy the three artifact folders and store
# in each model.json, banana-authors' included, the latents whose start pose tilts the tines 30, 45 (and,
# for the CurvVAE, 60) deg off vertical (tilt_latents; what the robot demo executes).
#   --metadata-only          keep the shipped weights and only redo the latent search (seconds, no training)
#   --authors CHECKPOINT     also re-import banana-authors (the paper authors' CurvVAE, curvvae import
#                            authors) from CHECKPOINT, with the LICENSE.txt next to it; or set
#                            CURVVAE_AUTHORS_CHECKPOINT. Without it the shipped banana-authors is left as it is.
#   --authors-only           with --authors: only that import and its latent search (no training)
set -euo pipefail
cd "$(dirname "$0")/.."
out=runs/default-models
metadata_only=0 authors_only=0
authors="${CURVVAE_AUTHORS_CHECKPOINT:-}"
while [ $# -gt 0 ]; do
    case "$1" in
        --metadata-only) metadata_only=1 ;;
        --authors) authors="${2:?--authors needs the checkpoint path}"; shift ;;
        --authors-only) authors_only=1 ;;
        *) echo "error: unknown option $1" >&2; exit 2 ;;
    esac
    shift
done
if [ "$authors_only" = 1 ] && [ -z "$authors" ]; then
    echo "error: --authors-only needs --authors CHECKPOINT (or CURVVAE_AUTHORS_CHECKPOINT)" >&2
    exit 2
fi
# the start tilts stored with each model (what `curvvae demo --model M` executes): the paper's 30/45/60 deg
# where the model reaches them with the paper's criteria; 60 lies beyond what the synthetic beta-VAE and PCA
# and the authors' real-data model reach (docs/reproduction.md)
tilts_of() { case "$1" in curvvae) echo "30 45 60" ;; *) echo "30 45" ;; esac; }
search() {
    # exits non-zero (and stores nothing) if a tilt cannot be reached: then the script fails here
    # shellcheck disable=SC2046
    .venv/bin/curvvae latent-search "curvvae/default_models/$1" --tilt $(tilts_of "$1") --store
}
if [ -n "$authors" ]; then
    # checked before anything is written; the artifact is replaced whole (a fresh model.json)
    .venv/bin/curvvae import authors "$authors" -o curvvae/default_models/banana-authors
    search banana-authors
fi
if [ "$authors_only" = 0 ]; then
    if [ "$metadata_only" = 0 ]; then
        .venv/bin/curvvae pipeline --out "$out" --subjects 12 --data-seed 0 --seed 0 --batches 3000 --quiet
        for m in curvvae betavae pca; do
            rm -rf "curvvae/default_models/$m"
            mkdir -p curvvae/default_models
            cp -r "$out/models/$m" "curvvae/default_models/$m"
        done
    fi
    for m in curvvae betavae pca; do search "$m"; done
    [ -n "$authors" ] || search banana-authors
fi
echo "default models written to curvvae/default_models/"
