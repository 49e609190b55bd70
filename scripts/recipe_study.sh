#!/usr/bin/env bash
# The pretraining recipe study (docs/results.md, "Pretraining recipe"): vpcpm on one dataset at batch 128, 256 and
# 512 for the same number of samples (ITERATIONS x 128; default 2500, the shipped encoders' budget), seed 0, one
# torch thread per run, two runs at a time; each encoder is probed, and the table gives probe R^2, wall time and
# R^2 per CPU-hour. Finished arms are skipped; an interrupted one resumes. JOBS=1 runs the arms one after another;
# ARMS="512" runs only those (one after another), and the table lists the arms finished so far.
#   DATA=data/cartpole-swingup scripts/recipe_study.sh
set -euo pipefail
export MUJOCO_GL=${MUJOCO_GL:-egl} OMP_NUM_THREADS=1
data=${DATA:-data/cartpole-swingup}
out=${OUT:-runs/recipe}
iterations=${ITERATIONS:-2500}
mkdir -p "$out"

arm() {  # batch size -> runs/recipe/vpcpm-b<B>: pretrain (timed), then the probe
  local batch=$1 n=$((iterations * 128 / $1)) enc=$out/vpcpm-b$1
  [ -f "$enc.probe.json" ] && return 0
  local resume=(); [ -f "$enc.train/checkpoint.json" ] && resume=(--resume)
  local start; start=$(date +%s)
  sb3-vpcpm pretrain --data "$data" --objective vpcpm --out "$enc" --iterations "$n" --batch-size "$batch" \
      --seed 0 --no-progress --overwrite "${resume[@]}"
  echo "$(( $(date +%s) - start ))" > "$enc.wall_s"
  sb3-vpcpm probe --encoder "$enc" --data "$data" --json "$enc.probe.json"
}

arms=${ARMS:-128 256 512}
if [ "${JOBS:-2}" = 1 ] || [ "$arms" != "128 256 512" ]; then for b in $arms; do arm "$b"; done
else arm 128 & arm 256 & wait; arm 512; fi
python - "$out" <<'PY'
import json, pathlib, sys
out = pathlib.Path(sys.argv[1])
print("| batch | iterations | probe R^2 (mean) | random | pretraining wall time | R^2 per CPU-hour |")
print("|---|---|---|---|---|---|")
for batch in (128, 256, 512):
    if not (out / f"vpcpm-b{batch}.probe.json").is_file():
        continue
    probe = json.loads((out / f"vpcpm-b{batch}.probe.json").read_text())
    wall = int((out / f"vpcpm-b{batch}.wall_s").read_text())
    config = json.loads((out / f"vpcpm-b{batch}" / "config.json").read_text())
    print(f"| {batch} | {config['iterations']} | {probe['r2_mean']:.3f} | {probe['random_r2_mean']:.3f} | "
          f"{wall / 60:.0f} min | {probe['r2_mean'] / (wall / 3600):.3f} |")
PY
