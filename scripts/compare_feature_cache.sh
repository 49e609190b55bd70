#!/usr/bin/env bash
# The frozen fast path against the uncached frozen path, as learning runs (docs/results.md, "Feature cache: same
# learning"). ALGO=rad (default: the shipped encoder) or ALGO=drq (the DrQ-matched one), frozen, cartpole-swingup,
# 20k environment steps, SEEDS (default 0 1 2), CPU scale (batch 128, hidden 256): uncached (the encoder runs on
# every sampled batch), cached (fp32 heads) and, for RAD, cached with bf16 heads. Finished runs are skipped; run two
# of these at once with different SEEDS to use two cores.
set -euo pipefail
export MUJOCO_GL=${MUJOCO_GL:-egl}
algo=${ALGO:-rad}
case $algo in
  rad) encoder=models/cartpole-swingup; keep=results/runs/feature-cache; arms=${ARMS:-cached cached-bf16 uncached} ;;
  drq) encoder=models/cartpole-swingup-drq; keep=results/runs/feature-cache-drq; arms=${ARMS:-cached uncached} ;;
  *) echo "ALGO must be rad or drq, got $algo" >&2; exit 2 ;;
esac
runs=${RUNS_DIR:-runs/cache-cmp}/$algo
common=(--task cartpole-swingup --algo "$algo" --encoder "$encoder" --mode frozen --env-steps 20000
        --render-profile fast --eval-freq 5000 --eval-episodes 10 --batch-size 128 --hidden 256 --torch-threads 1
        --overwrite)
for arm in $arms; do
  case $arm in
    cached)      extra=(--label "cached") ;;
    cached-bf16) extra=(--head-precision bf16 --label "cached, bf16 heads") ;;
    uncached)    extra=(--no-cache --label "uncached") ;;
  esac
  for seed in ${SEEDS:-0 1 2}; do
    out=$runs/$arm-s$seed
    [ -f "$out/agent/config.json" ] || sb3-vpcpm train "${common[@]}" "${extra[@]}" --seed "$seed" --out "$out"
    # Keep the eval CSVs and run metadata (not the agents) in results/.
    mkdir -p "$keep/$arm-s$seed" && cp "$out/eval.csv" "$out/run.json" "$keep/$arm-s$seed/"
  done
done
sb3-vpcpm report "$keep"/* --out "${keep/runs\//}" --at 5000 --at 10000 --at 15000 --at 20000
