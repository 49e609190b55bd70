#!/usr/bin/env bash
# Build DIR, an offline wheelhouse for a GPU node without internet (an HPC or air-gapped cluster node), on a machine
# that has internet: everything sb3_vpcpm needs as wheels for the node's Python and platform, at the versions
# installed in the Python that runs this script (the ones this project tests), with a dm_control slimmed to what
# dm_control.suite needs (scripts/slim_dm_control.py) and this package. torch is left out: the node's build matches
# its CUDA driver (docs/gpu.md says how to add one). Copy DIR to the node; scripts/paper_scale.sh installs it there.
# The .whl files already in DIR are replaced.
#
#   scripts/gpu_bundle.sh wheelhouse                                        # the node runs this machine's Python
#   PY_VERSION=3.12 NODE_PACKAGES=node.txt scripts/gpu_bundle.sh wheelhouse # node.txt: its pip list --format=freeze
#
# Options (environment):
#   PYTHON         the Python whose installed versions are pinned (python3)
#   PY_VERSION     the node's Python, e.g. 3.12 (this Python's)
#   ARCH           the node's machine, x86_64 or aarch64 (this machine's)
#   PLATFORMS      the node's wheel platforms (manylinux 2.17 to 2.28 of ARCH: glibc 2.28 or later on the node)
#   NODE_PACKAGES  what the node has, one requirement a line (`pip list --format=freeze` there): a package whose
#                  version there meets this package's requirements is left out, a name without a version counts
#                  as met; nothing is left out without it
#   MAX_MIB        refuse a wheelhouse larger than this (no limit unless set)
#   DRY_RUN=1      print what the wheelhouse would hold, one requirement a line, and stop
#
# On the node: python3 -m pip install --no-index --no-deps --target SITE DIR/*.whl; PYTHONPATH=SITE
set -euo pipefail
dir=${1:?usage: scripts/gpu_bundle.sh DIR}
py=${PYTHON:-python3}
here=$(cd "$(dirname "$0")" && pwd)
target=${PY_VERSION:-$("$py" -c 'import sys; print("%d.%d" % sys.version_info[:2])')}
arch=${ARCH:-$(uname -m)}
read -r -a platforms <<< "${PLATFORMS:-manylinux_2_28_$arch manylinux_2_27_$arch manylinux_2_24_$arch \
manylinux_2_17_$arch manylinux2014_$arch}"
# What sb3_vpcpm requires, all the way down, pinned to this Python's versions, less what the node has. Never
# bundled: torch (and so what only torch needs), MuJoCo Studio (a viewer), and what only the parts of dm_control that
# the slim wheel leaves out need.
requirements=$("$py" - "$target" "$arch" "${NODE_PACKAGES:-}" "$here" <<'PY'
import importlib.metadata as metadata
import platform
import sys

from packaging.markers import default_environment
from packaging.requirements import Requirement
from packaging.specifiers import SpecifierSet
from packaging.utils import canonicalize_name

target, arch, node_file, scripts = sys.argv[1:]
sys.path.insert(0, scripts)
from slim_dm_control import DROPPED_REQUIREMENTS  # noqa: E402

NEVER = {"torch", "mujoco-studio", *map(canonicalize_name, DROPPED_REQUIREMENTS)}
here = ".".join(platform.python_version_tuple()[:2])
environment = {**default_environment(), "platform_machine": arch, "python_version": target,
               "python_full_version": platform.python_version() if target == here else target + ".0"}


def node_packages(path):
    """name -> version (None where the line names none) of a `pip freeze` of the node."""
    found = {}
    for line in open(path).read().splitlines() if path else ():
        line = line.split("#")[0].strip()
        if line and not line.startswith("-"):
            requirement = Requirement(line)
            pinned = [s.version for s in requirement.specifier if s.operator == "=="]
            found[canonicalize_name(requirement.name)] = pinned[0] if len(pinned) == 1 else None
    return found


def closure(descend):
    """The requirements reachable from sb3-vpcpm (name -> the specifiers on it), going into those descend() keeps."""
    found, visited, todo = {}, {}, [("sb3-vpcpm", frozenset())]
    while todo:
        name, extras = todo.pop()
        if name in visited and extras <= visited[name]:
            continue
        visited[name] = visited.get(name, frozenset()) | extras
        try:
            requires = metadata.distribution(name).requires or []
        except metadata.PackageNotFoundError:  # not installed here: pinned by its specifiers alone
            continue
        for requirement in map(Requirement, requires):
            dep = canonicalize_name(requirement.name)
            marker = requirement.marker
            if dep in NEVER or not (marker is None or any(marker.evaluate({**environment, "extra": extra})
                                                          for extra in ("", *extras))):
                continue
            found[dep] = found.get(dep, SpecifierSet()) & requirement.specifier
            if descend(dep):
                todo.append((dep, frozenset(requirement.extras)))
    return found


wanted, node = closure(lambda name: True), node_packages(node_file)


def on_node(name):
    return name in node and (node[name] is None or wanted[name].contains(node[name], prereleases=True))


for name in sorted(set(closure(lambda name: not on_node(name))) | {"sb3-vpcpm"}):
    if on_node(name):
        continue
    try:
        version = metadata.version(name)
    except metadata.PackageNotFoundError:
        print(f"{name}{wanted[name]}")
        continue
    if name in wanted and not wanted[name].contains(version, prereleases=True):
        raise SystemExit(f"{name} {version} is installed here, but sb3_vpcpm's requirements need {name}"
                         f"{wanted[name]}: install that into {sys.executable} first.")
    print(f"{name}=={version}")
if "torch" not in node:
    print("torch is not in the wheelhouse: the node needs its own (docs/gpu.md).", file=sys.stderr)
PY
)
mapfile -t wanted <<< "$requirements"
if [ -n "${DRY_RUN:-}" ]; then
  printf '%s\n' "${wanted[@]}"
  exit 0
fi
pins=()
dm_control=
for requirement in "${wanted[@]}"; do
  case ${requirement%%[<>=!~]*} in
    sb3-vpcpm) ;;  # built from this checkout below
    dm-control) dm_control=$requirement ;;
    *) pins+=("$requirement") ;;
  esac
done
platform_args=()
for p in "${platforms[@]}"; do platform_args+=(--platform "$p"); done
mkdir -p "$dir"
rm -f "$dir"/*.whl
if [ ${#pins[@]} -gt 0 ]; then
  "$py" -m pip download -q --no-deps --only-binary=:all: --python-version "$target" --implementation cp \
    "${platform_args[@]}" -d "$dir" "${pins[@]}"
fi
if [ -n "$dm_control" ]; then  # a pure-Python wheel, slimmed
  tmp=$(mktemp -d)
  trap 'rm -rf "$tmp"' EXIT
  "$py" -m pip download -q --no-deps --only-binary=:all: -d "$tmp" "$dm_control"
  "$py" "$here/slim_dm_control.py" "$tmp"/dm_control-*.whl "$dir"
fi
"$py" -m pip wheel -q --no-deps --no-build-isolation -w "$dir" "$here/.." 2>/dev/null \
  || "$py" -m pip wheel -q --no-deps -w "$dir" "$here/.."
size=$(du -cb "$dir"/*.whl | tail -1 | cut -f1)
ls -1 "$dir"
echo "$dir: $(ls "$dir"/*.whl | wc -l) wheels, $((size / 1048576)) MiB, for CPython $target on ${platforms[0]}"
if [ -n "${MAX_MIB:-}" ] && [ "$size" -gt $((MAX_MIB * 1048576)) ]; then
  echo "The wheelhouse is larger than MAX_MIB=$MAX_MIB MiB: leave out what the node has (NODE_PACKAGES)." >&2
  exit 1
fi
