#!/usr/bin/env bash
# The frozen fast path against the uncached frozen path, as learning runs (docs/results.md, "Feature cache: same
# learning"). RAD, frozen shipped encoder, cartpole-swingup, 20k environment steps, 3 seeds, CPU scale
# (batch 128, hidden 256): uncached (the encoder runs on every sampled batch), cached (fp32 heads) and
# cached with bf16 heads. About 50 minutes on one CPU core; finished runs are skipped.
set -euo pipefail
export MUJOCO_GL=${MUJOCO_GL:-egl}
runs=${RUNS_DIR:-runs/cache-cmp}
common=(--task cartpole-swingup --algo rad --encoder models/cartpole-swingup --mode frozen --env-steps 20000
        --render-profile fast --eval-freq 5000 --eval-episodes 10 --batch-size 128 --hidden 256 --torch-threads 1
        --quiet --overwrite)
for arm in cached cached-bf16 uncached; do
  case $arm in
    cached)      extra=(--label "cached") ;;
    cached-bf16) extra=(--head-precision bf16 --label "cached, bf16 heads") ;;
    uncached)    extra=(--no-cache --label "uncached") ;;
  esac
  for seed in 0 1 2; do
    out=$runs/$arm-s$seed
    [ -f "$out/agent/config.json" ] || sb3-vpcpm train "${common[@]}" "${extra[@]}" --seed "$seed" --out "$out"
  done
done
# Keep the eval CSVs and run metadata (not the models) in results/, and report from there.
for run in "$runs"/*/; do
  keep=results/runs/feature-cache/$(basename "$run")
  mkdir -p "$keep" && cp "$run/eval.csv" "$run/run.json" "$keep/"
done
sb3-vpcpm report results/runs/feature-cache/* --out results/feature-cache --at 5000 --at 10000 --at 15000 --at 20000
