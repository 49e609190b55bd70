"""The GPU bundle: the slim dm_control still builds every task the package names, the wheelhouse fits in 48 MiB
(for this Python and for the device's 3.12), and scripts/paper_scale.sh runs end to end from it (at a tiny scale,
on this CPU) on a Python that sees only the device image's packages and the bundle, bringing back what a device
call can: a tar per task and the timings."""

from __future__ import annotations

import importlib.metadata
import json
import os
import subprocess
import sys
import tarfile
import zipfile
from pathlib import Path

import pytest

try:
    from conftest import import_script
except ImportError:  # tests/ imported as a package
    from tests.conftest import import_script

REPO = Path(__file__).resolve().parents[1]
SCRIPTS = REPO / "scripts"
#: The packages of the GPU machines' image (what the bundle need not carry).
DEVICE_IMAGE = SCRIPTS / "device_image.txt"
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


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    """The wheelhouse built for this Python (the device's is 3.12; the same script, another --python-version)."""
    out = tmp_path_factory.mktemp("bundle")
    env = {**os.environ, "PYTHON": sys.executable, "PY_VERSION": f"{sys.version_info.major}.{sys.version_info.minor}"}
    result = subprocess.run(["bash", str(SCRIPTS / "gpu_bundle.sh"), str(out)], env=env, capture_output=True,
                            text=True, timeout=600)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-3000:]
    return out


def image_python(tmp_path: Path) -> tuple[Path, Path]:
    """A ``python3`` that sees what the device image holds and nothing else of this venv: ``python -S`` (no
    site-packages) with the image's packages, where this venv has them, linked into one folder for ``PYTHONPATH``.
    A package the bundle should carry and does not then fails to import, as it would on the device."""
    from packaging.utils import canonicalize_name

    lines = (line.split("#")[0].strip() for line in DEVICE_IMAGE.read_text().splitlines())
    image = {canonicalize_name(line) for line in lines if line}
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


def test_the_image_python_lacks_what_the_bundle_carries(tmp_path):
    python, base = image_python(tmp_path)
    env = {**os.environ, "PYTHONPATH": str(base)}
    for module, found in (("torch", True), ("numpy", True), ("pip", True), ("dm_control", False),
                          ("stable_baselines3", False), ("sb3_vpcpm", False)):
        result = subprocess.run([str(python), "-c", f"import {module}"], env=env, capture_output=True, text=True,
                                cwd=tmp_path)
        assert (result.returncode == 0) == found, (module, result.stderr[-500:])


def test_the_bundle_fits_in_48_mib(bundle):
    wheels = sorted(p.name for p in bundle.glob("*.whl"))
    assert sum(p.stat().st_size for p in bundle.glob("*.whl")) <= 48 * 2**20
    for name in ("dm_control", "mujoco", "mujoco_core", "shimmy", "stable_baselines3", "gymnasium", "sb3_vpcpm"):
        assert any(w.startswith(name + "-") for w in wheels), name


def test_paper_scale_runs_end_to_end_from_the_bundle(bundle, tmp_path):
    # The budget leaves room for more pretraining after the timed first stretch however loaded the machine is
    # (120 s did not once the collection ran beside two long jobs); at tiny scale the run stops at the dataset's
    # 1100 transitions long before it.
    out, work = tmp_path / "out", tmp_path / "work"
    python, base = image_python(tmp_path)
    env = {**os.environ, "BUNDLE": str(bundle), "OUT": str(out), "WORK": str(work), "SITE": str(tmp_path / "site"),
           "SCALE": "tiny", "DEVICE": "cpu", "TASKS": "cartpole-swingup", "BUDGET_S": "400", "WORKERS": "2",
           "PYTHON": str(python), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "PYTHONPATH": str(base)}
    result = subprocess.run(["bash", str(SCRIPTS / "paper_scale.sh")], env=env, capture_output=True, text=True,
                            timeout=900, cwd=tmp_path)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-3000:]
    rows = json.loads((out / "timings.json").read_text())
    assert [r["step"] for r in rows] == ["preflight", "collect", "pretrain", "probe", "pack", "rad finetune", "pack"]
    assert rows[2]["iterations"] > 2, "the measured iteration time sized a longer pretraining"
    # what comes back from a device call: at most 8 files, none over 16 MiB, no deeper than 2 folders
    back = [p for p in out.rglob("*") if p.is_file()]
    assert sorted(p.name for p in back) == ["cartpole-swingup.tar", "timings.json", "timings.md"]
    assert all(p.stat().st_size <= 16 << 20 for p in back)
    with tarfile.open(out / "cartpole-swingup.tar") as archive:
        names = set(archive.getnames())
        archive.extractall(tmp_path / "back", filter="data")
    assert {"models/cartpole-swingup/config.json", "models/cartpole-swingup/encoder.safetensors",
            "models/cartpole-swingup.probe.json", "runs/cartpole-swingup/eval.csv"} <= names
    from sb3_vpcpm.artifacts import load_encoder

    _, config = load_encoder(tmp_path / "back" / "models" / "cartpole-swingup")  # whole, its sha256 checked
    assert config["iterations"] == rows[2]["iterations"]
    assert (work / "runs" / "cartpole-swingup" / "agent" / "config.json").is_file(), "the bulk stays in WORK"
    loaded = subprocess.run([str(python), "-c", "import dm_control, sb3_vpcpm; print(dm_control.__file__); "
                             "print(sb3_vpcpm.__file__)"], env={**env, "PYTHONPATH": f"{tmp_path / 'site'}:{base}"},
                            capture_output=True, text=True, cwd=tmp_path)
    assert loaded.returncode == 0, loaded.stderr[-2000:]
    assert all(line.startswith(str(tmp_path / "site")) for line in loaded.stdout.split()), loaded.stdout


def test_the_device_bundle_is_for_python_312_and_fits(tmp_path):
    env = {**os.environ, "PYTHON": sys.executable, "PY_VERSION": "3.12"}
    result = subprocess.run(["bash", str(SCRIPTS / "gpu_bundle.sh"), str(tmp_path)], env=env, capture_output=True,
                            text=True, timeout=600)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-3000:]
    wheels = list(tmp_path.glob("*.whl"))
    assert sum(p.stat().st_size for p in wheels) <= 48 * 2**20
    from packaging.utils import parse_wheel_filename

    tags = {p.name: parse_wheel_filename(p.name)[3] for p in wheels}
    for name, found in tags.items():  # each wheel installs on CPython 3.12
        assert any(t.interpreter in ("cp312", "py3", "py2") or t.abi == "abi3" for t in found), name
    assert any(t.interpreter == "cp312" for found in tags.values() for t in found), "no binary wheel for 3.12"


@pytest.fixture(scope="module")
def device_tree():
    return import_script("device_tree")


def test_the_checkout_without_models_travels_with_a_full_bundle(device_tree):
    # a device call carries the checkout and the bundle, 64 MiB in all: what stays once models/ is hidden must
    # leave room for a bundle at its 48 MiB cap
    rest = sum(device_tree.travelling(REPO, without=["models"]).values())
    assert rest + 48 * 2**20 <= device_tree.LIMIT_BYTES, f"{rest / 2**20:.1f} MiB besides models/"


def test_hide_and_restore_models_for_a_device_call(device_tree, tmp_path):
    def git(*args):
        return subprocess.run(["git", "-C", str(tmp_path), *args], check=True, capture_output=True, text=True).stdout

    git("init", "-q")
    git("config", "user.email", "t@t")
    git("config", "user.name", "t")
    (tmp_path / "models" / "enc").mkdir(parents=True)
    (tmp_path / "models" / "enc" / "encoder.safetensors").write_bytes(b"\0" * (1 << 20))
    (tmp_path / "code.py").write_text("x = 1\n")
    git("add", "-A")
    git("commit", "-q", "-m", "init")
    (tmp_path / ".whl").mkdir()
    (tmp_path / ".whl" / "a.whl").write_bytes(b"w" * 1000)
    git_exclude = tmp_path / ".git" / "info" / "exclude"
    git_exclude.write_text("/.whl/\n")
    assert set(device_tree.travelling(tmp_path)) == {"models/enc/encoder.safetensors", "code.py"}
    assert set(device_tree.travelling(tmp_path, carry=[".whl"], without=["models"])) == {"code.py", ".whl/a.whl"}

    (tmp_path / "code.py").write_text("x = 2\n")
    git("add", "code.py")
    with pytest.raises(SystemExit, match="Staged changes"):
        device_tree.hide(tmp_path, ["models"])
    git("reset", "-q")
    with pytest.raises(SystemExit, match="holds no tracked file"):
        device_tree.hide(tmp_path, ["models", "nosuch"])
    assert git("status", "--porcelain") == " M code.py\n" and device_tree.hidden(tmp_path) == [], "nothing changed"
    device_tree.hide(tmp_path, ["./models"])
    assert set(device_tree.travelling(tmp_path)) == {"code.py"}, "tracked no more, and not untracked-not-ignored"
    assert (tmp_path / "models" / "enc" / "encoder.safetensors").stat().st_size == 1 << 20, "the files stay"
    assert device_tree.hidden(tmp_path) == ["models"]
    with pytest.raises(SystemExit, match="Already hidden"):
        device_tree.hide(tmp_path, ["models"])
    committing = subprocess.run(["git", "-C", str(tmp_path), "commit", "-q", "-am", "oops"], capture_output=True,
                                text=True)
    assert committing.returncode != 0 and "device_tree.py restore" in committing.stderr, "the hook refuses"
    assert device_tree.restore(tmp_path) == ["models"]
    assert git("status", "--porcelain") == " M code.py\n", "the index as it was; the edit untouched"
    assert git_exclude.read_text() == "/.whl/\n" and not (tmp_path / ".git" / "hooks" / "pre-commit").exists()
    assert device_tree.restore(tmp_path) == []
    # a commit made anyway (past the hook) deleted models/: restore says how to bring it back
    device_tree.hide(tmp_path, ["models"])
    git("commit", "-q", "--no-verify", "-m", "deleted")
    with pytest.raises(SystemExit, match=r"git checkout HEAD~1 -- models"):
        device_tree.restore(tmp_path)
