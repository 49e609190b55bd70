"""The conv-map cache of frozen conv layers (FeatureCacheReplayBuffer): exact for every even crop offset, views drawn
independently, memory checked before a run."""

import numpy as np
import pytest
import torch as th

from sb3_vpcpm import RAD, DrQ, FeatureCacheReplayBuffer, make_dmc_env, vpcpm_policy_kwargs
from sb3_vpcpm.augmentations import crop_at, replicate_pad

TINY = {"n_filters": 4, "n_layers": 2}
#: fp32 rounding of these conv maps (values of order 1): an odd offset or a wrong window is off by far more
FP32 = 1e-5


def _model(cls, size, cache_dtype="float32", precision="fp32", **kwargs):
    env = make_dmc_env("cartpole", "swingup", image_size=size, render_profile="fast", action_repeat=8, seed=0)
    extractor = {**TINY, "precision": precision, **kwargs.pop("extractor", {})}
    return cls("RADSACPolicy", env, buffer_size=kwargs.pop("buffer_size", 400), learning_starts=1000, batch_size=8,
               cache_features=True, replay_buffer_kwargs={"cache_dtype": cache_dtype}, seed=0,
               policy_kwargs=vpcpm_policy_kwargs(None, freeze=True, features_dim=8, net_arch=[16],
                                                 features_extractor_kwargs=extractor), **kwargs)


def _every_offset(model, source, crop):
    """For stored stacks, the cached window at each offset k against the conv features of the pixels cropped at
    2k: the worst difference and the number of offsets."""
    buffer, extractor = model.replay_buffer, model.critic.features_extractor
    slots, envs = buffer._draw(6)
    stacks = buffer._stacks(slots, envs)[1]
    images = source(stacks)
    w, worst, n = buffer.window_size, 0.0, 0
    maps = buffer.conv_maps[th.from_numpy(slots), th.from_numpy(envs)].float()
    for top in range(buffer.max_offset + 1):
        for left in range(buffer.max_offset + 1):
            pixels = crop_at(images, th.full((6,), 2 * top), th.full((6,), 2 * left), crop)
            with th.no_grad():
                expected = model._conv(extractor, pixels)
            cached = maps[:, :, top:top + w, left:left + w].reshape(6, -1)
            worst, n = max(worst, float((cached - expected).abs().max())), n + 1
    return worst, n


@pytest.mark.parametrize("buffer_size", [400, 60])
def test_rad_cache_is_the_conv_features_of_every_even_crop(buffer_size):
    """Each cached map, windowed at k, is the frozen convs applied to the stack cropped at pixel offset 2k: for all
    of them, in fp32 to its rounding (oneDNN sums in another order for another batch size: bit for bit at the same
    one), also after the ring has wrapped (60 < 150 steps) and across an episode start."""
    model = _model(RAD, 40, crop_size=32, extractor={"image_size": 32}, buffer_size=buffer_size)
    model.learn(150)  # > one episode (125 steps)
    assert (model.replay_buffer.writes > model.replay_buffer.buffer_size).all() == (buffer_size == 60)
    worst, n = _every_offset(model, lambda stacks: stacks, 32)
    assert n == 25 and worst < FP32  # (40 - 32) / 2 + 1 = 5 even offsets a side


def test_drq_cache_is_the_conv_features_of_every_even_shift():
    model = _model(DrQ, 24)
    model.learn(40)
    worst, n = _every_offset(model, lambda stacks: replicate_pad(stacks, 4), 24)
    assert n == 25 and worst < FP32  # pad 4: shifts 0, 2, ..., 8 of the 32-px padded frame


def test_paper_sizes_give_81_rad_crops_and_25_drq_shifts():
    model = _model(RAD, 100, crop_size=84, extractor={"image_size": 84, "n_layers": 4}, buffer_size=10)
    buffer = model.replay_buffer
    assert (buffer.map_size, buffer.window_size, (buffer.max_offset + 1) ** 2) == (43, 35, 81)
    model = _model(DrQ, 84, extractor={"n_layers": 4}, buffer_size=10)
    assert (model.replay_buffer.map_size, model.replay_buffer.window_size, (model.replay_buffer.max_offset + 1) ** 2) \
        == (39, 35, 25)
    paper = _model(RAD, 100, cache_dtype="bfloat16", crop_size=84,
                   extractor={"image_size": 84, "n_layers": 4, "n_filters": 32}, buffer_size=10)
    assert paper.replay_buffer.bytes_per_observation == 32 * 43 * 43 * 2 == 118336


def test_bf16_cache_is_within_bf16_rounding():
    model = _model(RAD, 40, cache_dtype="bfloat16", crop_size=32, extractor={"image_size": 32})
    model.learn(40)
    worst, _ = _every_offset(model, lambda stacks: stacks, 32)
    scale = float(model.replay_buffer.conv_maps[:40].float().abs().max())
    assert 0 < worst <= scale * 2 ** -8  # bf16 keeps 8 significant bits


def test_views_and_sides_draw_independent_offsets():
    """K and M views, obs and next obs: each an independent even offset per sample, all offsets drawn."""
    model = _model(DrQ, 24)
    model.learn(40)
    buffer = model.replay_buffer
    rows = th.arange(buffer.map_size, dtype=th.float32)
    buffer.conv_maps[:] = (rows[:, None] * 100 + rows[None, :])  # the value at (y, x) names it
    samples = buffer.sample_conv_features(4000, n_obs_views=2, n_next_views=2)
    offsets = [side[view, :, 0] for side in (samples.conv_features, samples.next_conv_features) for view in range(2)]
    n_offsets = (buffer.max_offset + 1) ** 2
    for side in offsets:
        counts = np.unique(side.numpy(), return_counts=True)[1]
        assert len(counts) == n_offsets and counts.min() > 4000 / n_offsets / 2, "every offset, about uniformly"
    for i in range(4):
        for j in range(i + 1, 4):
            same = float((offsets[i] == offsets[j]).float().mean())
            assert 0.5 / n_offsets < same < 2 / n_offsets, "two draws agree as often as independent ones do"


def test_the_cache_is_computed_again_for_a_loaded_buffer():
    model = _model(RAD, 40, crop_size=32, extractor={"image_size": 32})
    model.learn(60)
    arrays = model.replay_buffer.state_arrays()
    assert "conv_maps" not in arrays and "features" not in arrays  # a function of the frames and the frozen convs
    twin = _model(RAD, 40, crop_size=32, extractor={"image_size": 32})
    twin.policy.load_state_dict(model.policy.state_dict())
    twin.replay_buffer.load_state_arrays(arrays)
    th.testing.assert_close(twin.replay_buffer.conv_maps[:60], model.replay_buffer.conv_maps[:60], rtol=0, atol=FP32)


def test_memory_is_checked_before_a_run(monkeypatch):
    """A run whose observations (frames and maps) do not fit in the memory available is refused before it starts,
    naming a buffer_size that fits."""
    import sb3_vpcpm.buffers as buffers

    model = _model(RAD, 40, crop_size=32, extractor={"image_size": 32}, buffer_size=1000)
    per = model.replay_buffer.bytes_per_observation + 3 * 40 * 40
    monkeypatch.setattr(buffers, "available_memory", lambda: 100 * per)
    with pytest.raises(MemoryError, match=r"more than the .* GB available; use buffer_size=90 \(or fewer\)"):
        model.learn(500)
    assert model.num_timesteps == 0
    model.learn(50)  # fits


def test_a_buffer_caches_with_its_own_augmentation():
    env = make_dmc_env("cartpole", "swingup", image_size=24, render_profile="fast", action_repeat=8, seed=0)
    buffer = FeatureCacheReplayBuffer(50, env.observation_space, env.action_space, augmentation="shift", pad=2)
    calls = []
    buffer.attach_encoder(lambda images: calls.append(images.shape) or th.zeros(len(images), 2, 11, 11), n_filters=2,
                          n_layers=2, augmentation="shift", pad=2)
    assert (buffer.map_size, buffer.window_size, buffer.max_offset) == (11, 9, 2)
    obs, _ = env.reset(seed=0)
    next_obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    buffer.add(obs[None], next_obs[None], np.zeros((1, 1)), np.array([reward]), np.array([False]), [info])
    assert calls and calls[-1][-1] == 28  # the 24-px frames padded by 2 on each side
