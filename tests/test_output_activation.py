"""How the encoder's projection ends, as in the references: RAD/CURL build actor and critic encoders with
``output_logits=True`` (Linear, LayerNorm: ``curl_sac.py``, and the VPCPM authors' ``sac_rad_lsf.py`` and
``sac_cpm.py``), DrQ with tanh (``drq.py``). Records written before the choice existed read as tanh."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch as th
from stable_baselines3 import SAC
from torch import nn

from sb3_vpcpm import RAD, DrQ, make_dmc_env, vpcpm_policy_kwargs
from sb3_vpcpm.agents import load_agent, save_agent
from sb3_vpcpm.artifact_format import parse_encoder_config
from sb3_vpcpm.artifacts import load_encoder, read_encoder_config, save_encoder
from sb3_vpcpm.encoder import PixelEncoder
from sb3_vpcpm.errors import InvalidRecordError, VPCPMError
from sb3_vpcpm.pretraining.trainer import VPCPMPretrainer
from sb3_vpcpm.settings import paper_settings

try:
    from conftest import random_dataset
except ImportError:  # tests/ imported as a package
    from tests.conftest import random_dataset

TINY = {"n_filters": 4, "n_layers": 2}


@pytest.fixture(scope="module")
def env():
    env = make_dmc_env("cartpole", "swingup", image_size=24, render_profile="fast", action_repeat=8, seed=0)
    yield env
    env.close()


def _ends_with_tanh(head: nn.Module) -> bool:
    return isinstance(list(head)[-1], nn.Tanh)


def test_the_paper_settings_end_rad_with_its_layernorm_and_drq_with_tanh():
    assert paper_settings("cartpole", "rad").output_activation == "none"
    assert paper_settings("walker", "drq").output_activation == "tanh"
    with pytest.raises(VPCPMError, match="output_activation must be one of"):
        paper_settings("cartpole", "rad").replace(output_activation="relu")


@pytest.mark.parametrize(("cls", "tanh"), [(RAD, False), (DrQ, True)])
@pytest.mark.parametrize("freeze", [False, True])
def test_every_projection_of_an_agent_ends_its_algorithms_way(env, cls, tanh, freeze):
    model = cls("RADSACPolicy", env, buffer_size=100, learning_starts=10, batch_size=8, seed=0, crop_size=20,
                policy_kwargs=vpcpm_policy_kwargs(None, freeze=freeze, features_dim=8, net_arch=[16],
                                                  features_extractor_kwargs=TINY))
    heads = (model.critic.features_extractor.encoder.head, model.critic_target.features_extractor.encoder.head,
             model.actor.features_extractor.head)
    assert [_ends_with_tanh(head) for head in heads] == [tanh] * 3
    obs = th.as_tensor(model.replay_buffer.observation_space.sample()[None]).float() / 255
    size = model.critic.features_extractor.image_size
    features = model.critic.features_extractor(obs[..., :size, :size])
    if not tanh:  # the LayerNorm's output: about unit variance, not squashed into [-1, 1]
        assert features.abs().max() > 1.0


def test_a_tanh_artifact_ends_without_tanh_in_rad_and_keeps_its_weights(env, tmp_path):
    encoder = PixelEncoder((env.observation_space.shape[0], 20, 20), features_dim=8, **TINY)
    assert _ends_with_tanh(encoder.head) and "output_activation" not in encoder.architecture()  # older readers
    folder = save_encoder(encoder, tmp_path / "enc", {"pixel_spec": dict(env.unwrapped.pixel_spec.to_dict())})
    assert read_encoder_config(folder).architecture.output_activation == "tanh"
    model = RAD("RADSACPolicy", env, buffer_size=100, learning_starts=10, batch_size=8, seed=0, crop_size=20,
                policy_kwargs=vpcpm_policy_kwargs(folder, freeze=True, net_arch=[16]))
    head = model.critic.features_extractor.encoder.head
    assert not _ends_with_tanh(head)
    for key, value in encoder.head.state_dict().items():
        assert th.equal(head.state_dict()[key], value), key
    # SB3's own SAC follows the artifact unless told otherwise
    stock = SAC("CnnPolicy", env, buffer_size=10, policy_kwargs=vpcpm_policy_kwargs(folder, freeze=True))
    assert _ends_with_tanh(stock.actor.features_extractor.encoder.head)
    told = SAC("CnnPolicy", env, buffer_size=10,
               policy_kwargs=vpcpm_policy_kwargs(folder, freeze=True, output_activation="none"))
    assert not _ends_with_tanh(told.critic.features_extractor.encoder.head)
    with pytest.raises(VPCPMError, match="give it once, as a policy kwarg"):
        RAD("RADSACPolicy", env, buffer_size=100, crop_size=20,
            policy_kwargs=vpcpm_policy_kwargs(folder, freeze=True, output_activation="tanh"))


def test_an_encoder_ending_with_its_layernorm_round_trips_and_bad_values_are_refused(tmp_path):
    encoder = PixelEncoder((9, 24, 24), features_dim=8, output_activation="none", **TINY)
    folder = save_encoder(encoder, tmp_path / "enc")
    config = json.loads((folder / "config.json").read_text())
    assert config["architecture"]["output_activation"] == "none"
    loaded, _ = load_encoder(folder)
    assert not _ends_with_tanh(loaded.head)
    for bad in ("relu", 1, None):
        config["architecture"]["output_activation"] = bad
        with pytest.raises(InvalidRecordError, match="output_activation must be one of"):
            parse_encoder_config(config, "config.json")
    with pytest.raises(VPCPMError, match="output_activation must be one of"):
        PixelEncoder((9, 24, 24), output_activation="sigmoid")


@pytest.mark.parametrize(("augmentation", "expected"), [("crop", "none"), ("none", "none"), ("shift", "tanh")])
def test_the_pretrainer_ends_the_encoder_as_the_agent_of_its_augmentation(tmp_path, augmentation, expected):
    data = random_dataset(tmp_path / "data", image_size=32, length=9)
    kwargs = {"image_size": 28} if augmentation == "crop" else {}
    trainer = VPCPMPretrainer(data, "vpcpm", iterations=1, batch_size=4, n_filters=4, n_layers=2, features_dim=8,
                              augmentation=augmentation, prefetch=0, progress=False, **kwargs)
    assert trainer.encoder.output_activation == expected
    told = VPCPMPretrainer(data, "vpcpm", iterations=1, batch_size=4, n_filters=4, n_layers=2, features_dim=8,
                           augmentation=augmentation, prefetch=0, progress=False, output_activation="tanh", **kwargs)
    assert told.encoder.output_activation == "tanh"


def test_an_agent_records_it_and_one_recorded_before_loads_with_tanh(env, tmp_path):
    model = RAD("RADSACPolicy", env, buffer_size=100, learning_starts=10, batch_size=8, seed=0, crop_size=20,
                policy_kwargs=vpcpm_policy_kwargs(None, freeze=True, features_dim=8, net_arch=[16],
                                                  features_extractor_kwargs=TINY))
    model.learn(20)
    folder = save_agent(model, tmp_path / "agent", optimizers=False, weights_dtype="float32")
    config = json.loads((folder / "config.json").read_text())
    assert config["policy_kwargs"]["output_activation"] == "none" and config["settings"]["output_activation"] == "none"
    obs, _ = env.reset(seed=1)
    assert not _ends_with_tanh(load_agent(folder).actor.features_extractor.head)
    # the same folder as a release before the setting wrote it: its projections ended with tanh
    old = tmp_path / "old"
    shutil.copytree(folder, old)
    del config["policy_kwargs"]["output_activation"], config["settings"]["output_activation"]
    (old / "config.json").write_text(json.dumps(config))
    loaded = load_agent(old)
    assert loaded.settings.output_activation == "tanh"
    assert all(_ends_with_tanh(head) for head in (loaded.actor.features_extractor.head,
                                                  loaded.critic.features_extractor.encoder.head))
    assert not np.array_equal(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
    config["policy_kwargs"]["output_activation"] = "softsign"
    (old / "config.json").write_text(json.dumps(config))
    with pytest.raises(InvalidRecordError, match=r"policy_kwargs\.output_activation must be one of"):
        load_agent(old)


def test_a_run_started_with_tanh_does_not_resume_as_rad_without_it(tmp_path):
    from sb3_vpcpm.training import train_agent

    out = tmp_path / "run"
    common = dict(task="cartpole-swingup", algo="rad", encoder=None, mode="frozen", seed=0, out=out, eval_freq=80,
                  eval_episodes=1, checkpoint_every=80, render_profile="fast", progress_bar=False, keep_buffer=True,
                  algo_overrides={"batch_size": 8, "buffer_size": 500, "learning_starts": 10, "image_size": 48,
                                  "crop_size": 40})
    tiny = {"net_arch": [16], "features_extractor_kwargs": TINY}
    train_agent(env_steps=80, policy_overrides={**tiny, "output_activation": "tanh"}, **common)
    record = json.loads((out / "run.json").read_text())
    assert record["settings"]["output_activation"] == "tanh"
    # what a run of a release before the setting recorded: read as tanh, so RAD's default now is another run
    del record["settings"]["output_activation"]
    (out / "run.json").write_text(json.dumps(record))
    with pytest.raises(VPCPMError, match=r"another run .*output_activation"):
        train_agent(env_steps=160, resume=True, extend=True, policy_overrides=tiny, **common)
    resumed = train_agent(env_steps=160, resume=True, extend=True,
                          policy_overrides={**tiny, "output_activation": "tanh"}, **common)
    assert _ends_with_tanh(resumed.actor.features_extractor.head) and resumed.num_timesteps == 20


def test_a_restored_reference_keeps_the_artifacts_ending_without_the_artifact(tmp_path):
    import pickle

    from sb3_vpcpm.torch_layers import VPCPMExtractor, encoder_reference

    encoder = PixelEncoder((9, 24, 24), features_dim=8, output_activation="none", **TINY)
    folder = save_encoder(encoder, tmp_path / "enc")
    reference, _ = encoder_reference(folder)
    assert reference.output_activation == "none"
    restored = pickle.loads(pickle.dumps(reference))  # what SB3's load does with a zip's policy kwargs
    shutil.rmtree(folder)  # another machine: the artifact is not there
    from gymnasium import spaces

    extractor = VPCPMExtractor(spaces.Box(0, 255, (9, 24, 24), np.uint8), encoder=restored, features_dim=8, **TINY)
    assert not _ends_with_tanh(extractor.encoder.head)


def test_a_record_without_a_value_or_contradicting_itself_is_refused(env, tmp_path):
    model = RAD("RADSACPolicy", env, buffer_size=100, learning_starts=10, batch_size=8, seed=0, crop_size=20,
                policy_kwargs=vpcpm_policy_kwargs(None, freeze=True, features_dim=8, net_arch=[16],
                                                  features_extractor_kwargs=TINY))
    folder = save_agent(model, tmp_path / "agent", optimizers=False, weights_dtype="float32")
    config = json.loads((folder / "config.json").read_text())
    for change, message in (({"output_activation": None}, "must be one of"),
                            ({"output_activation": "tanh"}, "contradicts itself")):
        bad = tmp_path / f"bad-{len(message)}"
        shutil.copytree(folder, bad)
        (bad / "config.json").write_text(json.dumps({**config, "policy_kwargs": {**config["policy_kwargs"], **change}}))
        with pytest.raises(InvalidRecordError, match=message):
            load_agent(bad)
