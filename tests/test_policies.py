import shutil

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.sac.policies import CnnPolicy

from sb3_vpcpm import artifacts, buffers
from sb3_vpcpm.artifacts import save_encoder
from sb3_vpcpm.encoder import PixelEncoder
from sb3_vpcpm.envs import make_dmc_env
from sb3_vpcpm.errors import VPCPMError
from sb3_vpcpm.policies import ActorProjection, RADSACPolicy
from sb3_vpcpm.torch_layers import VPCPMExtractor, vpcpm_policy_kwargs

OBS_SPACE = spaces.Box(0, 255, (9, 48, 48), np.uint8)
ACTION_SPACE = spaces.Box(-1, 1, (2,), np.float32)




def _policy(**kwargs):
    th.manual_seed(0)
    kwargs.setdefault("features_extractor_kwargs", {"image_size": 40, "features_dim": 16})
    return RADSACPolicy(OBS_SPACE, ACTION_SPACE, lambda _: 1e-3, net_arch=[16], **kwargs)


def _obs(batch=8, seed=0):
    return th.as_tensor(np.random.default_rng(seed).integers(0, 256, (batch, 9, 40, 40), dtype=np.uint8))


def _ids(params):
    return {id(p) for p in params}


def _encoder_tensors(extractor):
    return {k: v.clone() for k, v in extractor.encoder.state_dict().items()}


def test_usable_by_name():
    assert SAC.policy_aliases["RADSACPolicy"] is RADSACPolicy
    assert SAC.policy_aliases["CnnPolicy"] is CnnPolicy


def test_one_encoder_owned_by_the_critic():
    policy = _policy()
    encoder = policy.critic.features_extractor
    assert isinstance(encoder, VPCPMExtractor) and policy.encoder is encoder
    # RAD/CURL's: the critic's convs, the actor's own projection (Linear and LayerNorm: 4 tensors)
    assert isinstance(policy.actor.features_extractor, ActorProjection)
    assert policy.actor.features_extractor.extractor is encoder
    encoder_ids = _ids(encoder.parameters())
    assert len(encoder_ids) == 12
    assert not encoder_ids & _ids(policy.actor.parameters())
    assert sorted(k for k in policy.actor.state_dict() if "features_extractor" in k) == [
        f"features_extractor.head.{i}.{p}" for i in (0, 1) for p in ("bias", "weight")]
    # Optimizers: the critic's trains the encoder, the actor's does not.
    actor_opt = _ids(p for g in policy.actor.optimizer.param_groups for p in g["params"])
    critic_opt = _ids(p for g in policy.critic.optimizer.param_groups for p in g["params"])
    assert actor_opt == _ids(policy.actor.parameters())
    assert critic_opt == _ids(policy.critic.parameters()) and encoder_ids <= critic_opt
    # The target has its own copy, equal at start.
    target = policy.critic_target.features_extractor
    assert target is not encoder and not _ids(target.parameters()) & encoder_ids
    for key, value in _encoder_tensors(encoder).items():
        assert th.equal(value, _encoder_tensors(target)[key])
    keys = policy.state_dict().keys()
    assert sum(k.startswith("critic.features_extractor.encoder.") for k in keys) == 12
    assert sum(k.startswith("actor.features_extractor.head.") for k in keys) == 4


def test_gradient_flow():
    policy = _policy()
    encoder_params = list(policy.critic.features_extractor.parameters())
    obs = _obs()
    actions = th.rand(8, 2) * 2 - 1

    # Critic loss: reaches the encoder.
    critic_loss = sum(q.pow(2).mean() for q in policy.critic(obs, actions))
    critic_loss.backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in encoder_params)
    assert all(p.grad is None for p in policy.actor.parameters())

    for p in policy.parameters():
        p.grad = None
    # Actor loss, as SAC computes it (Q of the policy's actions through the critic): never reaches it.
    actions_pi, log_prob = policy.actor.action_log_prob(obs)
    q_pi = th.cat(policy.critic(obs, actions_pi), dim=1).min(dim=1, keepdim=True)[0]
    actor_loss = (0.1 * log_prob.reshape(-1, 1) - q_pi).mean()
    actor_loss.backward()
    assert all(p.grad is None for p in encoder_params)
    assert all(p.grad is not None for p in policy.actor.mu.parameters())

    # Explicit control over the detach as well.
    for p in policy.parameters():
        p.grad = None
    policy.critic(obs, actions, detach_features=True)[0].sum().backward()
    assert all(p.grad is None for p in encoder_params)


def test_target_runs_without_a_graph():
    policy = _policy()
    with th.no_grad():
        q = policy.critic_target(_obs(), th.zeros(8, 2))[0]
    assert not q.requires_grad


def test_features_api_and_log_std_bounds():
    policy = _policy(log_std_bounds=(-10, 2))
    obs = _obs()
    features = policy.critic.features_extractor(obs.float() / 255)
    mean, log_std, _ = policy.actor.dist_params_from_features(features)
    mean_obs, log_std_obs, _ = policy.actor.get_action_dist_params(obs)
    assert th.allclose(mean, mean_obs) and th.allclose(log_std, log_std_obs)
    # Extreme pre-activations stay inside the bounds (tanh squashing, not SB3's clamp to [-20, 2]).
    with th.no_grad():
        policy.actor.log_std.bias.fill_(-1e3)
    _, log_std, _ = policy.actor.dist_params_from_features(features)
    assert th.allclose(log_std, th.full_like(log_std, -10.0))
    actions, log_prob = policy.actor.action_log_prob_from_features(features.detach())
    assert actions.shape == (8, 2) and log_prob.shape == (8,) and actions.abs().max() <= 1
    with pytest.raises(VPCPMError, match="min < max"):
        _policy(log_std_bounds=(2, -10))


def test_soft_update_targets():
    policy = _policy(encoder_tau=0.05)
    th.manual_seed(1)
    with th.no_grad():
        for p in policy.critic.parameters():
            p.copy_(th.randn_like(p))
        for p in policy.critic_target.parameters():
            p.copy_(th.randn_like(p))
    online = {k: v.clone() for k, v in policy.critic.named_parameters()}
    before = {k: v.clone() for k, v in policy.critic_target.named_parameters()}
    policy.soft_update_targets(0.1)
    for key, value in policy.critic_target.named_parameters():
        tau = 0.05 if key.startswith("features_extractor.") else 0.1
        assert th.allclose(value, tau * online[key] + (1 - tau) * before[key], atol=1e-6), key
    assert sum(k.startswith("features_extractor.") for k in online) == 12


def test_bad_arguments():
    with pytest.raises(VPCPMError, match="share_features_extractor"):
        _policy(share_features_extractor=True)
    with pytest.raises(VPCPMError, match="encoder_tau"):
        _policy(encoder_tau=1.5)


# --------------------------------------------------------------------------- with SB3's SAC
def _artifact(folder):
    th.manual_seed(0)
    encoder = PixelEncoder((9, 40, 40), features_dim=16)
    return encoder, save_encoder(encoder, folder)


def _rad(env, policy_kwargs):
    return SAC(
        "RADSACPolicy",
        env,
        policy_kwargs=policy_kwargs,
        buffer_size=250,
        batch_size=16,
        learning_starts=40,
        replay_buffer_class=buffers.PixelReplayBuffer,
        replay_buffer_kwargs={"augmentation": "crop", "image_size": 40},
        seed=0,
        device="cpu",
    )


def test_rad_trains_on_crops_and_survives_save_load(tmp_path, monkeypatch):
    encoder, path = _artifact(tmp_path / "enc")
    env = make_dmc_env("cartpole", "swingup", image_size=48, render_profile="fast", seed=0)
    kwargs = vpcpm_policy_kwargs(path, net_arch=[16], encoder_tau=0.02, log_std_bounds=(-10, 2))
    model = _rad(env, kwargs)
    model.learn(70)
    trained = _encoder_tensors(model.policy.encoder)
    assert all(not th.equal(v, trained[k]) for k, v in encoder.state_dict().items())

    obs = np.random.default_rng(0).integers(0, 256, (4, 9, 48, 48), dtype=np.uint8)
    expected, _ = model.predict(obs, deterministic=True)
    model.save(tmp_path / "rad.zip")
    shutil.rmtree(path)
    monkeypatch.setattr(artifacts, "load_encoder", lambda *a: pytest.fail("SAC.load re-read the artifact"))
    loaded = SAC.load(tmp_path / "rad.zip", device="cpu")
    assert isinstance(loaded.policy, RADSACPolicy)
    assert loaded.policy.encoder_tau == 0.02 and loaded.policy.actor.log_std_bounds == (-10.0, 2.0)
    assert loaded.policy.actor.features_extractor.extractor is loaded.policy.critic.features_extractor
    actions, _ = loaded.predict(obs, deterministic=True)
    np.testing.assert_array_equal(actions, expected)
    for key, value in _encoder_tensors(loaded.policy.encoder).items():
        assert th.equal(value, trained[key]), key


@pytest.mark.parametrize("freeze", [True, "all"])
def test_frozen_rad_keeps_the_encoder(tmp_path, freeze):
    """Frozen: the artifact's convs bit for bit (and its projection too with freeze='all'), after updates and a
    soft update."""
    encoder, path = _artifact(tmp_path / "enc")
    env = make_dmc_env("cartpole", "swingup", image_size=48, render_profile="fast", seed=1)
    model = _rad(env, vpcpm_policy_kwargs(path, freeze=freeze, net_arch=[16]))
    model.learn(60)
    model.policy.soft_update_targets(0.5)
    for extractor in (model.policy.encoder, model.policy.critic_target.features_extractor):
        for key, value in encoder.state_dict().items():
            if key.startswith("convs.") or freeze == "all":
                assert th.equal(_encoder_tensors(extractor)[key], value), key


def test_adam_is_fused_unless_the_caller_chose():
    policy = _policy()
    for optimizer in (policy.actor.optimizer, policy.critic.optimizer):
        assert isinstance(optimizer, th.optim.Adam) and optimizer.defaults["fused"] is True
    chosen = _policy(optimizer_kwargs={"foreach": True, "eps": 1e-5})
    assert not chosen.critic.optimizer.defaults["fused"] and chosen.critic.optimizer.defaults["foreach"]
    assert chosen.critic.optimizer.defaults["eps"] == 1e-5
    sgd = _policy(optimizer_class=th.optim.SGD)
    assert "fused" not in sgd.optimizer_kwargs
    # The fused step is the same update as the default one.
    params = [th.nn.Parameter(th.randn(64, 32, generator=th.Generator().manual_seed(i))) for i in range(2)]
    twins = [th.nn.Parameter(p.detach().clone()) for p in params]
    fused, plain = th.optim.Adam(params, lr=1e-3, fused=True), th.optim.Adam(twins, lr=1e-3)
    for step in range(5):
        for a, b in zip(params, twins):
            a.grad = th.randn(a.shape, generator=th.Generator().manual_seed(step))
            b.grad = a.grad.clone()
        fused.step()
        plain.step()
    for a, b in zip(params, twins):
        th.testing.assert_close(a, b)
