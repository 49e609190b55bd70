"""Batched image augmentations of RAD and DrQ, one random offset per sample, no Python loop.

All functions take a ``(B, C, H, W)`` tensor (uint8 or float, any device) and return a tensor of the
same dtype on the same device. Offsets come from ``generator`` when given (it must live on the input's
device), else from torch's global RNG.
"""

from __future__ import annotations

import torch as th
import torch.nn.functional as F


def _check_batch(images: th.Tensor, name: str) -> None:
    if images.dim() != 4:
        raise ValueError(f"{name} expects a (B, C, H, W) batch, got shape {tuple(images.shape)}")


def crop_at(images: th.Tensor, top: th.Tensor, left: th.Tensor, size: int) -> th.Tensor:
    """Crop ``size x size`` windows at per-sample offsets ``top[i], left[i]`` (a batched gather)."""
    batch, channels, height, width = images.shape
    arange = th.arange(size, device=images.device)
    rows = (top.to(images.device).view(batch, 1) + arange).view(batch, 1, size, 1)
    cols = (left.to(images.device).view(batch, 1) + arange).view(batch, 1, 1, size)
    flat = rows * width + cols  # (B, 1, size, size) indices into each H*W plane
    flat = flat.expand(batch, channels, size, size).reshape(batch, channels, size * size)
    out = images.reshape(batch, channels, height * width).gather(2, flat)
    return out.view(batch, channels, size, size)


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


def random_shift(images: th.Tensor, pad: int = 4, generator: th.Generator | None = None) -> th.Tensor:
    """DrQ's random shift: replicate-pad by ``pad`` pixels, then crop back to the input size."""
    _check_batch(images, "random_shift")
    height, width = images.shape[-2:]
    if height != width:
        raise ValueError(f"random_shift expects square images, got {height}x{width}")
    dtype = images.dtype
    # replicate padding is not implemented for integer tensors
    padded = F.pad(images.float() if not dtype.is_floating_point else images, (pad,) * 4, mode="replicate")
    return random_crop(padded, height, generator=generator).to(dtype)
