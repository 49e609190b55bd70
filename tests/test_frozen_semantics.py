"""Frozen and fine-tuned as RAD/CURL and the VPCPM authors' code do it (``curl_sac.py``, ``sac_rad_lsf.py``): the actor
owns a projection of the shared convs that the actor loss trains, the convs are one set that the actor loss never
reaches, frozen means the convs only, and the target critic follows the projection by ``encoder_tau``."""

import json

import numpy as np
import pytest
import torch as th

from sb3_vpcpm import RAD, DrQ, make_dmc_env, vpcpm_policy_kwargs
from sb3_vpcpm.agents import load_agent, save_agent, to_stock_sac, upgrade_policy_kwargs
from sb3_vpcpm.errors import VPCPMError
from sb3_vpcpm.policies import ActorProjection, DetachedFeatures

TINY = {"n_filters": 4, "n_layers": 2, "precision": "fp32"}


@pytest.fixture(scope="module")
def env():
    env = make_dmc_env("cartpole", "swingup", image_size=24, render_profile="fast", action_repeat=8, seed=0)
    yield env
    env.close()


def _model(cls, env, freeze, **kwargs):
    return cls("RADSACPolicy", env, buffer_size=300, learning_starts=20, batch_size=8, seed=0,
               policy_kwargs=vpcpm_policy_kwargs(None, freeze=freeze, features_dim=8, net_arch=[16],
                                                 features_extractor_kwargs=TINY), **kwargs)


def _state(module):
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def _changed(before, module):
    return {k: not th.equal(before[k], v) for k, v in module.state_dict().items()}


@pytest.mark.parametrize("cls", [RAD, DrQ])
@pytest.mark.parametrize("cache", [False, True])
def test_frozen_fixes_the_convs_and_trains_both_projections(env, cls, cache):
    kwargs = {"crop_size": 20} if cls is RAD else {}
    model = _model(cls, env, True, cache_features=cache, **kwargs)
    critic_encoder = model.critic.features_extractor.encoder
    target_encoder = model.critic_target.features_extractor.encoder
    assert isinstance(model.actor.features_extractor, ActorProjection)
    actor_head = model.actor.features_extractor.head
    th.testing.assert_close(_state(actor_head), _state(critic_encoder.head))  # starts as the encoder's projection
    before = {"critic": _state(critic_encoder), "target": _state(target_encoder), "actor": _state(actor_head)}
    model.learn(60)
    critic, target = _changed(before["critic"], critic_encoder), _changed(before["target"], target_encoder)
    assert not any(v for k, v in critic.items() if k.startswith("convs.")), "frozen convs moved"
    assert not any(v for k, v in target.items() if k.startswith("convs.")), "the target's frozen convs moved"
    assert all(v for k, v in critic.items() if k.startswith("head.")), "the critic's projection did not train"
    assert all(v for k, v in target.items() if k.startswith("head.")), "the target's projection did not follow"
    assert all(_changed(before["actor"], actor_head).values()), "the actor's projection did not train"
    assert not th.equal(actor_head[0].weight, critic_encoder.head[0].weight), "actor and critic share a projection"
    names = {n for n, _ in model.actor.named_parameters()}
    assert "features_extractor.head.0.weight" in names and not any("convs" in n for n in names)


def test_fine_tune_trains_the_convs_by_the_critic_loss_only(env):
    model = _model(RAD, env, False, crop_size=20)
    model.learn(30)
    obs = th.as_tensor(model.replay_buffer.sample(4).observations)
    model.policy.zero_grad(set_to_none=True)
    actions = model.actor(model.policy.obs_to_tensor(obs.numpy())[0].float())  # the acting path, with gradient
    actions.sum().backward()
    convs = [p for n, p in model.critic.features_extractor.named_parameters() if "convs" in n]
    assert convs and all(p.grad is None for p in convs), "the actor loss reached the shared convs"
    assert all(p.grad is not None for p in model.actor.features_extractor.head.parameters())
    before = _state(model.critic.features_extractor.encoder)
    model.learn(10, reset_num_timesteps=False)
    changed = _changed(before, model.critic.features_extractor.encoder)
    assert all(changed.values()), "fine-tuned convs and projection train under the critic loss"


def test_target_follows_the_projection_by_encoder_tau_and_q_heads_by_tau(env):
    model = _model(RAD, env, True, crop_size=20)
    with th.no_grad():
        for p in model.critic.parameters():
            p.add_(1.0)
    online, target = _state(model.critic), _state(model.critic_target)
    model.policy.soft_update_targets(0.01)
    after = model.critic_target.state_dict()
    for key, value in after.items():
        if "convs." in key:
            assert th.equal(value, target[key]), key  # buffers: no polyak update ever touches them
            continue
        tau = model.policy.encoder_tau if key.startswith("features_extractor.") else 0.01
        th.testing.assert_close(value, (1 - tau) * target[key] + tau * online[key], msg=key)
    assert model.policy.encoder_tau == 0.05


def test_freeze_all_keeps_the_whole_encoder_fixed_as_before(env):
    """The linear-probe option: convs and projection fixed, the actor reads the critic's features (sb3_vpcpm < 0.3's
    frozen)."""
    model = _model(RAD, env, "all", crop_size=20, cache_features=True)
    assert isinstance(model.actor.features_extractor, DetachedFeatures)
    before = _state(model.critic.features_extractor.encoder)
    model.learn(60)
    assert not any(_changed(before, model.critic.features_extractor.encoder).values())
    assert not list(model.critic.features_extractor.parameters())


def test_agent_folders_keep_the_actor_projection_and_older_ones_load_as_they_were(env, tmp_path):
    model = _model(RAD, env, True, crop_size=20, cache_features=True)
    model.learn(40)
    for critics in (True, False):
        folder = save_agent(model, tmp_path / f"agent-{critics}", critics=critics, optimizers=False,
                            weights_dtype="float32")
        loaded = load_agent(folder)
        assert isinstance(loaded.actor.features_extractor, ActorProjection)
        th.testing.assert_close(_state(loaded.actor.features_extractor.head),
                                _state(model.actor.features_extractor.head))
        obs, _ = env.reset(seed=2)
        expected = model.predict(obs, deterministic=True)[0]
        np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], expected)
    sac = to_stock_sac(model)
    np.testing.assert_allclose(sac.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0],
                               rtol=1e-5, atol=1e-6)
    th.testing.assert_close(_state(sac.policy.actor.features_extractor.encoder.head),
                            _state(model.actor.features_extractor.head))
    # a config of sb3_vpcpm < 0.3: no actor_projection, freeze true meant the whole encoder
    old = {"net_arch": [16], "features_extractor_kwargs": {"freeze": True, "n_filters": 4}}
    assert upgrade_policy_kwargs(old) == {"net_arch": [16], "actor_projection": False, "output_activation": "tanh",
                                          "features_extractor_kwargs": {"freeze": "all", "n_filters": 4}}
    # one of 0.3 before the output activation was a setting: its projections ended with tanh
    assert upgrade_policy_kwargs({"actor_projection": True, "features_extractor_kwargs": {"freeze": "convs"}}) == \
        {"actor_projection": True, "output_activation": "tanh", "features_extractor_kwargs": {"freeze": "convs"}}
    recorded = {"actor_projection": True, "output_activation": "none", "features_extractor_kwargs": {}}
    assert upgrade_policy_kwargs(recorded) == recorded
    assert model.policy.output_activation == "none" and len(model.actor.features_extractor.head) == 2
    assert json.loads((folder / "config.json").read_text())["policy_kwargs"]["output_activation"] == "none"
    assert sac.policy.actor.features_extractor.encoder.output_activation == "none"


def test_freeze_values_are_checked():
    with pytest.raises(VPCPMError, match="freeze must be one of"):
        vpcpm_policy_kwargs(None, freeze="heads")
    assert vpcpm_policy_kwargs(None, freeze=True)["features_extractor_kwargs"]["freeze"] == "convs"
