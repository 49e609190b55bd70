"""The agents shipped in ``models/agents/``: every folder loads without unpickling anything, matches the sha256 of
every file its config lists, acts in the env its pixel spec names, and its card states the seed, the steps, the
wall time and the evaluation protocol.

The ``test_shipped_*`` tests are parametrized over the folders in ``$SB3_VPCPM_MODELS_DIR/agents`` (default
``<repo>/models/agents``); with none they skip with a reason. The same checks run on an agent exported here, and
fail on broken copies of it for the reason expected.
"""

from __future__ import annotations

import json
import math
import re
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from sb3_vpcpm.agent_format import (
    CONFIG_NAME,
    MODEL_CARD_NAME,
    POLICY_NAME,
    agent_problem,
    agent_weights_dtype,
    parse_agent_config,
)
from sb3_vpcpm.agents import load_agent
from sb3_vpcpm.envs import make_dmc_env
from sb3_vpcpm.training import export_run, train_agent

try:
    from test_models import AGENTS_SUBDIR, MODELS_DIR, MODELS_ENV_VAR
except ImportError:  # tests/ imported as a package
    from tests.test_models import AGENTS_SUBDIR, MODELS_DIR, MODELS_ENV_VAR

AGENTS_DIR = MODELS_DIR / AGENTS_SUBDIR


def agent_params(root: Path) -> list[Any]:
    folders = sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")) if root.is_dir() else []
    if folders:
        return [pytest.param(folder, id=folder.name) for folder in folders]
    reason = (f"no agent in {root} yet: train one (sweeps/agents.yaml), write it with `sb3-vpcpm export RUN "
              f"--out {root}/<task>-<algo>-<encoder>-<mode> --weights-dtype float16 --actor-only "
              f"--encoder-source ../../<its encoder folder>` and add its row to "
              f"models/README.md (or point {MODELS_ENV_VAR} at a folder holding agents/)")
    return [pytest.param(None, id="no-agents", marks=pytest.mark.skip(reason=reason))]


# --------------------------------------------------------------------------------------- the checks
def check_files(folder: Path) -> dict[str, Any]:
    """The config parses and every file it lists is there with its sha256; nothing else is in the folder."""
    config = parse_agent_config((folder / CONFIG_NAME).read_bytes(), folder / CONFIG_NAME)
    problem = agent_problem(folder, config)
    assert problem is None, problem
    present = {p.name for p in folder.iterdir()}
    assert present == {*config["files"], CONFIG_NAME, MODEL_CARD_NAME}, f"{folder}: unlisted files or no card"
    return config



def check_acts(folder: Path, config: dict[str, Any], model: Any) -> None:
    """The agent's name says its task, algorithm and mode; it acts in the env its pixel spec builds."""
    spec, name = config["pixel_spec"], f"{config['pixel_spec']['domain']}-{config['pixel_spec']['task']}"
    assert folder.name.startswith(f"{name}-{config['algo']}-") and folder.name.endswith(f"-{config['mode']}"), (
        f"{folder.name} is not named <task>-<algo>-<encoder>-<mode> ({name}, {config['algo']}, {config['mode']})")
    env = make_dmc_env(spec["domain"], spec["task"], image_size=spec["image_size"],
                       frame_stack=spec["frame_stack"], action_repeat=spec["action_repeat"],
                       camera_id=spec["camera_id"], render_profile=spec["render_profile"])
    try:
        assert env.observation_space == model.observation_space, f"{folder}: not the env its pixel_spec names"
        obs, _ = env.reset(seed=0)
        for _ in range(3):
            action, _ = model.predict(obs, deterministic=True)
            assert env.action_space.contains(action.astype(env.action_space.dtype))
            obs, *_ = env.step(action)
    finally:
        env.close()


def check_card(folder: Path, config: dict[str, Any]) -> None:
    """The card states the seed, the steps, the wall time and the evaluation protocol; a float16 agent's
    evaluation stays within noise of the float32 one (difference of means within three standard errors)."""
    card = (folder / MODEL_CARD_NAME).read_text()
    training, evaluation = config["training"], config["evaluation"]
    assert re.search(rf"environment steps, seed {training['seed']}\b", card), "the seed"
    steps = training["env_steps"]
    assert any(f"{n} environment steps" in card for n in (f"{steps:,}", f"{steps // 1000}k")), "the steps"
    assert "wall time" in card and isinstance(training["wall_time_s"], (int, float))
    assert f"over {evaluation['episodes']} episodes" in card and "deterministic" in card
    assert f"seeded with {evaluation['env_seed']}" in card
    assert len(evaluation["returns"]) == evaluation["episodes"]
    assert evaluation["mean"] == pytest.approx(float(np.mean(evaluation["returns"])))
    reference = config.get("evaluation_float32")
    if agent_weights_dtype(config) != "float32":
        assert reference is not None, f"{folder}: {config['weights_dtype']} weights without the float32 evaluation"
        n = evaluation["episodes"]
        assert n >= 2, f"{folder}: one evaluation episode says nothing about noise; export with --episodes 10"
        assert f"in float32: {reference['mean']:.1f} ±" in card, "the card gives the float32 evaluation"
        # three standard errors of the two means, or 1% of the return, whichever is larger
        noise = max(3 * math.sqrt((evaluation["std"] ** 2 + reference["std"] ** 2) / n), 0.01 * abs(reference["mean"]))
        assert abs(evaluation["mean"] - reference["mean"]) <= noise, (
            f"{folder}: {evaluation['mean']:.1f} with {config['weights_dtype']} weights against "
            f"{reference['mean']:.1f} as trained, more than the noise ({noise:.1f})")


#: How far a replayed deterministic action may be from the recorded one (actions live in [-1, 1]): fp32 on two x86-64
#: CPUs agrees to about 1e-5; software rendering of another Mesa build may move a pixel value.
ACTION_TOLERANCE = 0.02


def check_actions(config: dict[str, Any], model: Any) -> None:
    """The shipped weights give the recorded deterministic actions on the recorded observations, encoder in fp32."""
    from sb3_vpcpm.training import action_check_observations, fp32_encoder

    check = config.get("action_check")
    assert isinstance(check, dict) and check.get("actions"), "no action_check recorded: export the agent again"
    observations = action_check_observations(config["pixel_spec"], check["actions"], check["env_seed"])
    with fp32_encoder(model):
        actions = np.concatenate([model.predict(obs, deterministic=True)[0] for obs in observations])
    worst = float(np.abs(actions - np.asarray(check["actions"])).max())
    assert worst <= ACTION_TOLERANCE, f"the weights act {worst:.4f} away from the recorded actions"


def check_replays(config: dict[str, Any], model: Any) -> None:
    """The shipped weights give the returns the config records, as statistics over the whole fp32 evaluation played
    again: its mean within three standard errors of the two means (or 1% + 1 of the return). Episode by episode does
    not hold across CPUs: episodes are chaotic, and a rounding difference in one action grows into another episode
    (ball_in_cup-catch's third episode: 887 on one CPU, 713 on another). bf16 evaluations are not replayed: they round
    differently on each kind of CPU."""
    from sb3_vpcpm.training import evaluate_agent, fp32_encoder

    recorded = config.get("evaluation_fp32")
    assert isinstance(recorded, dict), "no evaluation_fp32 recorded: export the agent again"
    n = recorded["episodes"]
    with fp32_encoder(model):
        replayed, _ = evaluate_agent(model, config["pixel_spec"], n, recorded["env_seed"])
    noise = max(3 * math.sqrt((np.var(replayed) + recorded["std"] ** 2) / n), 0.01 * abs(recorded["mean"]) + 1.0)
    assert abs(float(np.mean(replayed)) - recorded["mean"]) <= noise, (
        f"the weights return {np.mean(replayed):.1f} ± {np.std(replayed):.1f} over the {n} episodes of the fp32 "
        f"evaluation replayed, which recorded {recorded['mean']:.1f} ± {recorded['std']:.1f}")


def check_agent_folder(folder: Path) -> dict[str, Any]:
    """All the checks (run under the ``no_unpickling`` fixture: loading fails the test if it unpickles)."""
    config = check_files(folder)
    model = load_agent(folder, device="cpu")
    check_acts(folder, config, model)
    check_card(folder, config)
    check_actions(config, model)
    check_replays(config, model)
    return config


# --------------------------------------------------------------------------------------- shipped agents
@pytest.mark.parametrize("folder", agent_params(AGENTS_DIR))
def test_shipped_agent_card_is_its_config_rendered(folder):
    # the card is the one file config.json does not hash: it must be exactly what the config renders
    from sb3_vpcpm.cards import agent_card_text

    config = json.loads((folder / CONFIG_NAME).read_text())
    expected = agent_card_text(config, f"models/{AGENTS_SUBDIR}/{folder.name}")
    assert (folder / MODEL_CARD_NAME).read_text() == expected, (
        f"{folder / MODEL_CARD_NAME} is not its config rendered: write it with sb3_vpcpm.cards.agent_card_text("
        f"config, 'models/{AGENTS_SUBDIR}/{folder.name}'), or export the agent again")


@pytest.mark.parametrize("folder", agent_params(AGENTS_DIR))
def test_shipped_agent(folder, no_unpickling):
    config = check_agent_folder(folder)
    assert agent_weights_dtype(config) == "float16", (
        f"{folder}: models/ ships float16 agents (its size budget): export with --weights-dtype float16")


@pytest.mark.parametrize("folder", agent_params(AGENTS_DIR))
def test_shipped_agent_is_listed_in_the_index(folder):
    index = folder.parent.parent / "README.md"
    rows = [line for line in index.read_text().splitlines() if line.startswith(f"| [`agents/{folder.name}`]")]
    assert len(rows) == 1, f"{index} does not list agents/{folder.name} once: add its row to the agents table"
    config = json.loads((folder / CONFIG_NAME).read_text())
    assert f"**{config['evaluation']['mean']:.1f}** ±" in rows[0], (
        f"{index}: the row of agents/{folder.name} does not give its evaluation ({config['evaluation']['mean']:.1f}, "
        "bold) as its config.json records it")


# --------------------------------------------------------------------------------------- the checks, checked
@pytest.fixture(scope="module")
def agent(tmp_path_factory):
    run = tmp_path_factory.mktemp("run") / "run"
    train_agent("cartpole-swingup", "rad", None, "frozen", env_steps=96, seed=1, out=run, eval_freq=48,
                eval_episodes=1, render_profile="fast", progress_bar=False,
                algo_overrides={"batch_size": 8, "buffer_size": 300, "learning_starts": 8, "image_size": 48,
                                "crop_size": 40},
                policy_overrides={"net_arch": [16], "features_extractor_kwargs": {"n_filters": 4, "n_layers": 2}})
    return export_run(run, tmp_path_factory.mktemp("agents") / "cartpole-swingup-rad-random-frozen", episodes=2,
                      gif=False, weights_dtype="float16")


def test_the_checks_pass_on_an_exported_agent(agent, no_unpickling):
    check_agent_folder(agent)


def test_the_card_gives_what_the_wall_time_leaves_out(agent):
    from sb3_vpcpm.cards import agent_card_text

    config = json.loads((agent / CONFIG_NAME).read_text())
    assert "wall time (" not in agent_card_text(config, "x")
    config["training"]["wall_time_note"] = "the first session uncounted"
    card = agent_card_text(config, "x")
    # then what the run's precisions resolved to
    assert re.search(r"seed 1, \S+ (min|s|h) wall time \(the first session uncounted\), encoder in (fp32|bf16), "
                     r"heads in (fp32|bf16) \|", card)


def test_the_no_unpickling_guard_fires(agent, tmp_path, request):
    from sb3_vpcpm import RAD

    load_agent(agent).save(tmp_path / "model.zip")  # SB3's own zip: cloudpickle inside
    request.getfixturevalue("no_unpickling")
    with pytest.raises(AssertionError, match="something was unpickled"):
        RAD.load(tmp_path / "model.zip")


def _edit(key: str, value: Any):
    def edit(folder: Path) -> None:
        config = json.loads((folder / CONFIG_NAME).read_text())
        config[key] = value(config) if callable(value) else value
        (folder / CONFIG_NAME).write_text(json.dumps(config))
    return edit


def _far(config: dict[str, Any]) -> float:  # well beyond three standard errors of either evaluation
    return 10 * (config["evaluation"]["std"] + config["evaluation_float32"]["std"]) + 50.0


def _other_returns(folder: Path) -> None:
    """Both evaluations moved far, the card rendered again: only playing the episodes again finds it out."""
    from sb3_vpcpm.cards import agent_card_text

    config = json.loads((folder / CONFIG_NAME).read_text())
    far = _far(config)
    for key in ("evaluation", "evaluation_float32", "evaluation_fp32"):
        config[key] = {**config[key], "mean": config[key]["mean"] + far,
                       "returns": [r + far for r in config[key]["returns"]]}
    (folder / CONFIG_NAME).write_text(json.dumps(config))
    (folder / MODEL_CARD_NAME).write_text(agent_card_text(config, str(folder)))


BROKEN = {
    "damaged weights": (lambda f: (f / POLICY_NAME).write_bytes((f / POLICY_NAME).read_bytes()[:-4] + b"\0" * 4),
                        "damaged"),
    "stray file": (lambda f: (f / "model.zip").write_bytes(b"PK"), "unlisted files"),
    "no card": (lambda f: (f / MODEL_CARD_NAME).unlink(), "unlisted files or no card"),
    "misnamed": (lambda f: f.rename(f.with_name("walker-walk-rad-random-frozen")), "is not named"),
    "float16 off by more than noise": (_edit("evaluation", lambda c: {
        **c["evaluation"], "mean": c["evaluation"]["mean"] + _far(c),
        "returns": [r + _far(c) for r in c["evaluation"]["returns"]]}), "more than the noise"),
    "float16 without the float32 evaluation": (_edit("evaluation_float32", None), "without the float32 evaluation"),
    "returns not the weights'": (_other_returns, "episodes of the fp32 evaluation replayed"),
    "actions not the weights'": (_edit("action_check", lambda c: {
        **c["action_check"], "actions": [[a + 0.5 if a < 0.5 else a - 0.5 for a in step]
                                         for step in c["action_check"]["actions"]]}), "away from the recorded actions"),
}


@pytest.mark.parametrize("case", sorted(BROKEN))
def test_the_checks_fail_on_a_broken_agent(agent, tmp_path, no_unpickling, case):
    breakage, message = BROKEN[case]
    folder = Path(shutil.copytree(agent, tmp_path / agent.name))
    breakage(folder)
    if not folder.exists():
        folder = tmp_path / "walker-walk-rad-random-frozen"
    with pytest.raises((AssertionError, ValueError), match=message):
        check_agent_folder(folder)
