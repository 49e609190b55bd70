"""The offline wheelhouse for a GPU node without internet (scripts/gpu_bundle.sh) and the paper-scale script run
from it (scripts/paper_scale.sh). All of it offline: the wheelhouse is built from this venv's own distributions,
repacked as wheels into a folder that pip reads instead of an index (PIP_NO_INDEX, PIP_FIND_LINKS), and
paper_scale.sh runs at a tiny scale on this CPU, on a Python that sees only a GPU image's packages
(scripts/pytorch_image_packages.txt) and the wheelhouse, so that a wheel the wheelhouse lacks fails to import."""

from __future__ import annotations

import importlib.metadata
import json
import math
import os
import subprocess
import sys
import tarfile
import zipfile
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

try:
    from conftest import import_script
except ImportError:  # tests/ imported as a package
    from tests.conftest import import_script

REPO = Path(__file__).resolve().parents[1]
SCRIPTS = REPO / "scripts"
#: What a GPU node already has: the packages of a CUDA PyTorch image.
NODE_IMAGE = SCRIPTS / "pytorch_image_packages.txt"
BUILD_EVERY_TASK = """
import dm_control, sys
assert dm_control.__file__.startswith(sys.argv[1]), dm_control.__file__
from dm_control import suite
from sb3_vpcpm.envs import SUITE_TASKS
for domain, task in SUITE_TASKS:
    env = suite.load(domain, task)
    env.reset()
    env.physics.render(16, 16)
print(len(SUITE_TASKS))
"""


def test_the_slim_dm_control_builds_every_suite_task(tmp_path):
    slim_dm_control = import_script("slim_dm_control")
    wheel = slim_dm_control.slim(slim_dm_control.installed_files(), tmp_path / "wheels")
    assert wheel.stat().st_size < 20 * 2**20
    site = tmp_path / "site"
    with zipfile.ZipFile(wheel) as archive:
        names = archive.namelist()
        archive.extractall(site)
    assert not [n for n in names if n.startswith(("dm_control/locomotion/", "dm_control/viewer/"))]
    metadata = next(n for n in names if n.endswith("METADATA"))
    assert "labmaze" not in (site / metadata).read_text()
    env = {**os.environ, "PYTHONPATH": str(site), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    result = subprocess.run([sys.executable, "-c", BUILD_EVERY_TASK, str(site)], env=env, capture_output=True,
                            text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stdout.strip() == "51"


def gpu_bundle(out: Path, **env: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHON": sys.executable, **env}
    return subprocess.run(["bash", str(SCRIPTS / "gpu_bundle.sh"), str(out)], env=env, capture_output=True,
                          text=True, timeout=600)


def planned(tmp_path: Path, **env: str) -> tuple[dict[str, str], str]:
    """What the wheelhouse would hold (name -> requirement), from ``DRY_RUN=1``, and what it said on stderr."""
    result = gpu_bundle(tmp_path / "never", DRY_RUN="1", **env)
    assert result.returncode == 0, result.stderr[-3000:]
    assert not (tmp_path / "never").exists(), "a dry run writes nothing"
    lines = result.stdout.split()
    return {canonicalize_name(Requirement(line).name): line for line in lines}, result.stderr


def test_the_wheelhouse_holds_what_sb3_vpcpm_needs_at_this_venvs_versions(tmp_path):
    wanted, said = planned(tmp_path)
    for name in ("sb3-vpcpm", "dm-control", "mujoco", "stable-baselines3", "gymnasium", "shimmy", "huggingface-hub",
                 "httpx2", "numpy", "scipy", "safetensors", "tensorboard"):
        assert wanted[name] == f"{name}=={importlib.metadata.version(name)}", name
    # torch is the node's own (and so is what only torch needs); studio, labmaze and the extras are not needed
    assert not {"torch", "triton", "sympy", "mujoco-studio", "labmaze", "pytest", "ray"} & set(wanted)
    assert not [name for name in wanted if name.startswith("nvidia-")]
    assert "torch is not in the wheelhouse" in said


def test_what_the_node_has_at_a_version_that_will_do_is_left_out(tmp_path):
    node = tmp_path / "node.txt"
    node.write_text("# pip list --format=freeze\nnumpy==1.0\nscipy\nhuggingface-hub==999.0\ntorch==2.11.0\n"
                    "-e ./a-checkout\n")
    wanted, said = planned(tmp_path, NODE_PACKAGES=str(node))
    assert wanted["numpy"] == f"numpy=={importlib.metadata.version('numpy')}", "1.0 is below the floor: bundled"
    assert "scipy" not in wanted, "a name alone counts as met"
    assert "huggingface-hub" not in wanted and "httpx2" not in wanted, "the node's hub, and so its own requirements"
    assert "torch is not in the wheelhouse" not in said
    # the image's huggingface-hub 1.33 is below the package's floor: the wheelhouse carries 2.x and what it needs
    wanted, _ = planned(tmp_path, NODE_PACKAGES=str(NODE_IMAGE))
    assert {"huggingface-hub", "httpx2", "filelock", "dm-control", "mujoco", "stable-baselines3"} <= set(wanted)
    assert not {"numpy", "scipy", "torch", "lxml", "tensorboard"} & set(wanted)


def repack(name: str, out: Path) -> Path:
    """The installed distribution ``name`` as a wheel again (its files, its own tags): what pip would download."""
    record_line = import_script("slim_dm_control")._record_line
    dist = importlib.metadata.distribution(name)
    info = next(f for f in dist.files if f.name == "WHEEL" and f.parent.name.endswith(".dist-info"))
    tags = [line.split(":", 1)[1].strip() for line in Path(dist.locate_file(info)).read_text().splitlines()
            if line.startswith("Tag:")]
    tag = "-".join(".".join(dict.fromkeys(t.split("-")[i] for t in tags)) for i in range(3))
    record = f"{info.parent}/RECORD"
    files = {}
    for entry in dist.files:
        path = str(entry)
        installer_s = entry.parent == info.parent and entry.name in ("RECORD", "INSTALLER", "REQUESTED",
                                                                     "direct_url.json")
        if not (path.startswith("..") or "__pycache__" in path or installer_s):  # scripts in bin/ are not needed
            files[path] = Path(dist.locate_file(entry)).read_bytes()
    wheel = out / f"{canonicalize_name(name).replace('-', '_')}-{dist.version}-{tag}.whl"
    with zipfile.ZipFile(wheel, "w") as archive:
        for path, data in files.items():
            archive.writestr(path, data)
        archive.writestr(record, "\n".join([*(record_line(p, d) for p, d in files.items()), f"{record},,"]) + "\n")
    return wheel


@pytest.fixture(scope="module")
def find_links(tmp_path_factory):
    """A folder of wheels standing in for the package index: this venv's distributions the wheelhouse for the
    image's node needs (the versions it pins, since they are the installed ones)."""
    out = tmp_path_factory.mktemp("index")
    wanted, _ = planned(out, NODE_PACKAGES=str(NODE_IMAGE))
    for name in set(wanted) - {"sb3-vpcpm"}:
        repack(name, out)
    return out


def offline(find_links: Path) -> dict[str, str]:
    return {"PIP_NO_INDEX": "1", "PIP_FIND_LINKS": str(find_links), "PIP_DISABLE_PIP_VERSION_CHECK": "1"}


@pytest.fixture(scope="module")
def wheelhouse(find_links, tmp_path_factory):
    """The wheelhouse for a node with the image's packages and this Python."""
    out = tmp_path_factory.mktemp("wheelhouse")
    result = gpu_bundle(out, NODE_PACKAGES=str(NODE_IMAGE), **offline(find_links))
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-3000:]
    return out


def test_the_wheelhouse_is_one_wheel_per_planned_package_and_dm_control_slim(wheelhouse, tmp_path):
    wanted, _ = planned(tmp_path, NODE_PACKAGES=str(NODE_IMAGE))
    from packaging.utils import parse_wheel_filename

    built = {"{}=={}".format(*parse_wheel_filename(p.name)[:2]): p for p in wheelhouse.glob("*.whl")}
    assert set(built) == set(wanted.values())
    assert built[wanted["dm-control"]].stat().st_size < 20 * 2**20, "the slim dm_control, not the whole one"


def test_a_wheelhouse_over_max_mib_is_refused(find_links, tmp_path):
    node = tmp_path / "node.txt"  # the node has all but this package: the wheelhouse is its wheel alone
    wanted, _ = planned(tmp_path)
    node.write_text("\n".join(sorted(set(wanted) - {"sb3-vpcpm"})) + "\n")
    result = gpu_bundle(tmp_path / "wheels", NODE_PACKAGES=str(node), MAX_MIB="0", **offline(find_links))
    assert result.returncode == 1 and "larger than MAX_MIB=0" in result.stderr, result.stderr[-2000:]
    assert [p.name.split("-")[0] for p in (tmp_path / "wheels").glob("*.whl")] == ["sb3_vpcpm"]


def test_the_wheels_are_for_the_nodes_python(find_links, tmp_path):
    # the index holds only this Python's binary wheels: a node on another Python gets none of them
    other = "3.12" if sys.version_info[:2] != (3, 12) else "3.11"
    result = gpu_bundle(tmp_path / "wheels", NODE_PACKAGES=str(NODE_IMAGE), PY_VERSION=other, **offline(find_links))
    assert result.returncode != 0 and "No matching distribution" in result.stderr, result.stderr[-2000:]


def node_python(tmp_path: Path) -> tuple[Path, Path]:
    """A ``python3`` that sees what the image holds and nothing else of this venv: ``python -S`` (no site-packages)
    with the image's packages, where this venv has them, linked into one folder for ``PYTHONPATH``. A package the
    wheelhouse should carry and does not then fails to import, as it would on the node."""
    lines = (line.split("#")[0].strip() for line in NODE_IMAGE.read_text().splitlines())
    image = {canonicalize_name(Requirement(line).name) for line in lines if line}
    base = tmp_path / "image"
    base.mkdir()
    for dist in importlib.metadata.distributions():
        if canonicalize_name(dist.metadata["Name"]) not in image:
            continue
        for root in {Path(str(f)).parts[0] for f in dist.files or ()} - {"..", "__pycache__", "bin"}:
            source = Path(dist.locate_file(root))
            if source.exists() and not root.endswith(".pth") and not (base / root).exists():
                (base / root).symlink_to(source)
    wrapper = tmp_path / "python3"
    wrapper.write_text(f'#!/bin/sh\nexec "{sys.executable}" -S "$@"\n')
    wrapper.chmod(0o755)
    return wrapper, base


def test_the_node_python_lacks_what_the_wheelhouse_carries(tmp_path):
    python, base = node_python(tmp_path)
    env = {**os.environ, "PYTHONPATH": str(base)}
    for module, found in (("torch", True), ("numpy", True), ("pip", True), ("dm_control", False),
                          ("stable_baselines3", False), ("sb3_vpcpm", False)):
        result = subprocess.run([str(python), "-c", f"import {module}"], env=env, capture_output=True, text=True,
                                cwd=tmp_path)
        assert (result.returncode == 0) == found, (module, result.stderr[-500:])


def fake_deb(folder: Path) -> Path:
    """A .deb holding one library file, as the GL loaders' packages hold theirs."""
    package = folder / "package"
    (package / "DEBIAN").mkdir(parents=True)
    (package / "DEBIAN" / "control").write_text("Package: fake-gl\nVersion: 1.0\nArchitecture: all\n"
                                                "Maintainer: t <t@t>\nDescription: a test\n")
    (package / "usr" / "lib" / "x86_64-linux-gnu").mkdir(parents=True)
    (package / "usr" / "lib" / "x86_64-linux-gnu" / "libfake.so.1").write_bytes(b"\0")
    (folder / "debs").mkdir()
    subprocess.run(["dpkg-deb", "--build", str(package), str(folder / "debs" / "fake-gl.deb")], check=True,
                   capture_output=True)
    return folder / "debs"


def test_paper_scale_runs_end_to_end_from_the_wheelhouse(wheelhouse, tmp_path):
    # No time limit: each task trains the paper's count (at the tiny scale, the dataset's 1100 transitions), past
    # a first stretch that times an iteration.
    results, work = tmp_path / "results", tmp_path / "work"
    python, base = node_python(tmp_path)
    env = {**os.environ, "WHEELHOUSE": str(wheelhouse), "RESULTS": str(results), "WORK": str(work),
           "SCALE": "tiny", "DEVICE": "cpu", "TASKS": "cartpole-swingup", "WORKERS": "2", "PYTHON": str(python),
           "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "PYTHONPATH": str(base),
           "PIP_DISABLE_PIP_VERSION_CHECK": "1"}
    if subprocess.run(["sh", "-c", "command -v dpkg-deb"], capture_output=True).returncode == 0:
        env["GL_DEBS"] = str(fake_deb(tmp_path))
    result = subprocess.run(["bash", str(SCRIPTS / "paper_scale.sh")], env=env, capture_output=True, text=True,
                            timeout=900, cwd=tmp_path)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-3000:]
    if "GL_DEBS" in env:  # unpacked without root, onto the library path
        assert (work / "gl" / "usr" / "lib" / "x86_64-linux-gnu" / "libfake.so.1").is_file()
        assert f"LD_LIBRARY_PATH={work}/gl/usr/lib" in result.stdout
    rows = json.loads((results / "timings.json").read_text())
    assert [r["step"] for r in rows] == ["preflight", "collect", "pretrain", "probe", "pack", "rad finetune", "pack"]
    assert rows[2]["iterations"] == rows[2]["of"] == 1100, "the paper's count: as many iterations as transitions"
    assert sorted(p.name for p in results.rglob("*") if p.is_file()) == \
        ["cartpole-swingup.tar", "timings.json", "timings.md"]
    with tarfile.open(results / "cartpole-swingup.tar") as archive:
        names = set(archive.getnames())
        archive.extractall(tmp_path / "back", filter="data")
    assert {"models/cartpole-swingup/config.json", "models/cartpole-swingup/encoder.safetensors",
            "models/cartpole-swingup.probe.json", "runs/cartpole-swingup/eval.csv"} <= names
    from sb3_vpcpm.artifacts import load_encoder

    _, config = load_encoder(tmp_path / "back" / "models" / "cartpole-swingup")  # whole, its sha256 checked
    assert config["iterations"] == 1100
    assert (work / "runs" / "cartpole-swingup" / "agent" / "config.json").is_file(), "the bulk stays in WORK"
    site = work / "site"
    loaded = subprocess.run([str(python), "-c", "import dm_control, sb3_vpcpm; print(dm_control.__file__); "
                             "print(sb3_vpcpm.__file__)"], env={**env, "PYTHONPATH": f"{site}:{base}"},
                            capture_output=True, text=True, cwd=tmp_path)
    assert loaded.returncode == 0, loaded.stderr[-2000:]
    assert all(line.startswith(str(site)) for line in loaded.stdout.split()), loaded.stdout


@pytest.fixture(scope="module")
def paper_scale():
    return import_script("paper_scale")


def test_a_time_limit_sizes_the_pretraining_from_the_measured_iteration(paper_scale):
    fit = paper_scale.iterations_that_fit
    assert fit(50, 25_000, 0.1, 100.0) == 1050
    assert fit(50, 25_000, 0.001, 100.0) == 25_000, "never past the paper's count"
    assert fit(50, 25_000, 0.1, -5.0) == 50, "what is trained already stays"
    assert fit(50, 25_000, 0.1, math.inf) == 25_000, "no time limit: the paper's count"


def test_a_tar_over_max_tar_mib_is_refused(paper_scale, tmp_path):
    encoder, probe, run, out = tmp_path / "enc", tmp_path / "probe.json", tmp_path / "run", tmp_path / "out"
    encoder.mkdir()
    (encoder / "encoder.safetensors").write_bytes(os.urandom(1 << 20))
    probe.write_text("{}")
    out.mkdir()
    with pytest.raises(ValueError, match=r"more than --max-tar-mib 0\.5"):
        paper_scale.pack("cartpole-swingup", encoder, probe, run, out, max_mib=0.5)
    assert not list(out.iterdir())
    with tarfile.open(paper_scale.pack("cartpole-swingup", encoder, probe, run, out)) as archive:
        assert archive.getnames() == ["models/cartpole-swingup", "models/cartpole-swingup/encoder.safetensors",
                                      "models/cartpole-swingup.probe.json"]
