#!/usr/bin/env bash
# The demo model's long training run, paused and resumed as often as it needs: its whole state
# (data, latent cache, weights, optimizer, generator states; the data order follows from the seed
# and the samples seen) lives in STATE, outside git. The first call records the data and starts the
# run; every later call resumes it exactly. It runs at the lowest priority, checkpoints every 12
# minutes, and `../shared/tools/quiet CMD` pauses it while CMD is timed or evaluated.
#
#   scripts/demo_training.sh STATE [MINUTES] >> STATE/train.log 2>&1 &
#
# If STATE is lost: record again (the same command, deterministic) and start from the last
# milestone committed under benchmarks/results/ with INIT=FILE (fresh optimizer), or INIT=demo.
set -euo pipefail
state=${1:?usage: scripts/demo_training.sh STATE [MINUTES]}
minutes=${2:-600}
mkdir -p "$state"
if [ ! -f "$state/data/dataset.json" ]; then
    nice -n 19 hydra-sim record --out "$state/data" --episodes 800 --seed 1000 --families training \
        --image-size 64 --max-attempts 5 --supersample 2 --quiet
fi
common=(--data "$state/data" --out "$state/run.safetensors" --minutes "$minutes" --latent-cache "$state/latents"
        --checkpoint-minutes 12 --no-progress)
# The VAE first, on its own (bf16 where the CPU has AMX: 2.5x a step), so the run starts from a file.
if [ ! -f "$state/vae.safetensors" ] && [ ! -f "$state/run.safetensors" ] && [ -z "${INIT:-}" ]; then
    nice -n 19 hydra-train --preset small-p4 --data "$state/data" --out "$state/vae.safetensors" --steps 0 \
        --vae-steps 2500 --seed 0 --no-progress
fi
if [ -f "$state/run.safetensors" ]; then
    exec nice -n 19 hydra-train --resume "$state/run.safetensors" "${common[@]}"
elif [ -n "${INIT:-}" ]; then
    exec nice -n 19 hydra-train --init "$INIT" --schedule-epochs 30 --seed 0 "${common[@]}"
else
    exec nice -n 19 hydra-train --preset small-p4 --vae "$state/vae.safetensors" --schedule-epochs 30 --seed 0 \
        "${common[@]}"
fi
