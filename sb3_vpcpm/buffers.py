"""A replay buffer for stacked pixel observations that stores every rendered frame once.

SB3's :class:`~stable_baselines3.common.buffers.ReplayBuffer` keeps ``obs`` and ``next_obs`` as full
stacks, so each rendered frame of a 3-frame stack is stored six times (127 KB per 9x84x84 transition).
:class:`PixelReplayBuffer` keeps one ring of frames per env and rebuilds the stacks when sampling, by index
arithmetic that never crosses the start of an episode. It then applies RAD's random crop or DrQ's random
shift on ``self.device``, after the uint8 transfer.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import BaseBuffer, ReplayBuffer
from stable_baselines3.common.preprocessing import is_image_space, is_image_space_channels_first
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.common.vec_env import VecNormalize

from sb3_vpcpm.augmentations import random_crop, random_shift, replicate_pad
from sb3_vpcpm.encoder import conv_map_size
from sb3_vpcpm.errors import InvalidArgumentError, InvalidRecordError, NotEnoughMemoryError
from sb3_vpcpm.settings import Augmentation, parse_augmentation
from sb3_vpcpm.torch_layers import EncodedBatches, StockSACBatch, VPCPMExtractor

try:
    import psutil
except ImportError:  # pragma: no cover - SB3 treats psutil as optional too
    psutil = None

def _physical_memory() -> int | None:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, OSError, ValueError):
        return None


def available_memory() -> int | None:
    """Bytes of memory available to a new allocation now (psutil's ``available``, else Linux's MemAvailable), or None
    where neither tells."""
    if psutil is not None:
        return int(psutil.virtual_memory().available)
    try:
        with open("/proc/meminfo") as handle:
            for line in handle:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


#: Crop size of RAD (renders 100x100, trains on 84x84 crops).
DEFAULT_CROP_SIZE = 84


def _frame_layout(observation_space: spaces.Space, frame_stack: int | None) -> tuple[int, int]:
    """Check that observations are channel-first frame stacks; return ``(frame_stack, frame_channels)``."""
    if not isinstance(observation_space, spaces.Box) or not is_image_space(observation_space):
        raise InvalidArgumentError(
            f"PixelReplayBuffer stores image observations, Box(0, 255, (C, H, W), uint8), got "
            f"{observation_space}. Use stable_baselines3's ReplayBuffer (the default) for other spaces."
        )
    if not is_image_space_channels_first(observation_space):
        raise InvalidArgumentError(
            f"PixelReplayBuffer expects channel-first images (C, H, W), got shape {observation_space.shape}. "
            "Wrap the env in stable_baselines3.common.vec_env.VecTransposeImage (SB3's algorithms do it "
            "for you) and pass the transposed observation space."
        )
    channels = observation_space.shape[0]
    if frame_stack is None:
        if channels % 3 != 0:
            raise InvalidArgumentError(
                f"Cannot infer the number of stacked RGB frames from {channels} channels; pass "
                "frame_stack=<number of stacked frames> in replay_buffer_kwargs."
            )
        frame_stack = channels // 3
    if not isinstance(frame_stack, (int, np.integer)) or frame_stack < 1 or channels % frame_stack != 0:
        raise InvalidArgumentError(
            f"frame_stack must be a positive integer that divides the {channels} observation channels, "
            f"got {frame_stack!r}."
        )
    return int(frame_stack), channels // int(frame_stack)


def _augmentation_settings(augmentation: str | None, image_size: int | None, pad: int,
                           height: int, width: int) -> tuple[str | None, int, int]:
    """Validate the augmentation arguments; return ``(augmentation, output image size, pad)``, the augmentation
    as ``"crop"``, ``"shift"`` or None (raw frames)."""
    kind = parse_augmentation(augmentation)
    augmentation = None if kind is Augmentation.NONE else kind.value
    if kind is Augmentation.CROP:
        size = DEFAULT_CROP_SIZE if image_size is None else image_size
        if not isinstance(size, (int, np.integer)) or size < 1:
            raise InvalidArgumentError(f"image_size must be a positive integer, got {size!r}")
        if size > height or size > width:
            raise InvalidArgumentError(
                f"Cannot crop {size}x{size} from the rendered {height}x{width} frames: render larger "
                f"frames (e.g. make_dmc_env(..., image_size=100) for 84x84 crops) or pass a smaller "
                f"image_size in replay_buffer_kwargs."
            )
        return augmentation, int(size), pad
    if height != width:
        raise InvalidArgumentError(f"PixelReplayBuffer with augmentation={augmentation!r} expects square frames, "
                         f"got {height}x{width}.")
    if image_size is not None and image_size != height:
        raise InvalidArgumentError(
            f"augmentation={augmentation!r} keeps the rendered size ({height}), got image_size={image_size}. "
            "Use augmentation='crop' to change the size, or leave image_size out."
        )
    if kind is Augmentation.SHIFT and (not isinstance(pad, (int, np.integer)) or pad < 0):
        raise InvalidArgumentError(f"pad must be a non-negative integer (DrQ uses 4), got {pad!r}")
    return augmentation, height, int(pad)


class PixelReplayBuffer(ReplayBuffer):
    """Replay buffer for frame-stacked image observations that stores each rendered frame once.

    Every env has a ring of ``buffer_size // n_envs`` frames. The first observation of an episode adds
    its frames (a leading run of repeated frames, like the reset fill of
    :class:`~sb3_vpcpm.envs.DMCPixelEnv`, is stored once); each transition then adds the newest frame of
    ``next_obs`` with its action, reward, done and timeout. Stacks are rebuilt at sample time from
    ``frame_stack + 1`` consecutive frames, clamped at the episode's first stored frame, so they never
    mix two episodes; transitions whose frames have been overwritten are never sampled.

    ``add`` checks that ``next_obs`` is ``obs`` shifted by one frame and raises otherwise. An ``obs``
    that does not continue the previous ``next_obs`` of its env (an env reset without ``done``, as
    ``learn(reset_num_timesteps=True)`` does) starts a new episode.

    SB3's ``pos`` and ``full`` are not used: envs advance at different rates (``writes`` counts the
    frames written per env), and :meth:`size` counts sampleable transitions over all envs.

    :param buffer_size: Max number of stored frames, over all envs (about one per transition)
    :param observation_space: Observation space, ``Box(0, 255, (frame_stack * C, H, W), uint8)``
    :param action_space: Action space
    :param device: PyTorch device of the sampled tensors (augmentation runs there)
    :param n_envs: Number of parallel environments
    :param optimize_memory_usage: Not supported (this buffer is already memory efficient); must be False
    :param handle_timeout_termination: Treat ``infos[i]["TimeLimit.truncated"]`` as a timeout, so that a
        truncated transition still bootstraps (``dones * (1 - timeouts)`` in the samples)
    :param augmentation: ``"crop"`` (RAD's random crop to ``image_size``), ``"shift"`` (DrQ's
        replicate-pad by ``pad`` and random crop back) or None (raw frames); drawn independently for
        ``observations`` and ``next_observations``
    :param image_size: Output size of ``"crop"`` (default 84, at most the rendered size); the other
        augmentations keep the rendered size
    :param pad: Padding of ``"shift"`` in pixels
    :param frame_stack: Number of stacked frames in an observation (default: channels // 3, RGB frames)
    :param share_encoded_batches: For SB3's stock ``SAC``: let frozen extractors
        (:class:`~sb3_vpcpm.torch_layers.VPCPMExtractor`) of equal weights, the actor's, the critic's and the
        target's, share what they encode of each sampled batch, kept in this buffer's :attr:`encoded_batches`
        (:class:`~sb3_vpcpm.torch_layers.StockSACBatch`): two conv passes per update instead of five. False turns it
        off (``RAD`` and ``DrQ`` do: their update encodes each batch once)
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        *,
        augmentation: str | None = None,
        image_size: int | None = None,
        pad: int = 4,
        frame_stack: int | None = None,
        share_encoded_batches: bool = True,
    ) -> None:
        if optimize_memory_usage:
            raise InvalidArgumentError(
                "PixelReplayBuffer already stores each frame once and does not support "
                "optimize_memory_usage=True; leave optimize_memory_usage=False (the default)."
            )
        self.frame_stack, frame_channels = _frame_layout(observation_space, frame_stack)
        # ReplayBuffer.__init__ would allocate the obs and next_obs arrays this class exists to avoid.
        BaseBuffer.__init__(self, buffer_size, observation_space, action_space, device, n_envs=n_envs)
        self.buffer_size = max(buffer_size // n_envs, 1)
        if self.buffer_size < self.frame_stack + 1:
            raise InvalidArgumentError(
                f"buffer_size={buffer_size} leaves {self.buffer_size} frames per env, fewer than the "
                f"{self.frame_stack + 1} frames of one transition; use buffer_size >= "
                f"{(self.frame_stack + 1) * n_envs}."
            )
        self.optimize_memory_usage = False
        self.handle_timeout_termination = handle_timeout_termination
        _, height, width = self.obs_shape
        self.augmentation, self.image_size, self.pad = _augmentation_settings(
            augmentation, image_size, pad, height, width
        )
        self.frame_shape = (frame_channels, height, width)

        shape = (self.buffer_size, self.n_envs)
        self._refuse_if_too_large(self.buffer_size * self.n_envs * int(np.prod(self.frame_shape)))
        self.frames = np.zeros((*shape, *self.frame_shape), dtype=np.uint8)
        self.actions = np.zeros((*shape, self.action_dim), dtype=self._maybe_cast_dtype(action_space.dtype))
        self.rewards = np.zeros(shape, dtype=np.float32)
        self.dones = np.zeros(shape, dtype=np.float32)
        self.timeouts = np.zeros(shape, dtype=np.float32)
        # Absolute frame index of the first stored frame of each slot's episode (where stacks clamp).
        self.episode_starts = np.zeros(shape, dtype=np.int64)
        # False for frames that only start an episode: no transition ends there.
        self.is_transition = np.zeros(shape, dtype=bool)
        self.writes = np.zeros(self.n_envs, dtype=np.int64)
        self._episode_start = np.zeros(self.n_envs, dtype=np.int64)
        self._needs_start = np.ones(self.n_envs, dtype=bool)
        self._last_next_obs = np.zeros((self.n_envs, *self.obs_shape), dtype=np.uint8)
        #: What frozen extractors encoded of this buffer's recent batches (None: not shared, see
        #: ``share_encoded_batches``).
        self.encoded_batches = EncodedBatches() if share_encoded_batches else None
        self._warn_if_too_large()

    # ------------------------------------------------------------------ memory
    @property
    def nbytes(self) -> int:
        """Bytes held by the buffer's arrays."""
        return sum(value.nbytes for value in vars(self).values() if isinstance(value, np.ndarray))

    @property
    def sample_shape(self) -> tuple[int, int, int]:
        """Shape of one sampled observation, after augmentation."""
        return (self.obs_shape[0], self.image_size, self.image_size)

    def _refuse_if_too_large(self, frame_bytes: int) -> None:
        """One line naming ``buffer_size`` when its frames alone exceed this machine's memory (before allocating:
        otherwise the allocator fails with an error that names nothing, or the machine swaps)."""
        total = psutil.virtual_memory().total if psutil is not None else _physical_memory()
        if total is not None and frame_bytes > total:
            raise InvalidArgumentError(
                f"buffer_size={self.buffer_size * self.n_envs} needs {frame_bytes / 1e9:.1f} GB for its frames alone, "
                f"more than this machine's {total / 1e9:.1f} GB of memory; lower buffer_size."
            )

    def _warn_if_too_large(self) -> None:
        if psutil is None:
            return
        available = psutil.virtual_memory().available
        if self.nbytes > available:
            warnings.warn(
                f"This system does not have apparently enough memory to store the complete replay buffer "
                f"{self.nbytes / 1e9:.2f}GB > {available / 1e9:.2f}GB; lower buffer_size.",
                stacklevel=3,
            )

    # ------------------------------------------------------------------ saving, without pickle
    #: Arrays indexed ``[slot, env, ...]``: only the slots written so far are saved.
    _SLOT_ARRAYS = ("frames", "actions", "rewards", "dones", "timeouts", "episode_starts", "is_transition")
    #: Arrays indexed by env, saved whole.
    _ENV_ARRAYS = ("writes", "_episode_start", "_needs_start", "_last_next_obs")

    def state_arrays(self) -> dict[str, np.ndarray]:
        """The buffer's content as plain arrays, for a pickle-free file (:func:`sb3_vpcpm.agents.save_agent`):
        the filled slots only, so a checkpoint is as large as the transitions stored, not the allocation."""
        filled = int(min(self.writes.max(initial=0), self.buffer_size))
        arrays = {name: getattr(self, name)[:filled] for name in self._SLOT_ARRAYS}
        arrays.update({name: getattr(self, name) for name in self._ENV_ARRAYS})
        return {name: np.ascontiguousarray(array) for name, array in arrays.items()}

    def load_state_arrays(self, arrays: dict[str, np.ndarray]) -> None:
        """Restore :meth:`state_arrays` into this buffer (same spaces, size and env count), checking every shape."""
        expected = {name: getattr(self, name) for name in (*self._SLOT_ARRAYS, *self._ENV_ARRAYS)}
        missing = sorted(set(expected) - set(arrays))
        if missing:
            raise InvalidRecordError(f"The saved replay buffer lacks {missing}.")
        filled = len(arrays["frames"])
        for name, target in expected.items():
            array = arrays[name]
            shape = (filled, *target.shape[1:]) if name in self._SLOT_ARRAYS else target.shape
            if filled > self.buffer_size or array.shape != shape or array.dtype != target.dtype:
                raise InvalidRecordError(
                    f"The saved replay buffer's {name} is {array.dtype}{list(array.shape)}, this buffer "
                    f"needs {target.dtype}{list(shape)}: it was saved by another configuration.")
        for name, target in expected.items():
            if name in self._SLOT_ARRAYS:
                target[:filled] = arrays[name]
            else:
                target[...] = arrays[name]

    # ------------------------------------------------------------------ writing
    def reset(self) -> None:
        super().reset()
        self.writes[:] = 0
        self._needs_start[:] = True
        self.is_transition[:] = False

    def add(
        self,
        obs: np.ndarray,
        next_obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        obs = np.asarray(obs).reshape((self.n_envs, *self.obs_shape))
        next_obs = np.asarray(next_obs).reshape((self.n_envs, *self.obs_shape))
        action = np.asarray(action).reshape((self.n_envs, self.action_dim))
        reward = np.asarray(reward, dtype=np.float32).reshape(self.n_envs)
        done = np.asarray(done).reshape(self.n_envs).astype(bool)
        timeout = [self.handle_timeout_termination and bool(info.get("TimeLimit.truncated", False))
                   for info in infos]
        channels = self.frame_shape[0]
        for env_idx in range(self.n_envs):
            if not np.array_equal(next_obs[env_idx, :-channels], obs[env_idx, channels:]):
                raise InvalidArgumentError(
                    f"next_obs of env {env_idx} is not obs shifted by one frame of {channels} channels: "
                    f"PixelReplayBuffer needs stacks of {self.frame_stack} frames, newest last. Pass the "
                    "env's number of stacked frames as frame_stack in replay_buffer_kwargs (frame_stack=1 "
                    "for unstacked observations); when an episode ends, pass its terminal observation as "
                    "next_obs (SB3's off-policy algorithms do), not the first observation of the next one."
                )
            if self._needs_start[env_idx] or not np.array_equal(obs[env_idx], self._last_next_obs[env_idx]):
                self._start_episode(env_idx, obs[env_idx])
            slot = self._next_slot(env_idx, is_transition=True)
            self.frames[slot, env_idx] = next_obs[env_idx, -channels:]
            self.actions[slot, env_idx] = action[env_idx]
            self.rewards[slot, env_idx] = reward[env_idx]
            self.dones[slot, env_idx] = done[env_idx]
            self.timeouts[slot, env_idx] = timeout[env_idx]
            self._needs_start[env_idx] = done[env_idx]
            self._last_next_obs[env_idx] = next_obs[env_idx]

    def _start_episode(self, env_idx: int, obs: np.ndarray) -> None:
        frames = obs.reshape(self.frame_stack, *self.frame_shape)
        same_as_first = (frames == frames[0]).reshape(self.frame_stack, -1).all(axis=1)
        # A leading run of equal frames (a reset fill) is stored once: clamping at the episode start
        # repeats it when the stack is rebuilt.
        first = self.frame_stack - 1 if same_as_first.all() else int(np.argmin(same_as_first)) - 1
        self._episode_start[env_idx] = self.writes[env_idx]
        for frame in frames[first:]:
            self.frames[self._next_slot(env_idx, is_transition=False), env_idx] = frame

    def _next_slot(self, env_idx: int, is_transition: bool) -> int:
        slot = int(self.writes[env_idx] % self.buffer_size)
        self.episode_starts[slot, env_idx] = self._episode_start[env_idx]
        self.is_transition[slot, env_idx] = is_transition
        self.writes[env_idx] += 1
        return slot

    # ------------------------------------------------------------------ reading
    def _absolute_index(self, batch_inds: np.ndarray, env_indices: np.ndarray) -> np.ndarray:
        """Absolute frame index now held by each ``(slot, env)`` (negative where nothing was written)."""
        last = self.writes[env_indices] - 1
        return last - (last - batch_inds) % self.buffer_size

    def _is_sampleable(self, batch_inds: np.ndarray, env_indices: np.ndarray) -> np.ndarray:
        """Whether a complete transition ends at each ``(slot, env)``, all its frames still stored."""
        writes = self.writes[env_indices]
        index = self._absolute_index(batch_inds, env_indices)
        oldest = np.maximum(index - self.frame_stack, self.episode_starts[batch_inds, env_indices])
        return (batch_inds < writes) & self.is_transition[batch_inds, env_indices] & (
            oldest >= writes - self.buffer_size
        )

    def size(self) -> int:
        """
        :return: The number of transitions that :meth:`sample` can return, summed over envs
        """
        slots, envs = np.divmod(np.arange(self.buffer_size * self.n_envs), self.n_envs)
        return int(self._is_sampleable(slots, envs).sum())

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> ReplayBufferSamples:
        """
        Sample transitions uniformly (with replacement) among the stored ones, over all envs.

        :param batch_size: Number of transitions to sample
        :param env: associated VecEnv, to normalize the rewards when sampling
        :return: uint8 observations of shape ``(batch_size, *sample_shape)`` on ``self.device``, augmented; with
            ``share_encoded_batches``, marked as this buffer's (:class:`~sb3_vpcpm.torch_layers.StockSACBatch`)
        """
        batch_inds, env_indices = self._draw(batch_size)
        samples = self._get_samples(batch_inds, env=env, env_indices=env_indices)
        if getattr(self, "encoded_batches", None) is None:  # also a buffer pickled before sb3_vpcpm had it
            return samples
        return samples._replace(observations=StockSACBatch.mark(samples.observations, self),
                                next_observations=StockSACBatch.mark(samples.next_observations, self))

    def _draw(self, batch_size: int) -> tuple[np.ndarray, np.ndarray]:
        # Rejection sampling from all written (slot, env) pairs is uniform over the sampleable ones
        # and costs O(batch_size), where listing the sampleable ones would cost O(buffer_size).
        # np.random's global state, like SB3's buffers, so that SAC(seed=...) fixes the draws.
        high = int(min(self.writes.max(), self.buffer_size))
        slots, envs = np.empty(0, dtype=np.int64), np.empty(0, dtype=np.int64)
        rounds = 0
        while len(slots) < batch_size:
            rounds += 1
            if rounds > 16 and len(slots) == 0 and self.size() == 0:
                raise InvalidArgumentError("The replay buffer holds no complete transition yet; add() some before "
                                 "sampling (SAC's learning_starts must be >= 1).")
            candidates = np.random.randint(0, max(high, 1), size=2 * batch_size)  # noqa: NPY002
            candidate_envs = np.random.randint(0, self.n_envs, size=2 * batch_size)  # noqa: NPY002
            keep = self._is_sampleable(candidates, candidate_envs)
            slots = np.concatenate([slots, candidates[keep]])
            envs = np.concatenate([envs, candidate_envs[keep]])
        return slots[:batch_size], envs[:batch_size]

    def _get_samples(  # type: ignore[override]
        self,
        batch_inds: np.ndarray,
        env: VecNormalize | None = None,
        env_indices: np.ndarray | None = None,
    ) -> ReplayBufferSamples:
        """
        :param batch_inds: ring slots of the transitions (the slot of each ``next_obs`` frame)
        :param env: associated VecEnv, to normalize the rewards
        :param env_indices: env of each transition; random when None, like SB3's ``ReplayBuffer``
        :return: the transitions, with stacks rebuilt and augmented on ``self.device``
        """
        batch_inds = np.asarray(batch_inds, dtype=np.int64)
        if env_indices is None:
            env_indices = np.random.randint(0, self.n_envs, size=len(batch_inds))  # noqa: NPY002
        env_indices = np.asarray(env_indices, dtype=np.int64)
        if not self._is_sampleable(batch_inds, env_indices).all():
            raise IndexError("Some (slot, env) pairs hold no complete transition; use sample() to draw "
                             "valid ones.")
        if env is not None and getattr(env, "norm_obs", False):
            raise InvalidArgumentError("PixelReplayBuffer stores raw uint8 frames and cannot normalize observations; "
                             "use VecNormalize(norm_obs=False) with image observations.")

        observations, next_observations = self._stacks(batch_inds, env_indices)
        dones = self.dones[batch_inds, env_indices] * (1 - self.timeouts[batch_inds, env_indices])
        rewards = self._normalize_reward(self.rewards[batch_inds, env_indices].reshape(-1, 1), env)
        return ReplayBufferSamples(
            observations=self._augment(observations),
            actions=self.to_torch(self.actions[batch_inds, env_indices]),
            next_observations=self._augment(next_observations),
            dones=self.to_torch(dones.reshape(-1, 1)),
            rewards=self.to_torch(rewards),
        )

    def _stacks(self, batch_inds: np.ndarray, env_indices: np.ndarray) -> tuple[th.Tensor, th.Tensor]:
        """Rebuild the uint8 ``obs`` and ``next_obs`` stacks of each transition on ``self.device``."""
        newest = self._absolute_index(batch_inds, env_indices)
        offsets = np.arange(-self.frame_stack, 1)
        starts = self.episode_starts[batch_inds, env_indices]
        slots = np.maximum(newest[:, None] + offsets, starts[:, None]) % self.buffer_size
        envs = env_indices[:, None]
        shape = (len(batch_inds), *self.obs_shape)
        if self.device.type == "cpu":
            # Two numpy gathers give contiguous stacks; a strided torch copy of the shared window is slower.
            return (th.from_numpy(self.frames[slots[:, :-1], envs].reshape(shape)),
                    th.from_numpy(self.frames[slots[:, 1:], envs].reshape(shape)))
        # On an accelerator, transfer the frame_stack + 1 frames once and split them there.
        window = th.from_numpy(self.frames[slots, envs]).to(self.device)
        return window[:, :-1].reshape(shape), window[:, 1:].reshape(shape)

    def _augment(self, images: th.Tensor) -> th.Tensor:
        if self.augmentation == "crop":
            return random_crop(images, self.image_size)
        if self.augmentation == "shift":
            return random_shift(images, self.pad)
        # On an accelerator obs and next_obs are overlapping views of one window: give each its own memory.
        return images.contiguous()


class CachedConvSamples(NamedTuple):
    """Samples of :class:`FeatureCacheReplayBuffer`: windows of cached conv maps instead of pixels.

    ``conv_features`` is ``(n_views, batch, n_flatten)`` for the observations, ``next_conv_features`` the same for
    the next observations, in the cache's dtype: the flattened conv map of each view's random crop (RAD) or shift
    (DrQ), an even pixel offset drawn independently per view, per side and per sample.
    """

    conv_features: th.Tensor
    actions: th.Tensor
    next_conv_features: th.Tensor
    dones: th.Tensor
    rewards: th.Tensor
    discounts: th.Tensor | None = None


#: How the conv-map cache stores its maps: bf16 (half the memory; its rounding, about 3 significant digits) or
#: float32 (the encoder's fp32 output exactly).
CACHE_DTYPES = {"bfloat16": th.bfloat16, "float32": th.float32}


class FeatureCacheReplayBuffer(PixelReplayBuffer):
    """A :class:`PixelReplayBuffer` that also caches the frozen conv layers' map of every stored stack, uncropped.

    The paper's encoder has valid 3x3 convolutions, stride 2 for the first and 1 after: the conv map of a crop at an
    even pixel offset ``(2i, 2j)`` is the conv map of the whole frame cropped at ``(i, j)``. So with frozen conv
    layers the map of each stored stack is computed once, when its frame is stored, for the whole frame (RAD's
    100-px render: a 43x43 map; DrQ's frame replicate-padded by 4 to 92 px: 39x39), and every sample takes the
    window of a fresh random crop from it (35x35 for 84-px crops): exactly the conv features of that crop, for RAD's
    81 even offsets out of its 289 (DrQ: 25 of 81 shifts). What follows the convs (each network's projection:
    Linear, LayerNorm, [tanh]) runs in the update, so it trains, as in RAD/CURL's ``detach_encoder``.

    Memory per stored observation: ``n_filters x map x map`` in ``cache_dtype`` (32 x 43 x 43 bf16 = 118 KB for RAD,
    97 KB for DrQ), beside the 30 KB of its 100-px frame. It is allocated for the whole ``buffer_size`` but the
    pages are only taken as observations are stored: RAD checks the observations a run will store against the
    memory available before it starts (:meth:`check_memory`). Checkpoints do not save the maps: they are a
    function of the frames and the frozen weights, and are computed again when a buffer is loaded.

    Two ways to use it:

    - ``RAD`` / ``DrQ`` with ``cache_features=True`` attach their frozen conv layers and augmentation, and sample
      with :meth:`sample_conv_features` (K/M views);
    - SB3's own ``SAC`` with ``replay_buffer_kwargs=dict(encoder=ARTIFACT, augmentation="crop", image_size=84)``:
      the buffer loads the frozen encoder itself and :meth:`sample` returns, in place of the pixels, the flattened
      conv window of a random crop of each observation, which a frozen :class:`~sb3_vpcpm.torch_layers.VPCPMExtractor`
      of the same artifact projects with its own Linear and LayerNorm (acting still works from pixels). They are
      returned times 255: SB3's image preprocessing divides by 255.

    :param encoder: with SB3's ``SAC``: the frozen encoder's artifact (folder or ``hub:`` spec, the one given to
        ``vpcpm_policy_kwargs(..., freeze=True)``)
    :param precision: precision of that encoder's passes (see :class:`~sb3_vpcpm.torch_layers.VPCPMExtractor`)
    :param cache_dtype: ``"bfloat16"`` (default) or ``"float32"`` (twice the memory; the fp32 maps exactly)
    :param kwargs: the arguments of :class:`PixelReplayBuffer`
    """

    def __init__(self, *args: Any, encoder: Any = None, precision: str = "auto", cache_dtype: str = "bfloat16",
                 **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        if cache_dtype not in CACHE_DTYPES:
            raise InvalidArgumentError(f"cache_dtype must be one of {list(CACHE_DTYPES)}, got {cache_dtype!r}.")
        self.cache_dtype = cache_dtype
        self.conv_maps: th.Tensor | None = None  # allocated by attach_encoder, once the map's shape is known
        self._conv_fn: Callable[[th.Tensor], th.Tensor] | None = None
        self._source: tuple[str, int] = ("none", 0)  # how stored stacks become the cached images: crop / shift(pad)
        self.map_size = self.window_size = self.max_offset = 0
        self.extractor: VPCPMExtractor | None = None
        if encoder is not None:
            self.extractor = VPCPMExtractor(self.observation_space, encoder=encoder, freeze=True,
                                            precision=precision).to(self.device)
            self.attach_encoder(self.extractor.conv_map, n_filters=self.extractor.encoder.n_filters,
                                n_layers=self.extractor.encoder.n_layers, augmentation=self.augmentation,
                                crop_size=self.extractor.image_size, pad=self.pad)

    # ------------------------------------------------------------------ the cache
    @property
    def bytes_per_observation(self) -> int:
        """Bytes of the conv-map cache per stored observation (0 before :meth:`attach_encoder`)."""
        if self.conv_maps is None:
            return 0
        return int(np.prod(self.conv_maps.shape[2:])) * self.conv_maps.element_size()

    def check_memory(self, n_observations: int) -> None:
        """Refuse, in one line naming a ``buffer_size`` that fits, when storing ``n_observations`` more observations
        (their frames and conv maps) needs more memory than is available now."""
        available = available_memory()
        if available is None or self.conv_maps is None:
            return
        stored = int(np.minimum(self.writes, self.buffer_size).sum())
        new = int(min(n_observations, self.buffer_size * self.n_envs - stored))
        per = self.bytes_per_observation + int(np.prod(self.frame_shape))
        if new > 0 and new * per > available:
            fits = max(int(0.9 * available) // per + stored, self.frame_stack + 1)
            frame = int(np.prod(self.frame_shape))
            raise NotEnoughMemoryError(
                f"The conv-map cache stores {self.bytes_per_observation / 1e3:.0f} KB per observation and its frame "
                f"{frame / 1e3:.0f} KB: {new} more observations need {new * per / 1e9:.1f} GB, more than the "
                f"{available / 1e9:.1f} GB available; use buffer_size={fits} (or fewer), or cache_features=False.")

    def attach_encoder(self, conv_fn: Callable[[th.Tensor], th.Tensor], *, n_filters: int, n_layers: int,
                       augmentation: str | None, crop_size: int = DEFAULT_CROP_SIZE, pad: int = 4) -> None:
        """Set the frozen conv layers that fill the cache, and the augmentation its samples draw.

        :param conv_fn: maps uint8 images ``(N, C, S, S)`` to their conv maps ``(N, n_filters, m, m)``
        :param n_filters: filters of the last conv layer
        :param n_layers: conv layers (3x3, stride 2 then 1)
        :param augmentation: ``"crop"`` (RAD: windows of ``crop_size``-px crops of the stored frames), ``"shift"``
            (DrQ: windows of the frames replicate-padded by ``pad``, back to their size) or ``"none"``/None
        :param crop_size: crop size of ``"crop"``
        :param pad: padding of ``"shift"``

        A buffer that already holds transitions (loaded from a checkpoint) has its maps computed here.
        """
        size = self.frame_shape[1]
        kind = parse_augmentation(augmentation)
        if kind is Augmentation.CROP:
            self._source, source, out = ("crop", 0), size, crop_size
        elif kind is Augmentation.SHIFT:
            self._source, source, out = ("shift", pad), size + 2 * pad, size
        else:
            self._source, source, out = ("none", 0), size, size
        self.map_size, self.window_size = conv_map_size(source, n_layers), conv_map_size(out, n_layers)
        if self.window_size < 1 or out > source:
            raise InvalidArgumentError(
                f"Cannot cache conv maps of {out}-px views of {source}-px frames with {n_layers} layers.")
        # even pixel offsets 0, 2, ..., up to the largest crop offset: 2 * max_offset <= source - out
        self.max_offset = min((source - out) // 2, self.map_size - self.window_size)
        shape = (self.buffer_size, self.n_envs, n_filters, self.map_size, self.map_size)
        dtype = CACHE_DTYPES[self.cache_dtype]
        if self.conv_maps is None or tuple(self.conv_maps.shape) != shape or self.conv_maps.dtype != dtype:
            try:  # pages are taken as observations are stored
                self.conv_maps = th.empty(shape, dtype=dtype)
            except RuntimeError as exc:
                per = int(np.prod(shape[2:])) * th.empty((), dtype=dtype).element_size()
                raise NotEnoughMemoryError(
                    f"The conv-map cache of buffer_size={self.buffer_size * self.n_envs} ({per / 1e3:.0f} KB per "
                    f"observation, {self.buffer_size * self.n_envs * per / 1e9:.1f} GB) cannot be allocated on this "
                    "machine: lower buffer_size, or use cache_features=False.") from exc
        self._conv_fn = conv_fn
        self._fill(*self._written())

    def _written(self) -> tuple[np.ndarray, np.ndarray]:
        """Slots and envs of every stored frame."""
        filled = np.minimum(self.writes, self.buffer_size)
        envs = np.concatenate([np.full(int(n), e, dtype=np.int64) for e, n in enumerate(filled)])
        slots = np.concatenate([np.arange(int(n), dtype=np.int64) for n in filled])
        return slots, envs

    def _source_images(self, stacks: th.Tensor) -> th.Tensor:
        kind, pad = self._source
        return replicate_pad(stacks, pad) if kind == "shift" and pad > 0 else stacks

    def _fill(self, slots: np.ndarray, envs: np.ndarray, chunk: int = 256) -> None:
        """Compute and store the conv maps of the stacks ending at these stored frames."""
        assert self._conv_fn is not None and self.conv_maps is not None
        for start in range(0, len(slots), chunk):
            part_slots, part_envs = slots[start:start + chunk], envs[start:start + chunk]
            # The stack ending at each frame is the "next_obs" side of _stacks (clamped at episode starts).
            stacks = self._stacks(part_slots, part_envs)[1].to(self.device)
            with th.no_grad():
                maps = self._conv_fn(self._source_images(stacks))
            self.conv_maps[th.from_numpy(part_slots), th.from_numpy(part_envs)] = maps.to("cpu", self.conv_maps.dtype)

    def conv_windows(self, slots: np.ndarray, envs: np.ndarray, n_views: int,
                     dtype: th.dtype | None = None) -> th.Tensor:
        """``(n_views, len(slots), n_flatten)``: the flattened conv window of a random augmentation of each stored
        stack, an even pixel offset drawn per view and per sample (exactly the conv features of that crop), in
        ``dtype`` (default the cache's; converted while copied)."""
        assert self.conv_maps is not None
        count, w = len(slots), self.window_size
        high = self.max_offset + 1
        top = np.random.randint(0, high, size=(n_views, count))  # noqa: NPY002
        left = np.random.randint(0, high, size=(n_views, count))  # noqa: NPY002
        maps, dtype = self.conv_maps, self.conv_maps.dtype if dtype is None else dtype
        bf16 = maps.dtype == th.bfloat16
        # One NumPy gather of every window from a sliding-window view of the maps (bf16 seen as uint16, NumPy has
        # no bf16): 3-5x faster than a strided copy per window or torch's advanced indexing on one core.
        stored = maps.view(th.uint16).numpy() if bf16 else maps.numpy()
        views = np.lib.stride_tricks.sliding_window_view(stored, (w, w), axis=(3, 4))  # (slot, env, C, y, x, w, w)
        windows = views[slots[None], envs[None], :, top, left]  # (n_views, count, C, w, w)
        if bf16 and dtype == th.float32:
            # bf16 is the upper half of an fp32: widening is a 16-bit shift, exact, and 3x faster than torch's
            # conversion where the CPU has no native bf16.
            widened = np.left_shift(windows, 16, dtype=np.uint32)
            out = th.from_numpy(widened.view(np.float32))
        elif bf16:
            out = th.from_numpy(windows).view(th.bfloat16)
        else:
            out = th.from_numpy(windows).to(dtype)
        return out.reshape(n_views, count, -1).to(self.device)

    # ------------------------------------------------------------------ saving
    def load_state_arrays(self, arrays: dict[str, np.ndarray]) -> None:
        arrays = dict(arrays)
        arrays.pop("features", None)  # the feature cache of sb3_vpcpm < 0.3: the maps are computed again instead
        super().load_state_arrays(arrays)
        if self._conv_fn is not None:
            self._fill(*self._written())

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_conv_fn"] = None  # a closure over the model: re-attached after loading
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        if self.extractor is not None:
            self._conv_fn = self.extractor.conv_map

    # ------------------------------------------------------------------ writing and sampling
    def add(self, obs, next_obs, action, reward, done, infos) -> None:  # type: ignore[override]
        if self._conv_fn is None:
            raise RuntimeError("FeatureCacheReplayBuffer.add() before attach_encoder(): the algorithm attaches "
                               "its frozen conv layers in _setup_model and after load_replay_buffer.")
        before = self.writes.copy()
        super().add(obs, next_obs, action, reward, done, infos)
        envs = np.concatenate([np.full(int(n), e, dtype=np.int64) for e, n in enumerate(self.writes - before)])
        absolute = np.concatenate([np.arange(b, a, dtype=np.int64) for b, a in zip(before, self.writes)])
        self._fill(absolute % self.buffer_size, envs)

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> ReplayBufferSamples:
        """Pixels (see :class:`PixelReplayBuffer`); with ``encoder``, one cached conv window of each side instead,
        flattened, times 255 and marked as this buffer's (see the class docstring): the policy's extractors accept
        them when their conv weights and precision are this buffer's encoder's."""
        if self.extractor is None:
            return super().sample(batch_size, env=env)
        samples = self.sample_conv_features(batch_size, 1, 1, env=env, dtype=th.float32)
        return ReplayBufferSamples(observations=StockSACBatch.mark(samples.conv_features[0] * 255, self),
                                   actions=samples.actions,
                                   next_observations=StockSACBatch.mark(samples.next_conv_features[0] * 255, self),
                                   dones=samples.dones, rewards=samples.rewards)

    def sample_conv_features(self, batch_size: int, n_obs_views: int = 1, n_next_views: int = 1,
                             env: VecNormalize | None = None, dtype: th.dtype | None = None) -> CachedConvSamples:
        """Sample transitions as conv windows: ``n_obs_views`` (DrQ's M) and ``n_next_views`` (K) random
        augmentations of each sample's observation and next observation, each drawn independently, in ``dtype``
        (default the cache's)."""
        slots, envs = self._draw(batch_size)
        obs_slots = (slots - 1) % self.buffer_size  # the obs stack ends at the frame before next_obs's, same episode
        dones = self.dones[slots, envs] * (1 - self.timeouts[slots, envs])
        rewards = self._normalize_reward(self.rewards[slots, envs].reshape(-1, 1), env)
        return CachedConvSamples(
            conv_features=self.conv_windows(obs_slots, envs, n_obs_views, dtype),
            actions=self.to_torch(self.actions[slots, envs]),
            next_conv_features=self.conv_windows(slots, envs, n_next_views, dtype),
            dones=self.to_torch(dones.reshape(-1, 1)),
            rewards=self.to_torch(rewards),
        )
