#!/usr/bin/env bash
# A milestone of the demo's training run (benchmarks/results/demo_training.md): a copy of the
# run's checkpoint, its health report on the run's validation trajectories and a quick closed loop
# on held-out scene seeds, all under ../shared/tools/quiet (the run paused meanwhile).
#
#   scripts/demo_milestone.sh STATE [CHECKPOINT]     # default: STATE/run.safetensors
#
# Writes STATE/milestones/step_N/{checkpoint.safetensors,health.json,health.txt,eval/}; add the
# row to demo_training.md by hand (the last validation line of STATE/train.log has the losses).
set -euo pipefail
state=${1:?usage: scripts/demo_milestone.sh STATE [CHECKPOINT]}
root=$(cd "$(dirname "$0")/.." && pwd)
quiet="$root/../shared/tools/quiet"
ckpt=${2:-$state/run.safetensors}
step=$(python -c "import sys; from hydra_server.model.checkpoint import read_checkpoint_metadata as r; print(r(sys.argv[1]).get('steps', 0))" "$ckpt")
out="$state/milestones/step_$step"
mkdir -p "$out"
cp "$ckpt" "$out/checkpoint.safetensors"  # the run goes on writing its own file
"$quiet" hydra-model-info --health "$out/checkpoint.safetensors" --data "$state/data" --split val --json > "$out/health.json"
python -c "import json, sys; from hydra_server.diagnostics.cli import _health_table as t; d = json.load(open(sys.argv[1])); print(t(d, d['release_gate_failures']))" "$out/health.json" > "$out/health.txt"
"$quiet" python "$root/benchmarks/eval_table.py" --checkpoint "$out/checkpoint.safetensors" --trials 10 --seed 500 \
    --max-time 60 --charge-latency 0.9 --executor actions --rows dlp:unobstructed dlp:obstructed dlp:corner \
    --out "$out/eval"
echo "milestone step $step: $out"
