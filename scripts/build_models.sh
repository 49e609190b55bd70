#!/usr/bin/env bash
# Build the shipped encoder of one task into models/DOMAIN-TASK: collect reward-free data, pretrain VPCPM,
# probe it against a random encoder, write the result into the model card and list it in models/README.md.
#
#   scripts/build_models.sh cartpole-swingup                  # CPU scale (the recipe of most of models/)
#   MODELS_DIR=runs/paper SCALE=paper DEVICE=cuda scripts/build_models.sh cheetah-run  # the paper's scale on a GPU
#
# An encoder that an agent in MODELS_DIR/agents references is not replaced (the agent was trained on it).
#
# CPU scale: 25k transitions (50k cheetah/walker) rendered with the fast profile, 2500 iterations at batch 128
# (the shipped encoders that were rebuilt with more compute came from sweeps/encoders-cpu*.yaml: each card says).
# Paper scale: the paper's transitions, iterations = transitions, batch 512, dm_control's default rendering.
set -euo pipefail
task=${1:?usage: scripts/build_models.sh DOMAIN-TASK}
scale=${SCALE:-cpu}
device=${DEVICE:-auto}
data=${DATA_DIR:-data}/$task
out=${MODELS_DIR:-models}/$task
work=${WORK_DIR:-runs/pretrain}/$task
case $scale in
  cpu)   profile=fast;  iters=(--iterations 2500 --batch-size 128) ;;
  paper) profile=paper; iters=(--batch-size 512) ;;  # iterations default to the number of transitions
  *) echo "SCALE must be cpu or paper, got $scale" >&2; exit 2 ;;
esac
# A build cut off between the two moves below left the old folder as $out.old: put it back first.
[ ! -e "$out" ] && [ -e "$out.old" ] && mv "$out.old" "$out"
# Checked before the hours of work: an agent in models/agents/ that references this encoder (a slim export)
# was trained with the old weights.
python - "$out" <<'PY'
import sys
from pathlib import Path
from sb3_vpcpm.agent_format import referencing_agents
out = Path(sys.argv[1])
if out.exists() and (found := referencing_agents(out.parent / "agents", out)):
    sys.exit(f"{out} is referenced by {', '.join(map(str, found))}: retrain and export those agents on the new "
             f"encoder (or store their encoder: sb3-vpcpm export without --encoder-source) before replacing it.")
PY
mkdir -p "$(dirname "$work")"
if [ ! -f "$data/manifest.json" ] || ! grep -q '"status": "complete"' "$data/manifest.json"; then
  resume=(); [ -d "$data" ] && resume=(--resume)
  sb3-vpcpm collect --task "$task" --out "$data" --image-size 100 --render-profile "$profile" --seed 0 "${resume[@]}"
fi
resume=(); [ -f "$work.train/checkpoint.json" ] && resume=(--resume)
# --output-activation tanh: the shipped encoders' (pretrained before the choice existed; new encoders default to
# RAD's, none, with crops): a rebuild is the same recipe
sb3-vpcpm pretrain --data "$data" --objective vpcpm --out "$work" --device "$device" --log-dir "$work.train" \
  --checkpoint-every 500 --output-activation tanh "${iters[@]}" "${resume[@]}" --overwrite
sb3-vpcpm probe --encoder "$work" --data "$data" --write-card --json "$work.probe.json"
mkdir -p "$(dirname "$out")"
rm -rf "$out.tmp" "$out.old"
cp -r "$work" "$out.tmp"
[ -e "$out" ] && mv "$out" "$out.old"
mv "$out.tmp" "$out"
rm -rf "$out.old"
# The card's "Use it" / "How it was built" sections and the folder's row in models/README.md.
python "$(dirname "$0")/model_card.py" "$out"
echo "built $out"
