"""Slim agent folders: an agent for acting only (no critics) and a frozen encoder left to the artifact it was
trained with (``sb3-vpcpm export --actor-only --encoder-source``), as ``models/agents/`` ships them. They act as the
full folder does, load without unpickling, check the referenced artifact's sha256, refuse to train, and reach the
hub only with a hub encoder."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest
import torch as th
from click.testing import CliRunner
from huggingface_hub import constants
from stable_baselines3 import SAC

from sb3_vpcpm import agent_format
from sb3_vpcpm import hub as sb3_hub
from sb3_vpcpm.agent_format import POLICY_NAME
from sb3_vpcpm.agents import ActingOnlySAC, load_agent, save_agent, to_stock_sac
from sb3_vpcpm.artifacts import save_encoder, weights_header
from sb3_vpcpm.cli import main
from sb3_vpcpm.encoder import PixelEncoder
from sb3_vpcpm.envs import make_dmc_env
from sb3_vpcpm.errors import IncompatibleError, IntegrityError, InvalidArgumentError, VPCPMError
from sb3_vpcpm.hub import push_agent, push_encoder
from sb3_vpcpm.training import export_run, train_agent

try:
    from test_hub import RecordingHfApi, hub  # hub: the loopback fake hub fixture
    from test_shipped_agents import check_agent_folder
except ImportError:  # tests/ imported as a package
    from tests.test_hub import RecordingHfApi, hub  # noqa: F401
    from tests.test_shipped_agents import check_agent_folder

SPEC = dict(domain="cartpole", task="swingup", image_size=48, frame_stack=3, action_repeat=8, camera_id=0,
            render_profile="fast")
TINY = dict(algo_overrides={"batch_size": 8, "buffer_size": 300, "learning_starts": 8, "image_size": 48,
                            "crop_size": 40},
            policy_overrides={"net_arch": [16]})


def _encoder(folder: Path, seed: int) -> Path:
    th.manual_seed(seed)
    return save_encoder(PixelEncoder((9, 40, 40), features_dim=8, n_filters=4, n_layers=2), folder,
                        {"pixel_spec": SPEC, "objective": "vpcpm",
                         "training": {"augmentation": {"name": "random_crop", "size": 40}}})


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    """A models/ folder: the encoder and a frozen RAD run trained on it."""
    root = tmp_path_factory.mktemp("models")
    _encoder(root / "cartpole-swingup", seed=0)
    run = tmp_path_factory.mktemp("run") / "run"
    train_agent("cartpole-swingup", "rad", str(root / "cartpole-swingup"), "frozen", env_steps=96, seed=1, out=run,
                eval_freq=48, eval_episodes=1, render_profile="fast", progress_bar=False, **TINY)
    return root, run


@pytest.fixture(scope="module")
def full(models):
    root, run = models
    return export_run(run, root / "agents" / "full", episodes=2, gif=False)


@pytest.fixture(scope="module")
def slim(models):
    root, run = models
    out = root / "agents" / "cartpole-swingup-rad-vpcpm-frozen"
    result = CliRunner().invoke(main, ["export", str(run), "--out", str(out), "--episodes", "2", "--no-gif",
                                       "--weights-dtype", "float16", "--actor-only",
                                       "--encoder-source", "../../cartpole-swingup"])
    assert result.exit_code == 0, result.output
    return out


def _obs():
    env = make_dmc_env("cartpole", "swingup", image_size=48, render_profile="fast")
    obs, _ = env.reset(seed=0)
    env.close()
    return obs


def _actions(model, n=5):
    env = make_dmc_env("cartpole", "swingup", image_size=48, render_profile="fast")
    obs, _ = env.reset(seed=0)
    actions = []
    for _ in range(n):
        action, _ = model.predict(obs, deterministic=True)
        actions.append(action)
        obs, *_ = env.step(action)
    env.close()
    return actions


def test_a_slim_agent_holds_the_actor_alone_and_acts_like_the_full_one(full, slim, no_unpickling):
    config = json.loads((slim / "config.json").read_text())
    assert config["critics"] is False and config["encoder_weights"] == "referenced"
    reference = config["policy_kwargs"]["features_extractor_kwargs"]["encoder"]["encoder_reference"]
    assert reference["source"] == "../../cartpole-swingup" and config["encoder"]["spec"] == "../../cartpole-swingup"
    stored = {k for k in weights_header(slim / POLICY_NAME) if k != "__metadata__"}
    assert stored and all(k.startswith("actor.") for k in stored), sorted(stored)
    everything = {k for k in weights_header(full / POLICY_NAME) if k != "__metadata__"}
    assert stored < everything and any(".features_extractor.encoder." in k for k in everything)
    assert (slim / POLICY_NAME).stat().st_size < 0.3 * (full / POLICY_NAME).stat().st_size
    agent, reference_agent = load_agent(slim), load_agent(full)
    assert agent.acting_only and not reference_agent.acting_only
    assert agent.replay_buffer.buffer_size <= SPEC["frame_stack"] + 1, "acting only: no buffer of the run's size"
    # the conv layers are the artifact's, bit for bit (the critic's projection is not stored: the actor has its
    # own); the actor, its projection included, is the full agent's rounded to float16
    convs = agent.policy.critic.features_extractor.encoder.convs.state_dict()
    assert all(th.equal(v, reference_agent.policy.critic.features_extractor.encoder.convs.state_dict()[k])
               for k, v in convs.items())
    assert any(k.startswith("actor.features_extractor.head.") for k in stored)
    actor, original = agent.policy.actor.state_dict(), reference_agent.policy.actor.state_dict()
    assert all(th.equal(actor[k], original[k].half().float()) for k in actor if actor[k].is_floating_point())
    for a, b in zip(_actions(agent), _actions(reference_agent)):
        assert a == pytest.approx(b, abs=1e-2)
    # the float16 evaluation is within noise of the float32 one, the card says what the folder holds
    config = check_agent_folder(slim)
    card = (slim / "README.md").read_text()
    assert "actor only" in card and "state dict: actor, in float16" in card
    assert f"artifact `../../cartpole-swingup`, whose weights must have the sha256 the agent was trained with " \
           f"(`{reference['sha256']}`)" in card


def test_a_slim_agent_refuses_to_train(models, full, slim):
    env = make_dmc_env("cartpole", "swingup", image_size=48, render_profile="fast")
    with pytest.raises(VPCPMError, match="holds the actor only"):
        load_agent(slim, env=env)
    agent = load_agent(slim)
    agent.set_env(env)
    with pytest.raises(VPCPMError, match="cannot learn"):
        agent.learn(16)
    env.close()
    with pytest.raises(VPCPMError, match="cannot resume training"):
        save_agent(load_agent(models[0] / "agents" / "full"), models[0] / "x", critics=False)
    # its untrained critics never pass for trained ones: not saved with critics, no stock SAC that trains
    with pytest.raises(VPCPMError, match="saved for acting only"):
        save_agent(agent, models[0] / "x", optimizers=False)
    env = make_dmc_env("cartpole", "swingup", image_size=48, render_profile="fast")
    with pytest.raises(VPCPMError, match="does not train"):
        to_stock_sac(agent, env)
    env.close()
    assert not (models[0] / "x").exists()
    again = save_agent(agent, models[0] / "agents" / "again", optimizers=False, critics=False)
    for a, b in zip(_actions(load_agent(again)), _actions(agent)):
        assert a == pytest.approx(b, abs=1e-6)
    sac = to_stock_sac(agent)
    assert isinstance(sac, ActingOnlySAC)
    assert sac.replay_buffer.buffer_size == agent.settings.frame_stack + 1, "it acts only: no buffer of the run's size"
    assert sac.predict(_obs(), deterministic=True)[0] == pytest.approx(
        agent.predict(_obs(), deterministic=True)[0], abs=1e-5)
    # its critics are random: SB3's learn and zip would pass them for trained ones
    env = make_dmc_env("cartpole", "swingup", image_size=48, render_profile="fast")
    sac.set_env(env)
    with pytest.raises(VPCPMError, match="cannot learn"):
        sac.learn(16)
    env.close()
    with pytest.raises(VPCPMError, match="share the agent folder itself"):
        sac.save(models[0] / "x.zip")
    assert not (models[0] / "x.zip").exists()
    assert type(to_stock_sac(load_agent(models[0] / "agents" / "full"))) is SAC, "a full agent gives SB3's own"


def test_a_referenced_encoder_with_critics_continues_training(models, tmp_path):
    root, run = models
    out = root / "agents" / "with-critics"
    export_run(run, out, episodes=1, gif=False, encoder_source="../../cartpole-swingup")
    header = weights_header(out / POLICY_NAME)
    assert not any(".encoder.convs." in k for k in header)  # the artifact's, referenced
    assert any("critic_target.features_extractor.encoder.head." in k for k in header)  # trained: stored
    env = make_dmc_env("cartpole", "swingup", image_size=48, render_profile="fast")
    model = load_agent(out, env=env)
    model.learn(model.num_timesteps + 24, reset_num_timesteps=False)
    assert model._n_updates > json.loads((out / "config.json").read_text())["counters"]["n_updates"]
    env.close()


@pytest.mark.parametrize("reset", [True, False], ids=["sb3-default-reset", "keep-count"])
@pytest.mark.parametrize("env_at_load", [True, False], ids=["env-at-load", "set-env"])
def test_an_agent_without_its_buffer_warms_up_then_updates(full, reset, env_at_load):
    """SB3's default learn() (which resets num_timesteps) and learn(reset_num_timesteps=False) of an agent loaded
    without its replay buffer, the env given to load_agent or to set_env: both collect learning_starts fresh
    transitions, then update, as a new run does."""
    env = make_dmc_env("cartpole", "swingup", image_size=48, render_profile="fast", action_repeat=8)
    model = load_agent(full, env=env) if env_at_load else load_agent(full)
    if not env_at_load:
        model.set_env(env)
    before, warmup = model._n_updates, model.settings.learning_starts
    assert model.num_timesteps > warmup, "the agent has trained past its warm-up"
    model.learn(warmup, reset_num_timesteps=reset)
    assert model._n_updates == before, "no update before learning_starts fresh transitions"
    model.learn(4, reset_num_timesteps=False)
    assert model._n_updates > before, "updates once they are in"
    # SB3's default reset with the buffer warm: the old count does not hold the next updates back
    before = model._n_updates
    model.learn(warmup + 4)
    assert model._n_updates > before
    env.close()


@pytest.mark.parametrize("env_at_load", [True, False], ids=["env-at-load", "set-env"])
def test_a_stock_sac_trains_on_a_buffer_of_the_runs_size_with_its_env_given_at_load_or_later(full, env_at_load):
    """SB3's own SAC of an agent with critics, the env given to load_agent or later to SB3's set_env: it trains on a
    replay buffer of the run's size (SB3's SAC.load without env builds one too), its first update after
    learning_starts fresh transitions counted from the agent's num_timesteps."""
    env = make_dmc_env("cartpole", "swingup", image_size=48, render_profile="fast", action_repeat=8)
    settings = load_agent(full).settings
    if env_at_load:
        with pytest.warns(UserWarning, match="clamps the log-std"):
            sac = load_agent(full, env=env, stock_sac=True)
    else:
        sac = load_agent(full, stock_sac=True)
        sac.set_env(env)
    assert sac.replay_buffer.buffer_size == settings.buffer_size, "not a ring of one transition's frames"
    before = sac._n_updates
    assert sac.num_timesteps > settings.learning_starts, "the agent has trained past its warm-up"
    sac.learn(settings.learning_starts, reset_num_timesteps=False)
    assert sac._n_updates == before, "no update before learning_starts fresh transitions"
    sac.learn(4, reset_num_timesteps=False)
    assert sac._n_updates > before, "updates once they are in"
    assert sac.replay_buffer.size() == settings.learning_starts + 4
    env.close()


def test_a_stock_sac_refuses_an_env_that_steps_otherwise(full):
    agent = load_agent(full)
    env = make_dmc_env("cartpole", "swingup", image_size=48, render_profile="fast", action_repeat=4)
    with pytest.raises(VPCPMError, match=r"action_repeat=4 \(this agent has 8\)"):
        to_stock_sac(agent, env)
    env.close()


def test_a_stock_sac_of_an_agent_before_its_warm_up_waits_for_learning_starts_fresh_transitions(full):
    agent = load_agent(full)
    agent.num_timesteps = agent.settings.learning_starts // 2  # saved before its first update: its buffer stays behind
    env = make_dmc_env("cartpole", "swingup", image_size=48, render_profile="fast", action_repeat=8)
    with pytest.warns(UserWarning, match="clamps the log-std"):
        sac = to_stock_sac(agent, env)
    before = sac._n_updates
    sac.learn(agent.settings.learning_starts, reset_num_timesteps=False)
    assert sac._n_updates == before, "no update before learning_starts fresh transitions"
    env.close()


@pytest.mark.parametrize(("change", "match"), [
    (dict(action_repeat=4), r"action_repeat=4 \(the agent at .* has 8\)"),
    (dict(render_profile="paper"), r"render_profile='paper' \(the agent at .* has 'fast'\)"),
])
def test_an_env_that_steps_or_renders_otherwise_is_refused(full, change, match):
    options = dict(image_size=48, render_profile="fast", action_repeat=8) | change
    env = make_dmc_env("cartpole", "swingup", **options)
    with pytest.raises(VPCPMError, match=match) as error:
        load_agent(full, env=env)
    assert "make_dmc_env('cartpole', 'swingup', image_size=48, frame_stack=3, action_repeat=8" in str(error.value)
    env.close()
    acting = load_agent(full)  # set_env checks the agent's settings: image size, frame stack, action repeat
    env = make_dmc_env("cartpole", "swingup", image_size=48, render_profile="fast", action_repeat=4)
    with pytest.raises(VPCPMError, match=r"action_repeat=4 \(this agent has 8\): it renders or steps otherwise. "
                                         r"Make the env with sb3_vpcpm.make_dmc_env\('cartpole', 'swingup', "
                                         r"image_size=48, frame_stack=3, action_repeat=8\)"):
        acting.set_env(env)
    env.close()
    other_task = make_dmc_env("cartpole", "balance", image_size=48, render_profile="fast", action_repeat=8)
    with pytest.warns(UserWarning, match="trained on cartpole-swingup, the env is cartpole-balance"):
        load_agent(full, env=other_task)
    other_task.close()


def test_the_referenced_artifact_is_checked(models, slim, tmp_path):
    root, run = models
    moved = Path(shutil.copytree(root, tmp_path / "moved"))
    agent = moved / "agents" / slim.name
    assert load_agent(agent).acting_only, "the reference is relative: the tree moves as one"
    _encoder(moved / "cartpole-swingup", seed=1)  # other weights in the referenced folder
    with pytest.raises(IntegrityError, match=r"not the .* the agent was trained with"):  # the folder's own reference
        load_agent(agent)
    # the config unchanged, the weights file replaced: the artifact's own check refuses it
    shutil.rmtree(moved / "cartpole-swingup")
    shutil.copytree(root / "cartpole-swingup", moved / "cartpole-swingup")
    shutil.copy(_encoder(tmp_path / "swapped", seed=3) / "encoder.safetensors", moved / "cartpole-swingup")
    with pytest.raises(IntegrityError, match=r"fails its checks \(.*sha256"):
        load_agent(agent)
    shutil.rmtree(moved / "cartpole-swingup")
    with pytest.raises(FileNotFoundError, match="put that encoder artifact there"):
        load_agent(agent)
    # the export checks the source before writing anything
    _encoder(tmp_path / "other", seed=2)
    # (an argument naming the wrong encoder is incompatible, not damaged)
    for source, error, message in (("../other", IncompatibleError, r"reference \(or restore\) the artifact it was "),
                                   (str(root / "cartpole-swingup"), InvalidArgumentError, "not a folder relative to"),
                                   ("../missing", FileNotFoundError, "put that encoder artifact there"),
                                   ("hub:org/enc@main", InvalidArgumentError, "names no commit")):
        with pytest.raises(error, match=message):
            export_run(run, tmp_path / "x", episodes=1, gif=False, encoder_source=source)
        assert not (tmp_path / "x").exists()


def test_only_frozen_artifact_encoders_are_referenced(tmp_path):
    run = tmp_path / "run"
    _encoder(tmp_path / "enc", seed=0)
    train_agent("cartpole-swingup", "rad", str(tmp_path / "enc"), "finetune", env_steps=96, seed=0, out=run,
                eval_freq=48, eval_episodes=1, render_profile="fast", progress_bar=False, **TINY)
    with pytest.raises(VPCPMError, match="trained or not built from an artifact"):
        export_run(run, tmp_path / "agent", episodes=1, gif=False, encoder_source="../enc")


def test_a_policy_file_that_does_not_match_its_config_is_refused(full, tmp_path):
    folder = Path(shutil.copytree(full, tmp_path / "mixed"))
    config = json.loads((folder / "config.json").read_text())
    config["critics"], config["format_version"] = False, 2  # says actor only, holds everything
    (folder / "config.json").write_text(json.dumps(config))
    with pytest.raises(VPCPMError, match=r"does not hold what its config\.json describes"):
        load_agent(folder)
    config["critics"] = "no"
    (folder / "config.json").write_text(json.dumps(config))
    with pytest.raises(VPCPMError, match="critics true or false"):
        load_agent(folder)


def test_the_hub_takes_a_slim_agent_with_a_hub_encoder_only(hub, models, full, slim, tmp_path, monkeypatch):
    root, run = models
    with pytest.raises(VPCPMError, match="local path"):
        push_agent(slim, "org/agent", api=RecordingHfApi(hub))
    push_agent(full, "org/full", api=RecordingHfApi(hub))  # trained on a local artifact, stored: it records the label
    commit = push_encoder(root / "cartpole-swingup", "org/encoder", api=RecordingHfApi(hub))
    out = tmp_path / "hub-slim"
    export_run(run, out, episodes=1, gif=False, critics=False, encoder_source=f"hub:org/encoder@{commit}")
    push_agent(out, "org/agent", api=RecordingHfApi(hub))
    spec = f"hub:org/agent@{hub.repos['org/agent']['refs']['main']}"
    local = load_agent(full)  # float32 weights, like this export
    for name in ("HF_HUB_CACHE",):  # a fresh cache: the agent and then its encoder come from the hub
        monkeypatch.setenv(name, str(tmp_path / "cache"))
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "cache"))
    remote = load_agent(spec)
    assert remote.acting_only
    assert sb3_hub.local_encoder_path(f"hub:org/encoder@{commit}") is not None, "the encoder was downloaded"
    for a, b in zip(_actions(remote), _actions(local)):
        assert a == pytest.approx(b, abs=1e-6)
    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", True)
    assert load_agent(spec).acting_only, "offline from the warm cache"
    # `download` (what the offline error advises) fills the cache with the referenced encoder as well
    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", False)
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "cache2"))
    sb3_hub.download(spec, tmp_path / "copy")
    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", True)
    assert load_agent(spec).acting_only, "offline after download"


def test_a_models_folder_agent_is_pushed_with_its_encoder_pushed_before(hub, models, full, slim, tmp_path,
                                                                       monkeypatch):
    """An agent as models/agents/ ships it (its encoder a folder beside it) goes to the hub with --encoder-source,
    the pinned spec of that encoder pushed before: checked against the sha256 it was trained with."""
    root, _ = models
    real = sb3_hub.HfApi

    class Recording(RecordingHfApi):  # commits land in the fake hub; reads go to it through the real client
        def __getattr__(self, name):
            return getattr(real(), name)

    monkeypatch.setattr(sb3_hub, "HfApi", lambda **kwargs: Recording(hub))
    before = (slim / "config.json").read_bytes()
    commit = push_encoder(root / "cartpole-swingup", "org/models-encoder", api=RecordingHfApi(hub))
    runner = CliRunner()
    result = runner.invoke(main, ["push", str(slim), "--repo", "org/models-agent"])
    assert result.exit_code != 0 and "--encoder-source hub:ORG/ENCODER@COMMIT" in result.output, result.output
    other = push_encoder(_encoder(tmp_path / "other", seed=3), "org/other-encoder", api=RecordingHfApi(hub))
    result = runner.invoke(main, ["push", str(slim), "--repo", "org/models-agent", "--encoder-source",
                                  f"hub:org/other-encoder@{other}"])
    assert result.exit_code != 0 and "not the" in result.output and "trained with" in result.output, result.output
    result = runner.invoke(main, ["push", str(root / "cartpole-swingup"), "--repo", "org/x", "--encoder-source",
                                  f"hub:org/models-encoder@{commit}"])
    assert result.exit_code != 0 and "--encoder-source is for agent folders" in result.output, result.output
    result = runner.invoke(main, ["push", str(slim), "--repo", "org/models-agent", "--encoder-source",
                                  f"hub:org/models-encoder@{commit}"])
    assert result.exit_code == 0, result.output
    assert (slim / "config.json").read_bytes() == before, "the local folder is left as it was"
    spec = f"hub:org/models-agent@{hub.repos['org/models-agent']['refs']['main']}"
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "cache"))
    remote = load_agent(spec)
    config = json.loads((sb3_hub.resolve(spec, kind="agent") / "config.json").read_text())
    assert config["encoder"]["spec"] == f"hub:org/models-encoder@{commit}"
    for a, b in zip(_actions(remote), _actions(load_agent(slim))):
        assert a == pytest.approx(b, abs=1e-6)
    with pytest.raises(VPCPMError, match="stores its encoder"):
        push_agent(full, "org/full", encoder_source=f"hub:org/models-encoder@{commit}", api=RecordingHfApi(hub))


def test_actor_only_with_the_encoder_stored(models, full, tmp_path):
    root, run = models
    out = export_run(run, tmp_path / "actor", episodes=1, gif=False, critics=False)
    config = json.loads((out / "config.json").read_text())
    assert config["format_version"] == 2 and config["encoder_weights"] == "stored"
    assert json.loads((full / "config.json").read_text())["format_version"] == 1, "full folders stay version 1"
    stored = {k for k in weights_header(out / POLICY_NAME) if k != "__metadata__"}
    assert any(k.startswith("critic.features_extractor.encoder.") for k in stored), "the actor reads this encoder"
    assert not any(k.startswith(("critic.qf", "critic_target.")) for k in stored)
    shutil.rmtree(root / "cartpole-swingup.moved", ignore_errors=True)
    (root / "cartpole-swingup").rename(root / "cartpole-swingup.moved")  # it needs no artifact
    try:
        agent = load_agent(out)
    finally:
        (root / "cartpole-swingup.moved").rename(root / "cartpole-swingup")
    for a, b in zip(_actions(agent), _actions(load_agent(full))):
        assert a == pytest.approx(b, abs=1e-6)
    config["format_version"] = 1  # says full, holds the actor only
    (out / "config.json").write_text(json.dumps(config))
    with pytest.raises(VPCPMError, match="format_version 1 does not match what the folder holds"):
        load_agent(out)


def test_the_promotion_sees_what_a_real_export_references(models, slim):
    root, _ = models
    assert slim in agent_format.referencing_agents(root / "agents", root / "cartpole-swingup")
    assert agent_format.referencing_agents(root / "agents", root / "other") == []


def test_a_given_encoder_source_replaces_hub_specs_too():
    from sb3_vpcpm.agent_format import with_encoder_source

    kwargs = {"encoder": {"encoder_reference": {"source": "hub:org/enc@" + "b" * 40, "sha256": "a" * 64}}}
    assert with_encoder_source(kwargs, "../../enc") == {
        "encoder": {"encoder_reference": {"source": "../../enc", "sha256": "a" * 64}}}


def test_a_shared_agent_references_hub_encoders_only(hub, models, slim, tmp_path):
    """Whatever path names it, a folder of the Hugging Face cache is someone else's: a local reference there (a
    crafted repo; push refuses to make one) is refused on download and on load, and so are absolute paths."""
    files = {name: (slim / name).read_bytes() for name in ("config.json", "README.md", POLICY_NAME)}
    oid = hub.add_commit("org/crafted", files, branch="main")
    for attempt in (lambda: load_agent(f"hub:org/crafted@{oid}"),
                    lambda: sb3_hub.download(f"hub:org/crafted@{oid}", tmp_path / "copy")):
        with pytest.raises(VPCPMError, match=re.escape("local path '../../cartpole-swingup', which nobody else has")) \
                as refused:
            attempt()
        assert "ask its author to push it again" in str(refused.value)  # not the reader's to mend
    assert not (tmp_path / "copy").exists()
    snapshot = tmp_path / "elsewhere" / "models--org--crafted" / "snapshots" / ("c" * 40)
    shutil.copytree(slim, snapshot)
    with pytest.raises(VPCPMError, match="which nobody else has"):
        load_agent(snapshot)
    config = json.loads((slim / "config.json").read_text())
    reference = config["policy_kwargs"]["features_extractor_kwargs"]["encoder"]["encoder_reference"]
    for source, message in ((str(models[0] / "cartpole-swingup"), "not a folder relative to"),
                            ("hub:org/encoder@main", "names no commit")):
        reference["source"] = source
        folder = Path(shutil.copytree(slim, tmp_path / f"edited-{len(source)}"))
        (folder / "config.json").write_text(json.dumps(config))
        with pytest.raises(VPCPMError, match=message):
            load_agent(folder)


def test_save_agent_names_the_encoder_source_and_replaces_agents_only(models, slim, tmp_path):
    root, _ = models
    agent = load_agent(slim)
    out = root / "agents" / "saved"
    with pytest.raises(VPCPMError, match=r"not a folder relative to.*pass encoder_source="):  # the model's is absolute
        save_agent(agent, out, optimizers=False, critics=False, encoder_weights="referenced")
    save_agent(agent, out, optimizers=False, critics=False, encoder_weights="referenced",
               encoder_source="../../cartpole-swingup")
    assert agent_format.agent_encoder_reference(json.loads((out / "config.json").read_text()))["source"] == \
        "../../cartpole-swingup"
    for a, b in zip(_actions(load_agent(out)), _actions(agent)):
        assert a == pytest.approx(b, abs=1e-6)
    with pytest.raises(VPCPMError, match="pass encoder_weights='referenced' with it"):
        save_agent(agent, tmp_path / "x", optimizers=False, critics=False, encoder_source="../enc")
    with pytest.raises(VPCPMError, match="plain file names"):
        save_agent(agent, tmp_path / "x", optimizers=False, critics=False, files={"a\\b.png": b""})
    # an encoder artifact has a config.json too, and agents rely on it: never replaced by an agent
    before = (root / "cartpole-swingup" / "encoder.safetensors").read_bytes()
    with pytest.raises(FileExistsError, match="not an agent folder"):
        save_agent(agent, root / "cartpole-swingup", optimizers=False, critics=False)
    assert (root / "cartpole-swingup" / "encoder.safetensors").read_bytes() == before
    assert not (tmp_path / "x").exists()


def test_a_newer_format_asks_for_an_upgrade(slim, tmp_path):
    folder = Path(shutil.copytree(slim, tmp_path / "future"))
    config = json.loads((folder / "config.json").read_text())
    config["format_version"] = max(agent_format.FORMAT_VERSIONS) + 1
    (folder / "config.json").write_text(json.dumps(config))
    with pytest.raises(VPCPMError, match="reads version 1 or 2; upgrade sb3_vpcpm to load it"):
        load_agent(folder)
    config["format_version"] = 0
    (folder / "config.json").write_text(json.dumps(config))
    with pytest.raises(VPCPMError, match="save the agent again with save_agent"):
        load_agent(folder)
