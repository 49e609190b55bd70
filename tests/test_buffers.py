"""PixelReplayBuffer: every sampled transition is one the env produced, stored with each frame once."""

from __future__ import annotations

import pickle
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, NatureCNN
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_vpcpm.augmentations import center_crop
from sb3_vpcpm.buffers import PixelReplayBuffer
from sb3_vpcpm.envs import make_dmc_env, make_dmc_vec_env
from sb3_vpcpm.errors import VPCPMError

TINY_SAC = dict(policy_kwargs=dict(net_arch=[16], features_extractor_kwargs=dict(features_dim=16)))


@pytest.fixture
def one_torch_thread():
    """Tiny networks gain nothing from intra-op threads, and on a shared 2-core machine spinning
    OpenMP threads make each SAC update about 8x slower."""
    threads = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(threads)


# ---------------------------------------------------------------------------- a env whose frames say who they are
def code_frame(env_id: int, episode: int, step: int, size: int) -> np.ndarray:
    """A 3 x size x size frame that encodes (env id, episode, step) in its first pixels."""
    base = np.arange(3 * size * size, dtype=np.int64).reshape(3, size, size)
    frame = (base * (2 * env_id + 3) + 17 * episode + 101 * step + 1) % 256
    frame[0, 0, :5] = (env_id, episode % 256, episode // 256, step % 256, step // 256)
    return frame.astype(np.uint8)


def decode_frame(frame: np.ndarray) -> tuple[int, int, int]:
    env_id, ep_low, ep_high, step_low, step_high = (int(v) for v in frame[0, 0, :5])
    return env_id, ep_low + 256 * ep_high, step_low + 256 * step_high


def code_stack(env_id: int, episode: int, step: int, frame_stack: int, size: int, fill: str) -> np.ndarray:
    """The observation the env shows at ``step``: older frames clamp at the reset frame (or are zeros)."""
    frames = []
    for back in range(frame_stack - 1, -1, -1):
        if step - back >= 0:
            frames.append(code_frame(env_id, episode, step - back, size))
        elif fill == "zeros":
            frames.append(np.zeros((3, size, size), dtype=np.uint8))
        else:
            frames.append(code_frame(env_id, episode, 0, size))
    return np.concatenate(frames)


class CodeEnv(gym.Env):
    """Episodes of lengths ``lengths[episode % len(lengths)]``; even episodes terminate, odd ones truncate.

    ``log[(episode, step)]`` records the action taken at ``step`` and its reward.
    """

    metadata = {"render_modes": []}

    def __init__(self, env_id: int, lengths: list[int], frame_stack: int = 3, size: int = 12,
                 fill: str = "repeat") -> None:
        self.env_id, self.lengths, self.frame_stack, self.size, self.fill = env_id, lengths, frame_stack, size, fill
        self.observation_space = spaces.Box(0, 255, (3 * frame_stack, size, size), dtype=np.uint8)
        self.action_space = spaces.Box(-1, 1, (2,), dtype=np.float32)
        self.episode, self.t = -1, 0
        self.log: dict[tuple[int, int], tuple[np.ndarray, float]] = {}

    def _obs(self) -> np.ndarray:
        return code_stack(self.env_id, self.episode, self.t, self.frame_stack, self.size, self.fill)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.episode, self.t = self.episode + 1, 0
        return self._obs(), {}

    def step(self, action):
        reward = float(self.env_id * 1000 + self.episode + self.t / 100)
        self.log[(self.episode, self.t)] = (np.array(action, dtype=np.float32), reward)
        self.t += 1
        ended = self.t >= self.lengths[self.episode % len(self.lengths)]
        terminated = ended and self.episode % 2 == 0
        return self._obs(), reward, terminated, ended and not terminated, {}

    def terminates(self, episode: int, step: int) -> bool:
        return step >= self.lengths[episode % len(self.lengths)] and episode % 2 == 0


def check_samples(samples, envs: list[CodeEnv]) -> set[tuple[int, int, int]]:
    """Assert that each sampled transition is exactly what its env produced; return their identities."""
    obs, next_obs = samples.observations.cpu().numpy(), samples.next_observations.cpu().numpy()
    actions, rewards, dones = (x.cpu().numpy() for x in (samples.actions, samples.rewards, samples.dones))
    assert samples.observations.dtype == th.uint8 and samples.next_observations.dtype == th.uint8
    seen = set()
    for i in range(len(obs)):
        env_id, episode, step = decode_frame(next_obs[i, -3:])
        env = envs[env_id]
        assert step >= 1, "an episode-start frame was sampled as a next observation"
        args = (env.frame_stack, env.size, env.fill)
        np.testing.assert_array_equal(next_obs[i], code_stack(env_id, episode, step, *args))
        np.testing.assert_array_equal(obs[i], code_stack(env_id, episode, step - 1, *args))
        action, reward = env.log[(episode, step - 1)]
        np.testing.assert_array_equal(actions[i], action)
        assert rewards[i, 0] == np.float32(reward)
        # truncated transitions bootstrap: only terminations count as done
        assert dones[i, 0] == float(env.terminates(episode, step))
        seen.add((env_id, episode, step))
    return seen


def all_sampleable(buffer: PixelReplayBuffer):
    slots, env_indices = np.divmod(np.arange(buffer.buffer_size * buffer.n_envs), buffer.n_envs)
    keep = buffer._is_sampleable(slots, env_indices)
    return buffer._get_samples(slots[keep], env_indices=env_indices[keep])


def run_vec_env(vec_env: DummyVecEnv, buffer: PixelReplayBuffer, n_steps: int, seed: int = 0) -> None:
    """Collect with SB3's own ``_store_transition`` (terminal_observation substitution included)."""
    rng = np.random.default_rng(seed)
    algo = SimpleNamespace(_vec_normalize_env=None, _last_obs=vec_env.reset())
    for _ in range(n_steps):
        actions = rng.uniform(-1, 1, (vec_env.num_envs, 2)).astype(np.float32)
        new_obs, rewards, dones, infos = vec_env.step(actions)
        OffPolicyAlgorithm._store_transition(algo, buffer, actions, new_obs, rewards, dones, infos)


def expected_kept(envs: list[CodeEnv], capacity: int, frame_stack: int, start_frames: int):
    """Transitions whose frames are all among the last ``capacity`` frames written for their env."""
    kept = set()
    for env in envs:
        writes: list[tuple[int, int]] = []  # (episode, step) of each stored frame, in write order
        starts: dict[int, int] = {}
        for episode, step in sorted(env.log):
            if step == 0:
                starts[episode] = len(writes)
                writes.extend([(episode, 0)] * start_frames)
            writes.append((episode, step + 1))
        for index, (episode, step) in enumerate(writes):
            if step == 0:
                continue
            oldest = max(index - frame_stack, starts[episode])
            if oldest >= len(writes) - capacity:
                kept.add((env.env_id, episode, step))
    return kept


# ---------------------------------------------------------------------------- exactness
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    lengths=st.lists(st.lists(st.integers(1, 6), min_size=1, max_size=4), min_size=1, max_size=2),
    frame_stack=st.integers(1, 3),
    extra_capacity=st.integers(0, 20),
    n_steps=st.integers(1, 70),
    fill=st.sampled_from(["repeat", "zeros"]),
)
def test_samples_are_what_the_envs_produced(lengths, frame_stack, extra_capacity, n_steps, fill):
    n_envs = len(lengths)
    envs = [CodeEnv(i, lengths[i], frame_stack=frame_stack, fill=fill) for i in range(n_envs)]
    vec_env = DummyVecEnv([lambda env=env: env for env in envs])
    capacity = frame_stack + 1 + extra_capacity
    buffer = PixelReplayBuffer(capacity * n_envs, vec_env.observation_space, vec_env.action_space,
                               device="cpu", n_envs=n_envs)
    run_vec_env(vec_env, buffer, n_steps)

    start_frames = 1 if fill == "repeat" or frame_stack == 1 else 2
    kept = expected_kept(envs, capacity, frame_stack, start_frames)
    assert buffer.size() == len(kept)
    if kept:
        assert check_samples(all_sampleable(buffer), envs) == kept
        assert check_samples(buffer.sample(64), envs) <= kept
    else:
        with pytest.raises(VPCPMError, match="no complete transition"):
            buffer.sample(4)


def test_before_wrap_every_transition_is_sampleable():
    envs = [CodeEnv(0, [1, 4, 2]), CodeEnv(1, [3, 1, 1, 5])]
    vec_env = DummyVecEnv([lambda env=env: env for env in envs])
    buffer = PixelReplayBuffer(2 * 200, vec_env.observation_space, vec_env.action_space, device="cpu", n_envs=2)
    run_vec_env(vec_env, buffer, 50)
    produced = {(env.env_id, episode, step + 1) for env in envs for episode, step in env.log}
    assert buffer.size() == len(produced) == 100
    assert check_samples(all_sampleable(buffer), envs) == produced
    # uniform over the stored transitions: 2000 draws of 100 reach almost all of them
    assert len(check_samples(buffer.sample(2000), envs)) >= 95


def test_sac_collects_and_trains_across_episodes_and_env_resets(one_torch_thread):
    envs = [CodeEnv(0, [1, 7, 3], size=40), CodeEnv(1, [5, 2], size=40)]
    vec_env = DummyVecEnv([lambda env=env: env for env in envs])
    model = SAC("CnnPolicy", vec_env, buffer_size=60, learning_starts=50, batch_size=8, seed=0,
                replay_buffer_class=PixelReplayBuffer, replay_buffer_kwargs=dict(augmentation="shift"),
                **TINY_SAC)
    model.learn(60)
    assert isinstance(model.replay_buffer, PixelReplayBuffer) and model.replay_buffer.writes.min() > 30
    buffer = model.replay_buffer
    buffer.augmentation = None  # check raw frames
    check_samples(buffer.sample(128), envs)
    # learn() again resets the envs without a done: the buffer must start new episodes there
    buffer.augmentation = "shift"
    model.learn(20, reset_num_timesteps=True)
    buffer.augmentation = None
    check_samples(all_sampleable(buffer), envs)


def test_real_dmc_env_transitions():
    # next stack -> every (obs, action, reward) that led to it: at 40 px a cart resting against the
    # wall renders identical stacks on consecutive steps
    recorded: dict[bytes, list[tuple[np.ndarray, np.ndarray, float]]] = {}

    class Recorder(gym.Wrapper):
        def reset(self, **kwargs):
            self.last, info = self.env.reset(**kwargs)
            return self.last, info

        def step(self, action):
            obs, reward, terminated, truncated, info = self.env.step(action)
            recorded.setdefault(obs.tobytes(), []).append((self.last, np.array(action), reward))
            assert not terminated  # cartpole only truncates
            self.last = obs
            return obs, reward, terminated, truncated, info

    env = make_dmc_env("cartpole", "swingup", image_size=40, render_profile="fast", seed=0)
    vec_env = DummyVecEnv([lambda: Recorder(env)])
    buffer = PixelReplayBuffer(100, vec_env.observation_space, vec_env.action_space, device="cpu")
    algo = SimpleNamespace(_vec_normalize_env=None, _last_obs=vec_env.reset())
    rng = np.random.default_rng(0)
    truncations = 0
    for _ in range(140):  # one 125-step episode, its truncation, and a wrap of the 100-frame ring
        action = rng.uniform(-1, 1, (1, 1)).astype(np.float32)
        new_obs, rewards, dones, infos = vec_env.step(action)
        truncations += int(infos[0].get("TimeLimit.truncated", False))
        OffPolicyAlgorithm._store_transition(algo, buffer, action, new_obs, rewards, dones, infos)
    assert truncations == 1 and buffer.writes[0] == 142

    samples = all_sampleable(buffer)
    # 142 frames written into 100 slots: transitions of episode 0 need frames max(p - 3, 0) >= 42
    assert len(samples.observations) == buffer.size() == (125 - 45 + 1) + 15
    assert (samples.dones == 0).all()  # the truncation bootstraps
    for i in range(len(samples.observations)):
        candidates = recorded[samples.next_observations[i].numpy().tobytes()]
        assert any(
            np.array_equal(samples.observations[i].numpy(), obs)
            and np.array_equal(samples.actions[i].numpy(), action.ravel())
            and samples.rewards[i, 0].item() == np.float32(reward)
            for obs, action, reward in candidates
        )


@pytest.mark.skipif(not th.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("augmentation", [None, "shift", "crop"])
def test_cuda_samples_match_cpu(augmentation):
    buffer, envs = filled_buffer(48, augmentation=augmentation, image_size=40 if augmentation == "crop" else None)
    slots, env_indices = buffer._draw(64)
    buffer.device = th.device("cuda")
    samples = buffer._get_samples(slots, env_indices=env_indices)
    assert samples.observations.is_cuda and samples.observations.shape == (64, *buffer.sample_shape)
    if augmentation is None:
        buffer.device = th.device("cpu")
        reference = buffer._get_samples(slots, env_indices=env_indices)
        assert th.equal(samples.observations.cpu(), reference.observations)
        assert th.equal(samples.next_observations.cpu(), reference.next_observations)
        check_samples(samples, envs)


def test_next_obs_must_be_the_terminal_observation():
    env = CodeEnv(0, [2])
    buffer = PixelReplayBuffer(50, env.observation_space, env.action_space, device="cpu")
    obs, _ = env.reset()
    first, *_ = env.step(np.zeros(2))
    reset_obs, _ = env.reset()
    buffer.add(obs[None], first[None], np.zeros((1, 2)), np.zeros(1), np.array([False]), [{}])
    with pytest.raises(VPCPMError, match="terminal observation"):
        buffer.add(first[None], reset_obs[None], np.zeros((1, 2)), np.zeros(1), np.array([True]), [{}])


# ---------------------------------------------------------------------------- timeouts
@pytest.mark.parametrize("handle_timeout_termination", [True, False])
def test_truncated_transitions_bootstrap(handle_timeout_termination):
    env = CodeEnv(0, [2, 2])  # episode 0 terminates, episode 1 truncates
    vec_env = DummyVecEnv([lambda: env])
    buffer = PixelReplayBuffer(50, vec_env.observation_space, vec_env.action_space, device="cpu",
                               handle_timeout_termination=handle_timeout_termination)
    run_vec_env(vec_env, buffer, 4)
    samples = all_sampleable(buffer)
    identity = [decode_frame(frame[-3:].numpy()) for frame in samples.next_observations]
    dones = dict(zip(identity, samples.dones[:, 0].tolist(), strict=True))
    assert dones == {(0, 0, 1): 0.0, (0, 0, 2): 1.0, (0, 1, 1): 0.0,
                     (0, 1, 2): 0.0 if handle_timeout_termination else 1.0}


# ---------------------------------------------------------------------------- memory
@pytest.mark.parametrize("size", [84, 100])
def test_memory_per_transition_is_a_quarter_of_sb3(size):
    obs_space = spaces.Box(0, 255, (9, size, size), dtype=np.uint8)
    action_space = spaces.Box(-1, 1, (6,), dtype=np.float32)
    ours = PixelReplayBuffer(1000, obs_space, action_space, device="cpu", n_envs=2)
    sb3 = ReplayBuffer(1000, obs_space, action_space, device="cpu", n_envs=2)
    sb3_bytes = sum(getattr(sb3, name).nbytes for name in
                    ("observations", "next_observations", "actions", "rewards", "dones", "timeouts"))
    assert ours.nbytes / 1000 <= 0.25 * sb3_bytes / 1000
    assert not hasattr(ours, "next_observations") and not hasattr(ours, "observations")
    assert ours.frames.shape == (500, 2, 3, size, size)


# ---------------------------------------------------------------------------- augmentation
def filled_buffer(size: int, n_envs: int = 2, **kwargs) -> tuple[PixelReplayBuffer, list[CodeEnv]]:
    envs = [CodeEnv(i, [3, 6], size=size) for i in range(n_envs)]
    vec_env = DummyVecEnv([lambda env=env: env for env in envs])
    buffer = PixelReplayBuffer(40 * n_envs, vec_env.observation_space, vec_env.action_space, device="cpu",
                               n_envs=n_envs, **kwargs)
    run_vec_env(vec_env, buffer, 30)
    return buffer, envs


@pytest.mark.parametrize(("augmentation", "kwargs", "out"), [
    ("crop", dict(image_size=40), 40),
    ("crop", dict(image_size=48), 48),
    ("shift", dict(pad=4), 48),
    ("shift", dict(pad=0), 48),
    (None, {}, 48),
])
def test_augmented_shapes(augmentation, kwargs, out):
    buffer, envs = filled_buffer(48, augmentation=augmentation, **kwargs)
    samples = buffer.sample(32)
    assert buffer.sample_shape == (9, out, out)
    for images in (samples.observations, samples.next_observations):
        assert images.shape == (32, 9, out, out) and images.dtype == th.uint8
        assert images.device == buffer.device
    if out == 48 and (augmentation is None or kwargs.get("pad") == 0):
        check_samples(samples, envs)


def test_crop_windows_come_from_the_stored_frames_with_independent_offsets():
    buffer, envs = filled_buffer(48, augmentation="crop", image_size=40)
    th.manual_seed(0)
    slots, env_indices = buffer._draw(64)
    cropped = buffer._get_samples(slots, env_indices=env_indices)
    buffer.augmentation = None
    raw = buffer._get_samples(slots, env_indices=env_indices)
    moved = 0
    for i in range(64):
        offsets = []
        for images, full in ((cropped.observations, raw.observations),
                             (cropped.next_observations, raw.next_observations)):
            windows = full[i].unfold(1, 40, 1).unfold(2, 40, 1)  # (C, 9, 9, 40, 40): every 40x40 window
            match = (windows == images[i][:, None, None]).flatten(3).all(-1).all(0).nonzero()
            assert len(match) >= 1
            offsets.append(tuple(match[0].tolist()))
        moved += offsets[0] != offsets[1]
    assert moved > 48  # obs and next_obs draw their offsets independently


def test_shift_is_a_window_of_the_replicate_padded_frames():
    buffer, _ = filled_buffer(48, augmentation="shift", pad=4)
    slots, env_indices = buffer._draw(32)
    shifted = buffer._get_samples(slots, env_indices=env_indices).observations
    buffer.augmentation = None
    raw = buffer._get_samples(slots, env_indices=env_indices).observations
    padded = th.nn.functional.pad(raw.float(), (4, 4, 4, 4), mode="replicate").to(th.uint8)
    windows = padded.unfold(2, 48, 1).unfold(3, 48, 1)  # (B, C, 9, 9, 48, 48)
    match = (windows == shifted[:, :, None, None]).flatten(4).all(-1).all(1)  # (B, 9, 9)
    assert match.flatten(1).any(1).all()
    assert not th.equal(shifted, raw)


# ---------------------------------------------------------------------------- SAC end to end
class CenterCropCNN(BaseFeaturesExtractor):
    """NatureCNN on the center crop: what a RAD agent sees when acting (training crops come cropped)."""

    def __init__(self, observation_space: spaces.Box, features_dim: int = 16, crop: int = 40) -> None:
        super().__init__(observation_space, features_dim)
        self.crop = crop
        inner = spaces.Box(0, 255, (observation_space.shape[0], crop, crop), dtype=np.uint8)
        self.cnn = NatureCNN(inner, features_dim=features_dim)

    def forward(self, observations: th.Tensor) -> th.Tensor:
        return self.cnn(center_crop(observations, self.crop))


@pytest.mark.parametrize(("augmentation", "image_size", "n_envs"), [("shift", 64, 2), ("crop", 48, 1)])
def test_sac_learns_with_the_pixel_buffer(augmentation, image_size, n_envs, one_torch_thread):
    env = make_dmc_vec_env("cartpole", "swingup", n_envs=n_envs, image_size=image_size, render_profile="fast")
    policy_kwargs = dict(TINY_SAC["policy_kwargs"])
    replay_buffer_kwargs: dict = dict(augmentation=augmentation)
    if augmentation == "crop":
        policy_kwargs["features_extractor_class"] = CenterCropCNN
        replay_buffer_kwargs["image_size"] = 40
    model = SAC("CnnPolicy", env, buffer_size=250, learning_starts=140, batch_size=32, seed=0,
                replay_buffer_class=PixelReplayBuffer, replay_buffer_kwargs=replay_buffer_kwargs,
                policy_kwargs=policy_kwargs)
    before = [p.detach().clone() for p in model.critic.parameters()]
    model.learn(200)
    assert model.replay_buffer.size() > 150
    assert any(not th.equal(a, b) for a, b in zip(before, model.critic.parameters(), strict=True))
    env.close()


# ---------------------------------------------------------------------------- pickling
def test_pickle_and_sb3_save_load_replay_buffer(tmp_path, one_torch_thread):
    envs = [CodeEnv(0, [2, 5], size=40)]
    vec_env = DummyVecEnv([lambda: envs[0]])
    model = SAC("CnnPolicy", vec_env, buffer_size=50, learning_starts=1000, seed=0,
                replay_buffer_class=PixelReplayBuffer, **TINY_SAC)
    model.learn(30)
    model.save_replay_buffer(tmp_path / "buffer.pkl")
    other = SAC("CnnPolicy", vec_env, buffer_size=50, learning_starts=1000, seed=1,
                replay_buffer_class=PixelReplayBuffer, **TINY_SAC)
    other.load_replay_buffer(tmp_path / "buffer.pkl")
    loaded = other.replay_buffer
    assert isinstance(loaded, PixelReplayBuffer) and loaded.size() == model.replay_buffer.size() == 30
    check_samples(all_sampleable(loaded), envs)
    for name in ("frames", "actions", "rewards", "dones", "timeouts", "episode_starts", "writes"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(model.replay_buffer, name))

    copy = pickle.loads(pickle.dumps(loaded))
    # the buffer draws from numpy's and torch's global RNGs, like SB3's buffers
    np.random.seed(3)  # noqa: NPY002
    a = copy.sample(16)
    np.random.seed(3)  # noqa: NPY002
    b = loaded.sample(16)
    assert th.equal(a.observations, b.observations) and th.equal(a.actions, b.actions)


# ---------------------------------------------------------------------------- errors
def test_bad_arguments_raise_clear_errors():
    obs_space = spaces.Box(0, 255, (9, 40, 40), dtype=np.uint8)
    action_space = spaces.Box(-1, 1, (1,), dtype=np.float32)
    with pytest.raises(VPCPMError, match="optimize_memory_usage=False"):
        PixelReplayBuffer(100, obs_space, action_space, optimize_memory_usage=True)
    with pytest.raises(VPCPMError, match="ReplayBuffer"):
        PixelReplayBuffer(100, spaces.Box(-1, 1, (5,), dtype=np.float32), action_space)
    with pytest.raises(VPCPMError, match="VecTransposeImage"):
        PixelReplayBuffer(100, spaces.Box(0, 255, (40, 40, 9), dtype=np.uint8), action_space)
    with pytest.raises(VPCPMError, match=r"Unknown augmentation .cutout.; valid: crop"):
        PixelReplayBuffer(100, obs_space, action_space, augmentation="cutout")
    with pytest.raises(VPCPMError, match="image_size=100"):
        PixelReplayBuffer(100, obs_space, action_space, augmentation="crop")  # 84 > 40
    with pytest.raises(VPCPMError, match="keeps the rendered size"):
        PixelReplayBuffer(100, obs_space, action_space, augmentation="shift", image_size=32)
    with pytest.raises(VPCPMError, match="pad"):
        PixelReplayBuffer(100, obs_space, action_space, augmentation="shift", pad=-1)
    with pytest.raises(VPCPMError, match="frame_stack"):
        PixelReplayBuffer(100, spaces.Box(0, 255, (4, 40, 40), dtype=np.uint8), action_space)
    with pytest.raises(VPCPMError, match="frame_stack"):
        PixelReplayBuffer(100, obs_space, action_space, frame_stack=2)
    with pytest.raises(VPCPMError, match="buffer_size >= 8"):
        PixelReplayBuffer(6, obs_space, action_space, n_envs=2)


def test_observations_that_are_not_frame_stacks_are_refused():
    env = CodeEnv(0, [4], frame_stack=3)
    vec_env = DummyVecEnv([lambda: env])
    # 9 channels read as 9 grayscale frames: next_obs is not obs shifted by one channel
    buffer = PixelReplayBuffer(50, vec_env.observation_space, vec_env.action_space, device="cpu", frame_stack=9)
    with pytest.raises(VPCPMError, match="frame_stack=1 for unstacked"):
        run_vec_env(vec_env, buffer, 1)
    # the same env read as one 9-channel frame is valid (3x the memory, still exact)
    buffer = PixelReplayBuffer(50, vec_env.observation_space, vec_env.action_space, device="cpu", frame_stack=1)
    run_vec_env(vec_env, buffer, 6)
    check_samples(all_sampleable(buffer), [env])


def test_reset_empties_the_buffer():
    buffer, _ = filled_buffer(12)
    assert buffer.size() > 0
    buffer.reset()
    assert buffer.size() == 0
    with pytest.raises(VPCPMError, match="no complete transition"):
        buffer.sample(4)
    with pytest.raises(IndexError, match="sample"):
        buffer._get_samples(np.array([0]), env_indices=np.array([0]))
