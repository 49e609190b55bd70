"""Encoder artifacts: the seam between pretraining and RL.

An artifact is a folder a person can read::

    models/cartpole-swingup/
        encoder.safetensors   # PixelEncoder state_dict (safetensors metadata {"format": "sb3_vpcpm.encoder"})
        config.json           # architecture, image size, pixel spec of the data, objective, dataset, ...
        README.md             # optional model card

No pickle anywhere: weights are read with ``safetensors.torch.load`` only, and every file is verified
(format keys, sha256, tensor names, shapes and dtypes) before an encoder is returned.

This module reads and writes local folders. An *encoder spec* is a folder or ``"hub:ORG/NAME@REV"``:
:mod:`sb3_vpcpm.hub` resolves hub specs to a folder in the Hugging Face cache, and its
:func:`~sb3_vpcpm.hub.load_encoder` (``sb3_vpcpm.load_encoder``) takes either.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import stat
import warnings
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import torch as th
from gymnasium import spaces
from safetensors.torch import load as load_safetensors
from safetensors.torch import save as save_safetensors

from sb3_vpcpm import errors
from sb3_vpcpm.artifact_format import (
    ARTIFACT_FORMAT,
    FORMAT_VERSION,
    EncoderConfig,
    parse_encoder_config,
)
from sb3_vpcpm.encoder import PixelEncoder
from sb3_vpcpm.fileio import fsync_dir as _fsync_dir
from sb3_vpcpm.fileio import fsync_write as _fsync_write
from sb3_vpcpm.fileio import resolved
from sb3_vpcpm.fileio import staging_dir as _staging_dir
from sb3_vpcpm.fileio import swap_in as _swap_in
from sb3_vpcpm.serialization import SAFETENSORS_CODES, WEIGHTS_DTYPES, refuse_non_finite
from sb3_vpcpm.version import __version__

WEIGHTS_NAME = "encoder.safetensors"
CONFIG_NAME = "config.json"
MODEL_CARD_NAME = "README.md"
#: Value of ``"format"`` in the safetensors metadata of ``encoder.safetensors``.
WEIGHTS_FORMAT = "sb3_vpcpm.encoder"
HUB_PREFIX = "hub:"
_DTYPES = WEIGHTS_DTYPES
MAX_PARAMETERS = 50_000_000
MAX_CONFIG_BYTES = 1 << 20
MAX_HEADER_BYTES = 1 << 20


def artifact_folder(path: str | os.PathLike[str]) -> Path:
    """The absolute path of a local artifact folder.

    :param path: artifact folder, or its ``encoder.safetensors`` / ``config.json``
    :raises ValueError: a hub spec (resolve it with :func:`sb3_vpcpm.hub.resolve_encoder_path`), or a file
    :raises FileNotFoundError: nothing at ``path``
    """
    text = os.fspath(path)
    if text.startswith(HUB_PREFIX):
        raise errors.InvalidArgumentError(
            f"{text!r} is a hub spec and sb3_vpcpm.artifacts reads local folders: use sb3_vpcpm.load_encoder "
            "(sb3_vpcpm.hub.load_encoder), which downloads it, or sb3_vpcpm.hub.resolve_encoder_path."
        )
    folder = Path(text).expanduser()
    if folder.is_file() and folder.name in (WEIGHTS_NAME, CONFIG_NAME):
        folder = folder.parent
    if not folder.exists():
        raise errors.NotFoundError(
            f"No encoder artifact at {folder}: expected a folder holding {WEIGHTS_NAME} and {CONFIG_NAME} "
            "(written by `sb3-vpcpm pretrain` or sb3_vpcpm.artifacts.save_encoder)."
        )
    if not folder.is_dir():
        raise errors.InvalidArgumentError(
            f"{folder} is a file; pass the artifact folder that holds {WEIGHTS_NAME} and {CONFIG_NAME}."
        )
    return folder.resolve()


def _check_overwritable(path: Path, overwrite: bool) -> None:
    if not path.exists():
        return
    if not overwrite:
        raise errors.AlreadyExistsError(
            f"{path} already exists; pass overwrite=True to replace it or choose another path."
        )
    if path.is_file() or (any(path.iterdir()) and not (path / CONFIG_NAME).exists()):
        # Replacing means deleting the old folder: never do that to something that is not an artifact.
        raise errors.AlreadyExistsError(
            f"{path} exists and is not an encoder artifact; choose another path or remove it."
        )


def _artifact_config(
    encoder: PixelEncoder, config: Mapping[str, Any] | None, weights: bytes, dtype: th.dtype
) -> dict[str, Any]:
    merged = dict(config or {})
    channels = encoder.observation_shape[0]
    frame_stack = merged.get("frame_stack", channels // 3 if channels % 3 == 0 else None)
    if frame_stack is not None and 3 * int(frame_stack) != channels:
        raise errors.InvalidArgumentError(
            f"config frame_stack={frame_stack} does not match the encoder's {channels} input channels "
            "(3 per RGB frame); fix the config."
        )
    if merged.get("image_size", encoder.image_size) != encoder.image_size:
        raise errors.InvalidArgumentError(
            f"config image_size={merged['image_size']} differs from the encoder's input size "
            f"{encoder.image_size}; image_size is what the encoder sees (the crop size), not the render size."
        )
    merged.update(
        format=ARTIFACT_FORMAT,
        format_version=FORMAT_VERSION,
        architecture=encoder.architecture(),
        image_size=encoder.image_size,
        frame_stack=frame_stack,
        package_version=__version__,
        weights_sha256=hashlib.sha256(weights).hexdigest(),
        weights_dtype=str(dtype).removeprefix("torch."),
    )
    return merged


def encoder_weights(encoder: PixelEncoder, dtype: th.dtype = th.float32) -> bytes:
    """The bytes of ``encoder.safetensors`` for ``encoder``: what :func:`save_encoder` writes, and what its
    config's ``weights_sha256`` is the sha256 of.

    :param encoder: the encoder
    :param dtype: ``th.float32`` or ``th.float16``
    """
    if dtype not in _DTYPES.values():
        raise errors.InvalidArgumentError(f"dtype must be th.float32 or th.float16, got {dtype}")
    tensors = {
        name: tensor.detach().to("cpu", dtype).contiguous() for name, tensor in encoder.state_dict().items()
    }
    return save_safetensors(tensors, metadata={"format": WEIGHTS_FORMAT})


def save_encoder(
    encoder: PixelEncoder,
    path: str | os.PathLike[str],
    config: Mapping[str, Any] | None = None,
    *,
    model_card: str | Callable[[dict[str, Any]], str] | None = None,
    dtype: th.dtype = th.float32,
    overwrite: bool = True,
) -> Path:
    """Write an encoder artifact folder atomically.

    The folder is built in a temporary sibling, fsynced, then swapped in (old folder renamed aside, new
    one renamed in, old one removed): a crash never leaves a half-written artifact in place of a good one.

    :param encoder: the encoder to save
    :param path: destination folder
    :param config: caller-known ``config.json`` keys (``pixel_spec``, ``objective``, ``dataset``,
        ``iterations``, ``device``, ``precision``, ...); the keys save_encoder knows (architecture,
        image_size, frame_stack, package_version, weights_sha256, weights_dtype, format, format_version)
        are filled in
    :param model_card: text of an optional ``README.md``, or a function of the complete config that returns it
        (:func:`sb3_vpcpm.cards.card_text` renders one)
    :param dtype: ``th.float32`` or ``th.float16`` (halves the size; loading casts back to float32)
    :param overwrite: replace an existing artifact at ``path``; if False it raises ``FileExistsError``
    :return: the artifact folder
    """
    path = Path(path).expanduser().absolute()
    _check_overwritable(path, overwrite)
    weights = encoder_weights(encoder, dtype)
    full_config = parse_encoder_config(_artifact_config(encoder, config, weights, dtype), "config")  # as read
    try:
        config_text = json.dumps(full_config.to_dict(), indent=2, sort_keys=True, allow_nan=False) + "\n"
    except (TypeError, ValueError) as exc:
        raise errors.InvalidArgumentError(
            f"The artifact config must be JSON-serialisable without NaN/inf: {exc}") from exc

    staging = _staging_dir(path)
    try:
        _fsync_write(staging / WEIGHTS_NAME, weights)
        _fsync_write(staging / CONFIG_NAME, config_text.encode())
        if callable(model_card):
            model_card = model_card(json.loads(config_text))
        if model_card is not None:
            _fsync_write(staging / MODEL_CARD_NAME, model_card.encode())
        _fsync_dir(staging)
        _swap_in(staging, path)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    _fsync_dir(path.parent)
    return path


def read_encoder_config(path: str | os.PathLike[str]) -> EncoderConfig:
    """Read and validate the ``config.json`` of an artifact, without touching the weights.

    :param path: artifact folder (see :func:`artifact_folder`)
    :return: the config (:class:`~sb3_vpcpm.artifact_format.EncoderConfig`: typed, and a read-only mapping of the
        file's JSON)
    """
    folder = artifact_folder(path)
    config_path = artifact_file(folder, CONFIG_NAME, max_bytes=MAX_CONFIG_BYTES)
    try:
        config = json.loads(config_path.read_bytes())
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:  # ValueError: bad JSON, 5000-digit integers
        raise errors.InvalidRecordError(f"{config_path} is not valid JSON ({type(exc).__name__}: {str(exc)[:200]}); "
                         "re-create or re-download the artifact.") from None
    return parse_encoder_config(config, source=str(config_path))


def artifact_file(folder: Path, name: str, max_bytes: int | None = None) -> Path:
    """``folder / name`` if it is a regular file of the artifact: a symlink may point inside the folder, or, for a
    Hugging Face cache snapshot (``<repo>/snapshots/<commit>``), into that repo's ``blobs``; anything else (a
    link leaving the folder, a FIFO, a device, a folder) is refused, named as what it is."""
    path = folder / name
    if not os.path.lexists(path):
        raise errors.NotFoundError(f"{path} is missing: the folder is not a complete encoder artifact; re-create or "
                                "re-download it.")
    target = resolved(path)
    if path.is_symlink():
        allowed = [folder.resolve()]
        if folder.parent.name == "snapshots":
            allowed.append((folder.parent.parent / "blobs").resolve())
        if not any(target.is_relative_to(root) for root in allowed):
            raise errors.InvalidRecordError(f"{path} is a symlink to {target}, outside the artifact folder: refused.")
    mode = os.stat(target).st_mode if target.exists() else None
    if mode is None or not stat.S_ISREG(mode):
        kind = ("a missing target" if mode is None else "a FIFO" if stat.S_ISFIFO(mode) else
                "a device" if stat.S_ISCHR(mode) or stat.S_ISBLK(mode) else "a socket" if stat.S_ISSOCK(mode) else
                "a folder" if stat.S_ISDIR(mode) else "not a regular file")
        raise errors.InvalidRecordError(f"{path} is {kind}, not a regular file: refused.")
    if max_bytes is not None and os.stat(target).st_size > max_bytes:
        raise errors.InvalidRecordError(
            f"{path} is {os.stat(target).st_size} bytes, more than the {max_bytes} an artifact's "
            f"{name} may have: refused.")
    return path


def expected_state(architecture: Mapping[str, Any], source: str) -> dict[str, tuple[int, ...]]:
    """Names and shapes of the state dict of ``PixelEncoder(**architecture)``, built on the meta device (no
    memory); an encoder of more than :data:`MAX_PARAMETERS` is refused before anything is allocated."""
    try:
        with th.device("meta"):
            state = PixelEncoder(**architecture).state_dict()
    except ValueError as exc:
        raise errors.InvalidRecordError(f"{source}: {exc}") from None
    shapes = {key: tuple(value.shape) for key, value in state.items()}
    count = sum(math.prod(shape) for shape in shapes.values())
    if count > MAX_PARAMETERS:
        raise errors.InvalidRecordError(
            f"{source}: the architecture has {count:,} parameters, more than the {MAX_PARAMETERS:,} an "
            "encoder artifact may have: refused.")
    return shapes


def _is_tensor_entry(entry: Any) -> bool:
    """Whether a safetensors header entry is what the format says: ``{"dtype": str, "shape": [int, ...],
    "data_offsets": [int, int]}``."""
    def counts(values: Any) -> bool:
        return isinstance(values, list) and all(isinstance(n, int) and not isinstance(n, bool) and n >= 0
                                                for n in values)

    return (isinstance(entry, dict) and set(entry) == {"dtype", "shape", "data_offsets"} and
            isinstance(entry["dtype"], str) and counts(entry["shape"]) and counts(entry["data_offsets"]) and
            len(entry["data_offsets"]) == 2)


def weights_header(weights_path: Path) -> dict[str, Any]:
    """The safetensors header (JSON) of a weights file, read without the tensors (bounded in size); shared with
    the agent folders (:mod:`sb3_vpcpm.agents`)."""
    with open(weights_path, "rb") as file:
        prefix = file.read(8)
        size = int.from_bytes(prefix, "little") if len(prefix) == 8 else -1
        header = None
        if 0 < size <= MAX_HEADER_BYTES:
            try:
                header = json.loads(file.read(size))
            except (UnicodeDecodeError, ValueError, RecursionError):
                header = None
    if isinstance(header, dict) and not all(_is_tensor_entry(entry) for key, entry in header.items()
                                            if key != "__metadata__"):
        raise errors.InvalidRecordError(
            f"{weights_path} is not a valid safetensors file (a tensor entry of its header is not "
            "a dtype name, a shape of sizes and two data offsets). Re-create the file (save_encoder, "
            "save_agent) or re-download it.")
    if not isinstance(header, dict):
        hint = ""
        if prefix[:4] == b"PK\x03\x04" or prefix[:1] == b"\x80":
            hint = " It looks like a pickle / torch.save file, which sb3_vpcpm never loads."
        raise errors.InvalidRecordError(
            f"{weights_path} is not a valid safetensors file (no readable header of at most "
            f"{MAX_HEADER_BYTES} bytes).{hint} Re-create the file (save_encoder, save_agent) or "
            "re-download it.")
    return header


def _parse_weights(weights_path: Path, data: bytes) -> dict[str, th.Tensor]:
    try:
        tensors = load_safetensors(data)
        header_size = int.from_bytes(data[:8], "little")
        metadata = json.loads(data[8 : 8 + header_size]).get("__metadata__") or {}
    except Exception as exc:  # safetensors raises its own error types, and may panic on random bytes
        hint = ""
        if data[:4] == b"PK\x03\x04" or data[:1] == b"\x80":
            hint = " It looks like a pickle / torch.save file, which sb3_vpcpm never loads."
        raise errors.InvalidRecordError(
            f"{weights_path} is not a valid safetensors file ({type(exc).__name__}: {exc}).{hint} "
            "Re-create the artifact with save_encoder or re-download it."
        ) from None
    if metadata.get("format") != WEIGHTS_FORMAT:
        raise errors.InvalidRecordError(
            f"{weights_path} has safetensors metadata {metadata}, expected "
            f"{{'format': {WEIGHTS_FORMAT!r}}}: it was not written by sb3_vpcpm.save_encoder."
        )
    return tensors


_CODES = SAFETENSORS_CODES


def _header_problems(header: Mapping[str, Any], expected: Mapping[str, tuple[int, ...]], dtype: th.dtype
                     ) -> list[str]:
    tensors = {key: value for key, value in header.items() if key != "__metadata__"}
    problems = [f"missing key {key!r}" for key in expected if key not in tensors]
    problems += [f"unexpected key {key!r}" for key in tensors if key not in expected]
    for key in expected.keys() & tensors.keys():
        entry = tensors[key] if isinstance(tensors[key], dict) else {}
        shape = tuple(entry.get("shape") or ()) if isinstance(entry.get("shape"), list) else None
        if shape != expected[key]:
            problems.append(f"{key!r} has shape {shape}, expected {expected[key]}")
        if entry.get("dtype") != _CODES[dtype]:
            found = next((str(t) for t, code in _CODES.items() if code == entry.get("dtype")), entry.get("dtype"))
            problems.append(f"{key!r} has dtype {found}, expected {dtype}")
    return sorted(problems)


def load_encoder(path: str | os.PathLike[str]) -> tuple[PixelEncoder, EncoderConfig]:
    """Load and verify an encoder artifact.

    Checks, in order: ``config.json`` format keys; a valid safetensors header written by save_encoder;
    tensor names, shapes and dtypes against the architecture; the sha256 recorded in the config. The
    weights go into a fresh :class:`PixelEncoder` with ``strict=True``: either the whole encoder loads or
    an error is raised.

    :param path: artifact folder (see :func:`artifact_folder`; hub specs: :func:`sb3_vpcpm.hub.load_encoder`)
    :return: the encoder (float32, CPU) and its config (:class:`~sb3_vpcpm.artifact_format.EncoderConfig`)
    """
    folder = artifact_folder(path)
    config = read_encoder_config(folder)
    weights_path = artifact_file(folder, WEIGHTS_NAME)
    expected = expected_state(config.architecture.to_dict(), f"{folder / CONFIG_NAME}")
    header = weights_header(weights_path)
    problems = _header_problems(header, expected, _DTYPES[config.weights_dtype])
    if problems:
        raise errors.InvalidRecordError(
            f"{weights_path} does not match the architecture in {CONFIG_NAME}: " + "; ".join(problems)
        )
    # The tensors the header declares, and at most a header's worth besides: nothing larger is read into memory.
    itemsize = th.empty((), dtype=_DTYPES[config.weights_dtype]).element_size()
    limit = 8 + MAX_HEADER_BYTES + itemsize * sum(math.prod(shape) for shape in expected.values())
    data = artifact_file(folder, WEIGHTS_NAME, max_bytes=limit).read_bytes()
    tensors = _parse_weights(weights_path, data)
    digest = hashlib.sha256(data).hexdigest()
    if digest != config.weights_sha256:
        raise errors.IntegrityError(
            f"{weights_path} has sha256 {digest} but {CONFIG_NAME} records {config.weights_sha256}: "
            "the file is corrupted or was replaced. Re-download or re-create the artifact."
        )
    refuse_non_finite(tensors, weights_path)
    encoder = PixelEncoder(**config.architecture.to_dict())
    encoder.load_state_dict({key: tensor.float() for key, tensor in tensors.items()}, strict=True)
    return encoder, config


def _spec_dict(pixel_spec: Any) -> dict[str, Any]:
    if pixel_spec is None:
        return {}
    if hasattr(pixel_spec, "to_dict"):
        return pixel_spec.to_dict()
    return dict(pixel_spec)


def check_encoder_compatibility(
    config: Mapping[str, Any], observation_space: spaces.Space, pixel_spec: Any = None
) -> list[str]:
    """Check that an encoder can take an env's observations, before any forward pass.

    Channels differing, or observations smaller than the encoder's image size, raise ``ValueError``
    naming both shapes (larger observations are center-cropped). With the env's ``pixel_spec``
    (``env.unwrapped.pixel_spec`` or its dict), a different render profile, camera, frame stack or
    render size than the pretraining data, or another domain (transfer), gives a ``UserWarning``.

    :param config: the artifact config (``load_encoder``/``read_encoder_config``)
    :param observation_space: the env's observation space, ``(C, H, W)``
    :param pixel_spec: the env's :class:`~sb3_vpcpm.envs.PixelSpec` or its dict, optional
    :return: the warning messages issued
    """
    encoder_shape = tuple(config["architecture"]["observation_shape"])
    obs_shape = tuple(observation_space.shape or ())
    if not isinstance(observation_space, spaces.Box) or len(obs_shape) != 3:
        raise errors.IncompatibleError(
            f"The encoder takes (C, H, W) image observations {encoder_shape}, but the observation "
            f"space is {observation_space}; use a pixel env such as sb3_vpcpm.make_dmc_env."
        )
    if obs_shape[0] != encoder_shape[0]:
        raise errors.IncompatibleError(
            f"The encoder expects {encoder_shape[0]} channels (shape {encoder_shape}) but the env gives "
            f"observations of shape {obs_shape}: make the env with frame_stack={encoder_shape[0] // 3}."
        )
    if obs_shape[1] < encoder_shape[1] or obs_shape[2] < encoder_shape[2]:
        raise errors.IncompatibleError(
            f"The encoder expects {encoder_shape[1]}x{encoder_shape[2]} images (shape {encoder_shape}) but "
            f"the env gives smaller observations of shape {obs_shape}: "
            f"render at image_size >= {encoder_shape[1]}."
        )
    env_spec, trained = _spec_dict(pixel_spec), _spec_dict(config.get("pixel_spec"))
    messages = []
    if env_spec and trained:
        source = f"{trained.get('domain')}-{trained.get('task')}"
        for key in ("render_profile", "camera_id", "frame_stack", "image_size"):
            if key in env_spec and key in trained and env_spec[key] != trained[key]:
                messages.append(
                    f"The encoder was pretrained on {source} data with {key}={trained[key]!r}, "
                    f"the env has {key}={env_spec[key]!r}; its features may be off-distribution."
                )
        if env_spec.get("domain") is not None and env_spec.get("domain") != trained.get("domain"):
            messages.append(
                f"Transfer across domains: the encoder was pretrained on {source}, the env is "
                f"{env_spec.get('domain')}-{env_spec.get('task')}."
            )
    for message in messages:
        warnings.warn(message, UserWarning, stacklevel=2)
    return messages
