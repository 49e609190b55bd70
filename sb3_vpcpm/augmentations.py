"""Batched image augmentations of RAD and DrQ, one random offset per sample, no Python loop.

All functions take a ``(B, C, H, W)`` tensor (uint8 or float, any device) and return a tensor of the
same dtype on the same device. Offsets come from ``generator`` when given (it must live on the input's
device), else from torch's global RNG. :class:`~sb3_vpcpm.settings.Augmentation` names the one a run uses.

:func:`crop_at_numpy` and :func:`shift_at_numpy` are :func:`crop_at` and :func:`shift_at` of uint8 NumPy
batches on the host, where they run 3-18x faster than the torch gather (batch 512, 100 -> 84 px): the pretraining
trainer cuts its views with them, and the tests hold both pairs to the same output for the same offsets.
"""

from __future__ import annotations

import numpy as np
import torch as th

from sb3_vpcpm.errors import InvalidArgumentError


def _check_batch(images: th.Tensor, name: str) -> None:
    if images.dim() != 4:
        raise InvalidArgumentError(f"{name} expects a (B, C, H, W) batch, got shape {tuple(images.shape)}")


def _gather_windows(images: th.Tensor, rows: th.Tensor, cols: th.Tensor) -> th.Tensor:
    """``out[b, :, i, j] = images[b, :, rows[b, i], cols[b, j]]``: one batched gather, no Python loop."""
    batch = images.shape[0]
    index = th.arange(batch, device=images.device).view(batch, 1, 1)
    # Advanced indices around a slice put the batch and window dims first: (B, S, S, C).
    out = images[index, :, rows.to(images.device)[:, :, None], cols.to(images.device)[:, None, :]]
    return out.permute(0, 3, 1, 2).contiguous()


def crop_at(images: th.Tensor, top: th.Tensor, left: th.Tensor, size: int) -> th.Tensor:
    """Crop ``size x size`` windows at per-sample offsets ``top[i], left[i]``."""
    arange = th.arange(size, device=images.device)
    return _gather_windows(images, top.to(images.device).view(-1, 1) + arange,
                           left.to(images.device).view(-1, 1) + arange)


def random_crop(images: th.Tensor, size: int, generator: th.Generator | None = None) -> th.Tensor:
    """RAD's random crop: a ``size x size`` window at an independent random offset for each sample."""
    _check_batch(images, "random_crop")
    batch, _, height, width = images.shape
    if size > height or size > width:
        raise InvalidArgumentError(f"Cannot crop {size}x{size} from {height}x{width} images; render larger images "
                         f"(e.g. image_size=100 for 84x84 crops) or lower the crop size.")
    device = generator.device if generator is not None else images.device
    top = th.randint(0, height - size + 1, (batch,), device=device, generator=generator)
    left = th.randint(0, width - size + 1, (batch,), device=device, generator=generator)
    return crop_at(images, top, left, size)


def center_crop(images: th.Tensor, size: int) -> th.Tensor:
    """The centred ``size x size`` window (what RAD agents see when acting and evaluating)."""
    if images.dim() < 2:
        raise InvalidArgumentError(f"center_crop expects (..., H, W) images, got shape {tuple(images.shape)}")
    height, width = images.shape[-2:]
    if size > height or size > width:
        raise InvalidArgumentError(f"Cannot center-crop {size}x{size} from {height}x{width} images.")
    top, left = (height - size) // 2, (width - size) // 2
    return images[..., top : top + size, left : left + size]


def replicate_pad(images: th.Tensor, pad: int) -> th.Tensor:
    """The images replicate-padded by ``pad`` pixels on each side (DrQ's padding; uint8 stays uint8)."""
    _check_batch(images, "replicate_pad")
    height, width = images.shape[-2:]
    rows = (th.arange(height + 2 * pad, device=images.device) - pad).clamp_(0, height - 1)
    cols = (th.arange(width + 2 * pad, device=images.device) - pad).clamp_(0, width - 1)
    return images[:, :, rows[:, None], cols[None, :]]


def random_shift(images: th.Tensor, pad: int = 4, generator: th.Generator | None = None) -> th.Tensor:
    """DrQ's random shift: replicate-pad by ``pad`` pixels, then crop back to the input size.

    Computed without materialising the padded images: a window of the replicate-padded image is a window
    of the original with its indices clamped to the border, which also keeps uint8 inputs uint8.
    """
    _check_batch(images, "random_shift")
    batch, _, height, width = images.shape
    if height != width:
        raise InvalidArgumentError(f"random_shift expects square images, got {height}x{width}")
    device = generator.device if generator is not None else images.device
    top = th.randint(0, 2 * pad + 1, (batch,), device=device, generator=generator)
    left = th.randint(0, 2 * pad + 1, (batch,), device=device, generator=generator)
    return shift_at(images, top, left, pad)


def shift_at(images: th.Tensor, top: th.Tensor, left: th.Tensor, pad: int) -> th.Tensor:
    """The input-sized windows at per-sample offsets ``top[i], left[i]`` (each in ``[0, 2 * pad]``) of the images
    replicate-padded by ``pad``: the windows of the original with their indices clamped to the border."""
    height, width = images.shape[-2:]
    top, left = top.to(images.device).view(-1, 1), left.to(images.device).view(-1, 1)
    rows = (top - pad + th.arange(height, device=images.device)).clamp_(0, height - 1)
    cols = (left - pad + th.arange(width, device=images.device)).clamp_(0, width - 1)
    return _gather_windows(images, rows, cols)


def crop_at_numpy(images: np.ndarray, top: np.ndarray, left: np.ndarray, size: int, nhwc: bool = False
                  ) -> np.ndarray:
    """:func:`crop_at` of a ``(B, C, H, W)`` NumPy batch; NHWC when ``nhwc`` (channels_last memory), always a
    fresh contiguous array."""
    windows = np.lib.stride_tricks.sliding_window_view(images, (size, size), axis=(2, 3))
    crops = windows[np.arange(len(images)), :, top, left]  # (B, C, size, size): copies the windows only
    return np.ascontiguousarray(crops.transpose(0, 2, 3, 1) if nhwc else crops)


def shift_at_numpy(images: np.ndarray, top: np.ndarray, left: np.ndarray, pad: int, nhwc: bool = False
                   ) -> np.ndarray:
    """:func:`shift_at` of a ``(B, C, H, W)`` NumPy batch (as :func:`crop_at_numpy` returns it)."""
    padded = np.pad(images, ((0, 0), (0, 0), (pad, pad), (pad, pad)), mode="edge")
    return crop_at_numpy(padded, top, left, images.shape[-1], nhwc)
