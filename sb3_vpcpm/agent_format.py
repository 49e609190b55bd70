"""The agent folder's format: file names, the config's envelope and the checks of a folder someone else wrote.

The one description of an agent folder (:mod:`sb3_vpcpm.agents` writes and loads them, :mod:`sb3_vpcpm.hub`
downloads and pushes them). It needs no RL code, so the hub can verify an agent without importing the agents'
algorithms. A folder's ``config.json`` lists every other file with its sha256 (``"files"``), except the model
card, which is a rendering of ``config.json`` and can always be rebuilt.
"""

from __future__ import annotations

import json
import os
import re
import stat
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from sb3_vpcpm.artifacts import HUB_PREFIX
from sb3_vpcpm.errors import InvalidRecordError, NotFoundError
from sb3_vpcpm.fileio import declared_format, resolved
from sb3_vpcpm.serialization import parse_versioned_json, sha256_file, weights_torch_dtype

AGENT_FORMAT = "sb3_vpcpm-agent"
#: Version 1: a full folder (critics and encoder stored), which every release reads; version 2: a slim folder,
#: leaving out the critics or the encoder (``critics``, ``encoder_weights``), so that an sb3_vpcpm older than it
#: says to upgrade instead of misreading it.
FULL_FORMAT_VERSION = 1
SLIM_FORMAT_VERSION = 2
FORMAT_VERSIONS = (FULL_FORMAT_VERSION, SLIM_FORMAT_VERSION)
CONFIG_NAME = "config.json"
POLICY_NAME = "policy.safetensors"
OPTIMIZERS_NAME = "optimizers.safetensors"
BUFFER_NAME = "replay_buffer.safetensors"
MODEL_CARD_NAME = "README.md"
CURVES_NAME = "curves.png"
EPISODE_NAME = "episode.gif"
#: What a shared agent holds (``sb3-vpcpm export`` writes it, ``push`` uploads it): the only files ever downloaded.
SHARED_FILES = (POLICY_NAME, CONFIG_NAME, MODEL_CARD_NAME, CURVES_NAME, EPISODE_NAME)
#: Largest size of each shared file, checked before a download and before a read.
MAX_BYTES = {CONFIG_NAME: 1 << 20, MODEL_CARD_NAME: 1 << 20, CURVES_NAME: 8 << 20, EPISODE_NAME: 32 << 20,
             POLICY_NAME: 1 << 30}
#: A sha256 hex digest, as every record of this package writes one.
SHA256_RE = re.compile(r"[0-9a-f]{64}")
#: How ``policy.safetensors`` holds the encoder (``config.json``'s ``"encoder_weights"``): ``"stored"`` (in the
#: file), or ``"referenced"``: a frozen encoder left out, read at load time from the artifact its encoder reference
#: names (a pinned hub spec, or a folder relative to the agent folder) and checked against its sha256.
ENCODER_WEIGHTS = ("stored", "referenced")


def parse_agent_config(raw: bytes, source: str | os.PathLike[str]) -> dict[str, Any]:
    """The ``config.json`` of an agent folder, its envelope checked: the format, its version and a ``"files"``
    record naming the policy, each file with a sha256.

    :param raw: the file's bytes
    :param source: where they come from (for the messages)
    """
    config = parse_versioned_json(raw, Path(source), AGENT_FORMAT, FORMAT_VERSIONS,
                                  "save the agent again with save_agent", newer="upgrade sb3_vpcpm to load it")
    files = config.get("files")
    if not isinstance(files, dict) or POLICY_NAME not in files:
        raise InvalidRecordError(f"{source} lists no {POLICY_NAME} with its sha256.")
    for name, digest in files.items():
        if not isinstance(name, str) or not is_plain_file_name(name) or name in (CONFIG_NAME, MODEL_CARD_NAME) or \
                not isinstance(digest, str) or not SHA256_RE.fullmatch(digest):
            raise InvalidRecordError(
                f"{source}: files must map plain file names (not {CONFIG_NAME} or {MODEL_CARD_NAME}) to "
                f"sha256 hex digests, got {name!r}: {digest!r}.")
    weights_torch_dtype(agent_weights_dtype(config), str(source))
    if agent_encoder_weights(config) not in ENCODER_WEIGHTS or not isinstance(agent_has_critics(config), bool):
        raise InvalidRecordError(
            f"{source}: encoder_weights must be one of {list(ENCODER_WEIGHTS)} and critics true or "
            f"false, got {config.get('encoder_weights')!r} and {config.get('critics')!r}.")
    if config["format_version"] != format_version(agent_has_critics(config), agent_encoder_weights(config)):
        raise InvalidRecordError(
            f"{source}: format_version {config['format_version']} does not match what the folder holds "
            f"(critics {agent_has_critics(config)}, encoder {agent_encoder_weights(config)}): the "
            "config was edited; download or export the agent again.")
    return config


def format_version(critics: bool, encoder_weights: str) -> int:
    """The ``format_version`` of a folder with these contents (see :data:`FORMAT_VERSIONS`)."""
    return FULL_FORMAT_VERSION if critics and encoder_weights == "stored" else SLIM_FORMAT_VERSION


def is_plain_file_name(name: str) -> bool:
    """Whether ``name`` may name a file of an agent folder: a plain, visible file name (no folder, no
    separator of any platform): the one rule for writing a folder and for reading one."""
    return bool(name) and "/" not in name and "\\" not in name and not name.startswith(".")


def is_hub_snapshot(folder: Path) -> bool:
    """Whether ``folder`` is a snapshot of the Hugging Face cache (``models--ORG--NAME/snapshots/COMMIT``): a
    folder someone else wrote, whatever path names it."""
    return folder.parent.name == "snapshots" and folder.parent.parent.name.startswith("models--")


def is_agent_folder(folder: Path) -> bool:
    """Whether ``folder`` holds an agent folder's ``config.json`` (its format, not yet its contents, checked):
    what :func:`sb3_vpcpm.agents.save_agent` may replace."""
    return declared_format(folder / CONFIG_NAME) == AGENT_FORMAT


def referencing_agents(agents: Path, target: Path) -> list[Path]:
    """The agent folders in ``agents`` (e.g. ``models/agents``) that leave their frozen encoder to the local
    artifact ``target`` (exported with a relative ``--encoder-source``): replacing or removing ``target`` would leave
    them without the encoder they were trained with."""
    found = []
    for folder in sorted(p for p in agents.glob("*/") if (p / CONFIG_NAME).is_file()):
        config = parse_agent_config(agent_file(folder, CONFIG_NAME).read_bytes(), folder / CONFIG_NAME)
        source = str(agent_encoder_reference(config).get("source"))
        if agent_encoder_weights(config) == "referenced" and not source.startswith(HUB_PREFIX) and \
                (folder / source).resolve() == target.resolve():
            found.append(folder)
    return found


def agent_weights_dtype(config: Mapping[str, Any]) -> str:
    """How an agent's ``policy.safetensors`` stores its floating-point weights (one of
    :data:`sb3_vpcpm.serialization.WEIGHTS_DTYPES`; folders written before the key existed are float32)."""
    return config.get("weights_dtype", "float32")


def agent_encoder_weights(config: Mapping[str, Any]) -> str:
    """Whether an agent's ``policy.safetensors`` holds its encoder (``"stored"``) or leaves a frozen one to the
    artifact it references (``"referenced"``, see :data:`ENCODER_WEIGHTS`); folders written before the key existed
    store it."""
    return config.get("encoder_weights", "stored")


def agent_has_critics(config: Mapping[str, Any]) -> bool:
    """Whether an agent's ``policy.safetensors`` holds the critics and target critics (needed to continue
    training) or the actor only, for acting (``critics: false``); folders written before the key existed hold them."""
    return config.get("critics", True)


def agent_encoder_reference(config: Mapping[str, Any]) -> Mapping[str, Any]:
    """The ``{"source", "sha256"}`` of the encoder artifact an agent's policy kwargs reference (empty where they
    reference none)."""
    found: Any = config.get("policy_kwargs")
    for key in ("features_extractor_kwargs", "encoder", "encoder_reference"):
        found = found.get(key) if isinstance(found, Mapping) else None
    return found if isinstance(found, Mapping) else {}


def config_bytes(config: Mapping[str, Any]) -> bytes:
    """``config.json``'s bytes, as every writer of an agent folder writes them."""
    return (json.dumps(config, indent=2, allow_nan=False) + "\n").encode()


def with_encoder_source(value: Any, source: str, *, keep_hub_specs: bool = False) -> Any:
    """``value`` (a config's JSON policy kwargs) with every encoder reference's source set to ``source`` (with
    ``keep_hub_specs``, only the references to local folders, which mean nothing on another machine)."""
    if isinstance(value, list):
        return [with_encoder_source(v, source, keep_hub_specs=keep_hub_specs) for v in value]
    if isinstance(value, dict):
        if set(value) == {"encoder_reference"}:
            if keep_hub_specs and str(value["encoder_reference"]["source"]).startswith(HUB_PREFIX):
                return value
            return {"encoder_reference": {**value["encoder_reference"], "source": source}}
        return {k: with_encoder_source(v, source, keep_hub_specs=keep_hub_specs) for k, v in value.items()}
    return value


def agent_file(folder: Path, name: str) -> Path:
    """``folder / name`` if it is a regular file within the size of :data:`MAX_BYTES` (links are followed only
    when they stay in the folder or, for a hub cache snapshot, in its repo's blobs)."""
    path = folder / name
    try:
        target = resolved(path, strict=True)
        info = os.stat(target)
    except FileNotFoundError:
        raise NotFoundError(f"{path} is missing.") from None
    roots = {folder.resolve()}
    if is_hub_snapshot(folder):
        roots.add((folder.parent.parent / "blobs").resolve())  # a Hugging Face cache snapshot links into its blobs
    if target.parent not in roots:
        raise InvalidRecordError(f"{path} is a link to {target}, outside the agent folder: refused.")
    if not stat.S_ISREG(info.st_mode):
        raise InvalidRecordError(f"{path} is not a regular file: refused.")
    limit = MAX_BYTES.get(name)
    if limit is not None and info.st_size > limit:
        raise InvalidRecordError(
            f"{path} is {info.st_size} bytes, more than the {limit} an agent's {name} may have: refused.")
    return path


def agent_problem(folder: Path, config: dict[str, Any], names: tuple[str, ...] | None = None) -> str | None:
    """None if every file ``config["files"]`` lists (those in ``names`` only, when given) is in ``folder`` with
    its sha256; else what is wrong."""
    for name, digest in sorted(config["files"].items()):
        if names is not None and name not in names:
            continue
        try:
            found = sha256_file(agent_file(folder, name))
        except (OSError, ValueError) as exc:
            return str(exc)
        if found != digest:
            return f"{folder / name} has sha256 {found}, but {CONFIG_NAME} records {digest}: the file is damaged."
    return None
