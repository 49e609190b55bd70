"""The design card's path: SB3's own ``SAC("CnnPolicy", env, policy_kwargs=vpcpm_policy_kwargs(...))``.

Frozen, each distinct batch goes through the conv encoder once per update (the actor's, critic's and target's
copies share it), and the same update as before comes out; with ``FeatureCacheReplayBuffer(encoder=...)`` the
update runs on cached features and equals the uncached one when both see the same crop.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.preprocessing import preprocess_obs

from sb3_vpcpm import DrQ, FeatureCacheReplayBuffer, PixelReplayBuffer, make_dmc_env, torch_layers, vpcpm_policy_kwargs
from sb3_vpcpm.agents import to_stock_sac
from sb3_vpcpm.artifacts import save_encoder
from sb3_vpcpm.encoder import PixelEncoder
from sb3_vpcpm.errors import InvalidArgumentError, VPCPMError
from sb3_vpcpm.torch_layers import EncodedBatches, StockSACBatch


@pytest.fixture(scope="module")
def artifact(tmp_path_factory):
    th.manual_seed(0)
    spec = dict(domain="cartpole", task="swingup", image_size=32, frame_stack=3, action_repeat=8, camera_id=0,
                render_profile="fast")
    return save_encoder(PixelEncoder((9, 32, 32), features_dim=8, n_filters=8, n_layers=2),
                        tmp_path_factory.mktemp("enc") / "enc", {"pixel_spec": spec})


def _sac(artifact, buffer_class=PixelReplayBuffer, freeze=True, **buffer_kwargs):
    env = make_dmc_env("cartpole", "swingup", image_size=32, render_profile="fast", seed=0)
    return SAC("CnnPolicy", env, policy_kwargs=vpcpm_policy_kwargs(artifact, freeze=freeze, net_arch=[16],
                                                                   features_extractor_kwargs={"precision": "fp32"}),
               replay_buffer_class=buffer_class, replay_buffer_kwargs=buffer_kwargs, buffer_size=300, batch_size=16,
               learning_starts=10_000, seed=0, device="cpu")


def _one_update(model, slots, seed=0):
    """One SB3 update on the transitions at ``slots`` (fixed batch), the losses SB3 logged and the parameters."""
    model.replay_buffer._draw = lambda batch_size: (slots, np.zeros(len(slots), dtype=np.int64))
    th.manual_seed(seed)
    model.train(gradient_steps=1, batch_size=len(slots))
    values = {k: v for k, v in model.logger.name_to_value.items() if k.endswith("loss")}
    return values, {k: v.clone() for k, v in model.policy.state_dict().items()}


def test_frozen_stock_sac_encodes_each_batch_once_and_gives_the_same_update(artifact, monkeypatch):
    slots = np.arange(5, 21)
    reference, shared = _sac(artifact, share_encoded_batches=False), _sac(artifact)  # as before: every call encodes
    for model in (reference, shared):
        model.learn(40)
    calls = []
    real = PixelEncoder.forward_conv
    monkeypatch.setattr(PixelEncoder, "forward_conv", lambda self, x: calls.append(len(x)) or real(self, x))
    losses, params = _one_update(shared, slots)
    assert calls == [16, 16], f"SB3's five encoder calls of an update became two: {calls}"
    calls.clear()
    expected_losses, expected_params = _one_update(reference, slots)
    assert calls == [16] * 5
    assert losses == expected_losses and losses
    for key, value in expected_params.items():
        assert th.equal(params[key], value), key


def test_cached_stock_sac_equals_the_uncached_update_on_one_crop(artifact):
    slots = np.arange(5, 21)
    uncached = _sac(artifact)
    cached = _sac(artifact, FeatureCacheReplayBuffer, encoder=artifact, precision="fp32",
                  cache_dtype="float32")
    for model in (uncached, cached):
        model.learn(40)
    np.testing.assert_array_equal(cached.replay_buffer.frames[:41], uncached.replay_buffer.frames[:41])
    cached.policy.load_state_dict(uncached.policy.state_dict())  # the same heads (the buffer's encoder drew RNG)
    samples = cached.replay_buffer.sample(4)
    n_flatten = cached.critic.features_extractor.encoder.n_flatten
    assert samples.observations.shape == (4, n_flatten)  # conv features in place of pixels
    losses, params = _one_update(cached, slots)
    expected_losses, expected_params = _one_update(uncached, slots)
    assert losses.keys() == expected_losses.keys() and losses
    for key in losses:
        assert losses[key] == pytest.approx(expected_losses[key], rel=1e-5, abs=1e-6), key
    for key, value in expected_params.items():
        th.testing.assert_close(params[key], value, rtol=1e-5, atol=1e-6, msg=key)
    obs, _ = make_dmc_env("cartpole", "swingup", image_size=32, render_profile="fast", seed=1).reset(seed=1)
    assert cached.predict(obs, deterministic=True)[0].shape == (1,), "acting still works from pixels"


def test_design_card_frozen_trains_each_projection_on_fixed_convs(artifact):
    """SAC("CnnPolicy") with vpcpm_policy_kwargs(freeze=True): actor and critic each train their own projection (SB3
    gives them separate extractors), the conv layers stay the artifact's, the target's projection follows by tau."""
    model = _sac(artifact)
    extractors = {name: getattr(model.policy, name).features_extractor for name in ("actor", "critic")}
    model.learn(40)  # no update yet (learning_starts)
    before = {name: {k: v.clone() for k, v in e.encoder.state_dict().items()} for name, e in extractors.items()}
    model.train(gradient_steps=2, batch_size=16)
    for name, extractor in extractors.items():
        after = extractor.encoder.state_dict()
        assert all(th.equal(before[name][k], v) for k, v in after.items() if k.startswith("convs.")), name
        assert not th.equal(before[name]["head.0.weight"], after["head.0.weight"]), name
    assert not th.equal(model.policy.actor.features_extractor.encoder.head[0].weight,
                        model.policy.critic.features_extractor.encoder.head[0].weight)


def test_a_cached_buffer_refuses_a_policy_with_other_weights(tmp_path):
    """The buffer caches one encoder's features: a policy on another encoder (or precision) refuses them instead
    of training its heads on features it never acts on."""
    spec = dict(domain="cartpole", task="swingup", image_size=32, frame_stack=3, action_repeat=8, camera_id=0,
                render_profile="fast")
    a, b, c = (save_encoder(PixelEncoder((9, 32, 32), features_dim=8, n_filters=8, n_layers=2), tmp_path / name,
                            {"pixel_spec": spec}) for name in "abc")
    for policy_encoder, buffer_kwargs in ((a, {"encoder": b, "precision": "fp32"}),
                                          (c, {"encoder": c, "precision": "bf16"})):
        model = _sac(policy_encoder, FeatureCacheReplayBuffer, **buffer_kwargs)
        model.learn(30)
        with pytest.raises(VPCPMError, match="encodes with this policy's conv weights"):
            model.train(gradient_steps=1, batch_size=8)


# ------------------------------------------------------------------ who owns the shared passes (StockSACBatch)
def _count_passes(monkeypatch):
    calls = []
    real = PixelEncoder.forward_conv
    monkeypatch.setattr(PixelEncoder, "forward_conv", lambda self, x: calls.append(len(x)) or real(self, x))
    return calls


def test_encoded_batches_belong_to_their_buffer_not_to_the_process(artifact, monkeypatch):
    """Two SACs on equal frames and weights: each update encodes its own batches (nothing reaches another model's
    update), and a model with share_encoded_batches=False encodes at every call."""
    slots = np.arange(5, 21)
    first, second = _sac(artifact), _sac(artifact)
    for model in (first, second):
        model.learn(40)
        assert isinstance(model.replay_buffer.encoded_batches, EncodedBatches)
    calls = _count_passes(monkeypatch)
    _one_update(first, slots)
    _one_update(second, slots)
    assert calls == [16, 16, 16, 16]
    assert not hasattr(torch_layers, "_MEMO") and not hasattr(torch_layers, "_CACHING_ENCODERS")


def test_the_mark_survives_preprocess_obs_and_nothing_else(artifact):
    model = _sac(artifact)
    model.learn(30)
    samples = model.replay_buffer.sample(4)
    assert isinstance(samples.observations, StockSACBatch) and samples.observations.buffer is model.replay_buffer
    images = preprocess_obs(samples.observations, model.observation_space)
    assert isinstance(images, StockSACBatch) and images.buffer is model.replay_buffer
    assert th.equal(images, samples.observations.as_subclass(th.Tensor).float() / 255)
    for other in (images[:, :3], images.reshape(4, -1), images + 1, th.split(images, 2)[0],
                  model.critic.features_extractor(images)):
        assert type(other) is th.Tensor


def test_rad_and_drq_buffers_share_nothing(artifact):
    env = make_dmc_env("cartpole", "swingup", image_size=32, render_profile="fast", seed=0)
    model = DrQ("RADSACPolicy", env, policy_kwargs=vpcpm_policy_kwargs(artifact, freeze=True, net_arch=[16]),
                buffer_size=300, batch_size=8, learning_starts=20, seed=0)
    model.learn(25)
    assert model.replay_buffer.encoded_batches is None
    assert type(model.replay_buffer.sample(4).observations) is th.Tensor


def test_a_plain_2d_input_is_not_taken_for_cached_features(artifact):
    model = _sac(artifact)
    extractor = model.critic.features_extractor
    with pytest.raises(InvalidArgumentError, match=r"not \(C, H, W\) images"):
        extractor(th.zeros(2, extractor.encoder.n_flatten))


def test_to_stock_sac_shares_the_frozen_passes_of_each_batch(artifact, monkeypatch):
    """The stock SAC of a frozen agent samples marked batches: its five extractor calls are two conv passes."""
    env = make_dmc_env("cartpole", "swingup", image_size=32, render_profile="fast", seed=0)
    policy_kwargs = vpcpm_policy_kwargs(artifact, freeze=True, net_arch=[16],
                                        features_extractor_kwargs={"precision": "fp32"})
    agent = DrQ("RADSACPolicy", env, policy_kwargs=policy_kwargs, buffer_size=300, batch_size=16,
                learning_starts=10_000, seed=0)
    sac = to_stock_sac(agent, env)
    sac.learn(40)
    calls = _count_passes(monkeypatch)
    sac.train(gradient_steps=1, batch_size=16)
    assert calls == [16, 16]


def test_a_pickled_buffer_keeps_sharing_and_none_of_its_batches(artifact, tmp_path):
    model = _sac(artifact)
    model.learn(30)
    model.train(gradient_steps=1, batch_size=8)
    assert model.replay_buffer.encoded_batches._entries
    model.save_replay_buffer(tmp_path / "buffer.pkl")
    model.load_replay_buffer(tmp_path / "buffer.pkl")
    assert isinstance(model.replay_buffer.encoded_batches, EncodedBatches)
    assert model.replay_buffer.encoded_batches._entries == {}
    model.train(gradient_steps=1, batch_size=8)
