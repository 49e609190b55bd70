#!/usr/bin/env bash
# Build DIR, a wheelhouse for the GPU machines (Python 3.12, PyTorch and the usual scientific stack installed,
# nothing reachable): everything sb3_vpcpm needs that their image lacks, as wheels for CPython 3.12 on
# manylinux x86_64, at the versions this project tests (read from the Python running this script), with a slimmed
# dm_control (scripts/slim_dm_control.py: only what dm_control.suite needs), and this package. At most 48 MiB.
#
#   scripts/gpu_bundle.sh .whl                 # then carry .whl; see scripts/paper_scale.sh
#
# On the device: python3 -m pip install -q --no-index --no-deps --target /tmp/site DIR/*.whl; PYTHONPATH=/tmp/site
set -euo pipefail
dir=${1:?usage: scripts/gpu_bundle.sh DIR}
py=${PYTHON:-python3}
here=$(cd "$(dirname "$0")" && pwd)
max_mib=${MAX_MIB:-48}
# What the image lacks (its packages: scripts/device_image.txt), or has at a version below this package's floor
# (huggingface-hub 1.33 there, >=2.7 here, with the httpx2 it needs; filelock, whose version there was not
# recorded, >=4.7 here); studio and labmaze are not needed.
packages=(mujoco mujoco-core dm-env dm-tree glfw pyopengl gymnasium farama-notifications shimmy stable-baselines3
          huggingface-hub httpx2 httpcore2 truststore filelock)
version() { "$py" -c "import importlib.metadata as m; print(m.version('$1'))"; }
pins=()
for name in "${packages[@]}"; do pins+=("$name==$(version "$name")"); done
platforms=(--platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_24_x86_64
           --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64)
mkdir -p "$dir"
rm -f "$dir"/*.whl
target=${PY_VERSION:-3.12}  # the device's Python; another version builds a bundle to check on this machine
"$py" -m pip download -q --no-deps --only-binary=:all: --python-version "$target" --implementation cp "${platforms[@]}" \
  -d "$dir" "${pins[@]}"
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
"$py" -m pip download -q --no-deps --only-binary=:all: -d "$tmp" "dm-control==$(version dm-control)"
"$py" "$here/slim_dm_control.py" "$tmp"/dm_control-*.whl "$dir"
"$py" -m pip wheel -q --no-deps --no-build-isolation -w "$dir" "$here/.." 2>/dev/null \
  || "$py" -m pip wheel -q --no-deps -w "$dir" "$here/.."
size=$(du -cb "$dir"/*.whl | tail -1 | cut -f1)
ls -1 "$dir"
echo "$dir: $(ls "$dir"/*.whl | wc -l) wheels, $((size / 1048576)) MiB"
if [ "$size" -gt $((max_mib * 1048576)) ]; then
  echo "The bundle is larger than $max_mib MiB" >&2
  exit 1
fi
