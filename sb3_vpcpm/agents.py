"""Agent folders: a RAD/DrQ agent saved and loaded without pickle.

SB3's ``model.save`` writes a zip of pickles (``cloudpickle`` for the settings, ``torch.save`` for the
weights): loading one runs whatever code it holds. An agent folder holds the same agent as files that load
without unpickling::

    config.json                 format, algorithm, the effective settings, policy kwargs (JSON), spaces, counters,
                                optimizer records, package version, sha256 of every file
    policy.safetensors          the policy's state dict (actor, critic and target critic, encoder included), its
                                floating-point weights in float32 or, to halve the size, float16 (``weights_dtype``);
                                a shared agent may leave out the critics (``critics: false``: it acts, it does not
                                train) and a frozen pretrained encoder (``encoder_weights: "referenced"``: read from
                                the artifact its encoder reference names, checked against its sha256)
    optimizers.safetensors      Adam moments of the actor, critic and temperature (for continued training)
    replay_buffer.safetensors   the filled part of the replay buffer (checkpoints that resume training)

:func:`save_agent` writes one atomically, :func:`load_agent` rebuilds a ready ``RAD`` / ``DrQ`` from it,
checking the sha256 of every file it reads (the weights, and the optimizer states and the buffer when it
resumes them; a shared folder's curve and GIF are checked by ``download`` and ``push``). The classes a config
may name (extractor, optimizer) come from a fixed list, so a crafted config cannot make the loader import
anything else.
"""

from __future__ import annotations

import dataclasses
import hashlib
import inspect
import itertools
import math
import os
import reprlib
import shutil
import warnings
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from safetensors.numpy import load as load_numpy
from safetensors.numpy import save as save_numpy
from stable_baselines3 import SAC
from stable_baselines3.common.torch_layers import NatureCNN
from stable_baselines3.sac.policies import SACPolicy

from sb3_vpcpm import errors, hub, sb3_compat
from sb3_vpcpm.agent_format import (
    AGENT_FORMAT,
    BUFFER_NAME,
    CONFIG_NAME,
    ENCODER_WEIGHTS,
    MODEL_CARD_NAME,
    OPTIMIZERS_NAME,
    POLICY_NAME,
    SHA256_RE,
    agent_encoder_reference,
    agent_encoder_weights,
    agent_file,
    agent_has_critics,
    agent_weights_dtype,
    config_bytes,
    format_version,
    is_agent_folder,
    is_hub_snapshot,
    is_plain_file_name,
    parse_agent_config,
    with_encoder_source,
)
from sb3_vpcpm.algorithms import ACTING_ONLY_MESSAGE, RAD, DrQ, PixelSAC
from sb3_vpcpm.artifact_format import ARCHITECTURE_BOUNDS
from sb3_vpcpm.artifacts import HUB_PREFIX, expected_state, weights_header
from sb3_vpcpm.artifacts import encoder_weights as artifact_weights
from sb3_vpcpm.buffers import FeatureCacheReplayBuffer, PixelReplayBuffer
from sb3_vpcpm.envs import check_env_spec
from sb3_vpcpm.fileio import fsync_tree, fsync_write, set_aside, staging_dir, swap_in
from sb3_vpcpm.hub import referenced_artifact
from sb3_vpcpm.policies import RADSACPolicy
from sb3_vpcpm.precision import resolve_device
from sb3_vpcpm.serialization import (
    SAFETENSORS_CODES,
    RecordView,
    box_from_json,
    box_to_json,
    load_optimizer_state,
    optimizer_state,
    sha256_file,
    tensors_from_file,
    tensors_to_bytes,
    weights_torch_dtype,
)
from sb3_vpcpm.settings import DEFAULT_OUTPUT_ACTIVATION, OUTPUT_ACTIVATIONS, AgentSettings
from sb3_vpcpm.torch_layers import EncoderReference, VPCPMExtractor, freeze_mode
from sb3_vpcpm.version import __version__

ALGO_CLASSES: dict[str, type[PixelSAC]] = {"rad": RAD, "drq": DrQ}
#: The only classes a config may name.
_CLASSES: dict[str, type] = {"VPCPMExtractor": VPCPMExtractor, "NatureCNN": NatureCNN, "Adam": th.optim.Adam,
                             "AdamW": th.optim.AdamW}
#: Algorithm attributes that are not settings, saved so that the agent continues exactly as it was.
_EXTRAS = ("encoder_precision", "head_precision", "cache_features", "target_entropy", "train_freq",
           "gradient_steps", "seed")


def _json_value(value: Any, where: str) -> Any:
    if isinstance(value, (str, bool, int, float)) or value is None:
        return value
    if isinstance(value, (list, tuple)):
        return [_json_value(v, where) for v in value]
    if isinstance(value, dict):
        return {str(k): _json_value(v, f"{where}.{k}") for k, v in value.items()}
    if isinstance(value, EncoderReference):
        return {"encoder_reference": {"source": value.source, "sha256": value.sha256}}
    if isinstance(value, type) and value.__name__ in _CLASSES and _CLASSES[value.__name__] is value:
        return {"class": value.__name__}
    raise TypeError(f"{where} = {value!r} cannot be saved in an agent folder (JSON values, an EncoderReference or "
                    f"one of the classes {sorted(_CLASSES)} only).")


def _named_class(name: Any, kinds: tuple[type, ...] = (object,)) -> type:
    """The class a config names, one of :data:`_CLASSES` (of ``kinds``), or the one-line refusal."""
    found = _CLASSES.get(name) if isinstance(name, str) else None
    if found is None or not issubclass(found, kinds):
        allowed = sorted(key for key, cls in _CLASSES.items() if issubclass(cls, kinds))
        raise errors.InvalidRecordError(
            f"An agent config names the class {_short(name)} there; only {allowed} are loaded: export "
            "the agent again with sb3_vpcpm.")
    return found


def _from_json(value: Any) -> Any:
    if isinstance(value, list):
        return [_from_json(v) for v in value]
    if isinstance(value, dict):
        if set(value) == {"encoder_reference"}:
            ref = value["encoder_reference"]
            return EncoderReference(str(ref["source"]), str(ref["sha256"]), from_saved_model=True)
        if set(value) == {"class"}:
            return _named_class(value["class"])
        return {k: _from_json(v) for k, v in value.items()}
    return value


def _extra(model: PixelSAC, name: str) -> Any:
    value = getattr(model, name)
    if name == "train_freq" and hasattr(value, "unit"):  # SB3's TrainFreq(frequency, unit)
        return [int(value.frequency), value.unit.value]
    return value


def _tensors(model: PixelSAC) -> tuple[dict[str, th.Tensor], dict[str, Any]]:
    tensors, records = {}, {}
    for name, optimizer in (("actor", model.actor.optimizer), ("critic", model.critic.optimizer),
                            ("ent_coef", model.ent_coef_optimizer)):
        if optimizer is not None:
            optimizer_tensors, records[name] = optimizer_state(optimizer, name)
            tensors.update(optimizer_tensors)
    return tensors, records


def _algo_name(model: PixelSAC) -> str:
    for name, cls in ALGO_CLASSES.items():
        if isinstance(model, cls):
            return name
    raise TypeError(f"save_agent saves RAD and DrQ agents, got {type(model).__name__}: build the model with "
                    "sb3_vpcpm.RAD or sb3_vpcpm.DrQ, or save it with SB3's model.save.")


def agent_config(model: PixelSAC) -> dict[str, Any]:
    """The ``config.json`` record of ``model`` (files and optimizer records aside): raises ``TypeError`` where
    the model holds something an agent folder cannot save, so a run can check it before training."""
    log_ent_coef = None if model.log_ent_coef is None else float(model.log_ent_coef.detach().cpu().item())
    return {
        "format": AGENT_FORMAT,
        "format_version": format_version(True, "stored"),  # save_agent sets the folder's own
        "package_version": __version__,
        "algo": _algo_name(model),
        "settings": model.settings.to_dict(),
        "extras": {name: _json_value(_extra(model, name), name) for name in _EXTRAS},
        "policy_kwargs": _json_value(_policy_kwargs_record(model), "policy_kwargs"),
        "observation_space": box_to_json(model.observation_space),
        "action_space": box_to_json(model.action_space),
        "counters": sb3_compat.counters(model),
        # the learned temperature is part of the agent, saved with or without the optimizers
        "log_ent_coef": log_ent_coef,
    }


def _policy_kwargs_record(model: PixelSAC) -> dict[str, Any]:
    """The policy kwargs as an agent folder records them: ``freeze`` by name (``"convs"``/``"all"``/false), so that
    a ``true`` can only come from a writer older than 0.3, where it meant the whole encoder
    (:func:`upgrade_policy_kwargs`); an encoder given by its spec (a folder, a hub spec) as the reference to the
    weights it was read from (source and sha256), so that loading the folder never fetches an encoder by name."""
    policy_kwargs = model.policy_kwargs
    extractor = policy_kwargs.get("features_extractor_kwargs")
    if not isinstance(extractor, dict):
        return policy_kwargs
    extractor = dict(extractor)
    if "freeze" in extractor:
        extractor["freeze"] = freeze_mode(extractor["freeze"])
    reference = getattr(model.critic.features_extractor, "encoder_reference", None)
    if extractor.get("encoder") is not None and not isinstance(extractor["encoder"], EncoderReference) and \
            isinstance(reference, EncoderReference):
        extractor["encoder"] = reference
    return {**policy_kwargs, "features_extractor_kwargs": extractor}


def upgrade_policy_kwargs(policy_kwargs: dict[str, Any]) -> dict[str, Any]:
    """The policy kwargs of an agent folder, read as they were meant, so that it loads and acts exactly as it was
    trained. A folder written before sb3_vpcpm 0.3 records no ``actor_projection``: its actor reads the critic's whole
    encoder output, and its ``freeze: true`` fixed the whole encoder (now ``"all"``). One written before the
    encoder's output activation was a setting records no ``output_activation``: its projections ended with tanh."""
    upgraded = dict(policy_kwargs)
    if "actor_projection" not in policy_kwargs:
        upgraded["actor_projection"] = False
        extractor = policy_kwargs.get("features_extractor_kwargs")
        if isinstance(extractor, dict) and extractor.get("freeze") is True:
            upgraded["features_extractor_kwargs"] = {**extractor, "freeze": "all"}
    upgraded.setdefault("output_activation", DEFAULT_OUTPUT_ACTIVATION)
    return upgraded


#: Keys of ``config.json`` that :func:`save_agent` writes itself (``metadata`` may not set them).
_OWN_KEYS = ("format", "format_version", "weights_dtype", "files", "optimizers", "critics", "encoder_weights")


def is_stored(key: str, critics: bool = True, encoder_weights: str = "stored", legacy: bool = False) -> bool:
    """Whether an agent folder's ``policy.safetensors`` holds the policy state dict's ``key``: the one rule that
    saving, rounding and loading follow. Without critics the folder keeps the actor and the critic's conv layers
    (the actor reads them); a referenced encoder leaves out every extractor's frozen conv layers, which are the
    artifact's (the projections train, so they are stored). ``legacy``: the actor has no projection of its own and
    reads the critic's whole encoder (agents of sb3_vpcpm < 0.3, and ``freeze="all"``): without critics the folder
    keeps the critic's whole extractor, and a referenced encoder, frozen whole, leaves out the whole encoder."""
    frozen_part = ".features_extractor.encoder." if legacy else ".features_extractor.encoder.convs."
    if encoder_weights == "referenced" and frozen_part in key:
        return False
    kept = "critic.features_extractor." if legacy else "critic.features_extractor.encoder.convs."
    if not critics and (key.startswith("critic_target.") or (key.startswith("critic.") and not key.startswith(kept))):
        return False
    return True


def _check_contents(critics: bool, encoder_weights: str) -> None:
    if encoder_weights not in ENCODER_WEIGHTS:
        raise errors.InvalidArgumentError(
            f"encoder_weights must be one of {list(ENCODER_WEIGHTS)}, got {encoder_weights!r}.")
    if not isinstance(critics, bool):
        raise TypeError(f"critics must be True or False, got {critics!r}.")


def referenced_encoder(model: PixelSAC) -> EncoderReference:
    """The encoder artifact an agent folder of ``model`` may reference instead of storing its encoder: the
    critic's and target critic's extractors must have frozen convs, be built from one artifact, and hold its conv
    weights unchanged (an extractor frozen whole, its whole encoder: the sha256 of its ``encoder.safetensors``
    bytes is the artifact's); raises ``ValueError`` otherwise."""
    found = None
    for extractor in (model.policy.critic.features_extractor, model.policy.critic_target.features_extractor):
        reference = getattr(extractor, "encoder_reference", None)
        if not isinstance(extractor, VPCPMExtractor) or not extractor.freeze or \
                not isinstance(reference, EncoderReference):
            raise errors.InvalidArgumentError(
                "A referenced encoder (encoder_source=..., `export --encoder-source`) leaves out frozen "
                "pretrained conv layers, but this agent's encoder is trained or not built from an "
                "artifact: store it in the agent (drop --encoder-source; encoder_weights='stored').")
        if found is not None and reference != found:
            raise errors.InvalidArgumentError(
                f"The agent's critic and target critic reference two artifacts ({found.source}, "
                f"{reference.source}): save it with encoder_weights='stored'.")
        if extractor.freeze == "all" or not model.policy.has_actor_projection:
            # the artifact's bytes in float32 or, for a float16 artifact (loaded as float32, so exactly), float16
            digests = [hashlib.sha256(artifact_weights(extractor.encoder, dtype)).hexdigest()
                       for dtype in (th.float32, th.float16)]
            same = reference.sha256 in digests
        else:
            artifact = _artifact_state(reference)
            same = artifact is not None and all(
                th.equal(tensor.detach().cpu(), artifact[f"convs.{name}"].to(tensor.dtype))
                for name, tensor in extractor.encoder.convs.state_dict().items())
        if not same:
            raise errors.IncompatibleError(
                f"The agent's frozen conv layers are not those of the artifact {reference.source} it "
                f"references (weights sha256 {reference.sha256}): save it with encoder_weights='stored'.")
        found = reference
    assert found is not None
    return found


def _artifact_state(reference: EncoderReference) -> dict[str, th.Tensor] | None:
    """The encoder state dict of the artifact a reference names, read where this machine has it (verified)."""
    from sb3_vpcpm.torch_layers import _restored_weights

    return _restored_weights(reference)[0]


def _cast_state(state: dict[str, th.Tensor], dtype: th.dtype) -> dict[str, th.Tensor]:
    if dtype == th.float32:  # nothing to round; finiteness is the checkpoints' own check (check_finite_weights)
        return state
    cast = {k: v.detach().to(dtype) if v.is_floating_point() else v for k, v in state.items()}
    overflow = next((k for k, v in cast.items() if v.is_floating_point() and not bool(th.isfinite(v).all())), None)
    if overflow is not None:
        raise errors.InvalidArgumentError(
            f"{overflow} is not finite in {str(dtype).removeprefix('torch.')}: save the agent with "
            "weights_dtype='float32'.")
    return cast


def round_weights(model: PixelSAC, weights_dtype: str, *, critics: bool = True,
                  encoder_weights: str = "stored") -> PixelSAC:
    """Round the policy's floating-point weights to ``weights_dtype`` in place (they stay float32 tensors): the
    model then acts as the agent folder :func:`save_agent` writes with that ``weights_dtype`` (and the same
    ``critics`` and ``encoder_weights``) loads, so its evaluation is the shipped weights'
    (:func:`sb3_vpcpm.training.export_run` measures both). Only what the folder stores is rounded: a referenced
    encoder loads from its artifact as it is. For acting: a model whose replay buffer already caches features of
    the unrounded encoder is refused."""
    _check_contents(critics, encoder_weights)
    dtype = weights_torch_dtype(weights_dtype)
    if dtype == th.float32:
        return model
    buffer = getattr(model, "replay_buffer", None)
    if isinstance(buffer, FeatureCacheReplayBuffer) and buffer.size() > 0:
        raise errors.InvalidArgumentError(
            f"The replay buffer caches {buffer.size()} transitions' features of the encoder as it is: "
            "round the weights of an agent loaded for acting (load_agent without an env) instead.")
    legacy = not model.policy.has_actor_projection
    stored = {k: v for k, v in model.policy.state_dict().items() if is_stored(k, critics, encoder_weights, legacy)}
    model.policy.load_state_dict(_cast_state(stored, dtype), strict=False)
    return model


def save_agent(model: PixelSAC, path: str | os.PathLike[str], *, optimizers: bool = True,
               replay_buffer: bool = False, metadata: dict[str, Any] | None = None,
               files: dict[str, bytes] | None = None, card: Callable[[dict[str, Any]], str] | None = None,
               weights_dtype: str = "float32", critics: bool = True, encoder_weights: str = "stored",
               encoder_source: str | None = None) -> Path:
    """Write ``model`` as an agent folder (see the module docstring): built next to ``path``, fsynced, swapped
    in, so a crash leaves the previous folder intact.

    :param model: a ``RAD`` or ``DrQ``
    :param path: the folder (replaced if it holds an agent)
    :param optimizers: also save the optimizers' states (to continue training exactly)
    :param replay_buffer: also save the filled part of the replay buffer (checkpoints)
    :param metadata: JSON-serialisable extra keys of ``config.json`` (e.g. evaluation results)
    :param files: more files to write in the folder (name -> bytes; e.g. a learning curve), listed with their
        sha256 like the weights
    :param card: renders the folder's ``README.md`` from its final ``config.json``
    :param weights_dtype: how ``policy.safetensors`` stores the floating-point weights: ``"float32"``, or
        ``"float16"`` for half the size (loaded as float32; round the model first with :func:`round_weights` to
        measure what that changes)
    :param critics: also save the critics and target critics; False writes an agent for acting only (smaller; it
        cannot continue training)
    :param encoder_weights: ``"stored"``, or ``"referenced"`` to leave out a frozen pretrained encoder: the folder
        then loads it from the artifact its encoder reference names, checked against the sha256 the agent was
        trained with (see :func:`referenced_encoder`)
    :param encoder_source: with ``encoder_weights="referenced"``, what the folder names as its encoder: a pinned
        ``"hub:ORG/NAME@COMMIT"`` or the artifact's folder relative to ``path`` (``"../../cartpole-swingup"`` in
        ``models/agents/``); checked to hold the agent's encoder. Default: the model's own reference, which must
        then be one of these (a local folder the model was built from is an absolute path: name it relative)
    :return: the folder
    """
    _check_contents(critics, encoder_weights)
    if encoder_source is not None and encoder_weights != "referenced":
        raise errors.InvalidArgumentError("encoder_source names the artifact of a referenced encoder: pass "
                         "encoder_weights='referenced' with it, or leave it out to store the encoder.")
    dtype = weights_torch_dtype(weights_dtype)
    if dtype != th.float32 and (optimizers or replay_buffer):
        raise errors.InvalidArgumentError(
            f"weights_dtype={weights_dtype!r} is for shared agents (sb3-vpcpm export); a folder that "
            "resumes training keeps float32: pass optimizers=False and replay_buffer=False.")
    if not critics and (optimizers or replay_buffer):
        raise errors.InvalidArgumentError(
            "critics=False writes an agent for acting only, which cannot resume training: pass "
            "optimizers=False and replay_buffer=False.")
    if getattr(model, "acting_only", False) and (critics or optimizers or replay_buffer):
        raise errors.InvalidArgumentError(
            "This agent was loaded from a folder without critics: its critics are not the trained ones, "
            "so it is saved for acting only: pass critics=False, optimizers=False and "
            "replay_buffer=False.")
    owned = sorted(set(metadata or {}) & set(_OWN_KEYS))
    if owned:
        raise errors.InvalidArgumentError(f"metadata may not set {owned}: save_agent writes them itself.")
    path = Path(path)
    check_replaceable(path)
    config = {**agent_config(model), **(metadata or {}), "weights_dtype": weights_dtype, "critics": critics,
              "encoder_weights": encoder_weights, "format_version": format_version(critics, encoder_weights)}
    if encoder_weights == "referenced":
        reference = referenced_encoder(model)
        if encoder_source is not None:
            config["policy_kwargs"] = with_encoder_source(config["policy_kwargs"], encoder_source)
        source = str(agent_encoder_reference(config).get("source"))
        referenced_artifact(path, source, reference.sha256, shared=False, given=True,
                            fix=None if encoder_source else "pass encoder_source=, the encoder artifact's folder "
                            "relative to the agent folder (e.g. '../../cartpole-swingup') or a pinned hub spec.")
    reserved = {CONFIG_NAME, MODEL_CARD_NAME, POLICY_NAME, OPTIMIZERS_NAME, BUFFER_NAME} & set(files or {})
    if reserved or not all(is_plain_file_name(name) for name in files or {}):
        raise errors.InvalidArgumentError(
            f"files may not name {sorted(reserved) or 'paths or hidden files'}: save_agent writes "
            "those itself; pass plain file names.")
    legacy = not model.policy.has_actor_projection
    state = {k: v for k, v in model.policy.state_dict().items() if is_stored(k, critics, encoder_weights, legacy)}
    contents = {POLICY_NAME: tensors_to_bytes(_cast_state(state, dtype), "sb3_vpcpm.agent.policy"), **(files or {})}
    if optimizers:
        tensors, config["optimizers"] = _tensors(model)
        contents[OPTIMIZERS_NAME] = tensors_to_bytes(tensors, "sb3_vpcpm.agent.optimizers")
    staging = staging_dir(path)
    try:
        for name, data in contents.items():
            fsync_write(staging / name, data)
        if replay_buffer:
            arrays = model.replay_buffer.state_arrays()
            fsync_write(staging / BUFFER_NAME, save_numpy(arrays, metadata={"format": "sb3_vpcpm.agent.buffer"}))
        config["files"] = {p.name: sha256_file(p) for p in sorted(staging.iterdir())}
        fsync_write(staging / CONFIG_NAME, config_bytes(config))
        if card is not None:
            fsync_write(staging / MODEL_CARD_NAME, card(config).encode())
        fsync_tree(staging)
        swap_in(staging, path)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return path


@dataclasses.dataclass(frozen=True)
class Counters:
    """Where an agent's training stood: agent steps, gradient updates and finished episodes."""

    num_timesteps: int
    n_updates: int
    episode_num: int


@dataclasses.dataclass(frozen=True, eq=False)
class AgentConfig(RecordView):
    """An agent folder's ``config.json``, checked once where it is read (:func:`read_agent_config`): typed where
    loading reads it, and a read-only mapping of the file's JSON (``config["evaluation"]``) for what it only shows
    (cards, evaluation records). :func:`save_agent` writes the file; :func:`agent_config` is a model's record.

    :param algo: ``"rad"`` or ``"drq"`` (:data:`ALGO_CLASSES`)
    :param settings: the agent's settings (the paper's Table 1 and the overrides)
    :param extras: the algorithm keywords that are not settings, as JSON (:data:`_EXTRAS`)
    :param policy_kwargs: the policy's keywords, as JSON (classes and encoder references as saved)
    :param observation_space: the observations it takes
    :param action_space: the actions it gives
    :param counters: where training stood
    :param log_ent_coef: the learned temperature (None for a fixed ``ent_coef``)
    :param files: each file of the folder but ``config.json`` and the card, with its sha256
    :param critics: whether the critics are stored (False: an agent for acting only)
    :param encoder_weights: ``"stored"`` or ``"referenced"`` (the frozen encoder read from its artifact)
    :param weights_dtype: how ``policy.safetensors`` stores its floating-point weights
    :param format_version: the folder's version (:func:`~sb3_vpcpm.agent_format.format_version`)
    :param pixel_spec: the pixels of its env (:class:`~sb3_vpcpm.envs.PixelSpec` as a dict), where recorded
    :param pending_gradient_steps: a training checkpoint's gradient steps still to make after its rollout
    :param record: the file's JSON as read
    """

    algo: str
    settings: AgentSettings
    extras: Mapping[str, Any]
    policy_kwargs: Mapping[str, Any]
    observation_space: spaces.Box
    action_space: spaces.Box
    counters: Counters
    log_ent_coef: float | None
    files: Mapping[str, str]
    critics: bool
    encoder_weights: str
    weights_dtype: str
    format_version: int
    pixel_spec: Mapping[str, Any] | None
    pending_gradient_steps: int
    record: Mapping[str, Any]

    @property
    def optimizer_records(self) -> Mapping[str, Any] | None:
        """The optimizers' records (hyperparameters, parameter groups), where the folder stores their states."""
        optimizers = self.record.get("optimizers")
        return optimizers if isinstance(optimizers, dict) else None

    def json_record(self) -> Mapping[str, Any]:
        return self.record


def read_agent_config(path: str | os.PathLike[str]) -> AgentConfig:
    """The :class:`AgentConfig` of an agent folder, every key checked before anything is built (no weights read):
    its envelope (:func:`~sb3_vpcpm.agent_format.parse_agent_config`), then what loading it needs
    (:func:`_check_record`).

    :raises ~sb3_vpcpm.errors.NotFoundError: no ``config.json`` there (naming a folder an interrupted save set aside)
    :raises ~sb3_vpcpm.errors.InvalidRecordError: a key of the wrong type or out of bounds, naming it
    """
    config_path = Path(path) / CONFIG_NAME
    if not config_path.is_file():
        aside = sorted((p for p in set_aside(path) if (p / CONFIG_NAME).is_file()),
                       key=lambda p: (p / CONFIG_NAME).stat().st_mtime)  # the newest, where several were left
        if not Path(path).exists() and aside:  # a crash between swap_in's two renames
            raise errors.NotFoundError(f"{path} is missing: a save into it was interrupted and left the previous "
                                       f"agent at {aside[-1]}: rename that folder back to {path}.")
        raise errors.NotFoundError(
            f"{config_path} is missing: {path} is not an agent folder (save_agent writes one).")
    config = parse_agent_config(agent_file(Path(path), CONFIG_NAME).read_bytes(), config_path)
    if config.get("algo") not in ALGO_CLASSES:
        raise errors.InvalidRecordError(
            f"{config_path}: algo must be one of {sorted(ALGO_CLASSES)}, got {_short(config.get('algo'))}.")
    unknown = sorted(set(config.get("extras") or {}) - set(_EXTRAS))
    if not isinstance(config.get("extras"), dict) or unknown:
        raise errors.InvalidRecordError(f"{config_path}: extras may have {list(_EXTRAS)} only, got "
                                        f"{_short(unknown or config.get('extras'))}.")
    _check_record(config, config_path, shared=is_hub_snapshot(Path(path).absolute()))
    pending = config.get("pending_gradient_steps") or 0
    if not _is_count(pending):
        raise errors.InvalidRecordError(
            f"{config_path}: pending_gradient_steps must be a count, got {_short(pending)}.")
    pixel_spec = config.get("pixel_spec")
    return AgentConfig(
        algo=config["algo"], settings=AgentSettings.from_dict(config["settings"], f"{config_path}: settings"),
        extras=config["extras"], policy_kwargs=config["policy_kwargs"],
        observation_space=box_from_json(config["observation_space"], "observation_space"),
        action_space=box_from_json(config["action_space"], "action_space"),
        counters=Counters(**{name: int(config["counters"][name]) for name in _COUNTERS}),
        log_ent_coef=None if config.get("log_ent_coef") is None else float(config["log_ent_coef"]),
        files=config["files"], critics=agent_has_critics(config), encoder_weights=agent_encoder_weights(config),
        weights_dtype=agent_weights_dtype(config), format_version=config["format_version"],
        pixel_spec=pixel_spec if isinstance(pixel_spec, dict) else None, pending_gradient_steps=int(pending),
        record=config)


#: The counters an agent folder records, each a count.
_COUNTERS = ("num_timesteps", "n_updates", "episode_num")
#: Largest count a folder may record (a float64 holds every integer up to it exactly).
_MAX_COUNT = 2**53
#: Policy kwargs a config may name: those the agents' policy takes (RADSACPolicy's own and SB3's SACPolicy's it
#: passes on), but the spaces and schedule (the loader's) and ``activation_fn`` (a class outside :data:`_CLASSES`).
_POLICY_KWARGS = tuple(sorted(
    {name for cls in (RADSACPolicy, SACPolicy) for name in inspect.signature(cls.__init__).parameters}
    - {"self", "observation_space", "action_space", "lr_schedule", "activation_fn", "args", "kwargs"}))
#: Policy kwargs that are true or false, and those that are numbers.
_BOOL_KWARGS = ("share_features_extractor", "actor_projection", "use_sde", "use_expln", "normalize_images")
_NUMBER_KWARGS = ("encoder_tau", "log_std_init", "clip_mean")
#: Integer architecture kwargs of an extractor, with their bounds (:data:`ARCHITECTURE_BOUNDS`' where it has one).
_EXTRACTOR_INTS = ("features_dim", "n_filters", "n_layers", "image_size")
_MAX_IMAGE_SIZE = ARCHITECTURE_BOUNDS["observation_shape"][1][1]


#: Largest action vector an agent folder may describe (dm_control's largest, the dog's, has 38).
MAX_ACTION_DIM = 256


def observation_shape_problem(shape: Any) -> str | None:
    """What is wrong with an agent's observation shape (channels, height, width within
    :data:`ARCHITECTURE_BOUNDS`), None if nothing."""
    (low_c, high_c), (low_s, high_s) = ARCHITECTURE_BOUNDS["observation_shape"]
    if isinstance(shape, list) and len(shape) == 3 and all(isinstance(n, int) and not isinstance(n, bool)
                                                           for n in shape) and \
            low_c <= shape[0] <= high_c and low_s <= shape[1] <= high_s and low_s <= shape[2] <= high_s:
        return None
    return f"shape {_short(shape)} is outside [{low_c}, {high_c}] x [{low_s}, {high_s}]^2"


def action_shape_problem(shape: Any) -> str | None:
    """What is wrong with an agent's action shape (one axis of at most :data:`MAX_ACTION_DIM`), None if nothing."""
    if isinstance(shape, list) and len(shape) == 1 and isinstance(shape[0], int) and \
            not isinstance(shape[0], bool) and 1 <= shape[0] <= MAX_ACTION_DIM:
        return None
    return f"shape {_short(shape)} is not one axis of 1 to {MAX_ACTION_DIM} actions"


def _is_count(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and 0 <= value <= _MAX_COUNT


def _is_finite_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _reference_source_problem(source: str, shared: bool) -> str | None:
    """What is wrong with where the encoder reference of a folder that stores its encoder points (the weights come
    from the folder; the reference is read only where this machine holds that artifact already): a hub spec is
    pinned to a commit, and a folder from the hub names no local path outside it (absolute, or climbing out with
    ``..``). None if nothing. A folder that leaves its encoder out follows
    :func:`sb3_vpcpm.hub.check_encoder_source`."""
    if source.startswith(HUB_PREFIX):
        try:
            pinned = hub.is_pinned(hub.parse_hub_spec(source)[1])
        except ValueError:
            pinned = False
        return None if pinned else "is not a hub spec pinned to a commit (hub:ORG/NAME@COMMIT)"
    if shared and (not is_plain_file_name(source) or source.startswith("~")):
        # a plain name (what export writes) is read only where it holds that very artifact (its sha256)
        return "is a local path, which a folder from the hub never reads"
    return None


def _check_record(config: dict[str, Any], source: Path, shared: bool) -> None:
    """What a folder someone else wrote must hold besides its envelope (:func:`parse_agent_config`), checked
    before anything is built: settings, counters, the temperature, the spaces' shapes and the policy kwargs, each
    refused in one line naming it.

    :param shared: whether the folder is someone else's (from the hub): its encoder is a reference (source and
        sha256) only; a folder of this machine may also name a local artifact folder (sb3_vpcpm < 0.3 saved the
        encoder spec a model was built with), never a hub spec, which would fetch whatever it names now
    """
    AgentSettings.from_dict(config.get("settings"), f"{source}: settings")
    counters = config.get("counters")
    if not isinstance(counters, dict) or set(counters) != set(_COUNTERS) or \
            not all(_is_count(value) for value in counters.values()):
        raise errors.InvalidRecordError(
            f"{source}: counters must be exactly {list(_COUNTERS)}, each an integer in [0, 2^53], got "
            f"{_short(counters)}: save the agent again with save_agent.")
    if config.get("log_ent_coef") is not None and not _is_finite_number(config["log_ent_coef"]):
        raise errors.IntegrityError(
            f"{source}: log_ent_coef must be a finite number, got {config['log_ent_coef']!r} (a "
            "diverged run?): load an earlier checkpoint of the run.")
    for name, check in (("observation_space", observation_shape_problem), ("action_space", action_shape_problem)):
        record = config.get(name)
        problem = check(record.get("shape") if isinstance(record, dict) else None)
        if problem:
            raise errors.InvalidRecordError(f"{source}: {name} {problem}: refused before building anything.")
    policy = config.get("policy_kwargs")
    if not isinstance(policy, dict) or set(policy) - set(_POLICY_KWARGS):
        unknown = sorted(set(policy) - set(_POLICY_KWARGS)) if isinstance(policy, dict) else policy
        raise errors.InvalidRecordError(
            f"{source}: policy_kwargs may have {list(_POLICY_KWARGS)}, got {_short(unknown)}.")
    n_critics = policy.get("n_critics", 2)
    if not isinstance(n_critics, int) or isinstance(n_critics, bool) or not 1 <= n_critics <= 16:
        raise errors.InvalidRecordError(f"{source}: n_critics must be an integer in [1, 16], got {n_critics!r}.")
    for name in _BOOL_KWARGS:
        if name in policy and not isinstance(policy[name], bool):
            raise errors.InvalidRecordError(
                f"{source}: policy_kwargs.{name} must be true or false, got {_short(policy[name])}.")
    for name in _NUMBER_KWARGS:
        if name in policy and not _is_finite_number(policy[name]):
            raise errors.InvalidRecordError(
                f"{source}: policy_kwargs.{name} must be a finite number, got {_short(policy[name])}.")
    extractor_record = policy.get("features_extractor_kwargs")
    for where, record in (("policy_kwargs", policy), ("features_extractor_kwargs", extractor_record)):
        if isinstance(record, dict) and "output_activation" in record and \
                record["output_activation"] not in OUTPUT_ACTIVATIONS:
            raise errors.InvalidRecordError(f"{source}: {where}.output_activation must be one of "
                                            f"{list(OUTPUT_ACTIVATIONS)}, got {_short(record['output_activation'])}.")
    recorded = (config.get("settings") or {}).get("output_activation") if isinstance(config.get("settings"), dict) \
        else None
    if recorded is not None and policy.get("output_activation", recorded) != recorded:
        raise errors.InvalidRecordError(
            f"{source}: settings.output_activation {_short(recorded)} is not policy_kwargs.output_activation "
            f"{_short(policy['output_activation'])}: the record contradicts itself; download or export it again.")
    optimizer = policy.get("optimizer_class", {"class": "Adam"})
    optimizer_class = _named_class(optimizer.get("class") if isinstance(optimizer, dict) else optimizer,
                                   (th.optim.Optimizer,))
    optimizer_kwargs = policy.get("optimizer_kwargs") or {}
    allowed = set(inspect.signature(optimizer_class.__init__).parameters) - {"self", "params", "lr"}

    def plain(value: Any) -> bool:
        return value is None or isinstance(value, bool) or _is_finite_number(value) or (
            isinstance(value, list) and all(_is_finite_number(v) for v in value))

    if not isinstance(optimizer_kwargs, dict) or set(optimizer_kwargs) - allowed or \
            not all(plain(value) for value in optimizer_kwargs.values()):
        raise errors.InvalidRecordError(f"{source}: optimizer_kwargs must map {optimizer_class.__name__}'s keywords "
                         f"{sorted(allowed)} to numbers or true/false, got {_short(optimizer_kwargs)}.")
    extractor = policy.get("features_extractor_kwargs") or {}
    extractor_class = (policy.get("features_extractor_class") or {}).get("class", "VPCPMExtractor") \
        if isinstance(policy.get("features_extractor_class", {}), dict) else None
    if isinstance(extractor_class, str):
        _named_class(extractor_class, (th.nn.Module,))
    if not isinstance(extractor, dict) or extractor_class not in ("VPCPMExtractor", "NatureCNN"):
        raise errors.InvalidRecordError(f"{source}: features_extractor_class must be VPCPMExtractor or NatureCNN and "
                         f"features_extractor_kwargs a mapping, got {_short(policy.get('features_extractor_class'))}"
                         f" and {_short(extractor)}.")
    takes = set(inspect.signature(_CLASSES[extractor_class].__init__).parameters) - {"self", "observation_space"}
    if set(extractor) - takes:
        raise errors.InvalidRecordError(
            f"{source}: features_extractor_kwargs has {sorted(set(extractor) - takes)}, which "
            f"{extractor_class} does not take; it takes {sorted(takes)}.")
    for name in _EXTRACTOR_INTS:
        value = extractor.get(name)
        low, high = ARCHITECTURE_BOUNDS.get(name, (1, _MAX_IMAGE_SIZE))
        if value is not None and (not isinstance(value, int) or isinstance(value, bool) or not low <= value <= high):
            raise errors.InvalidRecordError(
                f"{source}: features_extractor_kwargs.{name} must be an integer in [{low}, {high}], got "
                f"{value!r}.")
    encoder = extractor.get("encoder")
    reference = encoder.get("encoder_reference") if isinstance(encoder, dict) and set(encoder) == {
        "encoder_reference"} else None
    # a spec string (sb3_vpcpm < 0.3 saved the spec a model was built with): a folder of this machine, or a hub
    # spec pinned to a commit (immutable); never an unpinned one, which fetches whatever it names now
    local = isinstance(encoder, str) and not shared and (
        not encoder.startswith(HUB_PREFIX) or _reference_source_problem(encoder, shared) is None)
    referenced = isinstance(reference, dict) and set(reference) == {"source", "sha256"} and \
        isinstance(reference["source"], str) and isinstance(reference["sha256"], str) and \
        SHA256_RE.fullmatch(reference["sha256"]) is not None
    if referenced and agent_encoder_weights(config) == "stored":  # a referenced one: hub.check_encoder_source
        problem = _reference_source_problem(reference["source"], shared)
        if problem:
            raise errors.InvalidRecordError(
                f"{source}: the encoder reference's source {_short(reference['source'])} {problem}: "
                "download or export the agent again.")
    if encoder is not None and not local and not referenced:
        raise errors.InvalidRecordError(
            f"{source}: features_extractor_kwargs.encoder must be null or an encoder reference "
            '({"encoder_reference": {"source": ..., "sha256": ...}}, what save_agent writes), got '
            f"{_short(encoder)}: an agent folder never names an encoder to fetch.")


def _short(value: Any, limit: int = 120) -> str:
    """``repr(value)``, cut to ``limit`` characters (for messages about what someone else wrote)."""
    short = reprlib.Repr()  # keywords only from Python 3.12
    short.maxstring = short.maxother = limit
    return short.repr(value)[:limit]


def _parameter_floor(config: dict[str, Any], observation_space: Any, action_space: Any, source: Path,
                     critics: bool = True, encoder_weights: str = "stored") -> int:
    """A lower bound of the parameters the config describes, computed without building anything (the encoder on
    the meta device, the heads' weight matrices by arithmetic); bounds are refused in one line."""
    policy = config["policy_kwargs"]
    shape = tuple(observation_space.shape)
    problem = observation_shape_problem(list(shape))
    if problem:
        raise errors.InvalidRecordError(f"{source}: observation_space {problem}: refused.")
    arch = policy.get("net_arch", [256, 256])
    n_critics = policy.get("n_critics", 2)  # checked with the other kwargs (_check_record)
    if not (isinstance(arch, list) and len(arch) <= 16 and all(isinstance(w, int) and not isinstance(w, bool) and
                                                               1 <= w <= 8192 for w in arch)):
        raise errors.InvalidRecordError(
            f"{source}: net_arch must be at most 16 widths in [1, 8192], got {_short(arch)}.")
    extractor = policy.get("features_extractor_kwargs") or {}

    def given(name: str) -> int:  # what the config leaves to the encoder artifact counts as the smallest allowed
        value = extractor.get(name)
        return value if isinstance(value, int) and not isinstance(value, bool) else ARCHITECTURE_BOUNDS[name][0]

    features = given("features_dim")
    encoder = 0
    if (policy.get("features_extractor_class") or {}).get("class", "VPCPMExtractor") == "VPCPMExtractor":
        size = extractor.get("image_size") if isinstance(extractor.get("image_size"), int) else shape[1]
        architecture = {"observation_shape": (shape[0], size, size), "features_dim": features,
                        "n_filters": given("n_filters"), "n_layers": given("n_layers")}
        complete = all(isinstance(extractor.get(k), int) for k in ("features_dim", "n_filters", "n_layers"))
        try:
            encoder = sum(math.prod(s) for s in expected_state(architecture, str(source)).values())
        except ValueError:
            if complete:
                raise
            # the rest comes from the encoder artifact (itself bounded) or the defaults: no floor to add
            encoder = 0
    widths = [features, *arch]
    mlp = sum(a * b for a, b in itertools.pairwise(widths))
    # critic and target encoders (the critic's alone without critics, none referenced); the actor; critics, targets
    encoders = 0 if encoder_weights == "referenced" else 2 if critics else 1
    return encoders * encoder + mlp + (n_critics * 2 * mlp if critics else 0)


def _load_weights(model: PixelSAC, weights: dict[str, th.Tensor], path: Path, strict: bool) -> None:
    """The policy's state dict from ``path``'s tensors; tensors that do not fit the network the config describes
    (a shape, a missing or an extra key) are refused in one line."""
    try:
        model.policy.load_state_dict(weights, strict=strict)
    except RuntimeError as exc:
        details = " ".join(str(exc).split()).removeprefix("Error(s) in loading state_dict for RADSACPolicy: ")
        raise errors.InvalidRecordError(
            f"{path} does not fit the network its {CONFIG_NAME} describes ({details[:300]}): download "
            "or export the agent again.") from None


def _check_stored_dtype(header: dict[str, Any], name: str, path: Path) -> None:
    """Every floating-point tensor of a policy file's header is stored as its config's ``weights_dtype`` says."""
    expected = SAFETENSORS_CODES[weights_torch_dtype(name)]
    floating = set(SAFETENSORS_CODES.values())
    wrong = sorted(key for key, entry in header.items() if entry.get("dtype") in floating - {expected})
    if wrong:
        raise errors.InvalidRecordError(
            f"{path}: {wrong[0]} is stored as {header[wrong[0]]['dtype']}, but {CONFIG_NAME} records "
            f"weights_dtype {name}: the folder was edited or mixed up; download or export it again.")


def check_replaceable(path: Path) -> None:
    """Refuse to write an agent over a folder that is not one (agents rely on encoder artifacts; runs hold
    checkpoints).

    :raises FileExistsError: naming what to do
    """
    if path.exists() and any(path.iterdir()) and not is_agent_folder(path):
        raise errors.AlreadyExistsError(
            f"{path} exists and is not an agent folder (an encoder artifact, a run?), so it is not "
            "replaced; choose another path.")


def _local_encoder(policy_kwargs: dict[str, Any], folder: Path, from_hub: bool) -> dict[str, Any]:
    """``policy_kwargs`` of a folder that references its encoder, the reference pointing at the verified artifact
    on this machine (:func:`referenced_artifact`)."""
    extractor_kwargs = dict(policy_kwargs.get("features_extractor_kwargs") or {})
    reference = extractor_kwargs.get("encoder")
    if not isinstance(reference, EncoderReference):
        raise errors.InvalidRecordError(
            f"{folder / CONFIG_NAME} leaves its encoder to an artifact but names none: export the agent "
            "again.")
    source = reference.source
    artifact = referenced_artifact(folder, source, reference.sha256, shared=from_hub)
    local = source if source.startswith(HUB_PREFIX) else str(artifact)
    extractor_kwargs["encoder"] = EncoderReference(local, reference.sha256, from_saved_model=True)
    return {**policy_kwargs, "features_extractor_kwargs": extractor_kwargs}


def load_agent(path: str | os.PathLike[str], env: Any = None, *, device: str = "auto",
               optimizers: bool = True, replay_buffer: bool = False, stock_sac: bool = False) -> PixelSAC | SAC:
    """Rebuild the ``RAD`` / ``DrQ`` of an agent folder, without unpickling anything: check its record, build the
    model it describes, then restore its weights, optimizers and (with ``replay_buffer``) its replay buffer.

    :param path: the agent folder, or ``"hub:ORG/NAME@REVISION"`` (downloaded into the Hugging Face cache and
        verified, see :func:`sb3_vpcpm.hub.resolve`)
    :param env: env to continue training on (its spaces must be the saved ones); None to act, or to give one
        later with ``set_env``
    :param device: torch device
    :param optimizers: restore the optimizers' states when saved
    :param replay_buffer: restore the replay buffer (it must have been saved)
    :param stock_sac: return SB3's own ``SAC("CnnPolicy")`` instead (see :func:`to_stock_sac`)
    :return: the model, ``num_timesteps`` and update counters as saved
    """
    if stock_sac and replay_buffer:
        raise errors.InvalidArgumentError(
            "stock_sac=True starts SB3's own replay buffer; load the agent's with stock_sac=False.")
    resolve_device(device)  # a wrong device is refused before any download or file is read
    from_hub = os.fspath(path).startswith(HUB_PREFIX)
    folder = hub.resolve(path, kind="agent") if from_hub else Path(path)
    config = read_agent_config(folder)
    _check_loadable(config, folder, env, replay_buffer)
    # a folder of the Hugging Face cache is someone else's, however it is named
    model = _build(config, folder, env, device, small_buffer=not config.critics or stock_sac,
                   from_hub=from_hub or is_hub_snapshot(folder.absolute()))
    _restore_policy(model, config, folder)
    _restore_optimizers(model, config, folder, optimizers)
    if replay_buffer:
        _restore_replay_buffer(model, config, folder)
    model.acting_only = not config.critics
    sb3_compat.set_counters(model, **dataclasses.asdict(config.counters))
    # without the replay buffer, learn() collects learning_starts fresh transitions before the first update
    # (PixelSAC._setup_learn, with SB3's default reset_num_timesteps=True or without)
    return to_stock_sac(model, env, device=device) if stock_sac else model


def _check_loadable(config: AgentConfig, folder: Path, env: Any, replay_buffer: bool) -> None:
    """What this load asks of the folder, refused before anything is built: training needs the critics, the policy
    file must hold at least the network the record describes (no allocation from a crafted record), and ``env``
    must render the agent's pixels."""
    if not config.critics and (env is not None or replay_buffer):
        raise errors.InvalidArgumentError(
            f"{folder} holds the actor only (an agent for acting: exported with --actor-only), so it "
            "cannot continue training: load it without env to act, or continue from an agent folder "
            "with critics (the run's own, or `sb3-vpcpm export RUN --out DIR` without --actor-only).")
    policy_path = agent_file(folder, POLICY_NAME)
    header = {key: entry for key, entry in weights_header(policy_path).items()
              if key != "__metadata__" and isinstance(entry, dict)}
    _check_stored_dtype(header, config.weights_dtype, policy_path)
    stored = sum(math.prod(entry["shape"]) for entry in header.values() if isinstance(entry.get("shape"), list))
    floor = _parameter_floor(config.record, config.observation_space, config.action_space, folder / CONFIG_NAME,
                             config.critics, config.encoder_weights)
    if floor > stored:
        raise errors.InvalidRecordError(
            f"{folder / CONFIG_NAME} describes a network of at least {floor:,} parameters, but "
            f"{POLICY_NAME} holds {stored:,}: refused before building it.")
    if config.pixel_spec is not None:
        check_env_spec(env, config.pixel_spec, f"the agent at {folder}")


def _build(config: AgentConfig, folder: Path, env: Any, device: str, *, small_buffer: bool,
           from_hub: bool) -> PixelSAC:
    """The untrained model the record describes, on ``env``'s spaces (the saved ones) or the saved spaces alone.

    :param small_buffer: a replay buffer of one transition instead of the run's (an agent that acts and never
        learns, or whose replay buffer :func:`to_stock_sac` replaces: 3 GB of frames at 100k saved)
    """
    extras = _from_json(config.extras)
    kwargs = dict(config.settings.algo_kwargs(), **{k: v for k, v in extras.items() if k != "seed"})
    if isinstance(kwargs.get("train_freq"), list):
        kwargs["train_freq"] = tuple(kwargs["train_freq"])
    if small_buffer:
        kwargs["buffer_size"] = config.settings.frame_stack + 1
    policy_kwargs = upgrade_policy_kwargs(_from_json(config.policy_kwargs))
    if config.encoder_weights == "referenced":
        policy_kwargs = _local_encoder(policy_kwargs, folder, from_hub)
    model = sb3_compat.build_unset(ALGO_CLASSES[config.algo], "RADSACPolicy", env,
                                   observation_space=config.observation_space, action_space=config.action_space,
                                   device=device, seed=extras.get("seed"), policy_kwargs=policy_kwargs, **kwargs)
    if env is not None and (model.observation_space != config.observation_space
                            or model.action_space != config.action_space):
        raise errors.IncompatibleError(
            f"The env's spaces ({model.observation_space}, {model.action_space}) are not the saved agent's "
            f"({config.observation_space}, {config.action_space}).")
    model.settings = config.settings
    sb3_compat.setup_model(model)
    return model


def _restore_policy(model: PixelSAC, config: AgentConfig, folder: Path) -> None:
    """The policy's weights from ``policy.safetensors`` (its sha256 checked): all of them for a full folder, else
    exactly what the folder stores (:func:`is_stored`), the rest being the referenced artifact's."""
    policy_path = agent_file(folder, POLICY_NAME)
    weights = tensors_from_file(policy_path, "sb3_vpcpm.agent.policy", config.files[POLICY_NAME])
    if config.critics and config.encoder_weights == "stored":
        _load_weights(model, weights, policy_path, strict=True)  # float16 weights are copied into float32 tensors
        return
    legacy = not model.policy.has_actor_projection
    expected = {key for key in model.policy.state_dict()
                if is_stored(key, config.critics, config.encoder_weights, legacy)}
    missing, unexpected = sorted(expected - set(weights)), sorted(set(weights) - expected)
    if missing or unexpected:
        raise errors.InvalidRecordError(
            f"{policy_path} does not hold what its {CONFIG_NAME} describes (missing {missing[:3]}, "
            f"unexpected {unexpected[:3]}): download or export the agent again.")
    _load_weights(model, weights, policy_path, strict=False)
    if config.encoder_weights == "referenced" and any(
            getattr(m, "_awaiting_weights", False) for m in model.policy.modules()):
        raise errors.IntegrityError(
            f"The encoder artifact that {folder} references, checked a moment ago, could not be read by the "
            "extractor (was it replaced meanwhile?): load the agent again.")


def _restore_optimizers(model: PixelSAC, config: AgentConfig, folder: Path, optimizers: bool) -> None:
    """The optimizers' states (with ``optimizers``, where the folder stores them) and the learned temperature."""
    tensors: dict[str, th.Tensor] = {}
    records = config.optimizer_records
    if optimizers and OPTIMIZERS_NAME in config.files:
        if records is None:
            raise errors.InvalidRecordError(
                f"{folder / CONFIG_NAME}: optimizers must map actor, critic and ent_coef to their records, got "
                f"{_short(config.get('optimizers'))}: save the agent again.")
        tensors = tensors_from_file(agent_file(folder, OPTIMIZERS_NAME), "sb3_vpcpm.agent.optimizers",
                                    config.files[OPTIMIZERS_NAME])
        for name, optimizer in (("actor", model.actor.optimizer), ("critic", model.critic.optimizer),
                                ("ent_coef", model.ent_coef_optimizer)):
            if optimizer is not None and name in records:
                load_optimizer_state(optimizer, tensors, records[name], name,
                                     f"{folder / CONFIG_NAME}: optimizers.{name}")
    if model.log_ent_coef is None:
        return
    with th.no_grad():
        if config.log_ent_coef is not None:
            model.log_ent_coef.fill_(config.log_ent_coef)
        elif "log_ent_coef" in tensors:  # older folders kept it with the optimizers
            model.log_ent_coef.copy_(tensors["log_ent_coef"])


def _restore_replay_buffer(model: PixelSAC, config: AgentConfig, folder: Path) -> None:
    """The replay buffer of a training checkpoint (hashed and loaded from the same bytes)."""
    if BUFFER_NAME not in config.files:
        raise errors.NotFoundError(f"{folder} holds no {BUFFER_NAME} to resume training from.")
    buffer_path = agent_file(folder, BUFFER_NAME)
    data = buffer_path.read_bytes()
    if hashlib.sha256(data).hexdigest() != config.files[BUFFER_NAME]:
        raise errors.IntegrityError(f"{buffer_path} does not match the sha256 its config records: the file is "
                                    "damaged.")
    arrays = load_numpy(data)
    model.replay_buffer.load_state_arrays({k: np.asarray(v) for k, v in arrays.items()})
    if model.cache_features:
        model._attach_cache()
    # a training checkpoint, written before the gradient steps that followed its rollout: the next learn makes them
    model.pending_gradient_steps = config.pending_gradient_steps


class ActingOnlySAC(SAC):
    """SB3's ``SAC`` of an agent folder without critics (:func:`to_stock_sac` of an ``--actor-only`` export): it
    acts as the agent does, but its critics are not trained ones, so learning is refused and so is ``save``
    (SB3's zip would pass for an agent that can continue training)."""

    def _setup_learn(self, *args: Any, **kwargs: Any) -> Any:
        raise errors.InvalidArgumentError(ACTING_ONLY_MESSAGE)

    def save(self, *args: Any, **kwargs: Any) -> None:
        raise errors.InvalidArgumentError(
            "This SAC acts for an agent folder without critics (exported with --actor-only), which it "
            "cannot stand for in SB3's zip: share the agent folder itself, or convert an agent folder "
            "with critics.")


def to_stock_sac(model: PixelSAC, env: Any = None, *, device: str = "auto") -> SAC:
    """The same agent as SB3's own ``SAC("CnnPolicy")`` with its features extractor (the design card's path).

    Carried over: every weight (the actor gets its own encoder, SB3's ``share_features_extractor=False``: a copy of
    the critic's conv layers and the actor's own projection), the number of critics, the optimizer class, the
    encoder precision, the learned temperature and its optimizer's settings, the target entropy, the counters; so its
    deterministic actions are the agent's. What is RAD/DrQ's own is not: SB3 clamps the log-std to [-20, 2] where
    RAD rescales a tanh to its ``log_std_bounds`` (another stochastic policy from the same weights), updates the
    actor every step and soft-updates the whole critic with ``tau``, trains on SB3-style unaugmented batches from a
    :class:`~sb3_vpcpm.buffers.PixelReplayBuffer`, and starts its optimizers afresh.

    :param model: a ``RAD`` or ``DrQ``
    :param env: env to continue training on, refused if it renders or steps otherwise than the agent's settings
        (:func:`~sb3_vpcpm.envs.check_env_spec`); None to act, or to give one env later with SB3's ``set_env``
        (which checks its spaces only). Either way the SAC has a replay buffer of the run's ``buffer_size`` (as
        SB3's ``SAC.load`` without env builds one; an agent without critics gets ``frame_stack + 1`` slots: it
        acts only), and its first update comes after ``learning_starts`` fresh transitions counted from the
        agent's ``num_timesteps``: continue with ``learn(..., reset_num_timesteps=False)``, which keeps the
        counters (SB3's default ``reset_num_timesteps=True`` counts from 0, so it would act at random for the
        agent's whole ``num_timesteps`` first)
    :return: the ``SAC``; an :class:`ActingOnlySAC` for an agent loaded without critics. Its logger writes to
        stdout and nowhere else (SB3's default would leave an empty ``SB3-<date>`` folder in the temp dir at every
        ``learn``), and stays: for TensorBoard, give it one with
        ``sac.set_logger(stable_baselines3.common.logger.configure(folder, ["stdout", "tensorboard"]))``
    """
    acting_only = getattr(model, "acting_only", False)
    if acting_only and env is not None:
        raise errors.InvalidArgumentError(
            "This agent was loaded from a folder without critics (exported with --actor-only): a stock "
            "SAC of it acts (env=None) but does not train; continue from an agent folder with critics.")
    settings = model.settings
    check_env_spec(env, settings.env_kwargs(), "this agent")
    kwargs = dict(model.policy_kwargs)
    extractor = model.policy.critic.features_extractor
    kwargs.setdefault("features_extractor_class", type(extractor))
    policy_kwargs = {key: kwargs[key] for key in ("features_extractor_class", "features_extractor_kwargs", "net_arch",
                                                   "optimizer_class", "optimizer_kwargs", "n_critics") if key in kwargs}
    if isinstance(extractor, VPCPMExtractor):  # its precision, and how its projection ends (the actor's too)
        policy_kwargs["features_extractor_kwargs"] = {**(policy_kwargs.get("features_extractor_kwargs") or {}),
                                                      "precision": model.encoder_precision,
                                                      "output_activation": extractor.encoder.output_activation}
    if env is not None and kwargs.get("log_std_bounds") is not None:
        warnings.warn("The stock SAC clamps the log-std to [-20, 2] instead of the agent's tanh rescaling to "
                      f"{tuple(kwargs['log_std_bounds'])}: the same weights give another exploration noise.",
                      stacklevel=2)
    temperature = float(th.exp(model.log_ent_coef.detach()).item()) if model.log_ent_coef is not None else None
    # SB3's SAC cannot see that its new buffer is empty: its first update waits for learning_starts transitions
    # counted from the agent's num_timesteps (learn with reset_num_timesteps=False, which keeps the counters),
    # whether its env is given here or to set_env later
    learning_starts = model.learning_starts if acting_only else model.num_timesteps + settings.learning_starts
    sac = sb3_compat.build_unset(
        ActingOnlySAC if acting_only else SAC, "CnnPolicy", env, observation_space=model.observation_space,
        action_space=model.action_space, learning_rate=settings.learning_rate,
        buffer_size=settings.frame_stack + 1 if acting_only else settings.buffer_size,
        replay_buffer_class=PixelReplayBuffer,  # its batches share the frozen convs' passes (StockSACBatch)
        learning_starts=learning_starts, batch_size=settings.batch_size, tau=settings.tau,
        gamma=settings.gamma, ent_coef=settings.ent_coef if temperature is None else f"auto_{temperature}",
        target_update_interval=settings.target_update_interval, target_entropy=model.target_entropy,
        policy_kwargs=policy_kwargs, device=device, seed=model.seed)
    sb3_compat.setup_model(sac)
    sac.set_logger(sb3_compat.folderless_logger())  # no empty SB3-<date> folder at learn()
    if sac.ent_coef_optimizer is not None:  # the agent's temperature optimizer settings (SB3: lr, (0.9, 0.999))
        sac.ent_coef_optimizer = th.optim.Adam([sac.log_ent_coef], lr=settings.ent_coef_lr,
                                               betas=tuple(settings.ent_coef_betas))
    source = model.policy.state_dict()
    sac_keys = list(sac.policy.state_dict())
    if model.policy.has_actor_projection:
        # SB3's actor has its own encoder: the critic's conv layers (RAD's, shared) and the actor's own projection
        convs, head = "actor.features_extractor.encoder.convs.", "actor.features_extractor.encoder.head."
        mapping = {key: "critic.features_extractor.encoder.convs." + key[len(convs):] if key.startswith(convs) else
                   "actor.features_extractor.head." + key[len(head):] if key.startswith(head) else key
                   for key in sac_keys}
    else:
        prefix = "actor.features_extractor."  # the RAD actor reads the critic's whole encoder; SB3's has a copy
        mapping = {key: "critic.features_extractor." + key[len(prefix):] if key.startswith(prefix) else key
                   for key in sac_keys}
    unused = sorted(set(source) - set(mapping.values()))
    missing = sorted(name for name in mapping.values() if name not in source)
    if unused or missing:
        raise errors.IncompatibleError(
            f"The agent's weights do not map onto SB3's SAC policy (unused {unused[:3]}, missing "
            f"{missing[:3]}).")
    sac.policy.load_state_dict({key: source[name] for key, name in mapping.items()})
    sb3_compat.set_counters(sac, **sb3_compat.counters(model))
    return sac
