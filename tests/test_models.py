"""The encoder artifacts shipped in ``models/``: every folder loads, matches its sha256 and fits the env it names.

The ``test_shipped_*`` tests are parametrized over the folders found at collection time in
``$SB3_VPCPM_MODELS_DIR`` (default ``<repo>/models``). With no folder they skip with a reason; a folder that
is there and broken fails. The other tests run the same checks on artifacts written here with
``save_encoder``: good ones pass, broken ones fail for the reason expected, and a pytest run over a
temporary models dir passes the good folder and fails the broken one.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import os
import subprocess
import sys
import warnings
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import pytest
import torch as th
from stable_baselines3.common.preprocessing import preprocess_obs

from sb3_vpcpm.artifacts import (
    CONFIG_NAME,
    MODEL_CARD_NAME,
    WEIGHTS_NAME,
    check_encoder_compatibility,
    load_encoder,
    save_encoder,
)
from sb3_vpcpm.cards import card_text, shipped_name
from sb3_vpcpm.encoder import PixelEncoder
from sb3_vpcpm.envs import make_dmc_env, parse_task
from sb3_vpcpm.torch_layers import VPCPMExtractor

REPO_ROOT = Path(__file__).resolve().parents[1]
MODELS_ENV_VAR = "SB3_VPCPM_MODELS_DIR"
MODELS_DIR = Path(os.environ.get(MODELS_ENV_VAR, REPO_ROOT / "models"))
#: models/ stays under 100 MB in all (encoders and agents), to keep the repository small.
MAX_MODELS_BYTES = 100_000_000



def _agents_subdir() -> str:
    """The folder of models/ that holds agents, not encoders (tests/test_shipped_agents.py checks them), as
    scripts/model_card.py, which writes the index, names it."""
    spec = importlib.util.spec_from_file_location("model_card", REPO_ROOT / "scripts" / "model_card.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.AGENTS_DIR


AGENTS_SUBDIR = _agents_subdir()


def model_folders(root: Path) -> list[Path]:
    """Artifact folders under ``root`` (hidden folders, e.g. save_encoder's staging ones, are not artifacts, and
    the agents' folder holds agents)."""
    if not root.is_dir():
        return []
    return sorted(path for path in root.iterdir()
                  if path.is_dir() and not path.name.startswith(".") and path.name != AGENTS_SUBDIR)


def model_params(root: Path, explicit: bool) -> list[Any]:
    """One pytest param per folder; a skipped one when there is none, unless ``root`` was asked for and is
    missing (a mistyped ``SB3_VPCPM_MODELS_DIR`` must not pass as "nothing to test")."""
    folders = model_folders(root)
    if folders:
        return [pytest.param(folder, id=folder.name) for folder in folders]
    if explicit and not root.is_dir():
        return [pytest.param(root, id="missing-models-dir")]
    reason = (f"no encoder artifact in {root} yet: build one with scripts/build_models.sh DOMAIN-TASK "
              f"(or point {MODELS_ENV_VAR} at a folder of artifacts)")
    return [pytest.param(None, id="no-models", marks=pytest.mark.skip(reason=reason))]


# --------------------------------------------------------------------------------------- the checks
def check_loads(folder: Path) -> dict[str, Any]:
    """The artifact loads with ``load_encoder`` and its weights file has the sha256 its config records."""
    encoder, config = load_encoder(folder)
    assert isinstance(encoder, PixelEncoder)
    digest = hashlib.sha256((folder / WEIGHTS_NAME).read_bytes()).hexdigest()
    assert digest == config["weights_sha256"], f"{folder / WEIGHTS_NAME}: sha256 {digest} is not the recorded one"
    return config


def check_name(folder: Path, config: dict[str, Any]) -> tuple[str, str]:
    """The folder is named after ``config["pixel_spec"]``, a dm_control suite task: ``<domain>-<task>``, with
    ``-drq`` for a DrQ-matched encoder (pretrained with shift views)."""
    spec = config.get("pixel_spec")
    assert isinstance(spec, dict), f"{folder / CONFIG_NAME} has no pixel_spec: it does not say which env it fits"
    expected = shipped_name(config)
    assert folder.name == expected, f"folder {folder.name!r} holds an encoder of {expected!r}: rename it {expected}"
    assert parse_task(folder.name.removesuffix("-drq")) == (spec["domain"], spec["task"])
    return spec["domain"], spec["task"]


def check_fits_env(folder: Path, config: dict[str, Any]) -> None:
    """The env the artifact names, at its render size, takes the encoder: no compatibility error or warning,
    and a frozen ``VPCPMExtractor`` maps one observation to ``(1, features_dim)`` finite features (in [-1, 1] where
    its projection ends with tanh)."""
    spec = config["pixel_spec"]
    env = make_dmc_env(spec["domain"], spec["task"], seed=0, image_size=spec["image_size"],
                       frame_stack=spec["frame_stack"], action_repeat=spec["action_repeat"],
                       camera_id=spec["camera_id"], render_profile=spec["render_profile"])
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # any mismatch with the env it names is a defect of the artifact
            assert check_encoder_compatibility(config, env.observation_space, env.unwrapped.pixel_spec) == []
        features_dim = config["architecture"]["features_dim"]
        extractor = VPCPMExtractor(env.observation_space, features_dim=features_dim, encoder=folder, freeze=True)
        obs, _ = env.reset(seed=0)
        with th.no_grad():
            features = extractor(preprocess_obs(th.as_tensor(obs)[None], env.observation_space))
    finally:
        env.close()
    assert features.shape == (1, features_dim)
    assert th.isfinite(features).all()
    if extractor.encoder.output_activation == "tanh":  # an encoder ending with its LayerNorm is unbounded
        assert features.abs().max() <= 1.0
    pretrained, _ = load_encoder(folder)
    for key, value in pretrained.state_dict().items():  # the artifact's weights, not a random init
        assert th.equal(extractor.encoder.state_dict()[key], value), key


def _probe_r2_mean(probe: Any) -> float | None:
    """The encoder's mean R^2 in ``config["probe"]`` (flat, as ``sb3-vpcpm probe`` writes it, or nested)."""
    if not isinstance(probe, dict):
        return None
    value = probe.get("encoder", probe)
    value = value.get("r2_mean") if isinstance(value, dict) else None
    return float(value) if isinstance(value, (int, float)) else None


def check_model_card(folder: Path, config: dict[str, Any]) -> None:
    """A ``README.md`` model card; when the config has a probe, the card states its R^2."""
    card_path = folder / MODEL_CARD_NAME
    assert card_path.is_file(), f"{folder} has no {MODEL_CARD_NAME} model card"
    card = card_path.read_text()
    assert card.strip(), f"{card_path} is empty"
    if "probe" not in config:
        return
    assert "R^2" in card or "R²" in card, f"{card_path} does not report the probe's R^2 (config has one)"
    r2 = _probe_r2_mean(config["probe"])
    if r2 is not None:
        shown = {f"{r2:.3f}", f"{r2:.2f}"}
        assert any(text in card for text in shown), f"{card_path} does not state the probe's mean R^2 {r2:.3f}"


def check_model_folder(folder: Path) -> None:
    config = check_loads(folder)
    check_name(folder, config)
    check_model_card(folder, config)
    check_fits_env(folder, config)


# --------------------------------------------------------------------------------------- models/
@pytest.mark.parametrize("folder", model_params(MODELS_DIR, explicit=MODELS_ENV_VAR in os.environ))
def test_shipped_model_loads_with_recorded_sha256(folder):
    check_loads(folder)


@pytest.mark.parametrize("folder", model_params(MODELS_DIR, explicit=MODELS_ENV_VAR in os.environ))
def test_shipped_model_name_matches_pixel_spec(folder):
    check_name(folder, check_loads(folder))


@pytest.mark.parametrize("folder", model_params(MODELS_DIR, explicit=MODELS_ENV_VAR in os.environ))
def test_shipped_model_has_model_card(folder):
    check_model_card(folder, check_loads(folder))


@pytest.mark.parametrize("folder", model_params(MODELS_DIR, explicit=MODELS_ENV_VAR in os.environ))
def test_shipped_model_fits_its_env(folder):
    check_fits_env(folder, check_loads(folder))


@pytest.mark.skipif(not model_folders(MODELS_DIR), reason=f"no encoder artifact in {MODELS_DIR} yet")
def test_shipped_models_total_size():
    total = sum(path.stat().st_size for path in MODELS_DIR.rglob("*") if path.is_file())
    assert total < MAX_MODELS_BYTES, (f"{MODELS_DIR} holds {total / 2**20:.1f} MiB; export agents slim "
                                      "(--actor-only --encoder-source ../../<encoder folder>, docs/hub.md)")


@pytest.mark.parametrize("folder", model_params(MODELS_DIR, explicit=MODELS_ENV_VAR in os.environ))
def test_shipped_model_is_listed_in_the_index(folder):
    """models/README.md has a row for the folder with its probe R^2, as scripts/model_card.py writes it."""
    config = check_loads(folder)
    index = folder.parent / "README.md"
    assert index.is_file(), f"{folder.parent} has no README.md index: run scripts/model_card.py {folder}"
    rows = [line for line in index.read_text().splitlines() if line.startswith(f"| [`{folder.name}`]")]
    assert len(rows) == 1, f"{index} does not list {folder.name} once: run scripts/model_card.py {folder}"
    r2 = _probe_r2_mean(config.get("probe"))
    if r2 is not None:
        assert f"**{r2:.3f}**" in rows[0], f"{index}: the row of {folder.name} does not state R^2 {r2:.3f}"


# --------------------------------------------------------------------------------------- the checks, tested
PROBE = {"r2_mean": 0.6131, "random_r2_mean": 0.301, "r2": [0.7, 0.5262]}
CARD = "# cartpole-swingup encoder\n\n## Probe\n\n| state | encoder R^2 |\n|---|---|\n| **mean** | **0.613** |\n"


def write_model(root: Path, name: str = "cartpole-swingup", *, seed: int = 0, card: str | None = CARD,
                probe: dict[str, Any] | None = PROBE, **spec: Any) -> Path:
    """A tiny artifact like the shipped ones: 40x40 crops of 48x48 fast renders, probe and card."""
    domain, task = name.split("-") if "-" in name else (name, "swingup")
    pixel_spec = dict(domain=domain, task=task, image_size=48, frame_stack=3, action_repeat=8, camera_id=0,
                      render_profile="fast")
    pixel_spec.update(spec)
    config: dict[str, Any] = {"pixel_spec": pixel_spec, "objective": {"name": "vpcpm"}}
    if probe is not None:
        config["probe"] = probe
    th.manual_seed(seed)
    encoder = PixelEncoder((9, 40, 40), features_dim=16, n_filters=8, n_layers=2)
    return save_encoder(encoder, root / name, config, model_card=card, dtype=th.float16)


def _edit_config(folder: Path, **changes: Any) -> None:
    config = json.loads((folder / CONFIG_NAME).read_text())
    config.update(changes)
    (folder / CONFIG_NAME).write_text(json.dumps(config))


def test_model_params_skip_without_folders(tmp_path):
    (tmp_path / "README.md").write_text("# models\n")
    (tmp_path / ".cartpole-swingup.tmp-x").mkdir()  # an interrupted save_encoder leaves no artifact
    for root, explicit in ((tmp_path, True), (tmp_path, False), (tmp_path / "absent", False)):
        (param,) = model_params(root, explicit)
        assert param.id == "no-models" and param.marks[0].name == "skip"
        assert "scripts/build_models.sh" in param.marks[0].kwargs["reason"]
    (param,) = model_params(tmp_path / "absent", explicit=True)
    assert param.id == "missing-models-dir" and not param.marks
    write_model(tmp_path)
    assert [param.id for param in model_params(tmp_path, explicit=True)] == ["cartpole-swingup"]


@pytest.mark.parametrize("probe, card", [(PROBE, CARD), (None, "# an encoder\n"),
                                         ({"encoder": {"r2_mean": 0.5}}, "Probe R^2: 0.50 vs 0.20\n")])
def test_checks_pass_on_a_good_artifact(tmp_path, probe, card):
    folder = write_model(tmp_path, probe=probe, card=card)
    check_model_folder(folder)
    assert check_name(folder, check_loads(folder)) == ("cartpole", "swingup")


def _break_sha(folder: Path) -> None:
    _edit_config(folder, weights_sha256="0" * 64)


def _break_weights(folder: Path) -> None:
    data = bytearray((folder / WEIGHTS_NAME).read_bytes())
    data[-1] ^= 0xFF  # one weight changes: the header still parses, only the sha256 can tell
    (folder / WEIGHTS_NAME).write_bytes(bytes(data))


BROKEN = {  # name: (how the folder is written, how it is then broken, expected error)
    "sha-mismatch": (dict(), _break_sha, "sha256"),
    "corrupted-weights": (dict(), _break_weights, "sha256"),
    "weights-missing": (dict(), lambda f: (f / WEIGHTS_NAME).unlink(), "missing"),
    "wrong-folder-name": (dict(name="cartpole-balance", task="swingup"), None, "rename it cartpole-swingup"),
    "not-a-suite-task": (dict(name="cartpole-dance"), None, "Unknown task"),
    "no-pixel-spec": (dict(), lambda f: _edit_config(f, pixel_spec=None), "no pixel_spec"),
    "no-model-card": (dict(card=None), None, "no README.md"),
    "card-without-r2": (dict(card="# cartpole-swingup encoder\n"), None, "R\\^2"),
    "card-with-another-r2": (dict(card=CARD.replace("0.613", "0.713")), None, "mean R\\^2 0.613"),
    "renders-smaller-than-encoder": (dict(image_size=32), None, "smaller observations"),
    "frame-stack-mismatch": (dict(frame_stack=2), None, "channels"),
}


@pytest.mark.parametrize("case", list(BROKEN))
def test_checks_fail_on_a_broken_artifact(tmp_path, case):
    write_kwargs, breakage, message = BROKEN[case]
    folder = write_model(tmp_path, **write_kwargs)
    if breakage is not None:
        breakage(folder)
    with pytest.raises((AssertionError, ValueError, FileNotFoundError, UserWarning), match=message):
        check_model_folder(folder)


def test_pytest_run_over_a_models_dir_fails_on_the_broken_folder(tmp_path):
    models = tmp_path / "models"
    write_model(models, "cartpole-swingup")
    _break_sha(write_model(models, "ball_in_cup-catch", seed=1))
    report = tmp_path / "report.xml"
    env = {**os.environ, MODELS_ENV_VAR: str(models), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    result = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-k", "shipped", f"--junitxml={report}",
         str(Path(__file__).relative_to(REPO_ROOT))],
        cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=300,
    )
    outcomes = {}
    for case in ET.parse(report).getroot().iter("testcase"):
        failed = case.find("failure") is not None or case.find("error") is not None
        outcomes[case.get("name")] = "skipped" if case.find("skipped") is not None else (
            "failed" if failed else "passed")
    assert result.returncode == 1, result.stdout + result.stderr
    shipped = ("loads_with_recorded_sha256", "name_matches_pixel_spec", "has_model_card", "fits_its_env")
    for test in shipped:
        assert outcomes[f"test_shipped_model_{test}[cartpole-swingup]"] == "passed", outcomes
        assert outcomes[f"test_shipped_model_{test}[ball_in_cup-catch]"] == "failed", outcomes
    assert outcomes["test_shipped_models_total_size"] == "passed"
    assert "skipped" not in outcomes.values()


def _full_config(folder: Path, r2: float) -> None:
    """The fields a real pretraining run records, which scripts/model_card.py reads."""
    _edit_config(folder, dataset={"transitions": 25000}, iterations=2500, image_size=40, frame_stack=3,
                 device="cpu", precision="bf16", training={"batch_size": 128, "wall_time_s": 845.0},
                 probe={"r2_mean": r2, "random_r2_mean": 0.1, "r2": [r2, r2], "random_r2": [0.1, 0.1],
                        "state_names": ["position[0]", "velocity[0]"], "alpha": 10.0, "alpha_selection": "cv"})


def test_model_card_script_writes_card_sections_and_index_rows(tmp_path):
    models = tmp_path / "models"
    folders = [write_model(models, name, seed=i, card="# a stale hand-made card\n")
               for i, (name, r2) in enumerate((("cartpole-swingup", 0.613), ("finger-spin", 0.5)))]
    for folder, r2 in zip(folders, (0.613, 0.5)):
        _full_config(folder, r2)
    index = models / "README.md"
    index.write_text("| folder | x |\n|---|---|\n| [`cartpole-swingup`](cartpole-swingup/README.md) | STALE-ROW |\n\n"
                     "Not shipped yet: the other tasks;\n`scripts/build_models.sh TASK` builds each.\n")
    script = REPO_ROOT / "scripts" / "model_card.py"
    for _ in range(2):  # a second run changes nothing
        for folder in folders:
            subprocess.run([sys.executable, str(script), str(folder)], check=True, capture_output=True)
        cards = [(folder / MODEL_CARD_NAME).read_text() for folder in folders]
        text = index.read_text()
        assert text.count("| [`cartpole-swingup`]") == 1 and text.count("| [`finger-spin`]") == 1
        assert "STALE-ROW" not in text and "**0.613** / 0.100" in text and "2500 x 128" in text and "14 min" in text
        assert "Not shipped yet: reacher-easy, cheetah-run, walker-walk, ball_in_cup-catch;" in text
        for folder, card in zip(folders, cards):
            assert card == card_text(json.loads((folder / CONFIG_NAME).read_text()), f"models/{folder.name}")
            assert "stale" not in card and card.count("## Use it") == 1 and card.count("## How it was built") == 1
            assert f'encoder = "models/{folder.name}"' in card and "vpcpm_policy_kwargs(encoder, freeze=True)" in card
            # the card shows the commands that made this folder (not a script of this repository, which the
            # shipped cartpole-swingup encoder, a 6000-iteration rebuild, did not come from)
            assert "--iterations 2500 --batch-size 128" in card and "build_models.sh" not in card
            assert card.index("## Use it") < card.index("## Probe")  # before the probe section
        for folder in folders:
            check_model_folder(folder)
    subprocess.run([sys.executable, str(script), str(folders[0])], check=True, capture_output=True)
    assert [(folder / MODEL_CARD_NAME).read_text() for folder in folders] == cards


def test_model_card_script_needs_a_probe(tmp_path):
    folder = write_model(tmp_path / "models", probe=None)
    result = subprocess.run([sys.executable, str(REPO_ROOT / "scripts" / "model_card.py"), str(folder)],
                            capture_output=True, text=True)
    assert result.returncode == 2 and "sb3-vpcpm probe" in result.stderr
