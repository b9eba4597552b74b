#!/usr/bin/env bash
# The demo model's long training run, paused and resumed as often as it needs: its whole state
# (data, latent cache, weights, optimizer, generator states; the data order follows from the seed
# and the samples seen) lives in STATE, outside git. The first call records the data and starts the
# run; every later call resumes it exactly. It runs at low priority (NICE, default 10), checkpoints every 12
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
# At nice 19 any other job starves it (CFS weight 15 against 1024 at nice 0, 110 at nice 10).
nice=${NICE:-10}
record=(--episodes 800 --families training --image-size 64 --max-attempts 5 --supersample 2 --quiet)
if [ ! -f "$state/data/dataset.json" ]; then
    nice -n "$nice" hydra-sim record --out "$state/data" --seed 1000 "${record[@]}"
fi
# Recipe "perturbed" (a line in STATE/recipe): as many demonstrations again, on other scenes, with
# DART-style bursts the expert recovers from, so the data shows close approaches to obstacles and
# turning away from them (windows whose future holds a burst are dropped by the loader).
data=("$state/data")
if grep -qx perturbed "$state/recipe" 2>/dev/null; then
    if [ ! -f "$state/perturbed/dataset.json" ]; then
        nice -n "$nice" hydra-sim record --out "$state/perturbed" --seed 3000 --perturb-rate 0.1 --workers 2 \
            "${record[@]}"
    fi
    data+=("$state/perturbed")
fi
# Objective weights (lines KEY=VALUE in STATE/recipe, e.g. image_flow_weight=0.1): the recipe of a run
# warm-started with INIT (hydra-train --init ... --set KEY=VALUE); a resumed run keeps its checkpoint's.
objective=()
if [ -f "$state/recipe" ]; then
    while read -r line; do
        case "$line" in *=*) objective+=("$line") ;; esac
    done < "$state/recipe"
fi
common=(--data "${data[@]}" --out "$state/run.safetensors" --minutes "$minutes" --latent-cache "$state/latents"
        --checkpoint-minutes 12 --no-progress)
# The VAE first, on its own (bf16 where the CPU has AMX: 2.5x a step), so the run starts from a file.
if [ ! -f "$state/vae.safetensors" ] && [ ! -f "$state/run.safetensors" ] && [ -z "${INIT:-}" ]; then
    nice -n "$nice" hydra-train --preset small-p4 --data "$state/data" --out "$state/vae.safetensors" --steps 0 \
        --vae-steps 2500 --seed 0 --no-progress
fi
if [ -f "$state/run.safetensors" ]; then
    exec nice -n "$nice" hydra-train --resume "$state/run.safetensors" "${common[@]}"
elif [ -n "${INIT:-}" ]; then
    # SCHEDULE_EPOCHS: a warm start's curriculum restarts; a short schedule takes it to its end state
    # quickly (the run's checkpoint keeps the value for every resume).
    exec nice -n "$nice" hydra-train --init "$INIT" ${objective[@]:+--set "${objective[@]}"} \
        --schedule-epochs "${SCHEDULE_EPOCHS:-30}" --seed 0 "${common[@]}"
else
    exec nice -n "$nice" hydra-train --preset small-p4 --vae "$state/vae.safetensors" --schedule-epochs 30 --seed 0 \
        "${common[@]}"
fi
