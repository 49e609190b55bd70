"""Batched image augmentations of RAD and DrQ, one random offset per sample, no Python loop.

All functions take a ``(B, C, H, W)`` tensor (uint8 or float, any device) and return a tensor of the
same dtype on the same device. Offsets come from ``generator`` when given (it must live on the input's
device), else from torch's global RNG.
"""

from __future__ import annotations

import torch as th


def _check_batch(images: th.Tensor, name: str) -> None:
    if images.dim() != 4:
        raise ValueError(f"{name} expects a (B, C, H, W) batch, got shape {tuple(images.shape)}")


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
        raise ValueError(f"Cannot crop {size}x{size} from {height}x{width} images; render larger images "
                         f"(e.g. image_size=100 for 84x84 crops) or lower the crop size.")
    device = generator.device if generator is not None else images.device
    top = th.randint(0, height - size + 1, (batch,), device=device, generator=generator)
    left = th.randint(0, width - size + 1, (batch,), device=device, generator=generator)
    return crop_at(images, top, left, size)


def center_crop(images: th.Tensor, size: int) -> th.Tensor:
    """The centred ``size x size`` window (what RAD agents see when acting and evaluating)."""
    if images.dim() < 2:
        raise ValueError(f"center_crop expects (..., H, W) images, got shape {tuple(images.shape)}")
    height, width = images.shape[-2:]
    if size > height or size > width:
        raise ValueError(f"Cannot center-crop {size}x{size} from {height}x{width} images.")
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
        raise ValueError(f"random_shift expects square images, got {height}x{width}")
    device = generator.device if generator is not None else images.device
    top = th.randint(0, 2 * pad + 1, (batch,), device=device, generator=generator).to(images.device)
    left = th.randint(0, 2 * pad + 1, (batch,), device=device, generator=generator).to(images.device)
    arange = th.arange(height, device=images.device)
    rows = (top.view(-1, 1) - pad + arange).clamp_(0, height - 1)
    cols = (left.view(-1, 1) - pad + arange).clamp_(0, width - 1)
    return _gather_windows(images, rows, cols)
