"""Reward-free transition datasets: one compressed ``.npz`` per episode plus a ``manifest.json``.

On disk (readable with plain numpy, ``np.load(path, allow_pickle=False)``)::

    manifest.json          format, task, pixel_spec, seed, policy, transitions, episodes [{file, length, sha256, ...}]
    episode_000000.npz     frames (T+1, 3, H, W) uint8   reset frame, then one frame per step
                           actions (T, A) float32
                           rewards (T,) float32          kept for analysis, never read by pretraining
                           states (T+1, S) float32       info["state"] of each frame, for probes

Each RGB frame is stored once; frame stacks are rebuilt at sampling time by index arithmetic, with the
same reset fill as :class:`sb3_vpcpm.envs.DMCPixelEnv` (the stack of step ``t`` holds frames
``t-k+1 .. t`` of its episode, indices below the episode's first frame clamped to it).

Several datasets (the ``classification`` objective) are loaded with :func:`load_datasets`, which returns
a list of datasets with the same observation shape; the class of a sample is the position of its dataset
in that list, and the objective samples from each dataset separately (balanced classes, and the action
dimensions of different domains need not agree).
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import zipfile
from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sb3_vpcpm.errors import AlreadyExistsError, InvalidArgumentError, InvalidRecordError
from sb3_vpcpm.fileio import atomic_write_bytes, read_bounded
from sb3_vpcpm.serialization import parse_versioned_json
from sb3_vpcpm.version import __version__

FORMAT = "sb3_vpcpm-dataset"
FORMAT_VERSION = 1
MANIFEST_NAME = "manifest.json"
#: Largest manifest read whole (one entry per episode file: far more episodes than any collection here writes).
MAX_MANIFEST_BYTES = 64 << 20
#: Arrays of an episode file, their dtype and their length relative to the episode length ``T``.
EPISODE_ARRAYS: dict[str, tuple[np.dtype, int]] = {
    "frames": (np.dtype(np.uint8), 1),
    "actions": (np.dtype(np.float32), 0),
    "rewards": (np.dtype(np.float32), 0),
    "states": (np.dtype(np.float32), 1),
}
CONTENTS = {
    "frames": "(T+1, 3, H, W) uint8: the reset frame, then the frame after each step",
    "actions": "(T, A) float32: action taken at step t, in [-1, 1]",
    "rewards": "(T,) float32: reward of step t (never used by pretraining)",
    "states": "(T+1, S) float32: flat dm_control state (info['state']) of each frame",
}
#: A fixed timestamp makes the zip bytes depend on the arrays only (np.savez stamps the current time).
_ZIP_DATE_TIME = (1980, 1, 1, 0, 0, 0)


class DatasetError(InvalidRecordError):
    """A dataset folder that cannot be used as it is; the message says which file and what to do."""


def episode_filename(index: int) -> str:
    """File name of episode ``index``: ``episode_000123.npz``."""
    return f"episode_{index:06d}.npz"


# ---------------------------------------------------------------------------------------------- writing
def encode_episode(arrays: Mapping[str, np.ndarray]) -> bytes:
    """Serialise arrays as a compressed ``.npz`` whose bytes depend on the arrays only.

    :param arrays: name -> array; written in the given order, without pickle
    :return: the zip file's bytes, loadable with ``np.load(..., allow_pickle=False)``
    """
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, array in arrays.items():
            npy = io.BytesIO()
            np.lib.format.write_array(npy, np.ascontiguousarray(array), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_DATE_TIME)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, npy.getvalue())
    return buffer.getvalue()


def _episode_arrays(frames: np.ndarray, actions: np.ndarray, rewards: np.ndarray | None,
                    states: np.ndarray | None) -> dict[str, np.ndarray]:
    frames = np.asarray(frames)
    actions = np.asarray(actions, dtype=np.float32)
    length = actions.shape[0] if actions.ndim >= 1 else -1
    if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[1] != 3:
        raise InvalidArgumentError(f"frames must be uint8 of shape (T+1, 3, H, W), got {frames.dtype} {frames.shape}")
    if actions.ndim != 2 or length < 1 or frames.shape[0] != length + 1:
        raise InvalidArgumentError(f"actions must be (T, A) with T >= 1 and frames (T+1, 3, H, W); got actions "
                         f"{actions.shape} and frames {frames.shape}")
    rewards = np.zeros(length, np.float32) if rewards is None else np.asarray(rewards, dtype=np.float32)
    states = np.zeros((length + 1, 0), np.float32) if states is None else np.asarray(states, dtype=np.float32)
    if rewards.shape != (length,):
        raise InvalidArgumentError(f"rewards must have shape ({length},), got {rewards.shape}")
    if states.ndim != 2 or states.shape[0] != length + 1:
        raise InvalidArgumentError(f"states must have shape ({length + 1}, S), got {states.shape}")
    return {"frames": frames, "actions": actions, "rewards": rewards, "states": states}


def write_episode(
    folder: str | os.PathLike,
    index: int,
    frames: np.ndarray,
    actions: np.ndarray,
    rewards: np.ndarray | None = None,
    states: np.ndarray | None = None,
    *,
    seed: int | None = None,
    complete: bool = True,
) -> dict[str, Any]:
    """Write one episode file atomically and return its manifest entry.

    :param folder: dataset folder (must exist)
    :param index: episode index, which names the file
    :param frames: (T+1, 3, H, W) uint8, the reset frame then one frame per step
    :param actions: (T, A), stored as float32
    :param rewards: (T,), zeros when None
    :param states: (T+1, S), an empty state (S = 0) when None
    :param seed: seed the episode was collected with, recorded in the entry
    :param complete: False when the collector cut the episode short to hit a transition budget
    :return: ``{"file", "length", "sha256", "seed", "complete"}``
    """
    data = encode_episode(_episode_arrays(frames, actions, rewards, states))
    name = episode_filename(index)
    atomic_write_bytes(Path(folder) / name, data)
    return {
        "file": name,
        "length": int(np.shape(actions)[0]),
        "sha256": hashlib.sha256(data).hexdigest(),
        "seed": None if seed is None else int(seed),
        "complete": bool(complete),
    }


def build_manifest(
    pixel_spec: Mapping[str, Any],
    episodes: Sequence[Mapping[str, Any]],
    *,
    transitions: int,
    seed: int | None,
    policy: str,
    status: str = "complete",
) -> dict[str, Any]:
    """The manifest of a dataset (see the module docstring); its key order is fixed for reproducible bytes.

    :param pixel_spec: :class:`sb3_vpcpm.envs.PixelSpec` as a dict, ``frame_stack`` being the stack size
        training should rebuild (frames are stored one by one whatever it is)
    :param episodes: entries from :func:`write_episode`, in episode order
    :param transitions: transitions requested
    :param seed: base seed (episode ``i`` used ``seed + i``)
    :param policy: how actions were chosen, e.g. ``"uniform_random"``
    :param status: ``"collecting"`` while a collection runs, ``"complete"`` once it has finished
    """
    spec = dict(pixel_spec)
    domain, task = spec["domain"], spec["task"]
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "task": f"{domain}-{task}",
        "domain": domain,
        "task_name": task,
        "pixel_spec": spec,
        "frame_stack": int(spec["frame_stack"]),
        "seed": None if seed is None else int(seed),
        "policy": policy,
        "transitions": int(transitions),
        "status": status,
        "num_episodes": len(episodes),
        "episodes": [dict(e) for e in episodes],
        "contents": CONTENTS,
        "package_version": __version__,
    }


def write_manifest(folder: str | os.PathLike, manifest: Mapping[str, Any]) -> bytes:
    """Write ``manifest.json`` atomically; return its bytes (whose sha256 is the dataset fingerprint)."""
    data = (json.dumps(manifest, indent=2) + "\n").encode()
    atomic_write_bytes(Path(folder) / MANIFEST_NAME, data)
    return data


def write_dataset(
    folder: str | os.PathLike,
    episodes: Iterable[Mapping[str, np.ndarray]],
    pixel_spec: Mapping[str, Any] | Any,
    *,
    seed: int | None = None,
    policy: str = "synthetic",
) -> Path:
    """Write a complete dataset from in-memory episodes (synthetic data, tests, conversions).

    :param folder: output folder; created if needed, refused if it already holds files
    :param episodes: dicts with ``frames``, ``actions`` and optionally ``rewards``, ``states``
    :param pixel_spec: a :class:`sb3_vpcpm.envs.PixelSpec` or its dict; ``image_size`` must match the frames
    :param seed: recorded in the manifest
    :param policy: recorded in the manifest
    :return: the dataset folder
    """
    folder = Path(folder)
    if folder.exists() and any(folder.iterdir()):
        raise AlreadyExistsError(f"{folder} already exists and is not empty; choose another folder")
    folder.mkdir(parents=True, exist_ok=True)
    spec = pixel_spec.to_dict() if hasattr(pixel_spec, "to_dict") else dict(pixel_spec)
    entries = [
        write_episode(folder, i, ep["frames"], ep["actions"], ep.get("rewards"), ep.get("states"))
        for i, ep in enumerate(episodes)
    ]
    manifest = build_manifest(spec, entries, transitions=sum(e["length"] for e in entries), seed=seed,
                              policy=policy)
    write_manifest(folder, manifest)
    return folder


# ---------------------------------------------------------------------------------------------- reading
def read_manifest(path: str | os.PathLike) -> tuple[dict[str, Any], bytes]:
    """Read and check a dataset's ``manifest.json``; return it and its raw bytes.

    :param path: the dataset folder (or its ``manifest.json``)
    """
    path = Path(path)
    manifest_path = path if path.name == MANIFEST_NAME else path / MANIFEST_NAME
    if not manifest_path.is_file():
        hint = "" if path.exists() else " (the folder does not exist)"
        raise DatasetError(f"No {MANIFEST_NAME} in {manifest_path.parent}{hint}: not a dataset. "
                           "Create one with `sb3-vpcpm collect --task DOMAIN-TASK --out FOLDER`.")
    try:
        raw = read_bounded(manifest_path, MAX_MANIFEST_BYTES, "a manifest")
    except ValueError as exc:
        raise DatasetError(f"{exc} It is not a dataset this package wrote.") from None
    manifest = parse_versioned_json(raw, manifest_path, FORMAT, FORMAT_VERSION, "re-collect the dataset",
                                    DatasetError)
    missing = [k for k in ("pixel_spec", "episodes", "transitions") if k not in manifest]
    if missing:
        raise DatasetError(f"{manifest_path} lacks {', '.join(missing)}; re-collect the dataset")
    return manifest, raw


def dataset_fingerprint(path: str | os.PathLike) -> str:
    """The fingerprint of a dataset folder (:attr:`TransitionDataset.fingerprint`) without loading its episodes.

    :param path: the dataset folder (or its ``manifest.json``)
    :raises DatasetError: no readable manifest
    """
    return _fingerprint(read_manifest(path)[1])


def _fingerprint(manifest_bytes: bytes) -> str:
    return hashlib.sha256(manifest_bytes).hexdigest()


def load_dataset(path: str | os.PathLike, *, verify: bool = True) -> TransitionDataset:
    """Load a dataset folder into memory.

    :param path: folder with ``manifest.json`` and the episode files
    :param verify: check every episode file's sha256 against the manifest
    :return: the dataset, all frames in one contiguous array
    :raises DatasetError: missing manifest, unfinished collection, empty dataset, missing or corrupt
        episode file, sha256 mismatch, or arrays whose shape or dtype disagree with the manifest or with
        each other; the message names the file
    """
    folder = Path(path)
    if folder.name == MANIFEST_NAME:
        folder = folder.parent
    manifest, raw = read_manifest(folder)
    entries = manifest["episodes"]
    if manifest.get("status", "complete") != "complete":
        raise DatasetError(f"The collection into {folder} did not finish ({len(entries)} episodes written). "
                           "Continue it with `sb3-vpcpm collect ... --resume` using the same options.")
    if not entries:
        raise DatasetError(f"{folder} holds no episodes: the dataset is empty. Collect transitions into it "
                           "with `sb3-vpcpm collect`.")
    lengths = np.array([_entry_length(folder, e) for e in entries], dtype=np.int64)
    if int(lengths.sum()) != int(manifest["transitions"]):
        raise DatasetError(f"{folder / MANIFEST_NAME}: episodes hold {int(lengths.sum())} transitions but "
                           f"{manifest['transitions']} were requested; resume the collection with --resume")
    spec = manifest["pixel_spec"]
    size = int(spec["image_size"])
    n_frames = int(lengths.sum()) + len(entries)
    frames = np.empty((n_frames, 3, size, size), dtype=np.uint8)
    actions = states = rewards = None
    frame_offset = transition_offset = 0
    for entry, length in zip(entries, lengths.tolist()):
        arrays = _read_episode(folder, entry, verify=verify)
        _check_episode(folder / entry["file"], arrays, length, size)
        if actions is None:
            # Sized from the first episode; the others must agree (checked just below).
            n = int(lengths.sum())
            actions = np.empty((n, arrays["actions"].shape[1]), np.float32)
            rewards = np.empty(n, np.float32)
            states = np.empty((n_frames, arrays["states"].shape[1]), np.float32)
        for name, ref in (("actions", actions), ("states", states)):
            if arrays[name].shape[1] != ref.shape[1]:
                raise DatasetError(f"{folder / entry['file']}: {name} have {arrays[name].shape[1]} columns, "
                                   f"earlier episodes {ref.shape[1]}; the files come from different tasks")
        frames[frame_offset:frame_offset + length + 1] = arrays["frames"]
        states[frame_offset:frame_offset + length + 1] = arrays["states"]
        actions[transition_offset:transition_offset + length] = arrays["actions"]
        rewards[transition_offset:transition_offset + length] = arrays["rewards"]
        frame_offset += length + 1
        transition_offset += length
    return TransitionDataset(frames, actions, states, lengths, rewards=rewards, manifest=manifest,
                             fingerprint=_fingerprint(raw), path=folder)


def _entry_length(folder: Path, entry: Any) -> int:
    if not isinstance(entry, dict) or not isinstance(entry.get("file"), str):
        raise DatasetError(f"{folder / MANIFEST_NAME}: malformed episode entry {entry!r}; re-collect the dataset")
    name = entry["file"]
    if Path(name).name != name or name.startswith("."):
        raise DatasetError(f"{folder / MANIFEST_NAME}: episode file {name!r} must be a plain file name in the "
                           "dataset folder")
    length = entry.get("length")
    if not isinstance(length, int) or length < 1:
        raise DatasetError(f"{folder / name}: manifest length {length!r} is not a positive integer")
    return length


def _read_episode(folder: Path, entry: Mapping[str, Any], *, verify: bool) -> dict[str, np.ndarray]:
    path = folder / entry["file"]
    if not path.is_file():
        raise DatasetError(f"Episode file {path} is missing. Re-collect it with `sb3-vpcpm collect ... --resume` "
                           "(same options) or restore it.")
    data = path.read_bytes()
    if verify and hashlib.sha256(data).hexdigest() != entry.get("sha256"):
        raise DatasetError(f"Episode file {path} does not match the sha256 in {MANIFEST_NAME}: it was changed "
                           "or damaged. Re-collect it with `sb3-vpcpm collect ... --resume` (same options).")
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as npz:
            missing = [k for k in EPISODE_ARRAYS if k not in npz.files]
            if missing:
                raise DatasetError(f"Episode file {path} lacks {', '.join(missing)}")
            return {k: npz[k] for k in EPISODE_ARRAYS}
    except DatasetError:
        raise
    except Exception as exc:  # zipfile, zlib and numpy raise many types for damaged files
        raise DatasetError(f"Episode file {path} is corrupt ({type(exc).__name__}: {exc}). Re-collect it with "
                           "`sb3-vpcpm collect ... --resume` (same options).") from exc


def _check_episode(path: Path, arrays: Mapping[str, np.ndarray], length: int, image_size: int) -> None:
    for name, (dtype, extra) in EPISODE_ARRAYS.items():
        array = arrays[name]
        if array.dtype != dtype:
            raise DatasetError(f"{path}: {name} are {array.dtype}, expected {dtype}")
        if array.ndim == 0 or array.shape[0] != length + extra:
            raise DatasetError(f"{path}: {name} have shape {array.shape}; the manifest's length {length} "
                               f"implies {length + extra} rows")
    expected = (length + 1, 3, image_size, image_size)
    if arrays["frames"].shape != expected:
        raise DatasetError(f"{path}: frames have shape {arrays['frames'].shape}, the manifest's pixel_spec "
                           f"(image_size {image_size}) implies {expected}")
    if arrays["actions"].ndim != 2 or arrays["states"].ndim != 2 or arrays["rewards"].ndim != 1:
        raise DatasetError(f"{path}: actions and states must be 2-d and rewards 1-d, got "
                           f"{arrays['actions'].shape}, {arrays['states'].shape}, {arrays['rewards'].shape}")
    for name in ("actions", "rewards", "states"):
        bad = np.flatnonzero(~np.isfinite(arrays[name]).reshape(len(arrays[name]), -1).all(axis=1))
        if len(bad):
            raise DatasetError(f"{path}: {name} hold NaN or infinite values (first at row {bad[0]} of "
                               f"{len(arrays[name])}); the file is damaged or was written wrongly: collect this "
                               "episode again (delete it and run `sb3-vpcpm collect --resume`).")


def load_datasets(paths: Sequence[str | os.PathLike], *, verify: bool = True) -> list[TransitionDataset]:
    """Load several datasets whose observations look alike (the ``classification`` objective).

    The class of a sample is the position of its dataset in ``paths``.

    :param paths: dataset folders, at least one
    :param verify: check sha256 of every episode file
    :raises DatasetError: when image size, frame stack or render profile differ between datasets
    """
    if not paths:
        raise DatasetError("Give at least one dataset folder")
    datasets = [load_dataset(p, verify=verify) for p in paths]
    keys = ("image_size", "frame_stack", "render_profile")
    ref = {k: datasets[0].pixel_spec.get(k) for k in keys}
    for path, ds in zip(paths, datasets):
        got = {k: ds.pixel_spec.get(k) for k in keys}
        if got != ref:
            raise DatasetError(f"{path} has {got} but {paths[0]} has {ref}; collect all datasets with the same "
                               "--image-size and --render-profile")
    return datasets


# ---------------------------------------------------------------------------------------------- dataset
class TransitionDataset:
    """Transitions ``(s_t, a_t, s_t+1)`` of whole episodes held in memory, frames stored once.

    Indices: transition ``j`` (0 .. ``num_transitions``-1) goes from frame ``j + e`` to frame ``j + e + 1``
    where ``e`` is its episode, because every episode has one frame more than it has transitions.

    :param frames: (N_frames, 3, H, W) uint8, episodes one after another
    :param actions: (N, A) float32
    :param states: (N_frames, S) float32
    :param episode_lengths: (E,) transitions per episode, N = sum, N_frames = N + E
    :param rewards: (N,) float32 or None
    :param manifest: the dataset's manifest (``pixel_spec`` is read from it)
    :param fingerprint: sha256 of the manifest bytes
    :param path: folder the dataset was loaded from
    """

    def __init__(
        self,
        frames: np.ndarray,
        actions: np.ndarray,
        states: np.ndarray,
        episode_lengths: np.ndarray,
        *,
        rewards: np.ndarray | None = None,
        manifest: Mapping[str, Any],
        fingerprint: str | None = None,
        path: Path | None = None,
    ) -> None:
        lengths = np.asarray(episode_lengths, dtype=np.int64)
        n, n_episodes = int(lengths.sum()), len(lengths)
        if n_episodes == 0 or (lengths < 1).any():
            raise DatasetError("A dataset needs at least one episode, each with at least one transition")
        if frames.shape[0] != n + n_episodes or actions.shape[0] != n or states.shape[0] != n + n_episodes:
            raise DatasetError(f"Inconsistent arrays: frames {frames.shape}, actions {actions.shape}, states "
                               f"{states.shape} for {n_episodes} episodes of {n} transitions")
        self.frames = np.ascontiguousarray(frames)
        self.actions = actions
        self.states = states
        self.rewards = rewards
        self.episode_lengths = lengths
        #: First frame index of each episode, plus the total number of frames at the end.
        self.episode_frame_offsets = np.concatenate([[0], np.cumsum(lengths + 1)])
        #: Episode of each transition and of each frame.
        self.transition_episode = np.repeat(np.arange(n_episodes), lengths)
        self.frame_episode = np.repeat(np.arange(n_episodes), lengths + 1)
        self._transition_frame = np.arange(n) + self.transition_episode
        self._frame_episode_start = self.episode_frame_offsets[self.frame_episode]
        self._manifest = dict(manifest)
        self._fingerprint = fingerprint
        self.path = path

    # ------------------------------------------------------------------ properties
    @property
    def manifest(self) -> dict[str, Any]:
        return self._manifest

    @property
    def pixel_spec(self) -> dict[str, Any]:
        """Settings of the env the frames came from; ``frame_stack`` is the stack training rebuilds."""
        return dict(self._manifest["pixel_spec"])

    @property
    def fingerprint(self) -> str | None:
        """sha256 of ``manifest.json``'s bytes; identifies the data an encoder was trained on."""
        return self._fingerprint

    @property
    def num_transitions(self) -> int:
        return int(self.actions.shape[0])

    @property
    def num_episodes(self) -> int:
        return len(self.episode_lengths)

    @property
    def num_frames(self) -> int:
        return int(self.frames.shape[0])

    @property
    def frame_stack(self) -> int:
        return int(self._manifest.get("frame_stack", self._manifest["pixel_spec"]["frame_stack"]))

    @property
    def image_size(self) -> int:
        return int(self.frames.shape[-1])

    @property
    def action_dim(self) -> int:
        return int(self.actions.shape[1])

    @property
    def state_dim(self) -> int:
        return int(self.states.shape[1])

    def __len__(self) -> int:
        return self.num_transitions

    def __repr__(self) -> str:
        return (f"TransitionDataset({self._manifest.get('task')}, {self.num_transitions} transitions, "
                f"{self.num_episodes} episodes, frames {self.frames.shape[1:]}, actions {self.action_dim})")

    # ------------------------------------------------------------------ sampling
    def sample_indices(self, batch_size: int, rng: np.random.Generator) -> np.ndarray:
        """Draw transition indices uniformly with replacement."""
        return rng.integers(0, self.num_transitions, size=batch_size)

    def get(self, indices: np.ndarray, frame_stack: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Gather transitions.

        :param indices: (B,) transition indices
        :param frame_stack: frames per observation; the dataset's ``frame_stack`` when None
        :return: ``(obs, actions, next_obs)``: uint8 (B, 3k, H, W), float32 (B, A), uint8 (B, 3k, H, W)
        """
        indices = np.asarray(indices, dtype=np.int64)
        frame = self._transition_frame[indices]
        k = self._stack(frame_stack)
        return self._stacked(frame, k), self.actions[indices], self._stacked(frame + 1, k)

    def sample(self, batch_size: int, rng: np.random.Generator,
               frame_stack: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Sample ``batch_size`` transitions: :meth:`sample_indices` then :meth:`get`."""
        return self.get(self.sample_indices(batch_size, rng), frame_stack)

    def observations(self, frame_indices: np.ndarray,
                     frame_stack: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Stacked observations ending at the given frames, and those frames' states (for probes).

        :param frame_indices: (B,) frame indices (0 .. ``num_frames``-1)
        :return: ``(obs, states)``: uint8 (B, 3k, H, W) and float32 (B, S)
        """
        frame_indices = np.asarray(frame_indices, dtype=np.int64)
        return self._stacked(frame_indices, self._stack(frame_stack)), self.states[frame_indices]

    def episode_frame_indices(self, episodes: Sequence[int] | np.ndarray | None = None) -> np.ndarray:
        """Frame indices of the given episodes (all when None), in order."""
        episodes = np.arange(self.num_episodes) if episodes is None else np.asarray(episodes, dtype=np.int64)
        if episodes.size == 0:
            return np.zeros(0, dtype=np.int64)
        return np.concatenate([np.arange(self.episode_frame_offsets[e], self.episode_frame_offsets[e + 1])
                               for e in episodes])

    def iter_observations(self, batch_size: int = 256, *, episodes: Sequence[int] | np.ndarray | None = None,
                          frame_stack: int | None = None) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Every frame of the given episodes as a stacked observation, in batches.

        :return: an iterator of ``(obs, states, frame_indices)``
        """
        indices = self.episode_frame_indices(episodes)
        for start in range(0, len(indices), batch_size):
            chunk = indices[start:start + batch_size]
            obs, states = self.observations(chunk, frame_stack)
            yield obs, states, chunk

    def _stack(self, frame_stack: int | None) -> int:
        k = self.frame_stack if frame_stack is None else int(frame_stack)
        if k < 1:
            raise InvalidArgumentError(f"frame_stack must be >= 1, got {frame_stack}")
        return k

    def _stacked(self, frame: np.ndarray, k: int) -> np.ndarray:
        # Frames t-k+1 .. t, clamped at the episode's first frame: the env's reset fill.
        window = frame[:, None] + np.arange(1 - k, 1)
        window = np.maximum(window, self._frame_episode_start[frame][:, None])
        stacked = self.frames[window]  # (B, k, 3, H, W), a fresh contiguous array
        return stacked.reshape(len(frame), 3 * k, *self.frames.shape[2:])
