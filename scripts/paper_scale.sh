#!/usr/bin/env bash
# Paper-scale encoders on a GPU machine, from the bundle alone (scripts/gpu_bundle.sh BUNDLE). Installs the
# wheels offline, then for each of TASKS: collects with many workers (the paper's rendering), pretrains at the
# paper's scale for as long as the call allows (BUDGET_S seconds, sized from a measured iteration), probes, and
# runs RAD fine-tuned if time is left. OUT gets what a device call brings back (a TASK.tar per task: the encoder
# artifact, its probe, the RAD run's records; timings.md and .json); the bulk stays in WORK.
#
#   GL_DEBS=.gl TASKS="cartpole-swingup reacher-easy" BUNDLE=.whl OUT=$OUT DEVICE=cuda scripts/paper_scale.sh
#   SCALE=tiny DEVICE=cpu ... scripts/paper_scale.sh                                     # the same steps on a CPU
set -euo pipefail
bundle=${BUNDLE:-.whl}
out=${OUT:?set OUT to the output folder}
work=${WORK:-/tmp/paper_scale}
site=${SITE:-/tmp/site}
py=${PYTHON:-python3}
export MUJOCO_GL=${MUJOCO_GL:-egl} PYTHONUNBUFFERED=1
if [ -n "${GL_DEBS:-}" ]; then  # the GL loaders the image lacks (the device README's .gl debs), unpacked into /
  for f in "$GL_DEBS"/*.deb; do dpkg -x "$f" /; done
  ldconfig
fi
"$py" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$site" "$bundle"/*.whl
export PYTHONPATH="$site${PYTHONPATH:+:$PYTHONPATH}"
here=$(cd "$(dirname "$0")" && pwd)
"$py" "$here/paper_scale.py" --tasks ${TASKS:-cartpole-swingup} --out "$out" --work "$work" \
  --budget-s "${BUDGET_S:-480}" \
  --device "${DEVICE:-auto}" --scale "${SCALE:-paper}" ${WORKERS:+--workers "$WORKERS"}
cat "$out/timings.md"
