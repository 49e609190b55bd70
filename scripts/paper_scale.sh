#!/usr/bin/env bash
# Paper-scale encoders on a GPU node without internet, from the wheelhouse of scripts/gpu_bundle.sh (docs/gpu.md).
# Installs the wheels offline, then for each of TASKS: collects with many workers (the paper's rendering),
# pretrains at the paper's scale (or as much of it as TIME_LIMIT_S allows, sized from a measured iteration), probes,
# and fine-tunes RAD on the new encoder. RESULTS gets what to bring back (a TASK.tar per task: the encoder
# artifact, its probe, the RAD run's records; timings.md and .json); the bulk stays in WORK.
#
#   WHEELHOUSE=wheelhouse TASKS="cartpole-swingup reacher-easy" DEVICE=cuda scripts/paper_scale.sh
#   SCALE=tiny DEVICE=cpu scripts/paper_scale.sh                                # the same steps, in minutes on a CPU
#
# Options (environment):
#   WHEELHOUSE    the wheels to install (wheelhouse); empty: PYTHON has everything already, install nothing
#   TASKS         DMC tasks, DOMAIN-TASK (cartpole-swingup)
#   RESULTS       what to bring back (paper_scale_results)
#   WORK          datasets, logs, checkpoints, run folders, the installed wheels (/tmp/paper_scale)
#   SITE          where the wheels are installed ($WORK/site)
#   PYTHON        the node's Python (python3)
#   DEVICE        cuda, cpu or auto (auto; at SCALE=paper the run stops at once where no GPU is found)
#   SCALE         paper, or tiny (test sizes)
#   TIME_LIMIT_S  wall time for everything, e.g. a few minutes under the job's limit (none: the paper's count)
#   MAX_TAR_MIB   refuse a task's tar larger than this (none)
#   RAD_ENV_STEPS the RAD fine-tuning run's environment steps (the scale's: 20000 at paper scale; 0 skips it)
#   WORKERS       collection processes (one less than the CPUs)
#   GL_DEBS       a folder of .deb packages with the EGL/GL loaders the node lacks, unpacked into $WORK/gl (no
#                 root needed) and put on LD_LIBRARY_PATH
#   MUJOCO_GL     egl (headless, on the GPU), or osmesa
set -euo pipefail
wheelhouse=${WHEELHOUSE-wheelhouse}
results=${RESULTS:-paper_scale_results}
work=${WORK:-/tmp/paper_scale}
site=${SITE:-$work/site}
py=${PYTHON:-python3}
export MUJOCO_GL=${MUJOCO_GL:-egl} PYTHONUNBUFFERED=1
if [ -n "${GL_DEBS:-}" ]; then
  mkdir -p "$work/gl"
  for f in "$GL_DEBS"/*.deb; do dpkg -x "$f" "$work/gl"; done
  for d in "$work"/gl/usr/lib/*-linux-gnu "$work"/gl/usr/lib "$work"/gl/lib/*-linux-gnu; do
    if [ -d "$d" ]; then export LD_LIBRARY_PATH="$d${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"; fi
  done
  echo "GL loaders of $GL_DEBS: LD_LIBRARY_PATH=${LD_LIBRARY_PATH:-}"
fi
if [ -n "$wheelhouse" ]; then
  "$py" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$site" \
    "$wheelhouse"/*.whl
  export PYTHONPATH="$site${PYTHONPATH:+:$PYTHONPATH}"
fi
here=$(cd "$(dirname "$0")" && pwd)
"$py" "$here/paper_scale.py" --tasks ${TASKS:-cartpole-swingup} --out "$results" --work "$work" \
  --device "${DEVICE:-auto}" --scale "${SCALE:-paper}" ${WORKERS:+--workers "$WORKERS"} \
  ${TIME_LIMIT_S:+--time-limit-s "$TIME_LIMIT_S"} ${MAX_TAR_MIB:+--max-tar-mib "$MAX_TAR_MIB"} \
  ${RAD_ENV_STEPS:+--rad-env-steps "$RAD_ENV_STEPS"}
cat "$results/timings.md"
