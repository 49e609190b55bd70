import gymnasium as gym
import numpy as np
import pytest
import torch as th

from sb3_vpcpm import RAD, DrQ, FeatureCacheReplayBuffer, PixelReplayBuffer, make_dmc_env, vpcpm_policy_kwargs
from sb3_vpcpm.errors import VPCPMError

TINY_ENCODER = {"n_filters": 4, "n_layers": 2}


def _policy_kwargs(freeze=False, **extractor):
    return vpcpm_policy_kwargs(None, freeze=freeze, features_dim=8, net_arch=[16], log_std_bounds=(-10, 2),
                               features_extractor_kwargs={**TINY_ENCODER, **extractor})


@pytest.fixture(scope="module")
def env():
    env = make_dmc_env("cartpole", "swingup", image_size=24, render_profile="fast", action_repeat=8, seed=0)
    yield env
    env.close()


def _model(cls, env, freeze=False, extractor=None, **kwargs):
    kwargs.setdefault("buffer_size", 400)
    kwargs.setdefault("learning_starts", 20)
    kwargs.setdefault("batch_size", 8)
    return cls("RADSACPolicy", env, policy_kwargs=_policy_kwargs(freeze, **(extractor or {})), seed=0, **kwargs)


def test_rad_and_drq_defaults_follow_table_1(env):
    rad = _model(RAD, env, crop_size=16, extractor={"image_size": 16})
    drq = _model(DrQ, env)
    assert (rad.augmentation, rad.n_target_augmentations, rad.n_q_augmentations) == ("crop", 1, 1)
    assert (drq.augmentation, drq.pad, drq.n_target_augmentations, drq.n_q_augmentations) == ("shift", 4, 2, 2)
    for model in (rad, drq):
        assert model.tau == 0.01 and model.target_update_interval == 2 and model.actor_update_interval == 2
        assert model.ent_coef_optimizer.param_groups[0]["lr"] == 1e-4
        assert float(th.exp(model.log_ent_coef.detach())) == pytest.approx(0.1)
        assert isinstance(model.replay_buffer, PixelReplayBuffer) and model.replay_buffer.augmentation is None


@pytest.mark.parametrize("cls", [RAD, DrQ])
@pytest.mark.parametrize("freeze", [False, True])
def test_learns_and_updates_on_schedule(env, cls, freeze):
    extractor = {"image_size": 16} if cls is RAD else {}
    kwargs = {"crop_size": 16} if cls is RAD else {}
    model = _model(cls, env, freeze=freeze, extractor=extractor, cache_features=freeze, **kwargs)
    encoder = model.policy.encoder.encoder
    before = {k: v.clone() for k, v in encoder.state_dict().items()}
    actor_before = [p.clone() for p in model.actor.parameters()]
    model.learn(60)
    assert model._n_updates == 60 - 20
    changed = {k: not th.equal(before[k], v) for k, v in encoder.state_dict().items()}
    convs = [v for k, v in changed.items() if k.startswith("convs.")]
    assert (not any(convs)) if freeze else all(convs)
    assert all(v for k, v in changed.items() if k.startswith("head.0."))  # the projection trains, frozen or not
    assert all(not th.equal(a, b) for a, b in zip(actor_before, model.actor.parameters()))
    assert isinstance(model.replay_buffer, FeatureCacheReplayBuffer) == freeze


def test_actor_only_every_second_update(env):
    model = _model(DrQ, env, learning_starts=10, batch_size=4)
    model.learn(11)  # one update
    actor = [p.clone() for p in model.actor.parameters()]
    critic = [p.clone() for p in model.critic.parameters()]
    model.learn(1, reset_num_timesteps=False)  # update 2: actor steps
    assert all(not th.equal(a, b) for a, b in zip(critic, model.critic.parameters()) if b.requires_grad)
    assert any(not th.equal(a, b) for a, b in zip(actor, model.actor.parameters()))
    actor = [p.clone() for p in model.actor.parameters()]
    model.learn(1, reset_num_timesteps=False)  # update 3: critic only
    assert all(th.equal(a, b) for a, b in zip(actor, model.actor.parameters()))


def test_drq_target_is_the_mean_over_k_augmentations(env, monkeypatch):
    model = _model(DrQ, env)
    model.learn(30)
    data = model.replay_buffer.sample(8)
    views = [th.roll(data.next_observations, shifts=k + 1, dims=-1) for k in range(2)]
    calls = iter(views)
    monkeypatch.setattr(model, "_augment", lambda obs: next(calls))
    ent_coef = th.tensor(0.1)
    th.manual_seed(1)
    target = model.target_q_values(data, ent_coef)

    th.manual_seed(1)
    expected = []
    with th.no_grad():
        for view in views:
            online = model._actor_features(model._conv(model.critic.features_extractor, view))
            target_features = model._encode(model.critic_target.features_extractor, view)
            actions, log_prob = model.actor.action_log_prob_from_features(online)
            q = model._q_values(model.critic_target, target_features, actions).min(dim=1, keepdim=True)[0]
            q = q - ent_coef * log_prob.reshape(-1, 1)
            expected.append(data.rewards + (1 - data.dones) * model.gamma * q)
    th.testing.assert_close(target, (expected[0] + expected[1]) / 2)
    assert not th.allclose(expected[0], expected[1]), "the two views must differ for the test to mean anything"


def test_drq_q_loss_is_the_mean_over_m_augmentations(env, monkeypatch):
    model = _model(DrQ, env)
    model.learn(30)
    data = model.replay_buffer.sample(8)
    views = [th.roll(data.observations, shifts=k + 1, dims=-2) for k in range(2)]
    calls = iter(views)
    monkeypatch.setattr(model, "_augment", lambda obs: next(calls))
    target = th.randn(8, 1)
    loss, first = model.critic_loss(data, target)
    per_view = []
    for view in views:
        q = model._q_values(model.critic, model._encode(model.critic.features_extractor, view), data.actions)
        per_view.append(0.5 * ((q[:, :1] - target) ** 2).mean() + 0.5 * ((q[:, 1:] - target) ** 2).mean())
    th.testing.assert_close(loss, (per_view[0] + per_view[1]) / 2)
    th.testing.assert_close(first, model._conv(model.critic.features_extractor, views[0]))


def test_a_cached_update_equals_the_uncached_one(env):
    """The update of a frozen, feature-cached DrQ is the one its uncached twin makes from pixels (raw views, so the
    two see the same inputs): the cache's obs and next-obs sides, their slots, dones and rewards are the right ones,
    and K = 2 next views with M = 1 (swapped, the cache has one view too few). Which cached view is drawn is
    test_cached_k_and_m_views_differ's."""
    kwargs = dict(freeze=True, augmentation="none", n_target_augmentations=2, n_q_augmentations=1, learning_starts=1000,
                  extractor={"precision": "fp32"}, head_precision="fp32")
    models = [_model(DrQ, make_dmc_env("cartpole", "swingup", image_size=24, render_profile="fast", action_repeat=8,
                                       seed=0), cache_features=cache,
                     replay_buffer_kwargs={"cache_dtype": "float32"} if cache else None, **kwargs)
              for cache in (True, False)]
    cached, uncached = models
    cached.policy.load_state_dict(uncached.policy.state_dict())  # before any frame is cached: the same encoder
    for model in models:
        model.learn(150)  # > one episode (125 steps): the batch below straddles an episode start
    np.testing.assert_array_equal(cached.replay_buffer.frames, uncached.replay_buffer.frames)
    around = np.arange(112, 142)  # the transitions about the episode's end and the next one's start
    slots = around[uncached.replay_buffer._is_sampleable(around, np.zeros(len(around), dtype=np.int64))]
    assert len(slots) < len(around) and uncached.replay_buffer.dones[slots].any()
    results = []
    for model in models:
        model.replay_buffer._draw = lambda batch_size: (slots, np.zeros(len(slots), dtype=np.int64))
        th.manual_seed(0)
        model.train(gradient_steps=1, batch_size=len(slots))
        losses = {k: v for k, v in model.logger.name_to_value.items() if k.endswith("loss")}
        results.append((losses, {k: v.clone() for k, v in model.policy.state_dict().items()}))
    (losses, params), (expected_losses, expected_params) = results
    assert losses.keys() == expected_losses.keys() and "train/critic_loss" in losses
    for key in losses:
        assert losses[key] == pytest.approx(expected_losses[key], rel=1e-5, abs=1e-6), key
    for key, value in expected_params.items():
        th.testing.assert_close(params[key], value, rtol=1e-5, atol=1e-6, msg=key)


def test_cache_needs_a_frozen_encoder(env):
    with pytest.raises(VPCPMError, match="frozen"):
        _model(RAD, env, freeze=False, cache_features=True, crop_size=16, extractor={"image_size": 16})


def test_save_load_keeps_the_cache_working(env, tmp_path):
    model = _model(DrQ, env, freeze=True, cache_features=True)
    model.learn(40)
    model.save(tmp_path / "model.zip")
    model.save_replay_buffer(tmp_path / "buffer.pkl")
    loaded = DrQ.load(tmp_path / "model.zip", env=env)
    loaded.load_replay_buffer(tmp_path / "buffer.pkl")
    filled = int(model.replay_buffer.writes.max())
    th.testing.assert_close(loaded.replay_buffer.conv_maps[:filled], model.replay_buffer.conv_maps[:filled],
                            rtol=0, atol=0)
    obs, _ = env.reset(seed=3)
    np.testing.assert_allclose(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
    loaded.learn(10, reset_num_timesteps=False)
    assert loaded._n_updates > model._n_updates


def test_actor_loss_skips_critic_weight_gradients_and_keeps_the_actor_gradient(env):
    model = _model(RAD, env, freeze=True, cache_features=True, crop_size=16, extractor={"image_size": 16},
                   learning_starts=1000)
    model.learn(30)
    conv = model.replay_buffer.sample_conv_features(8).conv_features[0]
    features = model._project(model.critic.features_extractor, conv).detach()
    critic_params = [p for q_net in model.critic.q_networks for p in q_net.parameters()]

    def actor_grads(q_fn):
        model.actor.optimizer.zero_grad()
        model.critic.optimizer.zero_grad(set_to_none=True)
        th.manual_seed(0)
        actions, log_prob = model._action_log_prob(model._actor_features(conv))
        loss = (0.1 * log_prob.reshape(-1, 1) - q_fn(features, actions).min(dim=1, keepdim=True)[0]).mean()
        loss.backward()
        return [p.grad.clone() for p in model.actor.parameters()], [p.grad for p in critic_params]

    reference, critic_grads_reference = actor_grads(lambda f, a: model._q_values(model.critic, f, a))
    ours, critic_grads = actor_grads(model._actor_q_values)
    assert all(g is not None for g in critic_grads_reference)  # the plain path computes them (SB3 does too)
    assert all(g is None for g in critic_grads)
    assert all(p.requires_grad for p in critic_params)  # restored after the evaluation
    for a, b in zip(reference, ours):
        th.testing.assert_close(a, b)


def test_bf16_heads_are_close_to_fp32_and_keep_fp32_outputs(env):
    model = _model(RAD, env, freeze=True, cache_features=True, crop_size=16, extractor={"image_size": 16},
                   learning_starts=20, head_precision="bf16")
    assert model._heads_bf16
    model.learn(40)  # trains with bf16 heads
    samples = model.replay_buffer.sample_conv_features(8)
    features = model._project(model.critic.features_extractor, samples.conv_features[0])
    actions = samples.actions
    bf16 = model._q_values(model.critic, features, actions)
    model._heads_bf16 = False
    fp32 = model._q_values(model.critic, features, actions)
    assert bf16.dtype == fp32.dtype == th.float32
    th.testing.assert_close(bf16, fp32, atol=0.05, rtol=0.02)
    assert not th.equal(bf16, fp32)  # the hidden layers did run in bf16
    assert all(p.dtype == th.float32 for p in model.policy.parameters())


def test_head_precision_is_checked(env):
    with pytest.raises(VPCPMError, match="precision must be one of"):
        _model(RAD, env, crop_size=16, extractor={"image_size": 16}, head_precision="fp16")


def test_warns_when_the_agent_sees_other_pixels_than_its_encoder(tmp_path):
    import warnings

    from sb3_vpcpm.artifacts import save_encoder
    from sb3_vpcpm.encoder import PixelEncoder

    spec = dict(domain="cartpole", task="swingup", image_size=28, frame_stack=3, action_repeat=8, camera_id=0,
                render_profile="fast")
    encoder = PixelEncoder((9, 24, 24), features_dim=8, **TINY_ENCODER)
    path = save_encoder(encoder, tmp_path / "enc", {"pixel_spec": spec, "training": {
        "augmentation": {"name": "random_crop", "size": 24}}})
    kwargs = dict(buffer_size=300, policy_kwargs=vpcpm_policy_kwargs(path, freeze=True, net_arch=[16]))
    rad_env = make_dmc_env("cartpole", "swingup", image_size=28, render_profile="fast")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the pixels it was pretrained on: no warning
        RAD("CnnPolicy", rad_env, crop_size=24, **kwargs)
    drq_env = make_dmc_env("cartpole", "swingup", image_size=24, render_profile="fast")
    with pytest.warns(UserWarning) as record:
        DrQ("CnnPolicy", drq_env, **kwargs)
    messages = " ".join(str(w.message) for w in record)
    assert "image_size=28, the env has image_size=24" in messages
    assert "pretrained with random_crop views, this agent trains on random_shift views" in messages


def test_rad_through_the_python_api_crops_and_refuses_crops_that_do_not_augment(env):
    """RAD("RADSACPolicy", env) on larger renders: the random encoder sees the crops (no crash at the first
    update); crops as large as the renders would not augment and are refused at construction."""
    model = RAD("RADSACPolicy", env, crop_size=16, buffer_size=100, learning_starts=10, batch_size=4, seed=0,
                policy_kwargs={"net_arch": [8], "features_extractor_kwargs": TINY_ENCODER})
    assert model.critic.features_extractor.image_size == 16
    model.learn(14)
    assert model._n_updates > 0
    with pytest.raises(VPCPMError, match="crop_size=24 is not below the 24-px observations"):
        RAD("RADSACPolicy", env, crop_size=24, buffer_size=100)


def test_an_explicit_extractor_precision_is_kept_or_conflicts(env):
    model = _model(DrQ, env, extractor={"precision": "fp32"})
    assert model.encoder_precision == "fp32" and model.critic.features_extractor.precision == "fp32"
    with pytest.raises(VPCPMError, match="encoder_precision='bf16' but features_extractor_kwargs has precision"):
        _model(DrQ, env, extractor={"precision": "fp32"}, encoder_precision="bf16")


def test_sb3_load_keeps_a_small_crop_and_channels_last_envs_are_transposed_first(env, tmp_path):
    """SB3's load restores crop_size before the crop check; a (H, W, C) env is checked once transposed."""
    model = RAD("RADSACPolicy", env, crop_size=16, buffer_size=100, learning_starts=10, batch_size=4, seed=0,
                policy_kwargs={"net_arch": [8], "features_extractor_kwargs": TINY_ENCODER})
    model.learn(12)
    model.save(tmp_path / "rad.zip")
    loaded = RAD.load(tmp_path / "rad.zip", env=env)
    assert loaded.crop_size == 16 and loaded.critic.features_extractor.image_size == 16
    loaded.learn(4, reset_num_timesteps=False)

    class ChannelsLast(gym.ObservationWrapper):
        def __init__(self, inner):
            super().__init__(inner)
            c, h, w = inner.observation_space.shape
            self.observation_space = gym.spaces.Box(0, 255, (h, w, c), np.uint8)

        def observation(self, observation):
            return np.transpose(observation, (1, 2, 0))

    hwc = RAD("RADSACPolicy", ChannelsLast(env), crop_size=16, buffer_size=100, learning_starts=10, batch_size=4,
              policy_kwargs={"net_arch": [8], "features_extractor_kwargs": TINY_ENCODER})
    assert hwc.observation_space.shape == (9, 24, 24)
