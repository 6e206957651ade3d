#!/usr/bin/env bash
# hilt's convolutional policy network beside PyTorch's on the same network, batch and thread
# count (one thread), back to back and twice, so that both see the same load; prints both lines
# and hilt/PyTorch, per second and per CPU-second. Needs a release build and `pip install torch`.
#
#     bash benches/conv_vs_torch.sh            # batch 32, the maze's [3, 17, 17] images
#     BATCH=128 bash benches/conv_vs_torch.sh
set -euo pipefail
cd "$(dirname "$0")/.."
hilt=${HILT:-target/release/hilt}
batch=${BATCH:-32}
samples=${SAMPLES:-6400}
rate() { sed -E 's/.*: ([0-9.]+) samples\/s.*/\1/'; }
cpu() { sed -E 's/.* ([0-9.]+) per CPU-second.*/\1/'; }
for round in 1 2; do
    h=$(RAYON_NUM_THREADS=1 "$hilt" bench train --env maze --conv-only \
        --conv-batch "$batch" --conv-samples "$samples" | grep 'samples/s')
    t=$(python3 benches/conv_torch.py --image 3,17,17 --actions 4 \
        --batch "$batch" --samples "$samples" --threads 1)
    echo "$h"
    echo "$t"
    awk -v r="$round" -v a="$(echo "$h" | rate)" -v b="$(echo "$t" | rate)" \
        -v c="$(echo "$h" | cpu)" -v d="$(echo "$t" | cpu)" \
        'BEGIN { printf "round %d: hilt/pytorch = %.2f× per second, %.2f× per CPU-second\n", r, a / b, c / d }'
done
