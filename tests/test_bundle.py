"""The GPU bundle: the slim dm_control still builds every task the package names, the wheelhouse fits in 48 MiB,
and scripts/paper_scale.sh runs end to end from it (at a tiny scale, on this CPU)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SCRIPTS = REPO / "scripts"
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
    sys.path.insert(0, str(SCRIPTS))
    try:
        import slim_dm_control
    finally:
        sys.path.remove(str(SCRIPTS))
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


def test_the_bundle_fits_in_48_mib(bundle):
    wheels = sorted(p.name for p in bundle.glob("*.whl"))
    assert sum(p.stat().st_size for p in bundle.glob("*.whl")) <= 48 * 2**20
    for name in ("dm_control", "mujoco", "mujoco_core", "shimmy", "stable_baselines3", "gymnasium", "sb3_vpcpm"):
        assert any(w.startswith(name + "-") for w in wheels), name


def test_paper_scale_runs_end_to_end_from_the_bundle(bundle, tmp_path):
    # The budget leaves room for more pretraining after the timed first stretch however loaded the machine is
    # (120 s did not once the collection ran beside two long jobs); at tiny scale the run stops at the dataset's
    # 1100 transitions long before it.
    out = tmp_path / "out"
    env = {**os.environ, "BUNDLE": str(bundle), "OUT": str(out), "SITE": str(tmp_path / "site"), "SCALE": "tiny",
           "DEVICE": "cpu", "TASKS": "cartpole-swingup", "BUDGET_S": "400", "WORKERS": "2", "PYTHON": sys.executable,
           "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "PYTHONPATH": ""}
    result = subprocess.run(["bash", str(SCRIPTS / "paper_scale.sh")], env=env, capture_output=True, text=True,
                            timeout=900)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-3000:]
    rows = json.loads((out / "timings.json").read_text())
    assert [r["step"] for r in rows] == ["collect", "pretrain", "probe", "rad finetune"]
    assert rows[1]["iterations"] > 2, "the measured iteration time sized a longer pretraining"
    assert (out / "models" / "cartpole-swingup" / "config.json").is_file()
    assert (out / "runs" / "cartpole-swingup" / "agent" / "config.json").is_file()
    loaded = subprocess.run([sys.executable, "-c", "import dm_control, sys; print(dm_control.__file__)"],
                            env={**env, "PYTHONPATH": str(tmp_path / "site")}, capture_output=True, text=True)
    assert loaded.stdout.startswith(str(tmp_path / "site")), "the bundle's (slim) dm_control is the one used"
