"""Numerical precision of conv encoder passes: bf16 autocast where the hardware runs it natively.

Shared by pretraining and RL (neither owns it). On CPUs with AVX512-BF16 or AMX, bf16 autocast with
channels_last is 2-3x faster than fp32 for the encoder (``benchmarks/bench_encoder.py``); elsewhere bf16
is emulated and slower, so ``"auto"`` picks fp32 there.
"""

from __future__ import annotations

import contextlib
import functools
import os
from collections.abc import Callable

import torch as th

from sb3_vpcpm.errors import InvalidArgumentError

PRECISIONS = ("auto", "fp32", "bf16")
#: Environment variable that overrides what :func:`cpu_has_native_bf16` finds: ``0`` treats this CPU as one without
#: native bf16 (``"auto"`` then resolves to fp32 on it, as on an AVX2-only CPU), ``1`` as one with it. Test suites
#: set it to ``0`` so that a machine with bf16 runs the fp32 paths other users' machines run.
NATIVE_BF16_ENV = "SB3_VPCPM_NATIVE_BF16"


def cpu_has_native_bf16() -> bool:
    """Whether this CPU executes bf16 matmuls/convolutions natively (AVX512-BF16 or AMX), unless
    ``$SB3_VPCPM_NATIVE_BF16`` says otherwise (see :data:`NATIVE_BF16_ENV`)."""
    override = os.environ.get(NATIVE_BF16_ENV, "").strip()
    if override in ("0", "1"):
        return override == "1"
    if override:
        raise InvalidArgumentError(f"{NATIVE_BF16_ENV}={override!r}: set it to 0 (no native bf16) or 1, or unset it.")
    return _cpuinfo_has_bf16()


@functools.cache
def _cpuinfo_has_bf16() -> bool:
    try:
        with open("/proc/cpuinfo") as handle:
            flags = handle.read()
    except OSError:
        return False
    return any(flag in flags for flag in ("avx512_bf16", "amx_bf16"))


def resolve_precision(precision: str, device: th.device | str) -> str:
    """``"fp32"`` or ``"bf16"`` for ``precision`` in ``("auto", "fp32", "bf16")`` on ``device``."""
    if precision not in PRECISIONS:
        raise InvalidArgumentError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if precision != "auto":
        return precision
    device = th.device(device)
    if device.type == "cuda":
        return "bf16" if th.cuda.is_bf16_supported() else "fp32"
    if device.type == "cpu":
        return "bf16" if cpu_has_native_bf16() else "fp32"
    return "fp32"


def autocast_context(device: th.device | str, bf16: bool) -> contextlib.AbstractContextManager:
    """``th.autocast`` to bf16 on ``device`` when ``bf16``, else a no-op context."""
    if not bf16:
        return contextlib.nullcontext()
    return th.autocast(device_type=th.device(device).type, dtype=th.bfloat16)


def run_encoder(encoder: Callable[[th.Tensor], th.Tensor], images: th.Tensor, bf16: bool) -> th.Tensor:
    """The precision policy of conv encoder passes: channels_last memory on CPU and under bf16, bf16 autocast
    when ``bf16``, fp32 features out."""
    if images.device.type == "cpu" or bf16:
        images = images.contiguous(memory_format=th.channels_last)
    with autocast_context(images.device, bf16):
        return encoder(images).float()


def fp32_context(device: th.device | str) -> contextlib.AbstractContextManager:
    """Autocast switched off on ``device``: what runs inside computes in the dtype of its inputs (cast them to
    float32), whatever autocast region encloses it. Losses and InfoNCE logits use it."""
    return th.autocast(device_type=th.device(device).type, enabled=False)


def resolve_device(device: th.device | str) -> th.device:
    """``"auto"`` -> CUDA when available, else CPU; a CUDA device asked for without CUDA is refused."""
    if str(device) == "auto":
        return th.device("cuda" if th.cuda.is_available() else "cpu")
    try:
        device = th.device(device)
    except (RuntimeError, TypeError):
        raise InvalidArgumentError(f"device={device!r} is not a torch device; use auto, cpu, cuda or cuda:N.") from None
    if device.type == "cuda" and not th.cuda.is_available():
        raise InvalidArgumentError(
            f"device={device} was asked for but CUDA is not available; use --device cpu or auto.")
    return device
