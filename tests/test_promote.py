"""scripts/promote_encoders.py: a rebuilt encoder replaces the shipped one only where its probe is better, and the
before/after table in models/README.md records every comparison (real tiny artifacts, pretrained and probed)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from sb3_vpcpm.artifacts import CONFIG_NAME, MODEL_CARD_NAME, load_encoder
from sb3_vpcpm.cards import card_text
from sb3_vpcpm.pretraining.collect import collect_dataset
from sb3_vpcpm.pretraining.probe import probe_encoder, write_probe_to_artifact
from sb3_vpcpm.pretraining.trainer import pretrain_encoder

try:
    from test_models import check_model_folder
except ImportError:  # rootdir-relative imports
    from tests.test_models import check_model_folder

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"
TINY = dict(batch_size=8, image_size=40, n_filters=8, progress=False, log_interval=1)
INDEX = """# Shipped encoders

| folder | objective | data | iterations x batch | device, precision, wall time | probe R^2 (mean): encoder / random |
|---|---|---|---|---|---|

Not shipped yet: x; `scripts/build_models.sh TASK` builds each.

## Load one

# Shipped agents

| folder | training | evaluation (float16, as shipped) | as trained (float32) | wall time |
|---|---|---|---|---|
| [`agents/cartpole-swingup-rad`](agents/cartpole-swingup-rad/README.md) | RAD | **1.0** ± 0 | 1 | 1 min |
"""


@pytest.fixture(scope="module")
def promote_script():
    sys.path.insert(0, str(SCRIPTS))
    try:
        import promote_encoders
    finally:
        sys.path.remove(str(SCRIPTS))
    return promote_encoders


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """Two cartpole episodes (125 transitions at action repeat 8, then 5): the probe holds one out."""
    path = tmp_path_factory.mktemp("data") / "cartpole-swingup"
    collect_dataset("cartpole", "swingup", path, transitions=130, image_size=48,
                    render_profile="fast", seed=0, progress=False)
    return path


def encoder(folder: Path, data: Path, *, iterations: int, seed: int, r2_mean: float | None = None) -> Path:
    """Pretrain and probe a tiny encoder; ``r2_mean`` then overrides the measured mean (to pick the branch)."""
    pretrain_encoder(data, folder, iterations=iterations, seed=seed, checkpoint_every=0, **TINY)
    write_probe_to_artifact(folder, probe_encoder(folder, data, device="cpu", precision="fp32"), data)
    if r2_mean is not None:
        config = json.loads((folder / CONFIG_NAME).read_text())
        config["probe"]["r2_mean"] = r2_mean
        (folder / CONFIG_NAME).write_text(json.dumps(config))
    return folder


@pytest.fixture
def shipped(tmp_path, data, promote_script):
    models = tmp_path / "models"
    folder = encoder(models / "cartpole-swingup", data, iterations=2, seed=0, r2_mean=0.3)
    (models / "README.md").write_text(INDEX)
    promote_script.update_index(models / "README.md", folder, json.loads((folder / CONFIG_NAME).read_text()))
    return models


def sha(folder: Path) -> str:
    return json.loads((folder / CONFIG_NAME).read_text())["weights_sha256"]


def test_update_index_keeps_encoder_rows_out_of_the_agents_table(shipped):
    lines = (shipped / "README.md").read_text().splitlines()
    row = next(i for i, line in enumerate(lines) if line.startswith("| [`cartpole-swingup`]"))
    assert lines[row - 1].startswith("|---") and "**0.300**" in lines[row]
    assert lines.index("# Shipped agents") > row
    assert "Not shipped yet:" in lines[row + 2] and "cartpole-swingup," not in lines[row + 2]


def test_a_better_rebuild_is_shipped_and_tabled(shipped, data, tmp_path, promote_script):
    old_sha = sha(shipped / "cartpole-swingup")
    candidate = encoder(tmp_path / "rebuild" / "cartpole-swingup-vpcpm", data, iterations=4, seed=1, r2_mean=0.5)
    promote_script.main([str(candidate), "--models", str(shipped)])

    target = shipped / "cartpole-swingup"
    assert sha(target) == sha(candidate) != old_sha
    _, config = load_encoder(target)  # the weights match their sha256
    assert (target / MODEL_CARD_NAME).read_text() == card_text(config, "models/cartpole-swingup")
    check_model_folder(target)
    assert not [p for p in shipped.iterdir() if p.name.startswith(".")]  # no staging folder left
    index = (shipped / "README.md").read_text()
    assert "**0.500**" in next(line for line in index.splitlines() if line.startswith("| [`cartpole-swingup`]"))
    (row,) = [line for line in index.splitlines() if line.startswith("| `cartpole-swingup` |")]
    cells = [cell.strip() for cell in row.strip("|").split("|")]
    assert cells[1].startswith("2 x 8") and cells[2] == "0.300"
    assert cells[3].startswith("4 x 8") and cells[4] == "0.500" and cells[6] == "**shipped**"
    assert index.index("## Rebuilds") < index.index("## Load one")

    # Again: the candidate is now the shipped encoder, so nothing changes (the row still shows the old one).
    promote_script.main([str(candidate), "--models", str(shipped)])
    assert (shipped / "README.md").read_text() == index


def test_a_worse_rebuild_is_tabled_not_shipped(shipped, data, tmp_path):
    before = {p.name: p.read_bytes() for p in (shipped / "cartpole-swingup").iterdir()}
    candidate = encoder(tmp_path / "worse", data, iterations=3, seed=2, r2_mean=0.1)
    run = subprocess.run([sys.executable, str(SCRIPTS / "promote_encoders.py"), str(candidate), "--models",
                          str(shipped)], capture_output=True, text=True, check=True)
    assert "kept the shipped one" in run.stdout
    assert {p.name: p.read_bytes() for p in (shipped / "cartpole-swingup").iterdir()} == before
    (row,) = [line for line in (shipped / "README.md").read_text().splitlines()
              if line.startswith("| `cartpole-swingup` |")]
    assert "| 0.300 |" in row and "| 0.100 |" in row


def test_probes_of_other_datasets_do_not_compare(shipped, data, tmp_path, promote_script):
    other = tmp_path / "other-data"
    collect_dataset("cartpole", "swingup", other, transitions=130, image_size=48,
                    render_profile="fast", seed=1, progress=False)
    candidate = encoder(tmp_path / "elsewhere", other, iterations=2, seed=3, r2_mean=0.9)
    index = (shipped / "README.md").read_text()
    with pytest.raises(SystemExit, match=r"different datasets.*sb3-vpcpm probe --encoder .*cartpole-swingup"):
        promote_script.main([str(candidate), "--models", str(shipped)])
    assert (shipped / "README.md").read_text() == index and sha(shipped / "cartpole-swingup") != sha(candidate)


def test_only_shipped_tasks_are_replaced(shipped, data, tmp_path, promote_script):
    candidate = encoder(tmp_path / "c", data, iterations=2, seed=4)
    shutil.rmtree(shipped / "cartpole-swingup")
    with pytest.raises(SystemExit, match=r"build_models\.sh"):
        promote_script.main([str(candidate), "--models", str(shipped)])
