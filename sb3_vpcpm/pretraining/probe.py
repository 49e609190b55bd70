"""Linear probe of a frozen encoder: how much of the true state its features hold (``sb3-vpcpm probe``).

The probe is the cheap measure of representation quality of stage 1: features of center crops (what an
RAD agent sees when acting) of the dataset's frame stacks, a ridge regression from features to
``info["state"]`` fitted on training **episodes**, and R^2 per state dimension on held-out episodes.
Consecutive frames of one episode are nearly identical, so a split by frame would measure memorisation;
a split by episode measures generalisation to new trajectories. A randomly initialised encoder of the
same architecture, probed in the same run on the same split, is the baseline: convolutional features of
random weights already hold a lot of the state, and a pretrained encoder is only good if it beats them.

Ridge regression (closed form in float64 numpy, no sklearn): features and targets are standardised with
the training split's mean and std, then ``W = (X^T X + alpha I)^-1 X^T Y``, alpha on the sum of squares
as in sklearn's ``Ridge``. By default alpha is picked from :data:`RIDGE_ALPHAS` by grouped K-fold
cross-validation over the training episodes (the held-out episodes never take part), separately for the
encoder and for the random baseline, so that each is judged at its best regularisation.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import math
import os
import time
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch as th

from sb3_vpcpm import hub
from sb3_vpcpm.artifacts import (
    CONFIG_NAME,
    HUB_PREFIX,
    MODEL_CARD_NAME,
    artifact_folder,
    encoder_weights,
    load_encoder,
)
from sb3_vpcpm.augmentations import center_crop
from sb3_vpcpm.cards import card_text, probe_table
from sb3_vpcpm.encoder import PixelEncoder
from sb3_vpcpm.envs import select_gl_backend
from sb3_vpcpm.errors import IncompatibleError, InvalidArgumentError
from sb3_vpcpm.fileio import atomic_write_bytes
from sb3_vpcpm.precision import autocast_context, resolve_precision
from sb3_vpcpm.precision import resolve_device as _resolve_device
from sb3_vpcpm.pretraining.dataset import (
    DatasetError,
    TransitionDataset,
    dataset_fingerprint,
    load_dataset,
)
from sb3_vpcpm.pretraining.trainer import CHECKPOINT_NAME, LOG_MARKER, load_checkpoint_encoder
from sb3_vpcpm.version import __version__

#: Candidate ridge penalties for the cross-validated choice (on standardised features).
RIDGE_ALPHAS = tuple(float(a) for a in np.logspace(-3, 5, 9))
#: Penalty used when it is not cross-validated because fewer than two training episodes exist.
DEFAULT_ALPHA = 1.0
CV_FOLDS = 5
#: A feature or target whose std on the training split is below this (relative to its scale) is
#: treated as constant: float32 rounding alone makes such a column wiggle, and standardising the wiggle
#: would turn it into unit-variance noise.
_CONSTANT_RTOL = 1e-6


@dataclasses.dataclass
class ProbeResult:
    """Outcome of :func:`probe_encoder`. R^2 values of state dimensions that are constant on the held-out
    episodes are NaN (None in :meth:`to_dict`) and left out of the means.

    :param r2: held-out R^2 of the encoder, per state dimension
    :param r2_mean: mean of ``r2``
    :param random_r2: the same for the randomly initialised encoder (None without the baseline)
    :param random_r2_mean: mean of ``random_r2``
    :param state_names: name of each state dimension (``position[0]``, ...; indices when unknown)
    :param alpha: ridge penalty used for the encoder
    :param random_alpha: ridge penalty used for the random encoder
    :param alpha_selection: ``"cv"`` (grouped K-fold over training episodes) or ``"fixed"``
    :param train_episodes: dataset episodes the regressions were fitted on
    :param test_episodes: held-out dataset episodes R^2 is measured on
    :param n_train_frames: frames of the training episodes that were used
    :param n_test_frames: frames of the held-out episodes that were used
    :param checkpoint_iteration: the iteration of the pretraining checkpoint probed (None for an artifact)
    """

    r2: list[float]
    r2_mean: float
    random_r2: list[float] | None
    random_r2_mean: float | None
    state_names: list[str]
    alpha: float
    random_alpha: float | None
    alpha_selection: str
    train_episodes: list[int]
    test_episodes: list[int]
    n_train_frames: int
    n_test_frames: int
    holdout_fraction: float
    seed: int
    image_size: int
    render_size: int
    frame_stack: int
    features_dim: int
    dataset_task: str | None = None
    dataset_fingerprint: str | None = None
    encoder_sha256: str | None = None
    device: str = "cpu"
    precision: str = "fp32"
    wall_time_s: float = 0.0
    checkpoint_iteration: int | None = None

    @property
    def n_train_episodes(self) -> int:
        return len(self.train_episodes)

    @property
    def n_test_episodes(self) -> int:
        return len(self.test_episodes)

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable (NaN becomes None, so ``allow_nan=False`` works) dict of every field."""
        out = {key: _json_safe(value) for key, value in dataclasses.asdict(self).items()}
        out.update(n_train_episodes=self.n_train_episodes, n_test_episodes=self.n_test_episodes)
        return out

    @classmethod
    def from_dict(cls, record: dict[str, Any]) -> ProbeResult:
        """Rebuild a result from :meth:`to_dict` (e.g. a ``--json`` file or ``config.json["probe"]``)."""
        fields = {f.name for f in dataclasses.fields(cls)}
        values = {key: value for key, value in record.items() if key in fields}
        for key in ("r2", "random_r2"):
            if values.get(key) is not None:
                values[key] = [math.nan if v is None else v for v in values[key]]
        for per_dim, mean in (("r2", "r2_mean"), ("random_r2", "random_r2_mean")):
            if values.get(per_dim) is not None and values.get(mean) is None:
                values[mean] = math.nan  # every dimension was constant
        return cls(**values)

    def to_markdown(self) -> str:
        """Table of held-out R^2 per state dimension, encoder vs random encoder, and the mean."""
        return probe_table(self.to_dict())


# ---------------------------------------------------------------------------------------------- probing
def probe_encoder(
    encoder: PixelEncoder | str | os.PathLike[str],
    data: TransitionDataset | str | os.PathLike[str],
    *,
    holdout_fraction: float = 0.2,
    ridge_alpha: float | None = None,
    batch_size: int = 256,
    device: th.device | str = "auto",
    precision: str = "auto",
    seed: int = 0,
    random_baseline: bool = True,
    max_frames: int | None = None,
) -> ProbeResult:
    """Probe a frozen encoder with ridge regressions from its features to the true state.

    :param encoder: an encoder artifact (folder or ``hub:`` spec, see :func:`sb3_vpcpm.artifacts.load_encoder`),
        a pretraining run's log dir or ``checkpoint.json`` (its online encoder, to probe a run part way:
        :func:`sb3_vpcpm.pretraining.trainer.load_checkpoint_encoder`), or a :class:`PixelEncoder` (then only its
        input shape is checked against the data)
    :param data: a dataset folder (``sb3-vpcpm collect``) or a loaded :class:`TransitionDataset`
    :param holdout_fraction: share of the episodes held out for measuring R^2 (at least one episode)
    :param ridge_alpha: ridge penalty; None picks it from :data:`RIDGE_ALPHAS` by grouped K-fold
        cross-validation over the training episodes, for the encoder and the baseline separately
    :param batch_size: frames per encoder forward pass
    :param device: ``"auto"`` (CUDA when available), ``"cpu"``, ``"cuda"``, ...
    :param precision: ``"auto"``, ``"fp32"`` or ``"bf16"`` autocast of the encoder passes
        (see :mod:`sb3_vpcpm.precision`; the regressions are always float64)
    :param seed: seed of the episode split and of the random encoder's initialisation
    :param random_baseline: also probe a randomly initialised encoder of the same architecture
    :param max_frames: at most this many frames per split (train, test), evenly spaced; None for all
    :return: the result; R^2 per state dimension and its mean, for the encoder and the random encoder
    :raises ValueError: data the encoder cannot take (other render profile or frame stack, smaller images)
    :raises DatasetError: a dataset without states or with fewer than two episodes
    """
    start = time.perf_counter()
    if batch_size < 1:
        raise InvalidArgumentError(f"batch_size must be >= 1, got {batch_size}")
    if ridge_alpha is not None and ridge_alpha < 0:
        raise InvalidArgumentError(f"ridge_alpha must be >= 0 (or None to cross-validate it), got {ridge_alpha}")
    if max_frames is not None and max_frames < 2:
        raise InvalidArgumentError(f"max_frames must be >= 2 (or None for every frame), got {max_frames}")
    encoder, config = _as_encoder(encoder)
    dataset = data if isinstance(data, TransitionDataset) else load_dataset(data)
    check_probe_data(config, dataset)
    if dataset.state_dim == 0:
        raise DatasetError(f"{dataset.path or dataset} holds no states (info['state']) to probe; collect the "
                           "dataset with `sb3-vpcpm collect`, which records them.")

    train_episodes, test_episodes = split_episodes(dataset.num_episodes, holdout_fraction, seed)
    train_frames = _thin(dataset.episode_frame_indices(train_episodes), max_frames)
    test_frames = _thin(dataset.episode_frame_indices(test_episodes), max_frames)
    frames = np.concatenate([train_frames, test_frames])
    n_train = len(train_frames)
    # Fold of each training frame, by episode: frames of one episode never straddle folds.
    train_frame_episode = dataset.frame_episode[train_frames]

    torch_device = _resolve_device(device)
    precision = resolve_precision(precision, torch_device)
    encoders = [encoder]
    if random_baseline:
        encoders.append(random_encoder_like(encoder, seed))
    features = encode_frames(encoders, dataset, frames, batch_size=batch_size, device=torch_device,
                             precision=precision)
    states = dataset.states[frames].astype(np.float64)

    fits = [_fit_and_score(f[:n_train], states[:n_train], f[n_train:], states[n_train:], train_frame_episode,
                           ridge_alpha, seed) for f in features]
    (r2, alpha), random_fit = fits[0], (fits[1] if random_baseline else None)
    return ProbeResult(
        r2=r2.tolist(),
        r2_mean=_nanmean(r2),
        random_r2=None if random_fit is None else random_fit[0].tolist(),
        random_r2_mean=None if random_fit is None else _nanmean(random_fit[0]),
        state_names=state_names(dataset),
        alpha=alpha,
        random_alpha=None if random_fit is None else random_fit[1],
        alpha_selection="fixed" if ridge_alpha is not None or len(train_episodes) < 2 else "cv",
        train_episodes=train_episodes.tolist(),
        test_episodes=test_episodes.tolist(),
        n_train_frames=n_train,
        n_test_frames=len(test_frames),
        holdout_fraction=float(holdout_fraction),
        seed=int(seed),
        image_size=encoder.image_size,
        render_size=dataset.image_size,
        frame_stack=encoder.observation_shape[0] // 3,
        features_dim=encoder.features_dim,
        dataset_task=dataset.manifest.get("task"),
        dataset_fingerprint=dataset.fingerprint,
        encoder_sha256=config.get("weights_sha256"),
        device=str(torch_device),
        precision=precision,
        wall_time_s=round(time.perf_counter() - start, 3),
        checkpoint_iteration=config.get("checkpoint_iteration"),
    )


def check_probe_data(config: dict[str, Any], dataset: TransitionDataset) -> list[str]:
    """Refuse data an encoder cannot be probed on; warn when it comes from another task.

    :param config: the artifact config (at least ``architecture``; ``pixel_spec`` when known)
    :param dataset: the dataset to probe on
    :return: the warning messages issued
    :raises ValueError: a different render profile or frame stack, or frames smaller than the encoder's input
    """
    channels, size, _ = config["architecture"]["observation_shape"]
    trained = dict(config.get("pixel_spec") or {})
    spec = dataset.pixel_spec
    where = dataset.path or "the dataset"
    trained_profile, profile = trained.get("render_profile"), spec.get("render_profile")
    if trained_profile is not None and profile is not None and trained_profile != profile:
        raise IncompatibleError(
            f"The encoder was pretrained on frames rendered with render_profile={trained_profile!r} "
            f"but {where} has render_profile={profile!r}; probe it on data collected with "
            f"`sb3-vpcpm collect --render-profile {trained_profile}`.")
    if 3 * dataset.frame_stack != channels:
        raise IncompatibleError(
            f"The encoder takes stacks of {channels // 3} frames ({channels} channels) but {where} has "
            f"frame_stack={dataset.frame_stack}; probe it on data collected with "
            f"`sb3-vpcpm collect --frame-stack {channels // 3}`.")
    if dataset.image_size < size:
        raise IncompatibleError(f"The encoder takes {size}x{size} images but the frames of {where} are "
                         f"{dataset.image_size}x{dataset.image_size}; probe it on data collected with "
                         f"`sb3-vpcpm collect --image-size {size}` or larger (center crops are taken).")
    messages = []
    source = f"{trained.get('domain')}-{trained.get('task')}"
    target = f"{spec.get('domain')}-{spec.get('task')}"
    if trained.get("domain") is not None and (trained.get("domain"), trained.get("task")) != (
            spec.get("domain"), spec.get("task")):
        messages.append(f"The encoder was pretrained on {source} data and is probed on {target} data ({where}): "
                        "the probe measures transfer, not the pretraining task.")
    for key in ("image_size", "camera_id", "action_repeat"):
        if trained.get(key) is not None and spec.get(key) is not None and trained[key] != spec[key]:
            messages.append(f"The encoder was pretrained on data with {key}={trained[key]!r}, {where} has "
                            f"{key}={spec[key]!r}; its features may be off-distribution.")
    for message in messages:
        warnings.warn(message, UserWarning, stacklevel=3)
    return messages


def split_episodes(num_episodes: int, holdout_fraction: float = 0.2, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Split episode indices into training and held-out episodes, deterministically for a seed.

    :param num_episodes: episodes in the dataset, at least 2
    :param holdout_fraction: share held out, in (0, 1); rounded, but at least one episode on each side
    :param seed: seed of the permutation
    :return: ``(train_episodes, test_episodes)``, each sorted
    """
    if not 0.0 < holdout_fraction < 1.0:
        raise InvalidArgumentError(f"holdout_fraction must be in (0, 1), got {holdout_fraction}")
    if num_episodes < 2:
        raise DatasetError(f"The probe needs at least 2 episodes (one to fit, one held out), the dataset has "
                           f"{num_episodes}; collect more transitions.")
    n_test = min(max(round(holdout_fraction * num_episodes), 1), num_episodes - 1)
    order = np.random.default_rng(seed).permutation(num_episodes)
    return np.sort(order[n_test:]), np.sort(order[:n_test])


def random_encoder_like(encoder: PixelEncoder, seed: int = 0) -> PixelEncoder:
    """A freshly initialised :class:`PixelEncoder` of the same architecture, seeded without touching the
    global torch RNG of the caller."""
    with th.random.fork_rng(devices=[]):
        th.manual_seed(seed)
        return PixelEncoder(**encoder.architecture())


@th.no_grad()
def encode_frames(
    encoders: Sequence[PixelEncoder],
    dataset: TransitionDataset,
    frame_indices: np.ndarray,
    *,
    batch_size: int = 256,
    device: th.device | str = "cpu",
    precision: str = "fp32",
) -> list[np.ndarray]:
    """Features of frozen encoders for the center-cropped frame stacks ending at ``frame_indices``.

    All encoders must take the same input shape; each batch is gathered, moved and cropped once for all.

    :return: one float32 ``(len(frame_indices), features_dim)`` array per encoder
    """
    device = th.device(device)
    bf16 = resolve_precision(precision, device) == "bf16"
    # Copies: the caller's encoder keeps its device, mode and memory format.
    models = [copy.deepcopy(e).to(device).eval() for e in encoders]
    if bf16:
        models = [m.to(memory_format=th.channels_last) for m in models]
    size, stack = models[0].image_size, models[0].observation_shape[0] // 3
    outputs = [np.empty((len(frame_indices), m.features_dim), np.float32) for m in models]
    for start in range(0, len(frame_indices), batch_size):
        obs, _ = dataset.observations(frame_indices[start:start + batch_size], frame_stack=stack)
        pixels = center_crop(th.from_numpy(obs), size).to(device, non_blocking=True)
        pixels = pixels.float().div_(255.0)  # the only division: PixelEncoder takes [0, 1]
        if bf16:
            pixels = pixels.contiguous(memory_format=th.channels_last)
        with autocast_context(device, bf16):
            for model, out in zip(models, outputs):
                out[start:start + len(pixels)] = model(pixels).float().cpu().numpy()
    return outputs


# ---------------------------------------------------------------------------------------------- ridge
def _fit_and_score(x_train: np.ndarray, y_train: np.ndarray, x_test: np.ndarray, y_test: np.ndarray,
                   train_groups: np.ndarray, alpha: float | None, seed: int) -> tuple[np.ndarray, float]:
    """Held-out R^2 per target of a ridge fit on the training split, and the alpha used."""
    if alpha is None:
        alpha = _select_alpha(x_train, y_train, train_groups, seed)
    prediction = _ridge_predict(x_train, y_train, x_test, [alpha])[0]
    return r2_score(y_test, prediction), float(alpha)


def _select_alpha(x: np.ndarray, y: np.ndarray, groups: np.ndarray, seed: int) -> float:
    """Alpha of :data:`RIDGE_ALPHAS` with the best pooled out-of-fold R^2, folds made of whole episodes."""
    episodes = np.unique(groups)
    if len(episodes) < 2:
        return DEFAULT_ALPHA
    shuffled = np.random.default_rng(seed).permutation(episodes)
    folds = np.array_split(shuffled, min(CV_FOLDS, len(episodes)))
    predictions = np.empty((len(RIDGE_ALPHAS), *y.shape))
    for fold in folds:
        held = np.isin(groups, fold)
        predictions[:, held] = _ridge_predict(x[~held], y[~held], x[held], RIDGE_ALPHAS)
    scores = [_nanmean(r2_score(y, p, reference_mean=y.mean(axis=0))) for p in predictions]
    if all(math.isnan(s) for s in scores):
        return DEFAULT_ALPHA
    return RIDGE_ALPHAS[int(np.nanargmax(scores))]


def _ridge_predict(x_train: np.ndarray, y_train: np.ndarray, x_eval: np.ndarray,
                   alphas: Sequence[float]) -> np.ndarray:
    """Predictions ``(len(alphas), n_eval, n_targets)`` of ridge fits on standardised features and targets.

    One eigendecomposition of the Gram matrix serves every alpha.
    """
    x_mean, x_std = _standardisation(x_train)
    y_mean, y_std = _standardisation(y_train)
    xs = (x_train - x_mean) / x_std
    ys = (y_train - y_mean) / y_std
    eigenvalues, eigenvectors = np.linalg.eigh(xs.T @ xs)
    projected = eigenvectors.T @ (xs.T @ ys)  # (d, targets)
    eval_basis = ((x_eval - x_mean) / x_std) @ eigenvectors  # (n_eval, d)
    alphas = np.asarray(alphas, dtype=np.float64)
    # Clipping drops the tiny negative eigenvalues rounding produces for rank-deficient features.
    shrink = 1.0 / (np.clip(eigenvalues, 0.0, None)[None, :] + alphas[:, None])  # (n_alphas, d)
    if not np.isfinite(shrink).all():  # alpha = 0 with a singular Gram matrix: least norm solution
        shrink = np.where(np.isfinite(shrink), shrink, 0.0)
    predictions = np.einsum("ed,ad,dt->aet", eval_basis, shrink, projected)
    return predictions * y_std + y_mean


def _standardisation(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    mean = values.mean(axis=0)
    std = values.std(axis=0)
    constant = std <= _CONSTANT_RTOL * np.maximum(np.abs(mean), 1.0)
    # A constant column standardises to zeros (std 1 after centring) and so drops out of the fit.
    return mean, np.where(constant, 1.0, std)


def r2_score(y_true: np.ndarray, y_pred: np.ndarray, reference_mean: np.ndarray | None = None) -> np.ndarray:
    """Coefficient of determination per column, ``1 - SS_res / SS_tot``; NaN for a constant column.

    :param reference_mean: mean ``SS_tot`` is taken around (default: the mean of ``y_true``)
    """
    y_true = np.asarray(y_true, dtype=np.float64)
    mean = y_true.mean(axis=0) if reference_mean is None else reference_mean
    ss_res = ((y_true - y_pred) ** 2).sum(axis=0)
    ss_tot = ((y_true - mean) ** 2).sum(axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(ss_tot > 0, 1.0 - ss_res / np.where(ss_tot > 0, ss_tot, 1.0), np.nan)


# ---------------------------------------------------------------------------------------------- artifacts
def write_probe_to_artifact(
    path: str | os.PathLike[str],
    result: ProbeResult,
    data: TransitionDataset | str | os.PathLike[str] | None = None,
) -> Path:
    """Record a probe result in an encoder artifact: ``config.json["probe"]``, then its ``README.md`` model
    card rendered again from the config (:func:`sb3_vpcpm.cards.card_text`, which has a ``## Probe`` section).

    ``encoder.safetensors`` is not rewritten, so the weights and the ``weights_sha256`` in the config stay
    valid; ``config.json`` and then ``README.md`` are each replaced atomically.

    :param path: the artifact folder (a local one: a ``hub:`` download is a read-only cache)
    :param result: the result of :func:`probe_encoder` for this artifact's encoder
    :param data: the probed dataset (folder or loaded); when given, it must be the one ``result`` came from
    :return: the artifact folder
    """
    if os.fspath(path).startswith(HUB_PREFIX):
        raise InvalidArgumentError(
            f"Cannot write into {os.fspath(path)!r}: hub downloads live in a shared cache. Download "
            "the artifact into a folder (`sb3-vpcpm download`) and pass that folder.")
    folder = artifact_folder(path)
    _, config = load_encoder(folder)  # verifies the weights before anything is written next to them
    if result.encoder_sha256 is not None and result.encoder_sha256 != config.weights_sha256:
        raise IncompatibleError(f"This probe result was measured for the encoder with weights sha256 "
                                f"{result.encoder_sha256}, but {folder} holds {config.weights_sha256}; probe "
                                "this artifact instead.")
    record = result.to_dict()
    if data is not None:
        fingerprint, data_path = _dataset_identity(data)
        if result.dataset_fingerprint is not None and fingerprint != result.dataset_fingerprint:
            raise IncompatibleError(f"The probe result came from dataset {result.dataset_fingerprint[:16]}, not from "
                             f"{data_path or data} ({str(fingerprint)[:16]}); pass the dataset that was probed.")
        record.update(dataset_fingerprint=fingerprint, dataset_path=data_path)
    record["package_version"] = __version__
    config = config.replace(probe=record)
    config_text = json.dumps(config.to_dict(), indent=2, sort_keys=True, allow_nan=False) + "\n"

    atomic_write_bytes(folder / CONFIG_NAME, config_text.encode())
    atomic_write_bytes(folder / MODEL_CARD_NAME, card_text(config, os.fspath(path)).encode())
    return folder


# ---------------------------------------------------------------------------------------------- helpers
def _dataset_identity(data: TransitionDataset | str | os.PathLike[str]) -> tuple[str | None, str | None]:
    """Fingerprint and folder of a dataset, reading only the manifest of one on disk."""
    if isinstance(data, TransitionDataset):
        return data.fingerprint, None if data.path is None else str(data.path)
    return dataset_fingerprint(data), str(Path(data).resolve())


def _as_encoder(encoder: PixelEncoder | str | os.PathLike[str]) -> tuple[PixelEncoder, dict[str, Any]]:
    if isinstance(encoder, PixelEncoder):
        return encoder, {"architecture": encoder.architecture()}
    if is_checkpoint(encoder):
        module, record = load_checkpoint_encoder(encoder)
        config = {"architecture": module.architecture(), "checkpoint_iteration": int(record["iteration"]),
                  "weights_sha256": hashlib.sha256(encoder_weights(module)).hexdigest()}
        if "pixel_spec" in record:
            config["pixel_spec"] = record["pixel_spec"]
        return module, config
    return hub.load_encoder(encoder)


def is_checkpoint(encoder: str | os.PathLike[str]) -> bool:
    """Whether ``encoder`` names a pretraining checkpoint (a run's log dir, or its ``checkpoint.json``) rather
    than an encoder artifact; a log dir before its first checkpoint counts (so the message says so)."""
    path = Path(encoder).expanduser()
    if path.name == CHECKPOINT_NAME:
        return path.is_file()
    return path.is_dir() and not (path / CONFIG_NAME).is_file() and any(
        (path / name).is_file() for name in (CHECKPOINT_NAME, LOG_MARKER))


def _thin(indices: np.ndarray, limit: int | None) -> np.ndarray:
    if limit is None or len(indices) <= limit:
        return indices
    return indices[np.linspace(0, len(indices) - 1, limit).round().astype(np.int64)]


def state_names(dataset: TransitionDataset) -> list[str]:
    """Names of the flat state's dimensions: the manifest's ``state_names`` when it records them, else
    dm_control's observation spec of the task (``position[0]``, ``height``, ...), else ``state[i]``."""
    recorded = dataset.manifest.get("state_names")
    if isinstance(recorded, list) and len(recorded) == dataset.state_dim:
        return [str(name) for name in recorded]
    spec = dataset.pixel_spec
    try:
        select_gl_backend()  # importing dm_control loads OpenGL: pick a headless backend first
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            from dm_control import suite

        observation_spec = suite.load(spec["domain"], spec["task"]).observation_spec()
    except Exception:  # names are cosmetic: synthetic data, unknown tasks or no MuJoCo fall back to indices
        observation_spec = {}
    names = []
    for key, array in observation_spec.items():
        size = int(np.prod(array.shape))
        names += [key] if array.shape == () else [f"{key}[{i}]" for i in range(size)]
    if len(names) != dataset.state_dim:
        return [f"state[{i}]" for i in range(dataset.state_dim)]
    return names


def _nanmean(values: np.ndarray) -> float:
    finite = np.asarray(values, dtype=np.float64)
    finite = finite[~np.isnan(finite)]
    return float(finite.mean()) if finite.size else math.nan


def _json_safe(value: Any) -> Any:
    if isinstance(value, float):
        return None if math.isnan(value) or math.isinf(value) else value
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value

