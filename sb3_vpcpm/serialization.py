"""Pickle-free state: tensors as safetensors, everything else as JSON.

Shared by the pretraining checkpoints and the agent files (:mod:`sb3_vpcpm.agents`): optimizer states, gymnasium
Box spaces and safetensors files with a format marker. Nothing here unpickles, so opening a file someone else
wrote never runs their code.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import os
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from safetensors.torch import load as load_safetensors
from safetensors.torch import save as save_safetensors

from sb3_vpcpm.errors import IntegrityError, InvalidRecordError
from sb3_vpcpm.fileio import parse_json

#: The dtypes a saved Box space may have.
_SPACE_DTYPES = ("uint8", "float32", "float64", "int64")
#: How the safetensors files of encoders and agents may store floating-point weights (their ``config.json``'s
#: ``"weights_dtype"``): float16 halves a file, and loading casts back to float32 either way.
WEIGHTS_DTYPES: dict[str, th.dtype] = {"float32": th.float32, "float16": th.float16}
#: safetensors' header codes, by torch dtype.
SAFETENSORS_CODES = {th.float64: "F64", th.float32: "F32", th.float16: "F16", th.bfloat16: "BF16"}


def weights_torch_dtype(name: Any, source: str = "weights_dtype") -> th.dtype:
    """The torch dtype of a ``weights_dtype`` name (:data:`WEIGHTS_DTYPES`), or a ``ValueError`` naming
    ``source`` and the choices."""
    if not isinstance(name, str) or name not in WEIGHTS_DTYPES:
        raise InvalidRecordError(f"{source}: weights_dtype must be one of {list(WEIGHTS_DTYPES)}, got {name!r} (a file "
                         "written by a newer sb3-vpcpm? Upgrade it, or save the weights again in one of those).")
    return WEIGHTS_DTYPES[name]


def optimizer_state(optimizer: th.optim.Optimizer, prefix: str) -> tuple[dict[str, th.Tensor], dict[str, Any]]:
    """Split an optimizer's state into tensors (keyed ``prefix/index/name``) and a JSON record (param groups,
    scalar state entries, the indices that have state)."""
    state = optimizer.state_dict()
    tensors, scalars = {}, {}
    for index, param_state in state["state"].items():
        for key, value in param_state.items():
            if isinstance(value, th.Tensor):
                tensors[f"{prefix}/{index}/{key}"] = value.detach().to("cpu").contiguous()
            else:
                scalars.setdefault(str(index), {})[key] = value
    record = {"param_groups": state["param_groups"], "scalars": scalars, "indices": sorted(state["state"])}
    return tensors, record


#: The moments every parameter with state has, by optimizer class.
_MOMENTS: dict[type, tuple[str, ...]] = {th.optim.Adam: ("exp_avg", "exp_avg_sq"),
                                         th.optim.AdamW: ("exp_avg", "exp_avg_sq")}


def _optimizer_record_problem(optimizer: th.optim.Optimizer, record: Any) -> str | None:
    """What is wrong with a record of :func:`optimizer_state` for ``optimizer`` (its param groups and their
    hyperparameters, the indices with state, their scalars), None if nothing."""
    if not isinstance(record, dict) or set(record) != {"param_groups", "scalars", "indices"}:
        return "it must have exactly param_groups, scalars and indices"
    groups, ours = record["param_groups"], optimizer.state_dict()["param_groups"]
    if not isinstance(groups, list) or len(groups) != len(ours):
        return f"param_groups must be a list of {len(ours)} groups"
    for group, own in zip(groups, ours):
        if not isinstance(group, dict) or "params" not in group:
            return "a param group must be a mapping with its params"
        for key, value in group.items():
            if key not in own:  # a key of another torch release's optimizer: torch keeps it, so only a plain value
                if not (value is None or isinstance(value, bool) or
                        (isinstance(value, (int, float)) and math.isfinite(value))):
                    return f"the param-group key {str(key)[:40]}, unknown to this torch, holds {str(value)[:40]}"
                continue
            expected = own[key]
            if key == "params":
                if value != expected:
                    return f"param group params must be {expected}"
            elif isinstance(expected, bool) or expected is None:
                if not (value is None or isinstance(value, bool)):
                    return f"{key} must be true, false or null, got {str(value)[:40]}"
            elif isinstance(expected, (int, float)):
                if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
                    return f"{key} must be a finite number, got {str(value)[:40]}"
            elif isinstance(expected, (tuple, list)):
                if not isinstance(value, list) or len(value) != len(expected) or not all(
                        isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value):
                    return f"{key} must be {len(expected)} finite numbers, got {str(value)[:40]}"
    indices, scalars = record["indices"], record["scalars"]
    n_params = sum(len(group["params"]) for group in ours)
    if not isinstance(indices, list) or not all(isinstance(i, int) and not isinstance(i, bool) and 0 <= i < n_params
                                                for i in indices):
        return f"indices must be parameter indices in [0, {n_params})"
    if not isinstance(scalars, dict) or not all(
            isinstance(entry, dict) and all(isinstance(v, (int, float)) and not isinstance(v, bool) and
                                            math.isfinite(v) for v in entry.values()) for entry in scalars.values()):
        return "scalars must map parameter indices to finite numbers"
    return None


def load_optimizer_state(optimizer: th.optim.Optimizer, tensors: dict[str, th.Tensor], record: Any,
                         prefix: str, source: str = "optimizer record") -> None:
    """Restore what :func:`optimizer_state` saved; moments take their parameter's device and memory format.

    :param source: where the record comes from, for the message refusing a malformed one (a ``ValueError``)
    """
    problem = _optimizer_record_problem(optimizer, record)
    if problem:
        raise InvalidRecordError(f"{source} is malformed ({problem}): save the agent again, or load it with "
                         "optimizers=False.")
    state: dict[int, dict[str, Any]] = {}
    params = [param for group in optimizer.param_groups for param in group["params"]]
    for index in record["indices"]:
        entry = dict(record["scalars"].get(str(index), {}))
        key_prefix = f"{prefix}/{index}/"
        moments = {k.removeprefix(key_prefix): v for k, v in tensors.items() if k.startswith(key_prefix)}
        wrong = sorted(k for k, v in moments.items() if v.dim() > 0 and v.shape != params[index].shape)
        missing = sorted(set(_MOMENTS.get(type(optimizer), ())) - set(moments))
        if wrong or missing:
            raise InvalidRecordError(f"{source} does not fit the optimizer: parameter {index} has "
                             + (f"{wrong[0]} of shape {tuple(moments[wrong[0]].shape)}, not "
                                f"{tuple(params[index].shape)}" if wrong else f"no {missing}")
                             + ": save the agent again, or load it with optimizers=False.")
        entry.update(moments)
        state[int(index)] = entry
    groups = [{**g, "betas": tuple(g["betas"])} if "betas" in g else g for g in record["param_groups"]]
    optimizer.load_state_dict({"state": state, "param_groups": groups})
    for group in optimizer.param_groups:
        for param in group["params"]:
            param_state = optimizer.state.get(param, {})
            for key, value in param_state.items():
                if isinstance(value, th.Tensor) and value.shape == param.shape:
                    param_state[key] = th.empty_like(param).copy_(value)


def box_to_json(space: spaces.Space) -> dict[str, Any]:
    """A Box space as JSON: shape, dtype and bounds (a single number when every bound is the same)."""
    if not isinstance(space, spaces.Box):
        raise TypeError(f"Only Box spaces are saved, got {space}")

    def bound(values: np.ndarray) -> Any:
        flat = np.unique(values)
        return flat.item() if flat.size == 1 else values.tolist()

    return {"type": "Box", "shape": list(space.shape), "dtype": str(space.dtype), "low": bound(space.low),
            "high": bound(space.high)}


#: Largest number of elements a space read from a file may have (a 9 x 512 x 512 image has 2.4 million).
MAX_SPACE_ELEMENTS = 1 << 22


def box_from_json(record: Any, what: str) -> spaces.Box:
    """The Box of :func:`box_to_json`, checked (``what`` names it in errors)."""
    if not isinstance(record, dict) or record.get("type") != "Box" or record.get("dtype") not in _SPACE_DTYPES:
        raise InvalidRecordError(f"{what} must be a Box of {', '.join(_SPACE_DTYPES)}, got {record!r}")
    shape = record.get("shape")
    if not isinstance(shape, list) or not 1 <= len(shape) <= 3 or not all(
            isinstance(n, int) and 0 < n <= 4096 for n in shape):
        raise InvalidRecordError(f"{what}: shape must be 1 to 3 sizes in 1..4096, got {shape!r}")
    if math.prod(shape) > MAX_SPACE_ELEMENTS:
        raise InvalidRecordError(f"{what}: shape {shape} has more than {MAX_SPACE_ELEMENTS:,} elements: refused.")
    dtype = np.dtype(record["dtype"])
    try:
        low, high = (np.broadcast_to(np.asarray(record[k], dtype=dtype), tuple(shape)) for k in ("low", "high"))
    except (KeyError, TypeError, ValueError, OverflowError) as exc:  # "abc", -1 for a uint8, a missing bound
        raise InvalidRecordError(f"{what}: low and high must be numbers of {dtype} (or lists of the shape "
                                 f"{shape}), got {type(exc).__name__}: {str(exc)[:100]}") from None
    return spaces.Box(low, high, tuple(shape), dtype)


def parse_versioned_json(raw: bytes, source: Path, fmt: str, version: int | tuple[int, ...], fix: str,
                         error: type[ValueError] = InvalidRecordError, newer: str | None = None) -> dict[str, Any]:
    """A JSON object with ``"format": fmt`` and ``"format_version": version`` (one of them, given several: the
    files this package writes), or ``error`` naming ``source``, what is wrong and ``fix`` (what to do; ``newer``
    instead where the file's version is newer than any this package reads, e.g. "upgrade sb3_vpcpm")."""
    versions = (version,) if isinstance(version, int) else tuple(version)
    from sb3_vpcpm.version import __version__

    try:
        record = parse_json(raw, source)
    except ValueError as exc:
        raise error(f"{exc}; {fix}.") from None
    if not isinstance(record, dict) or record.get("format") != fmt:
        found = record.get("format") if isinstance(record, dict) else type(record).__name__
        raise error(f"{source} is not an {fmt} file (format {found!r}); {fix}.")
    found = record.get("format_version")
    if isinstance(found, bool) or found not in versions:
        later = newer is not None and isinstance(found, int) and found > max(versions)
        raise error(f"{source} has format_version {found!r}; this sb3_vpcpm ({__version__}) reads version "
                    f"{' or '.join(map(str, versions))}; {newer if later else fix}.")
    return record


def sha256_file(path: str | os.PathLike[str]) -> str:
    """The hex sha256 of a file, read 1 MiB at a time (every file checked against a recorded digest uses it)."""
    digest = hashlib.sha256()
    with open(path, "rb") as file:
        for block in iter(lambda: file.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def tensors_to_bytes(tensors: dict[str, th.Tensor], fmt: str, metadata: dict[str, str] | None = None) -> bytes:
    """safetensors bytes with ``{"format": fmt}`` (plus ``metadata``) in the header."""
    return save_safetensors({k: v.detach().to("cpu").contiguous() for k, v in tensors.items()},
                            metadata={"format": fmt, **(metadata or {})})


def tensors_from_file(path: Path, fmt: str, expected_sha256: str | None = None) -> dict[str, th.Tensor]:
    """The tensors of a safetensors file written with :func:`tensors_to_bytes` (format and sha256 checked)."""
    data = path.read_bytes()
    if expected_sha256 is not None and hashlib.sha256(data).hexdigest() != expected_sha256:
        raise IntegrityError(f"{path} does not match the sha256 its config records: the file is damaged or was "
                         "replaced.")
    try:
        header_size = int.from_bytes(data[:8], "little")
        metadata = json.loads(data[8:8 + header_size]).get("__metadata__") or {}
        tensors = load_safetensors(data)
    except Exception as exc:  # safetensors raises its own error types
        raise InvalidRecordError(f"{path} is not a valid safetensors file ({type(exc).__name__}: {exc}).") from None
    if metadata.get("format") != fmt:
        raise InvalidRecordError(f"{path} has format {metadata.get('format')!r}, expected {fmt!r}.")
    refuse_non_finite(tensors, path)
    return tensors


def refuse_non_finite(tensors: dict[str, th.Tensor], path: str | os.PathLike[str]) -> None:
    """The rule for every tensor file this package reads: a NaN or an infinity in a floating-point tensor (a
    diverged run, a damaged or forged file) is refused, naming the tensors, rather than loaded to fail later."""
    bad = sorted(key for key, tensor in tensors.items() if tensor.is_floating_point() and not th.isfinite(tensor).all())
    if bad:
        raise IntegrityError(f"{path} holds NaN or infinite weights ({', '.join(bad[:5])}): refused.")


class RecordView(Mapping):
    """A read-only mapping of a typed record's JSON (``config["evaluation"]``): for code that only shows what the
    file holds (model cards, evaluation records); a subclass gives :meth:`json_record`. A value is a copy (changing
    a nested dict changes nothing of the record), and two views are equal when their JSON is (``view ==
    dict(view)``)."""

    def json_record(self) -> Mapping[str, Any]:
        raise NotImplementedError

    def __getitem__(self, key: str) -> Any:
        return copy.deepcopy(self.json_record()[key])

    def __iter__(self) -> Iterator[str]:
        return iter(self.json_record())

    def __len__(self) -> int:
        return len(self.json_record())
