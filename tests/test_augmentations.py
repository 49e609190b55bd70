"""Batched RAD / DrQ augmentations: exact windows, one independent offset per sample; their NumPy twins give the
same windows; one vocabulary names them."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
import torch.nn.functional as F

from sb3_vpcpm.augmentations import (
    center_crop,
    crop_at,
    crop_at_numpy,
    random_crop,
    random_shift,
    shift_at,
    shift_at_numpy,
)
from sb3_vpcpm.errors import InvalidArgumentError, VPCPMError
from sb3_vpcpm.settings import Augmentation, paper_settings, parse_augmentation

DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(not th.cuda.is_available(), reason="no CUDA"))]
DTYPES = [th.uint8, th.float32]


def images(batch: int = 16, channels: int = 9, size: int = 48, dtype: th.dtype = th.uint8, device: str = "cpu"):
    """A pattern in which windows at different offsets differ, so a window tells where it was cut."""
    values = th.arange(batch * channels * size * size, device=device).view(batch, channels, size, size)
    values = (values * 7 + (values // 256) * 3) % 256 if dtype == th.uint8 else values.float() / 7
    return values.to(dtype)


def window_offsets(out: th.Tensor, source: th.Tensor) -> list[tuple[int, int]]:
    """The (top, left) of the window of ``source[i]`` that equals ``out[i]``, for each sample."""
    size = out.shape[-1]
    windows = source.unfold(2, size, 1).unfold(3, size, 1)  # (B, C, n, n, size, size)
    match = (windows == out[:, :, None, None]).flatten(4).all(-1).all(1)  # (B, n, n)
    assert match.flatten(1).sum(1).eq(1).all(), "each output must be exactly one window of its input"
    flat = match.flatten(1).float().argmax(1)
    return [divmod(int(index), match.shape[-1]) for index in flat]


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES)
def test_random_crop_windows_and_independent_offsets(device, dtype):
    x = images(batch=64, size=50, dtype=dtype, device=device)
    out = random_crop(x, 42)
    assert out.shape == (64, 9, 42, 42) and out.dtype == dtype and out.device == x.device
    offsets = window_offsets(out, x)
    assert all(0 <= top <= 8 and 0 <= left <= 8 for top, left in offsets)
    assert len(set(offsets)) > 20  # 64 draws from 81 offsets: one per sample, not one per batch


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES)
def test_random_shift_is_a_window_of_the_replicate_padded_image(device, dtype):
    x = images(batch=64, size=40, dtype=dtype, device=device)
    out = random_shift(x, pad=4)
    assert out.shape == x.shape and out.dtype == dtype and out.device == x.device
    padded = F.pad(x.float(), (4, 4, 4, 4), mode="replicate").to(dtype)
    offsets = window_offsets(out, padded)
    assert all(0 <= top <= 8 and 0 <= left <= 8 for top, left in offsets)
    assert len(set(offsets)) > 20
    # the centred window is the image itself
    centred = [i for i, offset in enumerate(offsets) if offset == (4, 4)]
    assert all(th.equal(out[i], x[i]) for i in centred)


def test_random_shift_with_zero_pad_is_the_identity():
    x = images()
    assert th.equal(random_shift(x, pad=0), x)


@pytest.mark.parametrize("dtype", DTYPES)
def test_center_crop_is_exact(dtype):
    x = images(size=100, dtype=dtype)
    out = center_crop(x, 84)
    assert th.equal(out, x[:, :, 8:92, 8:92]) and out.dtype == dtype
    odd = center_crop(images(size=41), 40)
    assert th.equal(odd, images(size=41)[:, :, 0:40, 0:40])
    assert th.equal(center_crop(x[0], 84), x[0, :, 8:92, 8:92])  # also unbatched (C, H, W)
    assert th.equal(center_crop(x, 100), x)


@pytest.mark.parametrize("dtype", DTYPES)
def test_crop_at_matches_slicing(dtype):
    x = images(batch=5, size=30, dtype=dtype)
    top, left = th.tensor([0, 3, 10, 7, 2]), th.tensor([10, 0, 5, 7, 1])
    out = crop_at(x, top, left, 20)
    for i in range(5):
        assert th.equal(out[i], x[i, :, top[i] : top[i] + 20, left[i] : left[i] + 20])


def test_generator_makes_draws_reproducible():
    x = images(batch=32)
    first = random_crop(x, 40, generator=th.Generator().manual_seed(0))
    again = random_crop(x, 40, generator=th.Generator().manual_seed(0))
    other = random_crop(x, 40, generator=th.Generator().manual_seed(1))
    assert th.equal(first, again) and not th.equal(first, other)
    shift = random_shift(x, 4, generator=th.Generator().manual_seed(0))
    assert th.equal(shift, random_shift(x, 4, generator=th.Generator().manual_seed(0)))


def test_bad_sizes_raise():
    x = images(size=40)
    with pytest.raises(VPCPMError, match="image_size=100"):
        random_crop(x, 84)
    with pytest.raises(VPCPMError, match="Cannot center-crop"):
        center_crop(x, 41)
    with pytest.raises(VPCPMError, match=r"\(B, C, H, W\)"):
        random_crop(x[0], 20)
    with pytest.raises(VPCPMError, match=r"\(B, C, H, W\)"):
        random_shift(x[0], 4)
    with pytest.raises(VPCPMError, match="square"):
        random_shift(x[:, :, :, :30], 4)


@pytest.mark.parametrize(("size", "crop", "pad"), [(48, 40, 4), (30, 17, 1), (24, 24, 0)])
@pytest.mark.parametrize("nhwc", [False, True])
def test_numpy_crops_and_shifts_match_the_torch_ones(size, crop, pad, nhwc):
    # The pretraining trainer cuts views with the NumPy twins: same offsets, same windows as the RL side's torch ones.
    rng = np.random.default_rng(size)
    x = rng.integers(0, 256, (12, 9, size, size), dtype=np.uint8)
    top, left = rng.integers(0, size - crop + 1, 12), rng.integers(0, size - crop + 1, 12)
    expected = crop_at(th.from_numpy(x), th.from_numpy(top), th.from_numpy(left), crop)
    shift_top, shift_left = rng.integers(0, 2 * pad + 1, 12), rng.integers(0, 2 * pad + 1, 12)
    shifted = shift_at(th.from_numpy(x), th.from_numpy(shift_top), th.from_numpy(shift_left), pad)
    for out, reference in ((crop_at_numpy(x, top, left, crop, nhwc), expected),
                           (shift_at_numpy(x, shift_top, shift_left, pad, nhwc), shifted)):
        assert out.dtype == np.uint8 and out.flags.c_contiguous
        assert th.equal(th.from_numpy(out.transpose(0, 3, 1, 2) if nhwc else out), reference)


def test_random_shift_is_shift_at_of_its_draws():
    x = images(batch=32, size=40)
    draws = th.Generator().manual_seed(3)
    top, left = th.randint(0, 9, (32,), generator=draws), th.randint(0, 9, (32,), generator=draws)
    assert th.equal(random_shift(x, 4, generator=th.Generator().manual_seed(3)), shift_at(x, top, left, 4))


@pytest.mark.parametrize(("spelling", "member"), [
    ("crop", Augmentation.CROP), ("random_crop", Augmentation.CROP), ("shift", Augmentation.SHIFT),
    ("random_shift", Augmentation.SHIFT), ("none", Augmentation.NONE), (None, Augmentation.NONE),
    (Augmentation.SHIFT, Augmentation.SHIFT),
])
def test_every_spelling_names_one_augmentation(spelling, member):
    assert parse_augmentation(spelling) is member
    # the agents' settings keep the short spelling that run.json and agent folders record
    assert paper_settings("cartpole", "rad").replace(augmentation=spelling).augmentation == member.value


def test_the_two_spellings_on_disk():
    # config.json of an encoder records the function's name; the agents' settings, the CLI and the API the short one
    assert [(m.value, m.record_name) for m in Augmentation] == [
        ("crop", "random_crop"), ("shift", "random_shift"), ("none", "none")]
    assert all(parse_augmentation(m.record_name) is m and f"{m}" == str(m) == m.value for m in Augmentation)


@pytest.mark.parametrize("name", ["cutout", "Crop", "", 3])
def test_an_unknown_augmentation_is_one_line_naming_the_valid_ones(name):
    with pytest.raises(InvalidArgumentError) as error:
        parse_augmentation(name)
    message = str(error.value)
    assert isinstance(error.value, ValueError) and "\n" not in message and repr(name) in message
    assert all(spelling in message for spelling in ("crop", "random_crop", "shift", "random_shift", "none"))
    with pytest.raises(InvalidArgumentError, match="Unknown augmentation"):
        paper_settings("cartpole", "drq").replace(augmentation=name)
