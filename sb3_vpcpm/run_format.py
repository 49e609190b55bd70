"""``run.json``, the record of a run folder of ``sb3-vpcpm train``: one typed record, read and written here only.

:class:`RunRecord` is what a run asked for (task, algorithm, mode, encoder, seed, settings, evaluation protocol) and,
once it finished, what it took (wall time, folder size). :func:`read_run_record` parses and bounds-checks a file
once, whatever version wrote it; :func:`write_run_record` writes one atomically. Versions:

- 0: sb3_vpcpm 0.1's runs: no ``format`` key, the algorithm's keyword arguments as ``algo_kwargs``;
- 1: ``format: sb3_vpcpm-run`` with the effective ``settings`` (:class:`~sb3_vpcpm.settings.AgentSettings` as a
  dict), ``algo_extras``, ``cache_features``; ``precision``, ``resumes``, ``wall_time_s`` and ``folder_bytes`` as
  the run gets them. 0.3 adds ``format_version: 1``; a file of 0.2 without it is version 1 too.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from sb3_vpcpm.errors import IncompatibleError, InvalidRecordError
from sb3_vpcpm.fileio import atomic_write_text, read_record

#: The record's file name in a run folder.
RUN_FILE = "run.json"
#: ``run.json``'s ``format``.
RUN_FORMAT = "sb3_vpcpm-run"
#: The version :func:`write_run_record` writes; :func:`read_run_record` reads it and every earlier one.
RUN_FORMAT_VERSION = 1
#: Training modes: the encoder's convs fixed (``frozen``) or trained under the critic loss (``finetune``).
MODES = ("frozen", "finetune")
#: Largest number of environment steps (and evaluation interval) a run may ask for.
MAX_ENV_STEPS = 10**9
#: Largest number of evaluation episodes.
MAX_EVAL_EPISODES = 1000
#: Largest seed: the evaluation env is seeded with ``seed + EVAL_SEED_OFFSET`` and numpy seeds are < 2**32.
EVAL_SEED_OFFSET = 10_000
MAX_SEED = 2**32 - EVAL_SEED_OFFSET - 1
#: What ``--resume`` must repeat exactly (``env_steps`` may grow with ``--extend``).
RESUMED_FIELDS = ("task", "algo", "mode", "encoder_weights_sha256", "seed", "pixel_spec", "settings", "algo_extras",
                  "cache_features", "eval_freq", "eval_episodes")

_SHA256 = re.compile(r"[0-9a-f]{64}")
_TASK = re.compile(r"[a-z_]+-[a-z_]+")
_PRECISIONS = ("fp32", "bf16")


@dataclasses.dataclass(frozen=True)
class RunRecord:
    """The record of one run (``run.json``); build a new one with :func:`dataclasses.replace`.

    :param task: ``DOMAIN-TASK``
    :param algo: ``rad`` or ``drq``
    :param mode: one of :data:`MODES`
    :param encoder: the encoder spec the run was given (a folder or ``hub:ORG/NAME@REV``), None for scratch
    :param encoder_label: its short name in reports
    :param encoder_weights_sha256: the sha256 of its weights (None for scratch)
    :param label: the run's label in reports (``"RAD frozen vpcpm"``)
    :param seed: the training seed (the evaluation env's is ``seed + EVAL_SEED_OFFSET``)
    :param env_steps: environment steps the run trains for
    :param pixel_spec: the env's pixels (:class:`~sb3_vpcpm.envs.PixelSpec` as a dict)
    :param settings: the effective settings (:class:`~sb3_vpcpm.settings.AgentSettings` as a dict); None in
        version 0, whose ``algo_kwargs`` are kept as they are
    :param algo_extras: algorithm keywords that are not settings (``head_precision``, ...)
    :param cache_features: whether frozen convs' features were cached
    :param eval_freq: environment steps between evaluations
    :param eval_episodes: episodes per evaluation
    :param package_version: the sb3_vpcpm that started the run
    :param precision: what ``auto`` resolved to, ``{"encoder": "bf16" | "fp32", "heads": ...}``
    :param resumes: agent steps at each resume
    :param wall_time_s: the run's training time, once it finished
    :param folder_bytes: the size of what the finished run left (``run.json`` aside)
    :param algo_kwargs: version 0's algorithm keywords (None from version 1)
    """

    task: str
    algo: str
    mode: str
    encoder: str | None
    encoder_label: str
    encoder_weights_sha256: str | None
    label: str
    seed: int
    env_steps: int
    pixel_spec: Mapping[str, Any]
    eval_freq: int
    eval_episodes: int
    package_version: str | None
    settings: Mapping[str, Any] | None = None
    algo_extras: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    cache_features: bool = False
    precision: Mapping[str, str] | None = None
    resumes: tuple[int, ...] = ()
    wall_time_s: float | None = None
    folder_bytes: int | None = None
    algo_kwargs: Mapping[str, Any] | None = None

    def resumed(self) -> dict[str, Any]:
        """The fields a resumed run must repeat (:data:`RESUMED_FIELDS`), as JSON values."""
        return _jsonable({name: getattr(self, name) for name in RESUMED_FIELDS})

    def to_dict(self) -> dict[str, Any]:
        """The ``run.json`` object of this record (version :data:`RUN_FORMAT_VERSION`; unset optional keys left
        out)."""
        record: dict[str, Any] = {"format": RUN_FORMAT, "format_version": RUN_FORMAT_VERSION}
        for item in dataclasses.fields(self):
            value = getattr(self, item.name)
            if item.name in _OPTIONAL and value in (None, ()):
                continue
            record[item.name] = value
        return _jsonable(record)


#: Keys written only once the run has them.
_OPTIONAL = ("settings", "precision", "resumes", "wall_time_s", "folder_bytes", "algo_kwargs")


def _jsonable(value: Any) -> Any:
    return json.loads(json.dumps(value, default=lambda item: list(item) if isinstance(item, tuple) else item))


def _int(record: Mapping[str, Any], name: str, low: int, high: int, source: str) -> int:
    value = record.get(name)
    if not isinstance(value, int) or isinstance(value, bool) or not low <= value <= high:
        raise InvalidRecordError(f"{source}: {name} must be an integer in [{low}, {high}], got {value!r}.")
    return value


def _text(record: Mapping[str, Any], name: str, source: str, *, optional: bool = False, limit: int = 1024
          ) -> str | None:
    value = record.get(name)
    if value is None and optional:
        return None
    if not isinstance(value, str) or len(value) > limit:
        got = f"{len(value)} characters" if isinstance(value, str) else type(value).__name__
        raise InvalidRecordError(f"{source}: {name} must be a string of at most {limit} characters, got {got}.")
    return value


def _mapping(record: Mapping[str, Any], name: str, source: str, *, optional: bool = False
             ) -> Mapping[str, Any] | None:
    value = record.get(name)
    if value is None and optional:
        return None
    if not isinstance(value, dict) or not all(isinstance(key, str) for key in value):
        raise InvalidRecordError(f"{source}: {name} must be a JSON object, got {type(value).__name__}.")
    return value


def parse_run_record(record: Any, source: str = RUN_FILE) -> RunRecord:
    """A :class:`RunRecord` of a ``run.json`` object of any version, each field checked (types and bounds).

    :raises InvalidRecordError: a field of the wrong type or out of bounds, or not a run record
    :raises IncompatibleError: a ``format_version`` newer than this sb3_vpcpm reads
    """
    if not isinstance(record, dict):
        raise InvalidRecordError(f"{source} holds a JSON {type(record).__name__}, not a run's record.")
    if "format" in record:
        if record["format"] != RUN_FORMAT:
            raise InvalidRecordError(f"{source} is not a run record (format {str(record['format'])[:60]!r}, "
                                     f"expected {RUN_FORMAT!r}).")
        version = record.get("format_version", 1)
        if not isinstance(version, int) or isinstance(version, bool) or version < 1:
            raise InvalidRecordError(f"{source}: format_version must be an integer >= 1, got {version!r}.")
        if version > RUN_FORMAT_VERSION:
            raise IncompatibleError(f"{source} has format_version {version}, newer than this sb3_vpcpm reads "
                                    f"({RUN_FORMAT_VERSION}): upgrade sb3_vpcpm to read it.")
    task = _text(record, "task", source, limit=100)
    if not _TASK.fullmatch(task):
        raise InvalidRecordError(f"{source}: task must be DOMAIN-TASK, got {task!r}.")
    algo = _text(record, "algo", source, limit=20).lower()
    mode = _text(record, "mode", source, limit=20)
    if algo not in ("rad", "drq") or mode not in MODES:
        raise InvalidRecordError(f"{source}: algo must be rad or drq and mode one of {MODES}, got {algo!r} and "
                                 f"{mode!r}.")
    sha = _text(record, "encoder_weights_sha256", source, optional=True, limit=64)
    if sha is not None and not _SHA256.fullmatch(sha):
        raise InvalidRecordError(f"{source}: encoder_weights_sha256 must be 64 hex digits or null, got {sha!r}.")
    precision = _mapping(record, "precision", source, optional=True)
    if precision is not None and (set(precision) != {"encoder", "heads"}
                                  or not set(precision.values()) <= set(_PRECISIONS)):
        raise InvalidRecordError(f"{source}: precision must map encoder and heads to fp32 or bf16, got "
                                 f"{precision!r}.")
    resumes = record.get("resumes", [])
    if not isinstance(resumes, list) or len(resumes) > 10_000 or not all(
            isinstance(step, int) and not isinstance(step, bool) and 0 <= step <= MAX_ENV_STEPS for step in resumes):
        raise InvalidRecordError(f"{source}: resumes must be a list of agent steps, got {str(resumes)[:100]}.")
    wall = record.get("wall_time_s")
    if wall is not None and (not isinstance(wall, (int, float)) or isinstance(wall, bool) or not math.isfinite(wall)
                             or wall < 0):
        raise InvalidRecordError(f"{source}: wall_time_s must be a non-negative number or null, got {wall!r}.")
    folder_bytes = record.get("folder_bytes")
    if folder_bytes is not None:
        folder_bytes = _int(record, "folder_bytes", 0, 2**62, source)
    cache_features = record.get("cache_features", False)
    if not isinstance(cache_features, bool):
        raise InvalidRecordError(f"{source}: cache_features must be true or false, got {cache_features!r}.")
    return RunRecord(
        task=task, algo=algo, mode=mode,
        encoder=_text(record, "encoder", source, optional=True),
        encoder_label=_text(record, "encoder_label", source, optional=True) or "scratch",
        encoder_weights_sha256=sha,
        label=_text(record, "label", source, optional=True) or f"{algo.upper()} {mode}",
        seed=_int(record, "seed", 0, 2**32 - 1, source),
        env_steps=_int(record, "env_steps", 1, MAX_ENV_STEPS, source),
        pixel_spec=_mapping(record, "pixel_spec", source),
        eval_freq=_int(record, "eval_freq", 1, MAX_ENV_STEPS, source),
        eval_episodes=_int(record, "eval_episodes", 1, MAX_EVAL_EPISODES, source),
        package_version=_text(record, "package_version", source, optional=True, limit=64),
        settings=_mapping(record, "settings", source, optional=True),
        algo_extras=_mapping(record, "algo_extras", source, optional=True) or {},
        cache_features=cache_features,
        precision=precision,
        resumes=tuple(resumes),
        wall_time_s=None if wall is None else float(wall),
        folder_bytes=folder_bytes,
        algo_kwargs=_mapping(record, "algo_kwargs", source, optional=True),
    )


def read_run_record(path: str | os.PathLike[str]) -> RunRecord:
    """The :class:`RunRecord` of a ``run.json`` (or of the run folder holding one); see :func:`parse_run_record`."""
    path = Path(path)
    if path.is_dir():
        path = path / RUN_FILE
    return parse_run_record(read_record(path), str(path))


def write_run_record(path: str | os.PathLike[str], record: RunRecord) -> Path:
    """Write ``record`` as ``run.json`` (into ``path``'s folder if ``path`` is one), atomically, after checking it
    as :func:`read_run_record` will (a run that could not read its own record back is refused before it trains).

    :raises InvalidRecordError: a field :func:`parse_run_record` refuses, naming it
    """
    path = Path(path)
    if path.is_dir():
        path = path / RUN_FILE
    written = record.to_dict()
    parse_run_record(written, f"the record of {path}")
    atomic_write_text(path, json.dumps(written, indent=2))
    return path
