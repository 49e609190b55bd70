#!/usr/bin/env bash
# The pretraining recipe study (docs/results.md, "Pretraining recipe"): vpcpm on one dataset at batch 128, 256 and
# 512 for the same number of samples (ITERATIONS x 128; default 2500, the shipped encoders' first budget), seed 0, one
# torch thread per run, two runs at a time; each encoder is probed, and the table gives probe R^2, wall time and
# R^2 per CPU-hour. Finished arms are skipped; an interrupted one resumes. JOBS=1 runs the arms one after another;
# ARMS="512" runs only those (one after another), and the table lists the arms finished so far. EQUAL_WALL=1 then
# compares at equal wall time too: a copy of each faster arm continues (resumed, so the same run as a longer one)
# to the iterations its own measured rate gives at the slowest finished arm's wall time, as
# runs/recipe/vpcpm-b<B>-wall.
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

equal_wall() {  # each faster arm continued to the slowest finished arm's wall time -> vpcpm-b<B>-wall
  local slowest=0 slowest_batch=0 wall b
  for b in 128 256 512; do
    [ -f "$out/vpcpm-b$b.probe.json" ] && wall=$(cat "$out/vpcpm-b$b.wall_s") && [ "$wall" -gt "$slowest" ] &&
      slowest=$wall slowest_batch=$b
  done
  if [ "$slowest" = 0 ]; then echo "EQUAL_WALL=1 needs finished arms" >&2; exit 2; fi
  for b in 128 256 512; do
    [ "$b" = "$slowest_batch" ] || [ ! -f "$out/vpcpm-b$b.probe.json" ] || continue_arm "$b" "$slowest"
  done
}

continue_arm() {  # batch, wall time to reach: a copy of the arm resumed to the iterations its own rate gives then
  local batch=$1 slowest=$2 base=$out/vpcpm-b$1 enc=$out/vpcpm-b$1-wall
  [ -f "$enc.probe.json" ] && return 0
  local base_wall n; base_wall=$(cat "$base.wall_s"); n=$((iterations * 128 / batch * slowest / base_wall))
  [ -d "$enc.train" ] || cp -r "$base.train" "$enc.train"
  local start; start=$(date +%s)
  sb3-vpcpm pretrain --data "$data" --objective vpcpm --out "$enc" --log-dir "$enc.train" --iterations "$n" \
      --batch-size "$batch" --seed 0 --no-progress --overwrite --resume
  echo "$(( base_wall + $(date +%s) - start ))" > "$enc.wall_s"
  sb3-vpcpm probe --encoder "$enc" --data "$data" --json "$enc.probe.json"
}

arms=${ARMS:-128 256 512}
if [ "${JOBS:-2}" = 1 ] || [ "$arms" != "128 256 512" ]; then for b in $arms; do arm "$b"; done
else arm 128 & arm 256 & wait; arm 512; fi
[ -n "${EQUAL_WALL:-}" ] && equal_wall
python - "$out" <<'PY'
import json, pathlib, sys
out = pathlib.Path(sys.argv[1])
print("| batch | iterations | probe R^2 (mean) | random | pretraining wall time | R^2 per CPU-hour |")
print("|---|---|---|---|---|---|")
for arm, batch in (("b128", 128), ("b256", 256), ("b512", 512), ("b128-wall", "128 (equal wall time)"),
                   ("b256-wall", "256 (equal wall time)")):
    if not (out / f"vpcpm-{arm}.probe.json").is_file():
        continue
    probe = json.loads((out / f"vpcpm-{arm}.probe.json").read_text())
    wall = int((out / f"vpcpm-{arm}.wall_s").read_text())
    config = json.loads((out / f"vpcpm-{arm}" / "config.json").read_text())
    print(f"| {batch} | {config['iterations']} | {probe['r2_mean']:.3f} | {probe['random_r2_mean']:.3f} | "
          f"{wall / 60:.0f} min | {probe['r2_mean'] / (wall / 3600):.3f} |")
PY
