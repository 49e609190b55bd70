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
from sb3_vpcpm.errors import VPCPMError
from sb3_vpcpm.pretraining.collect import collect_dataset
from sb3_vpcpm.pretraining.probe import probe_encoder, write_probe_to_artifact
from sb3_vpcpm.pretraining.trainer import pretrain_encoder

try:
    from conftest import import_script
    from test_models import check_model_folder
except ImportError:  # rootdir-relative imports
    from tests.conftest import import_script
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
    return import_script("promote_encoders")


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """Two cartpole episodes (125 transitions at action repeat 8, then 5): the probe holds one out."""
    path = tmp_path_factory.mktemp("data") / "cartpole-swingup"
    collect_dataset("cartpole", "swingup", path, transitions=130, image_size=48,
                    render_profile="fast", seed=0, progress=False)
    return path


def encoder(folder: Path, data: Path, *, iterations: int, seed: int, r2_mean: float | None = None,
            probe_file: Path | None = None) -> Path:
    """Pretrain and probe a tiny encoder; ``r2_mean`` then overrides the measured mean (to pick the branch). With
    ``probe_file`` the probe goes there, as the sweep's probe job writes it, instead of into the artifact."""
    pretrain_encoder(data, folder, iterations=iterations, seed=seed, checkpoint_every=0, **TINY)
    result = probe_encoder(folder, data, device="cpu", precision="fp32")
    if r2_mean is not None:
        result.r2_mean = r2_mean
    if probe_file is None:
        write_probe_to_artifact(folder, result, data)
    else:
        probe_file.parent.mkdir(parents=True, exist_ok=True)
        probe_file.write_text(json.dumps(result.to_dict()))
    return folder


def sweep_root(root: Path, data: Path, *, r2_mean: float, seed: int = 1) -> Path:
    """What ``sb3-vpcpm sweep`` leaves: encoders/<id> (next to its .train log folder) and probes/<id>.json."""
    encoder(root / "encoders" / "cartpole-swingup-vpcpm", data, iterations=4, seed=seed, r2_mean=r2_mean,
            probe_file=root / "probes" / "cartpole-swingup-vpcpm.json")
    assert (root / "encoders" / "cartpole-swingup-vpcpm.train").is_dir()
    return root


@pytest.fixture
def shipped(tmp_path, data, promote_script):
    models = tmp_path / "models"
    folder = encoder(models / "cartpole-swingup", data, iterations=2, seed=0, r2_mean=0.3)
    shutil.rmtree(models / "cartpole-swingup.train")
    (models / "README.md").write_text(INDEX)
    promote_script.update_index(models / "README.md", folder, json.loads((folder / CONFIG_NAME).read_text()))
    return models


def sha(folder: Path) -> str:
    return json.loads((folder / CONFIG_NAME).read_text())["weights_sha256"]


def snapshot(models: Path) -> dict[str, bytes]:
    return {str(p.relative_to(models)): p.read_bytes() for p in sorted(models.rglob("*")) if p.is_file()}


def rebuild_rows(models: Path) -> list[list[str]]:
    lines = (models / "README.md").read_text().splitlines()
    return [[cell.strip() for cell in line.strip("|").split("|")] for line in lines
            if line.startswith("| `cartpole-swingup` |")]


def test_update_index_keeps_encoder_rows_out_of_the_agents_table(shipped):
    lines = (shipped / "README.md").read_text().splitlines()
    row = next(i for i, line in enumerate(lines) if line.startswith("| [`cartpole-swingup`]"))
    assert lines[row - 1].startswith("|---") and "**0.300**" in lines[row]
    assert lines.index("# Shipped agents") > row
    assert "Not shipped yet:" in lines[row + 2] and "cartpole-swingup," not in lines[row + 2]


def test_a_better_rebuild_from_a_sweep_is_shipped_and_tabled(shipped, data, tmp_path, promote_script):
    old_sha = sha(shipped / "cartpole-swingup")
    root = sweep_root(tmp_path / "sweep", data, r2_mean=0.5)
    candidate = root / "encoders" / "cartpole-swingup-vpcpm"
    promote_script.main([str(root), "--models", str(shipped)])

    target = shipped / "cartpole-swingup"
    assert sha(target) == sha(candidate) != old_sha
    _, config = load_encoder(target)  # the weights match their sha256
    assert config["probe"]["r2_mean"] == 0.5  # the sweep's probe, recorded in the shipped config
    assert (target / MODEL_CARD_NAME).read_text() == card_text(config, "models/cartpole-swingup")
    check_model_folder(target)
    # no staging folder left (the lock files of the jobs that wrote the folders, `.NAME.lock`, stay: see fileio)
    assert not [p for p in shipped.iterdir() if p.name.startswith(".") and p.is_dir()]
    index = (shipped / "README.md").read_text()
    assert "**0.500**" in next(line for line in index.splitlines() if line.startswith("| [`cartpole-swingup`]"))
    (cells,) = rebuild_rows(shipped)
    assert cells[1] == f"`{candidate}`" and cells[2].startswith("2 x 8") and cells[3].startswith("4 x 8")
    assert cells[4:6] == ["0.300", "0.500"] and cells[7] == "**shipped**"
    assert index.index("## Rebuilds") < index.index("## Load one")

    # Again: the candidate is now the shipped encoder, so nothing changes (the row still shows the old one).
    promote_script.main([str(root), "--models", str(shipped)])
    assert (shipped / "README.md").read_text() == index


def test_a_worse_rebuild_is_tabled_not_shipped_and_keeps_earlier_rows(shipped, data, tmp_path):
    better = encoder(tmp_path / "better", data, iterations=3, seed=2, r2_mean=0.4)
    worse = encoder(tmp_path / "worse", data, iterations=3, seed=3, r2_mean=0.35)
    run = subprocess.run([sys.executable, str(SCRIPTS / "promote_encoders.py"), str(better), str(worse),
                          "--models", str(shipped)], capture_output=True, text=True, check=True)
    assert "kept the shipped one" in run.stdout
    # the second candidate is compared with the first, which replaced the shipped one
    assert sha(shipped / "cartpole-swingup") == sha(better)
    rows = {cells[1]: cells for cells in rebuild_rows(shipped)}
    assert rows[f"`{better}`"][4:6] == ["0.300", "0.400"] and rows[f"`{better}`"][7] == "**shipped**"
    assert rows[f"`{worse}`"][4:6] == ["0.400", "0.350"] and rows[f"`{worse}`"][7] == "kept the shipped one"


def test_nothing_is_shipped_unless_every_candidate_checks_out(shipped, data, tmp_path, promote_script):
    good = encoder(tmp_path / "good", data, iterations=2, seed=4, r2_mean=0.9)
    other = tmp_path / "other-data"
    collect_dataset("cartpole", "swingup", other, transitions=130, image_size=48, render_profile="fast", seed=1,
                    progress=False)
    elsewhere = encoder(tmp_path / "elsewhere", other, iterations=2, seed=3, r2_mean=0.9)
    before = snapshot(shipped)
    with pytest.raises(SystemExit, match=r"differ in dataset_fingerprint.*sb3-vpcpm probe --encoder .*elsewhere"):
        promote_script.main([str(good), str(elsewhere), "--models", str(shipped)])
    damaged = encoder(tmp_path / "damaged", data, iterations=2, seed=5, r2_mean=0.9)
    weights = damaged / "encoder.safetensors"
    weights.write_bytes(weights.read_bytes()[:-1] + bytes([weights.read_bytes()[-1] ^ 0xFF]))
    with pytest.raises(VPCPMError, match="sha256"):
        promote_script.main([str(good), str(damaged), "--models", str(shipped)])
    (tmp_path / "running-sweep" / "encoders" / "cartpole-swingup-vpcpm.train").mkdir(parents=True)
    with pytest.raises(SystemExit, match="no finished encoder"):
        promote_script.main([str(good), str(tmp_path / "running-sweep"), "--models", str(shipped)])
    assert snapshot(shipped) == before


def test_dry_run_writes_nothing(shipped, data, tmp_path, promote_script, capsys):
    candidate = encoder(tmp_path / "c", data, iterations=2, seed=6, r2_mean=0.8)
    before = snapshot(shipped)
    promote_script.main([str(candidate), "--models", str(shipped), "--dry-run"])
    assert "**shipped**" in capsys.readouterr().out and snapshot(shipped) == before


def test_only_shipped_tasks_are_replaced(shipped, data, tmp_path, promote_script):
    candidate = encoder(tmp_path / "c", data, iterations=2, seed=4)
    shutil.rmtree(shipped / "cartpole-swingup")
    with pytest.raises(SystemExit, match=r"build_models\.sh"):
        promote_script.main([str(candidate), "--models", str(shipped)])


def other_data(path: Path, seed: int) -> Path:
    """Cartpole data of another collection seed: what the same seed collected on another CPU looks like."""
    collect_dataset("cartpole", "swingup", path, transitions=130, image_size=48, render_profile="fast", seed=seed,
                    progress=False)
    return path


def test_reprobe_compares_a_rebuild_on_other_data_on_its_data(shipped, data, tmp_path, promote_script):
    """--reprobe probes the shipped encoder on the candidate's data with the candidate's settings; the data is
    found from the sweep's layout (the probe JSON names no path, and the path the candidate was trained on is
    gone, as a sweep's relative one is when run from elsewhere)."""
    root = tmp_path / "sweep"
    other = other_data(root / "data" / "cartpole-swingup", seed=1)
    elsewhere = tmp_path / "moved" / "cartpole-swingup"
    shutil.copytree(other, elsewhere)
    encoder(root / "encoders" / "cartpole-swingup-vpcpm", elsewhere, iterations=3, seed=3, r2_mean=0.9,
            probe_file=root / "probes" / "cartpole-swingup-vpcpm.json")
    shutil.rmtree(elsewhere)
    assert "dataset_path" not in json.loads((root / "probes" / "cartpole-swingup-vpcpm.json").read_text())
    before = snapshot(shipped)
    with pytest.raises(SystemExit, match=r"differ in dataset_fingerprint.*--reprobe"):
        promote_script.main([str(root), "--models", str(shipped)])
    promote_script.main([str(root), "--models", str(shipped), "--reprobe", "--dry-run"])
    assert snapshot(shipped) == before

    expected = probe_encoder(shipped / "cartpole-swingup", other)
    promote_script.main([str(root), "--models", str(shipped), "--reprobe"])
    (cells,) = rebuild_rows(shipped)
    assert cells[4] == f"{expected.r2_mean:.3f} (re-probed)" and cells[5] == "0.900" and cells[7] == "**shipped**"
    assert sha(shipped / "cartpole-swingup") == sha(root / "encoders" / "cartpole-swingup-vpcpm")


def test_reprobes_are_shared_and_a_winner_is_reprobed_before_anything_ships(shipped, data, tmp_path,
                                                                            promote_script, monkeypatch):
    other, third = other_data(tmp_path / "d1", seed=1), other_data(tmp_path / "d2", seed=2)
    losers = [encoder(tmp_path / f"loser{i}", other, iterations=2, seed=10 + i, r2_mean=-5.0) for i in range(2)]
    first = encoder(tmp_path / "first", other, iterations=2, seed=12, r2_mean=0.9)
    second = encoder(tmp_path / "second", third, iterations=2, seed=13, r2_mean=0.95)
    calls = []

    def counting_probe(encoder, data, **kwargs):
        calls.append((Path(encoder).name, Path(data).name))
        assert snapshot(shipped) == before  # every re-probe comes before anything is shipped
        return probe_encoder(encoder, data, **kwargs)

    before = snapshot(shipped)
    monkeypatch.setattr(promote_script, "probe_encoder", counting_probe)
    promote_script.main([*map(str, [*losers, first, second]), "--models", str(shipped), "--reprobe"])
    # the losers share one re-probe of the shipped encoder; the second is compared with the first, re-probed
    assert calls == [("cartpole-swingup", "d1"), ("first", "d2")]
    rows = {cells[1]: cells for cells in rebuild_rows(shipped)}
    assert [rows[f"`{c}`"][7] for c in losers] == ["kept the shipped one"] * 2
    assert rows[f"`{first}`"][7] == rows[f"`{second}`"][7] == "**shipped**"
    assert rows[f"`{second}`"][4] == f"{probe_encoder(first, third).r2_mean:.3f} (re-probed)"
    assert sha(shipped / "cartpole-swingup") == sha(second)


def test_reprobe_needs_the_candidates_data(shipped, data, tmp_path, promote_script):
    other = other_data(tmp_path / "other-data", seed=1)
    candidate = encoder(tmp_path / "elsewhere", other, iterations=2, seed=3, r2_mean=0.9)
    shutil.rmtree(other)
    before = snapshot(shipped)
    with pytest.raises(SystemExit, match=r"--reprobe needs the dataset .*elsewhere.*collect it again"):
        promote_script.main([str(candidate), "--models", str(shipped), "--reprobe"])
    assert snapshot(shipped) == before


def test_an_encoder_that_a_shipped_agent_references_is_not_replaced(shipped, data, tmp_path, promote_script):
    # an agent exported with --encoder-source ../../cartpole-swingup: only its config matters here
    agent = shipped / "agents" / "cartpole-swingup-rad-vpcpm-frozen"
    agent.mkdir(parents=True)
    reference = {"source": "../../cartpole-swingup", "sha256": sha(shipped / "cartpole-swingup")}
    (agent / CONFIG_NAME).write_text(json.dumps({
        "format": "sb3_vpcpm-agent", "format_version": 2, "files": {"policy.safetensors": "0" * 64},
        "critics": False, "encoder_weights": "referenced",
        "policy_kwargs": {"features_extractor_kwargs": {"encoder": {"encoder_reference": reference}}}}))
    before = snapshot(shipped)
    root = sweep_root(tmp_path / "sweep", data, r2_mean=0.5)
    with pytest.raises(SystemExit, match=r"leave their frozen encoder to .*cartpole-swingup, which a rebuild would"):
        promote_script.main([str(root), "--models", str(shipped)])
    assert snapshot(shipped) == before, "nothing shipped, no row written"
    # an agent that stores its encoder does not hold the rebuild back
    (agent / CONFIG_NAME).write_text((agent / CONFIG_NAME).read_text().replace('"referenced"', '"stored"'))
    promote_script.main([str(root), "--models", str(shipped)])
    assert sha(shipped / "cartpole-swingup") == sha(root / "encoders" / "cartpole-swingup-vpcpm")


def test_an_unpacked_paper_scale_artifact_is_read_with_its_probe_beside_it(shipped, data, tmp_path, promote_script):
    # scripts/paper_scale.sh's TASK.tar unpacks into models/TASK/ and models/TASK.probe.json
    folder = tmp_path / "paper" / "models" / "cartpole-swingup"
    encoder(folder, data, iterations=3, seed=2, r2_mean=0.6, probe_file=folder.with_name("cartpole-swingup.probe.json"))
    promote_script.main([str(folder), "--models", str(shipped)])
    assert sha(shipped / "cartpole-swingup") == sha(folder)
    assert json.loads((shipped / "cartpole-swingup" / CONFIG_NAME).read_text())["probe"]["r2_mean"] == 0.6


def test_rows_rewritten_by_hand_stay_distinct(shipped, promote_script):
    """Two rows of one folder whose rebuild cells were rewritten into descriptions with backticks of their own
    (a committed table should not show a machine's paths) must stay two rows when a third is added."""
    index = shipped / "README.md"
    first = "| `cartpole-swingup` | the 4x rebuild (`sweeps/x.yaml`), at 6000 | a | b | 0.1 | 0.2 | r | s |"
    second = "| `cartpole-swingup` | the 4x rebuild (`sweeps/x.yaml`), run to 10000 | a | b | 0.2 | 0.3 | r | s |"
    promote_script.update_rebuilds(index, ("cartpole-swingup", "/runs/one"), first)
    promote_script.update_rebuilds(index, ("cartpole-swingup", "/runs/two"), second)
    third = "| `cartpole-swingup` | `/runs/three` | a | b | 0.3 | 0.4 | r | s |"
    promote_script.update_rebuilds(index, ("cartpole-swingup", "/runs/three"), third)
    lines = index.read_text().splitlines()
    assert first in lines and second in lines and third in lines
    again = third.replace("0.4", "0.5")  # the same rebuild again replaces its row
    promote_script.update_rebuilds(index, ("cartpole-swingup", "/runs/three"), again)
    lines = index.read_text().splitlines()
    assert again in lines and third not in lines and first in lines and second in lines
