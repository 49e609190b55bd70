#!/usr/bin/env bash
# RAD fine-tuned from scratch against RAD fine-tuning the shipped VPCPM encoder (docs/results.md, "Fine-tuning"):
# cartpole-swingup, 20k environment steps, CPU scale (batch 128, hidden 256), SEEDS (default: 0). About 20 minutes
# per run on one CPU core; finished runs are skipped.
set -euo pipefail
export MUJOCO_GL=${MUJOCO_GL:-egl}
runs=${RUNS_DIR:-runs/finetune-cmp}
seeds=${SEEDS:-0}
common=(--task cartpole-swingup --algo rad --mode finetune --env-steps 20000 --render-profile fast --eval-freq 5000
        --eval-episodes 10 --batch-size 128 --hidden 256 --torch-threads 1 --quiet --overwrite)
pids=()
for seed in $seeds; do
  for enc in none models/cartpole-swingup; do
    label=$([ $enc = none ] && echo scratch || echo vpcpm)
    out=$runs/$label-s$seed
    if [ ! -f "$out/agent/config.json" ]; then
      sb3-vpcpm train "${common[@]}" --encoder $enc --label "RAD fine-tune $label" --seed "$seed" --out "$out" &
      pids+=($!)
    fi
  done
done
for pid in "${pids[@]}"; do wait "$pid"; done
for run in "$runs"/*/; do
  keep=results/runs/finetune/$(basename "$run")
  mkdir -p "$keep" && cp "$run/eval.csv" "$run/run.json" "$keep/"
done
sb3-vpcpm report results/runs/finetune/* --out results/finetune --at 10000 --at 20000
