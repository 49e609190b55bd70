#!/usr/bin/env bash
# Reproduce the CPU-scale results of docs/results.md (results/): one dataset, four objectives, six RL runs.
# About 4 hours on a 2-core CPU. Every step resumes or skips what exists.
set -euo pipefail
export MUJOCO_GL=${MUJOCO_GL:-egl}
data=data/cartpole-swingup
[ -f $data/manifest.json ] || sb3-vpcpm collect --task cartpole-swingup --transitions 25000 --image-size 100 \
  --render-profile fast --seed 0 --out $data
# The RL runs below use the shipped models/cartpole-swingup. docs/results.md's RL figures were measured on the one
# shipped before 2026-12-20 (2500 iterations at batch 128, weights sha256 be45bf8f...), which
# `git checkout 32337b1^ -- models/cartpole-swingup` restores; the one shipped now is the 10000-iteration rebuild.
[ -f models/cartpole-swingup/config.json ] || scripts/build_models.sh cartpole-swingup
# Equal-budget comparison of objectives: 1000 iterations at batch 128 each, probed against a random encoder.
for obj in vpcpm atc curl ae; do
  out=runs/pretrain/cmp1000-$obj
  [ -f $out/config.json ] || sb3-vpcpm pretrain --data $data --objective $obj --out $out --iterations 1000 \
    --batch-size 128 --checkpoint-every 500 --no-progress
  sb3-vpcpm probe --encoder $out --data $data --write-card --json results/pretraining/$obj-1000.probe.json
done
# RAD with the frozen VPCPM encoder vs a frozen random encoder, 100k env steps, 3 seeds (CPU scale: batch 128,
# hidden 256; everything else as in the paper's Table 1).
for seed in 0 1 2; do
  for enc in models/cartpole-swingup none; do
    label=$([ $enc = none ] && echo random || echo vpcpm)
    out=runs/rad-frozen-$label-s$seed
    [ -f $out/agent/config.json ] || sb3-vpcpm train --task cartpole-swingup --algo rad --encoder $enc --mode frozen \
      --env-steps 100000 --render-profile fast --eval-freq 10000 --eval-episodes 10 --batch-size 128 --hidden 256 \
      --seed $seed --torch-threads 1 --label "RAD frozen $label" --out $out --quiet --overwrite
  done
done
sb3-vpcpm report runs/rad-frozen-* --out results/cartpole-swingup-rad-frozen --at 20000 --at 50000 --at 100000
# The frozen fast path against the uncached frozen path (20k env steps, 3 seeds per arm).
scripts/compare_feature_cache.sh
