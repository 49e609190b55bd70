"""The pretraining loop shared by every objective, and the ``sb3-vpcpm pretrain`` command.

One iteration (Algorithm 1 of the paper): sample ``batch_size`` transitions, crop ``s_t`` and ``s_t+1``
independently (random ``image_size`` windows of the stored frames, 100 -> 84 by default), update the EMA
target encoders every ``target_update_interval`` iterations (2, the authors' code), then step each of the
objective's optimizers on its loss in turn (VPCPM: the forward step, then the inverse step).

Sampling, gathering, cropping and the conversion to the encoder's input dtype (on CPU) run in a background
thread (numpy and torch release the GIL), so the model rarely waits for data; the fraction of wall time
it does wait is logged as ``time/data_wait_fraction``. On CUDA the thread ships pinned uint8 crops and the
GPU converts them.
The batch of iteration ``k`` depends on ``(seed, k)`` only, which is what makes resuming exact.

Outputs under ``log_dir``: ``metrics.csv``, TensorBoard scalars in ``tensorboard/``, and a checkpoint
(``checkpoint.json`` + ``checkpoint-<iteration>.safetensors``, no pickle) every ``checkpoint_every``
iterations and at the end.
"""

from __future__ import annotations

import copy
import csv
import hashlib
import io
import json
import math
import os
import platform
import queue
import shutil
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from safetensors.torch import load as load_safetensors
from safetensors.torch import save as save_safetensors

from sb3_vpcpm import errors
from sb3_vpcpm.artifacts import save_encoder
from sb3_vpcpm.augmentations import crop_at_numpy, shift_at_numpy
from sb3_vpcpm.cards import card_text
from sb3_vpcpm.encoder import PixelEncoder
from sb3_vpcpm.fileio import atomic_write_bytes, exclusive, read_record
from sb3_vpcpm.precision import autocast_context, resolve_precision
from sb3_vpcpm.precision import resolve_device as _resolve_device
from sb3_vpcpm.pretraining.dataset import (
    DatasetError,
    TransitionDataset,
    load_dataset,
    load_datasets,
    read_manifest,
)
from sb3_vpcpm.pretraining.objectives import Objective, check_objective_kwargs, get_objective_class
from sb3_vpcpm.progress import progress_bar
from sb3_vpcpm.serialization import load_optimizer_state, optimizer_state
from sb3_vpcpm.settings import OUTPUT_ACTIVATION, Augmentation, check_output_activation, parse_augmentation
from sb3_vpcpm.version import __version__

CHECKPOINT_NAME = "checkpoint.json"
CHECKPOINT_FORMAT = "sb3_vpcpm-pretrain-checkpoint"
CHECKPOINT_VERSION = 1
METRICS_NAME = "metrics.csv"
TENSORBOARD_DIR = "tensorboard"
#: Written into a log folder when training starts: what makes it recognisably this trainer's (for --overwrite).
LOG_MARKER = "pretrain.json"
LOG_FORMAT = "sb3_vpcpm-pretrain-log"
#: Settings that must agree between a checkpoint and the trainer resuming it.
_RESUME_KEYS = ("objective", "hyperparameters", "datasets", "batch_size", "lr", "image_size", "augmentation",
                "architecture",
                "seed", "precision", "channels_last")


def default_checkpoint_every(iterations: int) -> int:
    """Iterations between checkpoints when none is asked for: a tenth of the run, at most 1000 (a run stopped
    part way loses at most a tenth of its work, however short)."""
    return max(1, min(1000, int(iterations) // 10))


class NonFiniteLossError(errors.TrainingDivergedError):
    """A loss, a parameter or an optimizer state became NaN or infinite; the message names the iteration, what
    went wrong and the last checkpoint."""


class RepresentationCollapseError(errors.VPCPMError, FloatingPointError):
    """Every frame maps to (nearly) the same features for ``collapse_patience`` iterations in a row."""


#: Per-dimension feature std (over the batch, mean over dimensions) below which features count as collapsed: far
#: below the ~0.005 of a freshly initialised encoder, which the contrastive loss lifts after a few hundred
#: iterations.
COLLAPSE_STD = 1e-5


DataSource = str | os.PathLike | TransitionDataset
#: What the encoder sees unless told: the paper's 84x84.
DEFAULT_IMAGE_SIZE = 84


class VPCPMPretrainer:
    """Pretrain a :class:`~sb3_vpcpm.torch_layers.PixelEncoder` on reward-free transitions.

    :param data: a dataset folder or :class:`~sb3_vpcpm.pretraining.dataset.TransitionDataset`, or a list of
        them (``classification`` only: one class per dataset)
    :param objective: name of the objective (see :data:`sb3_vpcpm.pretraining.objectives.OBJECTIVES`)
    :param iterations: total iterations; the number of transitions in the data when None (the paper's recipe)
    :param batch_size: transitions per iteration (512 in the paper)
    :param lr: learning rate of every optimizer; the paper's by domain when None (1e-4 walker, 2e-4 cheetah,
        1e-3 otherwise; 3e-4 for classification)
    :param image_size: what the encoder sees (84: random crops of the 100x100 stored frames); with
        ``augmentation="shift"`` it must be the stored frames' size (None: 84, or the frames' size for ``"shift"``)
    :param augmentation: how each view is cut from its stored frames: ``"crop"`` (RAD's random crop to
        ``image_size``, the paper's), ``"shift"`` (DrQ's random shift: replicate-pad by ``pad``, random crop back
        to the frames' size; for DrQ agents, which see 84-px renders) or ``"none"`` (center crops, no
        augmentation), or any spelling of :func:`~sb3_vpcpm.settings.parse_augmentation`. A crop as large as the
        frames has one offset, so it is refused: pick ``"shift"`` or ``"none"``.
    :param pad: padding of ``"shift"`` in pixels (DrQ: 4)
    :param features_dim: encoder output size (50)
    :param n_filters: conv filters (32)
    :param n_layers: conv layers (4)
    :param output_activation: how the encoder's projection ends, ``"tanh"`` or ``"none"`` (its LayerNorm); None:
        the one of the agent whose augmentation this is (:data:`~sb3_vpcpm.settings.OUTPUT_ACTIVATION`): ``"none"``
        with ``"crop"`` and ``"none"`` (RAD's: the VPCPM authors pretrain inside their RAD agent, whose encoder has
        ``output_logits=True``), ``"tanh"`` with ``"shift"`` (DrQ's). Encoders before the choice existed ended with
        tanh whatever their augmentation.
    :param device: ``"auto"`` (CUDA when available), ``"cpu"``, ``"cuda"``, ...
    :param precision: ``"auto"`` (bf16 autocast on CUDA with bf16 and on CPUs with native bf16, fp32
        otherwise), ``"fp32"`` or ``"bf16"``; losses are always computed in fp32
    :param channels_last: NHWC memory format for convolutions (faster with oneDNN and cuDNN); True when None
    :param seed: seed of the initialisation and of the data stream
    :param log_dir: folder for metrics, TensorBoard scalars and checkpoints; nothing is written when None
    :param checkpoint_every: iterations between checkpoints (0: only at the end; None:
        :func:`default_checkpoint_every`, so a short run checkpoints too)
    :param log_interval: iterations averaged into one logged row
    :param objective_kwargs: keyword arguments of the objective (e.g. ``{"target": "online_detached"}``)
    :param prefetch: batches prepared ahead by the background thread (0: prepare in the loop)
    :param progress: show progress (a bar on a terminal, a line every 5% otherwise)
    :param verify: check the sha256 of every episode file when loading datasets from folders
    :param collapse_patience: stop with :class:`RepresentationCollapseError` when the features' std stays below
        :data:`COLLAPSE_STD` this many iterations in a row (0: never)
    """

    def __init__(
        self,
        data: DataSource | Sequence[DataSource],
        objective: str = "vpcpm",
        *,
        iterations: int | None = None,
        batch_size: int = 512,
        lr: float | None = None,
        image_size: int | None = None,
        augmentation: str | Augmentation = Augmentation.CROP,
        pad: int = 4,
        features_dim: int = 50,
        n_filters: int = 32,
        n_layers: int = 4,
        output_activation: str | None = None,
        device: str | th.device = "auto",
        precision: str = "auto",
        channels_last: bool | None = None,
        seed: int = 0,
        log_dir: str | os.PathLike | None = None,
        checkpoint_every: int | None = None,
        log_interval: int = 10,
        objective_kwargs: dict[str, Any] | None = None,
        prefetch: int = 2,
        progress: bool = True,
        verify: bool = True,
        collapse_patience: int = 100,
    ) -> None:
        objective_class = get_objective_class(objective)
        check_objective_kwargs(objective_class, objective_kwargs or {})
        self.datasets = _load_data(data, verify=verify)
        if len(self.datasets) > 1 and objective_class.name != "classification":
            raise errors.InvalidArgumentError(
                f"{len(self.datasets)} datasets were given, but only the classification objective "
                f"trains on several; pass one dataset for {objective!r}.")
        frame_size = self.datasets[0].image_size
        augmentation = parse_augmentation(augmentation)
        if image_size is None:
            image_size = frame_size if augmentation is Augmentation.SHIFT else min(DEFAULT_IMAGE_SIZE, frame_size)
        if augmentation is Augmentation.SHIFT and image_size != frame_size:
            raise errors.InvalidArgumentError(
                f"augmentation='shift' keeps the frames' size ({frame_size}), got image_size="
                f"{image_size}: leave image_size out, or use augmentation='crop' to cut smaller views.")
        if augmentation is Augmentation.CROP and image_size == frame_size:
            raise errors.InvalidArgumentError(
                f"A {image_size}x{image_size} random crop of {frame_size}x{frame_size} frames has a single offset, so "
                "it would train with no augmentation. Use augmentation='shift' (DrQ's pad-4 random shift, for "
                f"{frame_size}-px agents such as DrQ), collect larger frames (--image-size {image_size + 16}), or "
                "augmentation='none' to train without augmentation on purpose.")
        if augmentation is Augmentation.SHIFT and (not isinstance(pad, int) or pad < 1):
            raise errors.InvalidArgumentError(
                f"pad must be an integer >= 1 for augmentation='shift' (DrQ uses 4), got {pad!r}")
        for value, name in ((batch_size, "batch_size"), (image_size, "image_size"), (log_interval, "log_interval")):
            if int(value) < 1:
                raise errors.InvalidArgumentError(f"{name} must be >= 1, got {value}")
        if batch_size < len(self.datasets):
            raise errors.InvalidArgumentError(f"batch_size={batch_size} is smaller than the number of datasets "
                             f"({len(self.datasets)}): every class needs samples in each batch.")
        if (checkpoint_every is not None and checkpoint_every < 0) or prefetch < 0:
            raise errors.InvalidArgumentError("checkpoint_every and prefetch must be >= 0")
        for ds in self.datasets:
            if ds.image_size < image_size:
                raise errors.InvalidArgumentError(
                    f"The frames of {ds.path or ds} are {ds.image_size}x{ds.image_size}, smaller than the crop "
                    f"image_size={image_size}. Collect with --image-size {image_size + 16} (the paper renders "
                    f"100 for 84 crops) or lower image_size to at most {ds.image_size}.")

        self.objective_name = objective_class.name
        self.batch_size = int(batch_size)
        self.image_size = int(image_size)
        self.augmentation, self.pad = augmentation, int(pad) if augmentation is Augmentation.SHIFT else 0
        self.seed = int(seed)
        self.iterations = int(iterations) if iterations is not None else sum(ds.num_transitions for ds in self.datasets)
        if self.iterations < 1:
            raise errors.InvalidArgumentError(f"iterations must be >= 1, got {self.iterations}")
        self.lr = float(lr) if lr is not None else objective_class.default_lr(self.domain)
        self.device = _resolve_device(device)
        self.precision_requested = precision
        self.precision = resolve_precision(precision, self.device)
        self.channels_last = True if channels_last is None else bool(channels_last)
        self.log_dir = Path(log_dir) if log_dir is not None else None
        self.checkpoint_every = (default_checkpoint_every(self.iterations) if checkpoint_every is None
                                 else int(checkpoint_every))
        self.log_interval = int(log_interval)
        self.prefetch = int(prefetch)
        self.progress = progress
        self.collapse_patience = int(collapse_patience)
        self._collapsed_for = 0
        if self.device.type == "cuda":
            # Fixed shapes every iteration: let cuDNN pick its fastest kernels once.
            th.backends.cudnn.benchmark = True

        th.manual_seed(self.seed)
        frame_stack = self.datasets[0].frame_stack
        if output_activation is None:
            output_activation = OUTPUT_ACTIVATION["drq" if self.augmentation is Augmentation.SHIFT else "rad"]
        encoder = PixelEncoder((3 * frame_stack, self.image_size, self.image_size), features_dim=features_dim,
                               n_filters=n_filters, n_layers=n_layers,
                               output_activation=check_output_activation(output_activation))
        self.objective: Objective = objective_class(
            encoder, self.datasets[0].action_dim, n_classes=len(self.datasets), **(objective_kwargs or {}))
        memory_format = th.channels_last if self.channels_last else th.preserve_format
        self.objective.to(self.device, memory_format=memory_format)
        groups = self.objective.param_groups(self.lr)
        self.optimizers = {step: _adam(groups[step], self.lr, self.device) for step in self.objective.steps}
        # The encoder's input dtype: under bf16 autocast the first conv would cast [0, 1] floats to bf16 on
        # every call; converting once on the host (same rounding) saves those passes over the batch.
        self._input_dtype = th.bfloat16 if self.precision == "bf16" else th.float32
        self.iteration = 0
        self.stats = {"wall_time_s": 0.0, "data_wait_s": 0.0, "timed_iterations": 0}
        #: Metrics of the last logged row.
        self.last_metrics: dict[str, float] = {}

    # ------------------------------------------------------------------------------------------ properties
    @property
    def encoder(self) -> PixelEncoder:
        """The online encoder (what :meth:`save` writes)."""
        return self.objective.encoder

    @property
    def domain(self) -> str | None:
        return self.datasets[0].pixel_spec.get("domain")

    @property
    def data_wait_fraction(self) -> float:
        """Fraction of the training loop's wall time spent waiting for a batch."""
        return self.stats["data_wait_s"] / self.stats["wall_time_s"] if self.stats["wall_time_s"] else 0.0

    def run_config(self) -> dict[str, Any]:
        """The settings of this run (recorded in checkpoints and in the artifact)."""
        return {
            "objective": self.objective_name,
            "hyperparameters": self.objective.hyperparameters(),
            "datasets": [_dataset_record(ds) for ds in self.datasets],
            "batch_size": self.batch_size,
            "lr": self.lr,
            "image_size": self.image_size,
            "architecture": self.encoder.architecture(),
            "seed": self.seed,
            "precision": self.precision,
            "channels_last": self.channels_last,
            "optimizers": {step: {"name": "Adam", "param_groups": [
                {k: v for k, v in group.items() if k != "params"} for group in opt.param_groups]}
                for step, opt in self.optimizers.items()},
            "steps": list(self.objective.steps),
            "augmentation": {"name": self.augmentation.record_name, "size": self.image_size,
                             **({"pad": self.pad} if self.augmentation is Augmentation.SHIFT else {}),
                             "views": {name: vars(view) for name, view in self.objective.views.items()}},
        }

    # ------------------------------------------------------------------------------------------ training
    def train(self) -> PixelEncoder:
        """Train from the current iteration up to ``iterations`` and return the online encoder.

        :raises ~sb3_vpcpm.errors.FolderInUseError: another process is training in ``log_dir`` now
        """
        if self.log_dir is None:
            return self._train()
        with exclusive(self.log_dir, "pretrain"):
            return self._train()

    def _train(self) -> PixelEncoder:
        if self.iteration == 0 and self.log_dir is not None and self._log_files():
            if (self.log_dir / CHECKPOINT_NAME).exists():
                advice = ("call resume() (--resume) to continue it, choose another log_dir, or clear it with "
                          "reset_log_dir() (--overwrite)")
            else:  # resuming would only say that there is no checkpoint
                advice = ("it stopped before its first checkpoint, so there is nothing to resume: clear it with "
                          "reset_log_dir() (--overwrite) or choose another log_dir")
            raise errors.AlreadyExistsError(
                f"{self.log_dir} already holds {', '.join(self._log_files())} of another run; "
                f"{advice}.")
        if self.iteration >= self.iterations:
            return self.encoder
        if self.log_dir is not None:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            atomic_write_bytes(self.log_dir / LOG_MARKER, json.dumps({"format": LOG_FORMAT}).encode())
        logger = _MetricsLogger(self.log_dir, start=self.iteration) if self.log_dir is not None else None
        prefetcher = _Prefetcher(self._prepare_batch, self.iteration, self.iterations, self.prefetch)
        bar = progress_bar(self.iterations, self.iteration, desc=f"pretrain {self.objective_name}",
                           unit="iterations", disable=not self.progress)
        window = _Window()
        try:
            while self.iteration < self.iterations:
                start = time.perf_counter()
                batch, waited = prefetcher.get()
                metrics = self.train_step(batch)
                self._check_collapse(metrics)
                self.iteration += 1
                elapsed = time.perf_counter() - start
                self.stats["wall_time_s"] += elapsed
                self.stats["data_wait_s"] += waited
                self.stats["timed_iterations"] += 1
                window.add(metrics, elapsed, waited)
                bar.update(1)
                if self.iteration % self.log_interval == 0 or self.iteration == self.iterations:
                    self.last_metrics = window.flush(self._learning_rates())
                    if logger is not None:
                        logger.write(self.iteration, self.last_metrics)
                    bar.set_postfix(_postfix(self.last_metrics), refresh=False)
                if self.log_dir is not None and (
                    (self.checkpoint_every and self.iteration % self.checkpoint_every == 0)
                    or self.iteration == self.iterations
                ):
                    self.save_checkpoint()
        finally:
            prefetcher.close()
            bar.close()
            if logger is not None:
                logger.close()
        return self.encoder

    def train_step(self, batch: dict[str, th.Tensor]) -> dict[str, float]:
        """One iteration on a prepared host batch: the EMA updates when this iteration is one of every
        ``objective.target_update_interval`` (the authors' order: before the optimizer steps), then every
        optimizer step in order."""
        tensors = self._to_device(batch)
        if self.iteration % self.objective.target_update_interval == 0:
            self.update_targets()
        metrics: dict[str, th.Tensor] = {}
        for step in self.objective.steps:
            metrics.update(self.optimizer_step(step, tensors))
        return {key: float(value) for key, value in metrics.items()}

    def optimizer_step(self, step: str, tensors: dict[str, th.Tensor]) -> dict[str, th.Tensor]:
        """Minimise ``step``'s loss with ``step``'s optimizer (only its parameters move)."""
        self.objective.zero_grad(set_to_none=True)
        with autocast_context(self.device, self.precision == "bf16"):
            loss, metrics = self.objective.losses(step, tensors)
        value = loss.detach().item()
        if not math.isfinite(value):
            raise NonFiniteLossError(self._non_finite_message(step, value))
        loss.backward()
        self.optimizers[step].step()
        self._check_finite_state(step)
        return metrics

    def _check_finite_state(self, step: str) -> None:
        """Raise :class:`NonFiniteLossError` if a parameter or Adam moment of ``step``'s optimizer is not finite
        (a finite loss can still give inf gradients, and inf Adam states make every later update NaN)."""
        optimizer = self.optimizers[step]
        tensors = [t for group in optimizer.param_groups for p in group["params"]
                   for t in (p, *(v for v in optimizer.state.get(p, {}).values()
                                  if isinstance(v, th.Tensor) and v.is_floating_point()))]
        if not th.stack([t.isfinite().all() for t in tensors]).all():
            raise NonFiniteLossError(self._failure_message(
                f"The {step} optimizer of {self.objective_name} holds NaN or infinite parameters or Adam moments"))

    def _check_collapse(self, metrics: dict[str, float]) -> None:
        std = metrics.get("features/std_mean")
        self._collapsed_for = self._collapsed_for + 1 if std is not None and std < COLLAPSE_STD else 0
        if self.collapse_patience and self._collapsed_for >= self.collapse_patience:
            raise RepresentationCollapseError(self._failure_message(
                f"The features of {self.objective_name} collapsed: their per-dimension std stayed below "
                f"{COLLAPSE_STD:g} (every frame maps to the same features) for {self._collapsed_for} iterations"))

    @th.no_grad()
    def update_targets(self) -> None:
        """``target <- (1 - tau) * target + tau * online`` for each EMA pair of the objective."""
        for online, target, tau in self.objective.ema_pairs():
            target_params = list(target.parameters())
            th._foreach_lerp_(target_params, list(online.parameters()), tau)
            for target_buffer, buffer in zip(target.buffers(), online.buffers()):
                target_buffer.copy_(buffer)

    def _non_finite_message(self, step: str, value: float) -> str:
        return self._failure_message(f"The {step} loss of {self.objective_name} is {value}")

    def _failure_message(self, what: str) -> str:
        where = f"iteration {self.iteration + 1} of {self.iterations}"
        checkpoint = self.log_dir / CHECKPOINT_NAME if self.log_dir is not None else None
        if checkpoint is not None and checkpoint.exists():
            saved = json.loads(checkpoint.read_text())["iteration"]
            kept = (f"The last good checkpoint ({checkpoint}, iteration {saved}) is untouched: resume from it "
                    f"with a lower --lr (now {self.lr:g}) or --precision fp32.")
        else:
            kept = (f"No checkpoint had been written yet; restart with a lower --lr (now {self.lr:g}) or "
                    "--precision fp32.")
        return f"{what} at {where}. {kept}"

    def _learning_rates(self) -> dict[str, float]:
        return {f"lr/{step}": opt.param_groups[0]["lr"] for step, opt in self.optimizers.items()}

    # ------------------------------------------------------------------------------------------ data
    def batch_rng(self, iteration: int) -> np.random.Generator:
        """The generator of iteration ``iteration``'s batch: child ``iteration`` of the seed's SeedSequence."""
        return np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=(iteration,)))

    def _prepare_batch(self, iteration: int) -> dict[str, th.Tensor]:
        """Sample, gather and crop one batch on the host (runs in the prefetch thread)."""
        rng = self.batch_rng(iteration)
        n = len(self.datasets)
        shares = [self.batch_size // n + (i < self.batch_size % n) for i in range(n)]
        parts: dict[str, list[np.ndarray]] = {"obs": [], "next_obs": [], "actions": [], "labels": []}
        for label, (ds, share) in enumerate(zip(self.datasets, shares)):
            if self.objective.needs_transitions:
                obs, actions, next_obs = ds.sample(share, rng)
                parts["next_obs"].append(next_obs)
                parts["actions"].append(actions)
            else:  # single-frame objectives see every stored frame, the last of each episode included
                obs, _ = ds.observations(rng.integers(0, ds.num_frames, size=share))
            parts["obs"].append(obs)
            parts["labels"].append(np.full(share, label, dtype=np.int64))
        sources = {key: value[0] if n == 1 else np.concatenate(value) for key, value in parts.items() if value}
        on_host = self.device.type == "cpu"
        batch = {}
        for name, view in self.objective.views.items():
            mode = "center" if self.augmentation is Augmentation.NONE else view.crop
            nhwc = on_host and self.channels_last
            crop = _view(sources[view.source], self.image_size, mode, self.pad, rng, nhwc=nhwc)
            batch[name] = self._scale(crop) if on_host else th.from_numpy(crop)
        for key in ("actions", "labels"):
            if key in sources:
                batch[key] = th.from_numpy(sources[key])
        if self.device.type == "cuda":
            batch = {key: value.pin_memory() for key, value in batch.items()}
        return batch

    def _scale(self, crops: np.ndarray) -> th.Tensor:
        """uint8 crops (NCHW, or NHWC for channels_last) to ``(B, C, H, W)`` pixels in [0, 1] of the input
        dtype, rounded as ``(x.float() / 255).to(dtype)`` (bf16 division computes in float32 and rounds once)."""
        pixels = th.from_numpy(crops).to(self._input_dtype).div_(255)
        return pixels.permute(0, 3, 1, 2) if self.channels_last else pixels

    def _to_device(self, batch: dict[str, th.Tensor]) -> dict[str, th.Tensor]:
        if self.device.type == "cpu":
            return batch
        out = {}
        for key, value in batch.items():
            value = value.to(self.device, non_blocking=True)
            if key in self.objective.views:
                value = value.float().div_(255).to(self._input_dtype)
                if self.channels_last:
                    value = value.contiguous(memory_format=th.channels_last)
            out[key] = value
        return out

    # ------------------------------------------------------------------------------------------ checkpoints
    def save_checkpoint(self) -> Path:
        """Write a checkpoint of the current iteration under ``log_dir`` (tensors first, then the JSON that
        points at them: a crash at any moment leaves the previous checkpoint usable)."""
        if self.log_dir is None:
            raise errors.InvalidArgumentError("This trainer has no log_dir to write checkpoints to; pass log_dir=...")
        self.log_dir.mkdir(parents=True, exist_ok=True)
        tensors: dict[str, th.Tensor] = {f"model/{k}": v for k, v in self.objective.state_dict().items()}
        optimizers = {}
        for step, opt in self.optimizers.items():
            optimizer_tensors, optimizers[step] = optimizer_state(opt, f"optim/{step}")
            tensors.update(optimizer_tensors)
        tensors["rng/torch_cpu"] = th.get_rng_state()
        if self.device.type == "cuda":
            tensors["rng/torch_cuda"] = th.cuda.get_rng_state(self.device)
        tensors = {k: v.detach().to("cpu").contiguous() for k, v in tensors.items()}
        data = save_safetensors(tensors, metadata={"format": CHECKPOINT_FORMAT, "iteration": str(self.iteration)})
        tensors_name = f"checkpoint-{self.iteration:09d}.safetensors"
        atomic_write_bytes(self.log_dir / tensors_name, data)
        record = {
            "format": CHECKPOINT_FORMAT,
            "format_version": CHECKPOINT_VERSION,
            "package_version": __version__,
            "iteration": self.iteration,
            "iterations": self.iterations,
            "tensors": tensors_name,
            "tensors_sha256": hashlib.sha256(data).hexdigest(),
            "config": self.run_config(),
            "pixel_spec": self.datasets[0].pixel_spec,  # what the encoder takes (for probing it part way)
            "optimizers": optimizers,
            "sampler": {"seed": self.seed, "scheme": "numpy SeedSequence(seed, spawn_key=(iteration,))"},
            "stats": self.stats,
            "metrics": _finite(self.last_metrics),  # the artifact's final_metrics, if it is written from here
        }
        path = self.log_dir / CHECKPOINT_NAME
        atomic_write_bytes(path, (json.dumps(record, indent=2) + "\n").encode())
        for old in self.log_dir.glob("checkpoint-*.safetensors"):
            if old.name != tensors_name:
                old.unlink(missing_ok=True)
        return path

    def resume(self, checkpoint: str | os.PathLike | None = None) -> int:
        """Restore model, optimizers, EMA targets, RNG state and iteration from a checkpoint.

        :param checkpoint: a ``checkpoint.json`` or the folder holding it; ``log_dir`` when None
        :return: the iteration training continues from
        """
        if checkpoint is None and self.log_dir is None:
            raise errors.InvalidArgumentError(
                "Nothing to resume from: pass checkpoint=... or construct the trainer with log_dir.")
        started = checkpoint is None and bool(self._log_files())  # a run that wrote logs, then stopped
        path, record = read_checkpoint(checkpoint if checkpoint is not None else self.log_dir,
                                       "the run there stopped before its first checkpoint: start it again with "
                                       "--overwrite (reset_log_dir()) instead of --resume" if started else
                                       "start without resume (drop --resume)")
        self._check_resumable(record["config"], path)
        tensors = _checkpoint_tensors(path, record, "restart the run without --resume")
        model = {k.removeprefix("model/"): v for k, v in tensors.items() if k.startswith("model/")}
        self.objective.load_state_dict(model, strict=True)
        for step, opt in self.optimizers.items():
            load_optimizer_state(opt, tensors, record["optimizers"][step], f"optim/{step}")
        th.set_rng_state(tensors["rng/torch_cpu"])
        if self.device.type == "cuda" and "rng/torch_cuda" in tensors:
            th.cuda.set_rng_state(tensors["rng/torch_cuda"], self.device)
        self.iteration = int(record["iteration"])
        self.stats = dict(record["stats"])
        self.last_metrics = dict(record.get("metrics", {}))  # absent from checkpoints before 0.2.1
        return self.iteration

    def _check_resumable(self, saved: dict[str, Any], path: Path) -> None:
        current = json.loads(json.dumps(self.run_config()))  # same JSON types as the saved one
        for config in (saved, current):  # a dataset is its manifest, wherever it lives now
            config["datasets"] = [{k: v for k, v in d.items() if k != "path"} for d in config.get("datasets", [])]
        differ = [key for key in _RESUME_KEYS if saved.get(key) != current.get(key)]
        if differ:
            details = "; ".join(f"{k}: checkpoint {saved.get(k)!r}, now {current.get(k)!r}" for k in differ)
            raise errors.IncompatibleError(
                f"{path} was written by a run with other settings ({details}). Resume with the "
                "same options, or start a new run in another log_dir.")

    def _log_files(self) -> list[str]:
        """The names in ``log_dir`` that a training run writes and that exist now."""
        if self.log_dir is None or not self.log_dir.is_dir():
            return []
        return sorted(path.name for path in self.log_dir.iterdir() if _is_log_file(path.name))

    def reset_log_dir(self) -> None:
        """Delete the checkpoint, metrics and TensorBoard files a trainer wrote in ``log_dir``, and nothing else.

        A folder that holds such names but was not written by a trainer (no ``pretrain.json`` marker, no
        checkpoint of this format) is left alone: ``FileExistsError``.
        """
        if not self._log_files():
            return
        with exclusive(self.log_dir, "pretrain"):  # never under a run that is writing there now
            self._reset_log_files(self._log_files())

    def _reset_log_files(self, present: list[str]) -> None:
        if not (self.log_dir / LOG_MARKER).is_file() and not (self.log_dir / CHECKPOINT_NAME).is_file():
            raise errors.AlreadyExistsError(
                f"{self.log_dir} holds {', '.join(present)} that sb3-vpcpm pretrain did not write, "
                "so --overwrite deletes nothing there; choose another --log-dir.")
        for name in present:
            path = self.log_dir / name
            if path.is_dir() and not path.is_symlink():
                shutil.rmtree(path)
            else:
                path.unlink()

    # ------------------------------------------------------------------------------------------ artifact
    def artifact_config(self) -> dict[str, Any]:
        """The ``config.json`` keys this run contributes to the encoder artifact."""
        records = [_dataset_record(ds) for ds in self.datasets]
        spec = self.datasets[0].pixel_spec
        if len(records) == 1:
            dataset = records[0]
        else:
            joined = "".join(r["fingerprint"] or "" for r in records).encode()
            dataset = {"fingerprint": hashlib.sha256(joined).hexdigest(), "path": [r["path"] for r in records],
                       "transitions": sum(r["transitions"] for r in records), "task": [r["task"] for r in records],
                       "datasets": records}
        run = self.run_config()
        return {
            "pixel_spec": spec,
            "objective": {"name": self.objective_name, "hyperparameters": run["hyperparameters"]},
            "dataset": dataset,
            "iterations": self.iteration,
            "device": str(self.device),
            "precision": self.precision,
            "source": {"domain": spec.get("domain"), "task": spec.get("task")},
            "training": {
                "batch_size": self.batch_size, "lr": self.lr, "seed": self.seed,
                "precision_requested": self.precision_requested, "channels_last": self.channels_last,
                "optimizers": run["optimizers"], "steps": run["steps"],
                "augmentation": run["augmentation"], "wall_time_s": round(self.stats["wall_time_s"], 3),
                "data_wait_fraction": round(self.data_wait_fraction, 4), "device_name": _device_name(self.device),
                "final_metrics": _finite(self.last_metrics),
            },
        }

    def save(self, out: str | os.PathLike, overwrite: bool = False) -> Path:
        """Write the online encoder as an artifact (``encoder.safetensors`` + ``config.json`` + model card).

        :param out: artifact folder
        :param overwrite: replace an existing artifact at ``out``
        :return: the artifact folder
        """
        encoder = copy.deepcopy(self.encoder).to("cpu", memory_format=th.contiguous_format)
        return save_encoder(encoder, out, self.artifact_config(), overwrite=overwrite,
                            model_card=lambda config: card_text(config, os.fspath(out)))


def _finite(metrics: dict[str, float]) -> dict[str, float]:
    """The metrics that JSON can hold (a NaN or an infinity is left out)."""
    return {k: v for k, v in metrics.items() if math.isfinite(v)}


def read_checkpoint(checkpoint: str | os.PathLike, remedy: str = "pass a pretraining run's log dir"
                    ) -> tuple[Path, dict[str, Any]]:
    """The path and record (``checkpoint.json``) of a pretraining checkpoint.

    :param checkpoint: a run's log dir or its ``checkpoint.json``
    :param remedy: what the message of a missing checkpoint tells the user to do
    :raises FileNotFoundError: no checkpoint there
    :raises ValueError: not a checkpoint of this format
    """
    path = Path(checkpoint).expanduser()
    if path.is_dir() or path.name != CHECKPOINT_NAME:
        path = path / CHECKPOINT_NAME
    if not path.is_file():
        raise errors.NotFoundError(f"No checkpoint at {path}; {remedy}.")
    record = read_record(path)
    if not isinstance(record, dict) or record.get("format") != CHECKPOINT_FORMAT or \
            record.get("format_version") != CHECKPOINT_VERSION:
        raise errors.InvalidRecordError(f"{path} is not a {CHECKPOINT_FORMAT} v{CHECKPOINT_VERSION} checkpoint.")
    return path, record


def _checkpoint_tensors(path: Path, record: dict[str, Any], remedy: str) -> dict[str, th.Tensor]:
    data = (path.parent / record["tensors"]).read_bytes()
    if hashlib.sha256(data).hexdigest() != record["tensors_sha256"]:
        raise errors.IntegrityError(
            f"{path.parent / record['tensors']} does not match the sha256 in {path}: the checkpoint is "
            f"damaged; {remedy}.")
    return load_safetensors(data)


def load_checkpoint_encoder(checkpoint: str | os.PathLike) -> tuple[PixelEncoder, dict[str, Any]]:
    """The online encoder of a pretraining checkpoint, to probe a run part way (``sb3-vpcpm probe --encoder
    LOG_DIR``) without stopping it.

    :param checkpoint: a run's log dir or its ``checkpoint.json``
    :return: the encoder (on the CPU, in eval mode) and the checkpoint's record (``iteration``, ``config``,
        ``pixel_spec``: for a checkpoint written before that was recorded, the first dataset's, when its manifest
        is still where the run read it)
    :raises FileNotFoundError: no checkpoint there
    :raises ValueError: not a checkpoint of this format, or tensors that do not match their sha256
    """
    remedy = "copy the log dir aside and probe the copy, or probe again after the run's next checkpoint"
    path, record = read_checkpoint(checkpoint)
    try:
        tensors = _checkpoint_tensors(path, record, remedy)
    except FileNotFoundError:  # the run replaced the checkpoint between the two reads: read the new one
        path, record = read_checkpoint(checkpoint)
        tensors = _checkpoint_tensors(path, record, remedy)
    encoder = PixelEncoder(**record["config"]["architecture"])
    prefix = "model/encoder."
    encoder.load_state_dict({k.removeprefix(prefix): v for k, v in tensors.items() if k.startswith(prefix)},
                            strict=True)
    if "pixel_spec" not in record:
        datasets = record["config"].get("datasets") or [{}]
        try:
            record["pixel_spec"] = read_manifest(datasets[0]["path"])[0]["pixel_spec"]
        except (KeyError, TypeError, DatasetError):
            pass
    return encoder.eval(), record


# ---------------------------------------------------------------------------------------------- helpers
def _load_data(data: DataSource | Sequence[DataSource], verify: bool) -> list[TransitionDataset]:
    items = list(data) if isinstance(data, (list, tuple)) else [data]
    if not items:
        raise DatasetError("No dataset given; pass a dataset folder (`sb3-vpcpm collect` writes one).")
    if all(isinstance(item, (str, os.PathLike)) for item in items):
        return load_datasets(items, verify=verify) if len(items) > 1 else [load_dataset(items[0], verify=verify)]
    datasets = [item if isinstance(item, TransitionDataset) else load_dataset(item, verify=verify) for item in items]
    keys = ("image_size", "frame_stack", "render_profile")
    reference = {k: datasets[0].pixel_spec.get(k) for k in keys}
    for ds in datasets[1:]:
        got = {k: ds.pixel_spec.get(k) for k in keys}
        if got != reference:
            raise DatasetError(f"{ds.path or ds} has {got} but {datasets[0].path or datasets[0]} has {reference}; "
                               "collect all datasets with the same --image-size and --render-profile.")
    for ds in datasets:
        if ds.num_transitions == 0:
            raise DatasetError(f"{ds.path or ds} is empty; collect transitions into it with `sb3-vpcpm collect`.")
    return datasets


def _dataset_record(ds: TransitionDataset) -> dict[str, Any]:
    return {"fingerprint": ds.fingerprint, "path": str(ds.path) if ds.path is not None else None,
            "transitions": ds.num_transitions, "task": ds.manifest.get("task")}


def _device_name(device: th.device) -> str:
    if device.type == "cuda":
        return th.cuda.get_device_name(device)
    return platform.processor() or platform.machine()


def _view(images: np.ndarray, size: int, mode: str, pad: int, rng: np.random.Generator | None, nhwc: bool
          ) -> np.ndarray:
    """A view of ``(B, C, H, W)`` uint8 images: the centre ``size x size`` window (``mode="center"``), else
    DrQ's random shift by ``pad`` when ``pad`` is given, else RAD's random ``size`` crop; random offsets are drawn
    from ``rng``, top then left. NCHW, or NHWC when ``nhwc`` (channels_last memory)."""
    batch, _, height, width = images.shape
    if mode == "center":
        top, left = np.full(batch, (height - size) // 2), np.full(batch, (width - size) // 2)
        return crop_at_numpy(images, top, left, size, nhwc)
    if pad:
        top, left = rng.integers(0, 2 * pad + 1, size=batch), rng.integers(0, 2 * pad + 1, size=batch)
        return shift_at_numpy(images, top, left, pad, nhwc)
    top, left = rng.integers(0, height - size + 1, size=batch), rng.integers(0, width - size + 1, size=batch)
    return crop_at_numpy(images, top, left, size, nhwc)


def _adam(groups: list[dict[str, Any]], lr: float, device: th.device) -> th.optim.Adam:
    # The fused kernel is one pass per tensor (50x faster than the per-tensor loop on CPU).
    try:
        return th.optim.Adam(groups, lr=lr, fused=device.type in ("cpu", "cuda"))
    except (RuntimeError, TypeError, ValueError):
        return th.optim.Adam(groups, lr=lr)


class _Prefetcher:
    """Runs ``produce(iteration)`` for ``start <= iteration < stop`` in a daemon thread, ``depth`` ahead."""

    def __init__(self, produce: Callable[[int], Any], start: int, stop: int, depth: int) -> None:
        self._produce, self._next, self._stop_at = produce, start, stop
        self._threaded = depth > 0
        if self._threaded:
            self._queue: queue.Queue = queue.Queue(maxsize=depth)
            self._closed = threading.Event()
            self._thread = threading.Thread(target=self._run, name="vpcpm-prefetch", daemon=True)
            self._thread.start()

    def _run(self) -> None:
        try:
            for iteration in range(self._next, self._stop_at):
                if not self._put((iteration, self._produce(iteration))):
                    return
        except BaseException as exc:  # re-raised in the training thread
            self._put((None, exc))

    def _put(self, item: Any) -> bool:
        while not self._closed.is_set():
            try:
                self._queue.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def get(self) -> tuple[Any, float]:
        """The next batch and the seconds spent waiting for it."""
        start = time.perf_counter()
        if not self._threaded:
            batch = self._produce(self._next)
            self._next += 1
            return batch, time.perf_counter() - start
        iteration, item = self._queue.get()
        waited = time.perf_counter() - start
        if iteration is None:
            raise item
        return item, waited

    def close(self) -> None:
        if not self._threaded:
            return
        self._closed.set()
        while True:
            try:
                self._queue.get_nowait()
            except queue.Empty:
                break
        self._thread.join(timeout=10)


class _Window:
    """Averages metrics over the iterations between two logged rows."""

    def __init__(self) -> None:
        self._reset()

    def _reset(self) -> None:
        self.sums: dict[str, float] = {}
        self.count, self.elapsed, self.waited = 0, 0.0, 0.0

    def add(self, metrics: dict[str, float], elapsed: float, waited: float) -> None:
        for key, value in metrics.items():
            self.sums[key] = self.sums.get(key, 0.0) + value
        self.count += 1
        self.elapsed += elapsed
        self.waited += waited

    def flush(self, extra: dict[str, float]) -> dict[str, float]:
        row = {key: value / self.count for key, value in self.sums.items()}
        row.update(extra)
        row["time/data_wait_fraction"] = self.waited / self.elapsed if self.elapsed else 0.0
        row["time/it_per_s"] = self.count / self.elapsed if self.elapsed else 0.0
        row["time/ms_per_iteration"] = 1000 * self.elapsed / self.count if self.count else 0.0
        self._reset()
        return row


def _postfix(metrics: dict[str, float]) -> dict[str, str]:
    shown = {k.split("/", 1)[1]: f"{v:.4g}" for k, v in metrics.items() if k.startswith("loss/")}
    for key in ("infonce/top1", "classification/accuracy"):
        if key in metrics:
            shown[key.split("/")[1]] = f"{metrics[key]:.2f}"
    shown["wait"] = f"{100 * metrics.get('time/data_wait_fraction', 0.0):.0f}%"
    return shown


class _MetricsLogger:
    """``metrics.csv`` plus TensorBoard scalars; on resume, rows after the checkpoint are dropped."""

    def __init__(self, log_dir: Path, start: int) -> None:
        from torch.utils.tensorboard import SummaryWriter

        log_dir.mkdir(parents=True, exist_ok=True)
        self.path = log_dir / METRICS_NAME
        self.fields: list[str] | None = None
        rows: list[dict[str, str]] = []
        if start > 0 and self.path.exists():
            with open(self.path, newline="") as handle:
                reader = csv.DictReader(handle)
                self.fields = list(reader.fieldnames or []) or None
                rows = [row for row in reader if int(row["iteration"]) <= start]
        text = io.StringIO()
        if self.fields:
            writer = csv.DictWriter(text, self.fields)
            writer.writeheader()
            writer.writerows(rows)
        atomic_write_bytes(self.path, text.getvalue().encode())
        self._file = open(self.path, "a", newline="")
        self._csv = csv.DictWriter(self._file, self.fields, extrasaction="ignore") if self.fields else None
        self.tensorboard = SummaryWriter(str(log_dir / TENSORBOARD_DIR), purge_step=start if start > 0 else None)

    def write(self, iteration: int, metrics: dict[str, float]) -> None:
        if self._csv is None:
            self.fields = ["iteration", *sorted(metrics)]
            self._csv = csv.DictWriter(self._file, self.fields, extrasaction="ignore")
            self._csv.writeheader()
        self._csv.writerow({"iteration": iteration, **metrics})
        self._file.flush()
        for key, value in metrics.items():
            self.tensorboard.add_scalar(key, value, iteration)

    def close(self) -> None:
        self._file.close()
        self.tensorboard.close()


def _is_log_file(name: str) -> bool:
    """Whether ``name`` is one a trainer writes in its log folder."""
    return name in (CHECKPOINT_NAME, METRICS_NAME, TENSORBOARD_DIR, LOG_MARKER) or (
        name.startswith("checkpoint-") and name.endswith(".safetensors"))


def _check_log_dir(log_dir: Path) -> None:
    """Refuse a log folder that no trainer wrote (no marker, no checkpoint) but that holds other files: an artifact
    or a run folder given as ``--log-dir`` is never written into. (Dot files, what interrupted atomic writes
    leave, do not count.)"""
    if not log_dir.is_dir() or (log_dir / LOG_MARKER).is_file() or (log_dir / CHECKPOINT_NAME).is_file():
        return
    foreign = sorted(p.name for p in log_dir.iterdir() if not _is_log_file(p.name) and not p.name.startswith("."))
    if foreign:
        raise errors.AlreadyExistsError(
            f"{log_dir} holds {', '.join(foreign[:5])}{', ...' if len(foreign) > 5 else ''}, "
            "which sb3-vpcpm pretrain did not write; choose another log_dir (--log-dir), a new or "
            "empty folder.")


def pretrain_encoder(
    data: DataSource | Sequence[DataSource],
    out: str | os.PathLike,
    objective: str = "vpcpm",
    *,
    log_dir: str | os.PathLike | None = None,
    resume: bool = False,
    overwrite: bool = False,
    **trainer_kwargs: Any,
) -> VPCPMPretrainer:
    """Pretrain an encoder and write it as an artifact: what ``sb3-vpcpm pretrain`` runs.

    ``out`` and the log folder are checked before any work, so a wrong ``out`` fails at once, not after
    hours of training.

    :param data: dataset folder(s), as for :class:`VPCPMPretrainer`
    :param out: artifact folder to write
    :param objective: objective name (see :data:`~sb3_vpcpm.pretraining.objectives.OBJECTIVES`)
    :param log_dir: metrics, TensorBoard and checkpoints; default ``OUT.train`` next to ``out``
    :param resume: continue from the checkpoint in ``log_dir``
    :param overwrite: replace an existing artifact at ``out``; without ``resume``, also start the log folder afresh
    :param trainer_kwargs: the other arguments of :class:`VPCPMPretrainer` (``iterations``, ``batch_size``, ...)
    :return: the trainer, after training; the artifact is at ``out``
    """
    out = Path(out)
    if out.exists() and not overwrite:
        raise errors.AlreadyExistsError(
            f"{out} already exists; pass overwrite=True (--overwrite) to replace it or choose "
            "another out (--out).")
    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and not (out / "config.json").is_file())):
        raise errors.AlreadyExistsError(f"{out} exists and is not an encoder artifact, so it is never replaced; choose "
                              "another out (--out).")
    log_path = Path(log_dir) if log_dir is not None else out.with_name(out.name + ".train")
    resolved_out, resolved_log = out.resolve(), log_path.resolve()
    if resolved_log == resolved_out or resolved_out in resolved_log.parents or resolved_log in resolved_out.parents:
        raise errors.InvalidArgumentError(
            f"log_dir {log_path} and out {out} overlap: the log folder (checkpoints, metrics) and the "
            "artifact must be separate folders; leave --log-dir out (OUT.train next to OUT) or choose "
            "another.")
    with exclusive(log_path, "pretrain"):  # from the trainer's start to the artifact: one process at a time
        _check_log_dir(log_path)  # before the data loads, and before --overwrite resets anything
        trainer = VPCPMPretrainer(data, objective, log_dir=log_path, **trainer_kwargs)
        if resume:
            trainer.resume()
        elif overwrite:
            trainer.reset_log_dir()
        trainer.train()
        trainer.save(out, overwrite=overwrite)
    return trainer
