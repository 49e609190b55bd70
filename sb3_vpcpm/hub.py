"""Encoder and agent specs and the Hugging Face hub: ``hub:ORG/NAME@REVISION`` specs, push and download.

An *encoder spec* is a local artifact folder or ``"hub:ORG/NAME@REVISION"``. :func:`resolve_encoder_path`
turns either into a local folder, and :func:`load_encoder` / :func:`read_encoder_config` (``sb3_vpcpm.load_encoder``)
accept either; the local format itself is :mod:`sb3_vpcpm.artifacts`. Agents (:mod:`sb3_vpcpm.agent_format`)
go the same way: :func:`push_agent` publishes one and ``sb3_vpcpm.load_agent("hub:...")`` loads it. Downloads go
into the standard Hugging Face cache (``HF_HOME`` / ``HF_HUB_CACHE``), through ``huggingface_hub`` only:

- only the files of the repo's kind are ever fetched (an encoder's ``encoder.safetensors``, ``config.json`` and
  ``README.md``; an agent's :data:`~sb3_vpcpm.agent_format.SHARED_FILES`), each of a bounded size; a repo
  that holds only pickled weights is refused before anything is downloaded;
- the weights (and an agent's every file) are checked against the sha256 recorded in ``config.json``; a
  mismatch removes the files from the cache and the artifact is not used;
- a full 40-hex commit pins the artifact (a warm cache then needs no network at all); a branch or tag
  is resolved to a commit, which is logged;
- ``HF_HUB_OFFLINE=1`` works from a warm cache, and says what to run when the cache is cold.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import shutil
from dataclasses import dataclass
from pathlib import Path

from huggingface_hub import CommitOperationAdd, HfApi, constants, snapshot_download
from huggingface_hub.errors import (
    HfHubHTTPError,
    LocalEntryNotFoundError,
    RepositoryNotFoundError,
    RevisionNotFoundError,
)
from huggingface_hub.utils import HFValidationError, validate_repo_id

from sb3_vpcpm import agent_format, artifacts
from sb3_vpcpm.artifact_format import EncoderConfig, parse_encoder_config
from sb3_vpcpm.artifacts import (
    CONFIG_NAME,
    HUB_PREFIX,
    MAX_CONFIG_BYTES,
    MAX_PARAMETERS,
    MODEL_CARD_NAME,
    WEIGHTS_NAME,
)
from sb3_vpcpm.cards import LIBRARY_NAME, agent_card_text, card_text, objective_name, task_name
from sb3_vpcpm.encoder import PixelEncoder
from sb3_vpcpm.errors import (
    AlreadyExistsError,
    HubAccessError,
    HubConnectionError,
    IncompatibleError,
    IntegrityError,
    InvalidArgumentError,
    InvalidRecordError,
    NotFoundError,
)
from sb3_vpcpm.fileio import atomic_write_text
from sb3_vpcpm.fileio import staging_dir as _staging_dir
from sb3_vpcpm.fileio import swap_in as _swap_in
from sb3_vpcpm.serialization import sha256_file
from sb3_vpcpm.version import __version__

logger = logging.getLogger(__name__)

#: The only files ever downloaded from a repo.
ARTIFACT_FILES = (WEIGHTS_NAME, CONFIG_NAME, MODEL_CARD_NAME)
#: Weight formats that unpickle on load (SB3 ``.zip`` models hold pickled parameters too).
PICKLE_SUFFIXES = (".bin", ".pt", ".pth", ".pkl", ".pickle", ".ckpt", ".joblib", ".zip")
_COMMIT_RE = re.compile(r"[0-9a-f]{40}")
#: A branch or tag name as a spec may give it: no "..", no absolute path, nothing that leaves the cache's refs/.
_REVISION_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._/-]*")
#: Largest files downloaded (checked in the repo's file list before any download): a config and a card are
#: small, the weights at most an encoder of MAX_PARAMETERS float32 values.
MAX_DOWNLOAD_BYTES = {CONFIG_NAME: MAX_CONFIG_BYTES, MODEL_CARD_NAME: 1 << 20,
                      WEIGHTS_NAME: 4 * MAX_PARAMETERS + (1 << 20)}


@dataclass(frozen=True)
class ArtifactKind:
    """What the hub code needs to know of one kind of artifact."""

    name: str
    #: the file that makes a repo this kind (its weights)
    weights: str
    #: every file ever downloaded
    files: tuple[str, ...]
    #: their largest sizes
    max_bytes: dict[str, int]
    #: how a user loads one (for messages)
    loader: str


ENCODER = ArtifactKind("encoder", WEIGHTS_NAME, ARTIFACT_FILES, MAX_DOWNLOAD_BYTES, "vpcpm_policy_kwargs(...)")
AGENT = ArtifactKind("agent", agent_format.POLICY_NAME, agent_format.SHARED_FILES, agent_format.MAX_BYTES,
                     "load_agent(...)")
KINDS = {kind.name: kind for kind in (ENCODER, AGENT)}


def _kind(name: str | None) -> ArtifactKind | None:
    if name is not None and name not in KINDS:
        raise InvalidArgumentError(f"kind must be one of {sorted(KINDS)} or None, got {name!r}.")
    return None if name is None else KINDS[name]


def _is_org_name(repo_id: object) -> bool:
    """Whether ``repo_id`` has the shape ORG/NAME (two non-empty names joined by one '/')."""
    parts = repo_id.split("/") if isinstance(repo_id, str) else []
    return len(parts) == 2 and all(parts)


def _repo_id_problem(repo_id: object) -> str | None:
    """What is wrong with ``repo_id`` as a hub repo id (ORG/NAME, then the hub's own naming rules), or None."""
    if not _is_org_name(repo_id):
        return f"the repo is {repo_id!r}, not two names joined by one '/'"
    try:  # characters, length
        validate_repo_id(repo_id)
    except HFValidationError as exc:
        return f"{repo_id!r} is not a valid hub repo id ({exc})"
    return None


def parse_hub_spec(spec: str | os.PathLike[str]) -> tuple[str, str | None]:
    """Split ``"hub:ORG/NAME@REVISION"`` into ``("ORG/NAME", "REVISION")``.

    :param spec: the spec; ``@REVISION`` may be left out (the ``main`` branch, unpinned)
    :return: the repo id and the revision (None when left out)
    """
    text = os.fspath(spec)
    usage = "expected 'hub:ORG/NAME@REVISION' (REVISION: a 40-hex commit to pin, or a branch or tag)"
    if not text.startswith(HUB_PREFIX):
        raise InvalidArgumentError(f"{text!r} is not a hub spec: {usage}.")
    repo_id, at, revision = text[len(HUB_PREFIX) :].partition("@")
    problem = _repo_id_problem(repo_id)
    if problem is not None:
        raise InvalidArgumentError(f"{text!r}: {problem}; {usage}.")
    if at and (not _REVISION_RE.fullmatch(revision) or ".." in revision or "//" in revision
               or revision.endswith(("/", ".lock"))):
        raise InvalidArgumentError(
            f"{text!r}: empty or malformed revision {revision!r} after '@' (letters, digits, '.', "
            f"'_', '-' and single '/' between names); {usage}.")
    return repo_id, (revision if at else None)


def is_pinned(revision: str | None) -> bool:
    """Whether a revision is a full commit sha (immutable), as opposed to a branch or tag."""
    return revision is not None and _COMMIT_RE.fullmatch(revision) is not None


#: What to do about a folder from the hub whose encoder reference breaks the rule: it is not the reader's to mend.
RECEIVED_FIX = ("ask its author to push it again with the encoder referenced as hub:ORG/NAME@COMMIT (or stored in "
                "the folder).")


def check_encoder_source(source: str, where: str, *, shared: bool, fix: str | None = None, given: bool = False
                         ) -> None:
    """The rule for what an agent folder that leaves its frozen encoder out (``"encoder_weights": "referenced"``)
    may name as that encoder: a hub spec pinned to a commit (``hub:ORG/NAME@COMMIT``, always the encoder the agent
    was trained with) or, for a folder on this machine, a folder relative to the agent folder (the two move
    together). A shared folder (pushed, downloaded, or in the Hugging Face cache) names pinned hub specs only.

    :param source: the encoder reference's source
    :param where: the agent folder (or what writes it), for the message
    :param shared: whether the folder is, or is about to be, someone else's
    :param fix: what to do, instead of the default advice (for a folder received from the hub:
        :data:`RECEIVED_FIX`)
    :param given: ``source`` is the caller's argument (``encoder_source=``), not what a folder records
    :raises ~sb3_vpcpm.errors.InvalidArgumentError: a given source that breaks the rule (``InvalidRecordError`` for
        a recorded one), naming what to do
    """
    refused = InvalidArgumentError if given else InvalidRecordError
    if source.startswith(HUB_PREFIX):
        if not is_pinned(parse_hub_spec(source)[1]):
            raise refused(
                f"{where}: the encoder source {source!r} names no commit, so the agent could load another "
                "encoder than the one it was trained with: "
                + (fix or "pin it (hub:ORG/NAME@COMMIT)."))
    elif shared:
        raise refused(
            f"{where} leaves its frozen encoder to the local path {source!r}, which nobody else has: a "
            "shared agent references its encoder by a pinned hub spec; "
            + (fix or "push the encoder first and export the agent with --encoder-source "
            "hub:ORG/NAME@COMMIT, or export it with the encoder stored."))
    elif not source or Path(source).is_absolute():
        raise refused(
            f"{where}: the encoder source {source!r} is not a folder relative to the agent folder, which "
            "is what moves with it to another machine: "
            + (fix or "give the encoder artifact's folder relative to the agent folder (e.g. "
            "'../../cartpole-swingup'), or a pinned hub spec."))


def resolve_encoder_path(spec: str | os.PathLike[str]) -> Path:
    """The local folder of an encoder spec: a hub spec is downloaded into the cache (see :func:`resolve`), a
    folder is checked (:func:`sb3_vpcpm.artifacts.artifact_folder`).

    :param spec: artifact folder (or its ``encoder.safetensors`` / ``config.json``), or ``"hub:ORG/NAME@REV"``
    :return: absolute path of the artifact folder
    """
    return resolve(spec) if os.fspath(spec).startswith(HUB_PREFIX) else artifacts.artifact_folder(spec)


def local_encoder_path(spec: str | os.PathLike[str]) -> Path | None:
    """The local folder of an encoder spec without any network call, or None where there is none: a folder
    that is not a readable artifact, a hub spec not pinned to a commit or not (verified) in the cache.

    :param spec: artifact folder or ``"hub:ORG/NAME@COMMIT"``
    """
    spec = os.fspath(spec)
    try:
        if not spec.startswith(HUB_PREFIX):
            return artifacts.artifact_folder(spec)
        repo_id, revision = parse_hub_spec(spec)
        if not is_pinned(revision):
            return None
        cached = _cached_snapshot(repo_id, revision, ENCODER)
        return cached if cached is not None and _verified_or_evicted(cached, spec, ENCODER) is None else None
    except (OSError, ValueError):
        return None


def load_encoder(spec: str | os.PathLike[str]) -> tuple[PixelEncoder, EncoderConfig]:
    """Load and verify the encoder artifact of a spec (see :func:`sb3_vpcpm.artifacts.load_encoder`).

    :param spec: artifact folder or ``"hub:ORG/NAME@REV"``
    :return: the encoder (float32, CPU) and its config
    """
    return artifacts.load_encoder(resolve_encoder_path(spec))


def read_encoder_config(spec: str | os.PathLike[str]) -> EncoderConfig:
    """The validated ``config.json`` of a spec's artifact, without reading the weights."""
    return artifacts.read_encoder_config(resolve_encoder_path(spec))


def pin_spec(spec: str, folder: str | os.PathLike[str]) -> str:
    """``hub:ORG/NAME@COMMIT`` for a hub spec that resolved to the cache snapshot ``folder`` (named by its commit)."""
    repo_id, _ = parse_hub_spec(spec)
    return f"{HUB_PREFIX}{repo_id}@{Path(folder).name}"


def resolve(spec: str | os.PathLike[str], kind: str | None = "encoder") -> Path:
    """Local folder of a hub artifact, downloaded into the Hugging Face cache if needed.

    A pinned spec found complete and verified in the cache makes no network call; a branch or tag makes
    one metadata call (the repo's file list), then downloads what the cache lacks. With ``HF_HUB_OFFLINE=1``
    only the cache is used.

    :param spec: ``"hub:ORG/NAME@REVISION"``
    :param kind: ``"encoder"``, ``"agent"``, or None for whichever the repo holds (:func:`artifact_kind` tells)
    :return: the snapshot folder in the cache (holds the weights and ``config.json``)
    :raises ValueError: malformed spec, unknown repo or revision, a repo that is not an artifact of that kind
        or holds only pickled weights, a sha256 mismatch
    :raises FileNotFoundError: offline with a cold cache
    :raises ConnectionError: the hub (``HF_ENDPOINT``) cannot be reached or the download broke off
    """
    spec = os.fspath(spec)
    repo_id, revision = parse_hub_spec(spec)
    wanted = _kind(kind)
    offline = bool(constants.HF_HUB_OFFLINE)
    if offline or is_pinned(revision):
        cached, found = _cached_any(repo_id, revision, wanted, spec)
        if cached is not None and _verified_or_evicted(cached, spec, found) is None:
            return cached
        if offline:
            raise _offline_error(spec, repo_id, revision, evicted=cached is not None)
    try:
        commit, found = _check_repo_files(repo_id, revision, spec, wanted)
    except ConnectionError:
        # Like huggingface_hub itself: an unreachable hub falls back to what the cache has for a branch.
        cached, found = (None, None) if is_pinned(revision) else _cached_any(repo_id, revision, wanted, spec)
        if cached is None or _verified_or_evicted(cached, spec, found) is not None:
            raise
        logger.warning("%s: the hub at %s is unreachable; using the cached commit %s.", spec, endpoint(), cached.name)
        return cached
    problem = None
    # A second download repairs a corrupted cache entry or a transfer altered on the way; a repo whose
    # config disagrees with its own weights fails both times.
    for _ in range(2):
        # Pinned to the commit checked above: the files land in snapshots/<commit>, whatever else the hub says.
        folder = _download_snapshot(repo_id, commit, spec, found)
        if folder.name != commit:
            raise IntegrityError(
                f"{spec}: the hub at {endpoint()} served commit {folder.name!r} for {commit}: refused.")
        problem = _verified_or_evicted(folder, spec, found)
        if problem is None:
            if not is_pinned(revision):  # what huggingface_hub records for a branch, written from validated names
                refs = folder.parent.parent / "refs" / (revision or constants.DEFAULT_REVISION)
                refs.parent.mkdir(parents=True, exist_ok=True)
                atomic_write_text(refs, commit)
            _log_resolution(spec, repo_id, revision, folder.name)
            return folder
    raise IntegrityError(
        f"{problem} It failed twice, so the repo itself is inconsistent (or something between you and "
        f"{endpoint()} alters downloads): ask its author to re-push it with `sb3-vpcpm push`."
    )


def artifact_kind(spec: str | os.PathLike[str]) -> str:
    """``"encoder"`` or ``"agent"``: what a hub spec (resolved as by :func:`resolve`) or a local folder holds."""
    spec = os.fspath(spec)
    folder = resolve(spec, kind=None) if spec.startswith(HUB_PREFIX) else Path(spec)
    return _local_kind(folder)


def _local_kind(folder: Path) -> str:
    for kind in (AGENT, ENCODER):
        if (folder / kind.weights).is_file():
            return kind.name
    raise NotFoundError(f"{folder} is neither an encoder artifact ({WEIGHTS_NAME}) nor an agent folder "
                            f"({AGENT.weights}).")


def download_encoder(spec: str | os.PathLike[str], out: str | os.PathLike[str], *, overwrite: bool = False) -> Path:
    """Download a hub encoder artifact and copy its files into a folder of your own.

    :param spec: ``"hub:ORG/NAME@REVISION"``
    :param out: destination folder; it must not exist or be empty, unless ``overwrite``
    :param overwrite: replace an existing artifact folder at ``out``
    :return: the folder
    """
    return download(spec, out, overwrite=overwrite, kind="encoder")


def download(spec: str | os.PathLike[str], out: str | os.PathLike[str], *, overwrite: bool = False,
             kind: str | None = None) -> Path:
    """Download a hub artifact (an encoder or an agent) and copy its files into a folder of your own; the copy
    is verified like the cache.

    :param spec: ``"hub:ORG/NAME@REVISION"``
    :param out: destination folder; it must not exist or be empty, unless ``overwrite``
    :param overwrite: replace an existing artifact folder at ``out``
    :param kind: ``"encoder"``, ``"agent"`` or None (whichever the repo holds)
    :return: the folder
    """
    return _download_to(spec, out, overwrite=overwrite, kind=kind)[0]


def referenced_artifact(folder: Path, source: str, sha256: str, *, shared: bool, fix: str | None = None,
                        given: bool = False) -> Path:
    """The encoder artifact that the agent folder ``folder`` (or the one about to be written there) references as
    ``source``, on this machine: a pinned hub spec downloaded into the cache, or a folder relative to ``folder``;
    checked against the rule of :func:`sb3_vpcpm.hub.check_encoder_source` and verified (its weights against its
    config, and against the ``sha256`` the agent was trained with), so that loading the agent can only read those
    weights.

    :param shared: whether the folder is someone else's (from the hub), which references hub specs only
    :param fix: what a refusal advises, instead of the rule's default advice
    :param given: ``source`` is the caller's argument (``encoder_source=``, the model's own reference): an artifact
        that is not the agent's encoder is then :class:`~sb3_vpcpm.errors.IncompatibleError` (the wrong one was
        named), where an agent folder's own reference is :class:`~sb3_vpcpm.errors.IntegrityError` (damaged)
    :return: the artifact's folder (absolute)
    """
    check_encoder_source(source, str(folder), shared=shared, fix=fix or (RECEIVED_FIX if shared else None),
                         given=given)
    mismatch = IncompatibleError if given else IntegrityError
    if source.startswith(HUB_PREFIX):
        artifact = resolve_encoder_path(source)
    else:
        artifact = Path(os.path.realpath(folder / source))  # folder itself may not exist yet
        if not artifact.is_dir():
            raise NotFoundError(f"{folder} leaves its frozen encoder to the artifact {source!r} (relative to the "
                                    f"agent folder), which is not at {artifact}: put that encoder artifact there, or "
                                    "use an agent folder that stores its encoder.")
    try:
        found = load_encoder(artifact)[1]["weights_sha256"]  # the weights checked against their config
    except (OSError, ValueError) as exc:
        raise mismatch(
            f"The encoder artifact {artifact} that {folder} references fails its checks ({exc}): restore "
            "that artifact (download or copy it again), or use an agent folder that stores its "
            "encoder.") from exc
    if found != sha256:
        raise mismatch(
            f"The encoder artifact {artifact} that {folder} references has weights sha256 {found}, not "
            f"the {sha256} the agent was trained with: reference (or restore) the artifact it was trained "
            "with, or use an agent folder that stores its encoder.")
    return artifact


def push_encoder(
    path: str | os.PathLike[str],
    repo_id: str,
    *,
    revision: str | None = None,
    private: bool = False,
    commit_message: str | None = None,
    token: str | None = None,
    api: HfApi | None = None,
) -> str:
    """Upload an encoder artifact to the hub with a generated model card.

    The folder is verified with :func:`~sb3_vpcpm.artifacts.load_encoder` first. One commit uploads exactly
    ``encoder.safetensors``, ``config.json`` and ``README.md``; the card is rendered from ``config.json`` by
    :func:`sb3_vpcpm.cards.card_text`, with the hub spec in its usage lines. The local folder is not modified.

    :param path: local artifact folder
    :param repo_id: ``ORG/NAME`` (created if missing)
    :param revision: branch to commit to (created from ``main`` if missing); default ``main``
    :param private: create the repo private (an existing repo keeps its visibility)
    :param commit_message: default ``"Upload sb3-vpcpm encoder (<objective>, <task>)"``
    :param token: hub token with write access; default the saved login or ``HF_TOKEN``
    :param api: the ``HfApi`` to use (default ``HfApi(token=token)``)
    :return: the commit sha; load it pinned with ``"hub:<repo_id>@<sha>"``
    """
    _check_push(path, repo_id, revision, "push_encoder uploads a local artifact folder")
    folder = artifacts.artifact_folder(path)
    _, config = artifacts.load_encoder(folder)
    weights, config_bytes = (folder / WEIGHTS_NAME).read_bytes(), (folder / CONFIG_NAME).read_bytes()
    if hashlib.sha256(weights).hexdigest() != config["weights_sha256"]:
        raise IntegrityError(f"{folder / WEIGHTS_NAME} changed while it was being pushed; push again.")
    card = card_text(config, f"{HUB_PREFIX}{repo_id}@{revision or constants.DEFAULT_REVISION}")
    operations = [
        CommitOperationAdd(path_in_repo=WEIGHTS_NAME, path_or_fileobj=weights),
        CommitOperationAdd(path_in_repo=CONFIG_NAME, path_or_fileobj=config_bytes),
        CommitOperationAdd(path_in_repo=MODEL_CARD_NAME, path_or_fileobj=card.encode()),
    ]
    message = commit_message or f"Upload sb3-vpcpm encoder ({objective_name(config)}, {task_name(config) or 'pixels'})"
    sha = _commit(repo_id, operations, message, revision=revision, private=private, token=token, api=api)
    logger.info("Pushed %s to %s: commit %s", folder, repo_id, sha)
    return sha


def push_agent(
    path: str | os.PathLike[str],
    repo_id: str,
    *,
    revision: str | None = None,
    private: bool = False,
    commit_message: str | None = None,
    encoder_source: str | None = None,
    token: str | None = None,
    api: HfApi | None = None,
) -> str:
    """Upload a shared agent folder (``sb3-vpcpm export`` writes one) to the hub with a generated model card.

    Every file its ``config.json`` lists is checked against its sha256 first; a folder that holds more than a
    shared agent does (optimizer states, a replay buffer: a training checkpoint) is refused. One commit uploads
    the listed files, ``config.json`` and ``README.md``, the card rendered from ``config.json`` by
    :func:`sb3_vpcpm.cards.agent_card_text` with the hub spec in its usage lines.

    :param path: local agent folder
    :param repo_id: ``ORG/NAME`` (created if missing)
    :param revision: branch to commit to (created from ``main`` if missing); default ``main``
    :param private: create the repo private (an existing repo keeps its visibility)
    :param commit_message: default ``"Upload sb3-vpcpm agent (<algo>, <task>)"``
    :param encoder_source: for a folder that references its frozen encoder by a local folder (those in
        ``models/agents/`` do): the pinned hub spec ``hub:ORG/NAME@COMMIT`` of that encoder, pushed before; its
        weights are checked against the sha256 the agent was trained with, and the pushed ``config.json`` names it
    :param token: hub token with write access; default the saved login or ``HF_TOKEN``
    :param api: the ``HfApi`` to use (default ``HfApi(token=token)``)
    :return: the commit sha; load it pinned with ``load_agent("hub:<repo_id>@<sha>")``
    """
    _check_push(path, repo_id, revision, "push_agent uploads a local agent folder")
    folder = Path(path)
    config_bytes = agent_format.agent_file(folder, CONFIG_NAME).read_bytes()
    config = agent_format.parse_agent_config(config_bytes, folder / CONFIG_NAME)
    extra = sorted(set(config["files"]) - set(AGENT.files))
    if extra:
        raise InvalidArgumentError(
            f"{folder} holds {', '.join(extra)} besides a shared agent's files (a training checkpoint?): "
            "write a shareable folder with `sb3-vpcpm export RUN --out DIR` and push that.")
    if "pixel_spec" not in config:
        raise InvalidArgumentError(
            f"{folder / CONFIG_NAME} records no pixel_spec, so nobody could build its env: write the "
            "folder with `sb3-vpcpm export RUN --out DIR` and push that.")
    if not isinstance(config.get("evaluation"), dict):
        raise InvalidArgumentError(
            f"{folder / CONFIG_NAME} records no evaluation, so it is not a shared agent folder (a run's "
            "own agent/ folder?): write one with `sb3-vpcpm export RUN --out DIR` and push that.")
    reference = agent_format.agent_encoder_reference(config)
    source = str(reference.get("source", ""))
    if encoder_source is not None:
        if agent_format.agent_encoder_weights(config) != "referenced":
            raise InvalidArgumentError(
                f"{folder} stores its encoder: encoder_source (--encoder-source) names the artifact of "
                "an agent that references its encoder; push this one without it.")
        referenced_artifact(folder, encoder_source, str(reference.get("sha256")), shared=True, given=True,
                            fix="give the encoder's pinned hub spec (push it first: `sb3-vpcpm push ENCODER --repo "
                                "ORG/NAME` prints it).")
        config = {**config, "policy_kwargs": agent_format.with_encoder_source(config["policy_kwargs"], encoder_source)}
        if isinstance(config.get("encoder"), dict):
            config["encoder"] = {**config["encoder"], "spec": encoder_source}
        config_bytes = agent_format.config_bytes(config)
        source = encoder_source
    elif agent_format.agent_encoder_weights(config) == "referenced":  # referenced_artifact checked a given source
        check_encoder_source(source, str(folder), shared=True,
                             fix="push the encoder first and pass its pinned hub spec as encoder_source (`sb3-vpcpm "
                             "push AGENT --repo ORG/NAME --encoder-source hub:ORG/ENCODER@COMMIT`), or export the "
                             "agent with the encoder stored.")
    elif os.path.isabs(os.path.expanduser(source)):
        raise InvalidArgumentError(
            f"{folder / CONFIG_NAME} names its encoder by the local path {source!r}, which means nothing "
            "on other machines: write the folder with `sb3-vpcpm export RUN --out DIR` (it records the "
            "encoder's label) and push that.")
    contents = {name: agent_format.agent_file(folder, name).read_bytes() for name in sorted(config["files"])}
    for name, data in contents.items():
        if hashlib.sha256(data).hexdigest() != config["files"][name]:
            raise IntegrityError(f"{folder / name} does not match the sha256 its {CONFIG_NAME} records: the folder is "
                             "damaged or changed while it was being pushed.")
    card = agent_card_text(config, f"{HUB_PREFIX}{repo_id}@{revision or constants.DEFAULT_REVISION}")
    operations = [CommitOperationAdd(path_in_repo=name, path_or_fileobj=data) for name, data in contents.items()]
    operations += [CommitOperationAdd(path_in_repo=CONFIG_NAME, path_or_fileobj=config_bytes),
                   CommitOperationAdd(path_in_repo=MODEL_CARD_NAME, path_or_fileobj=card.encode())]
    message = commit_message or f"Upload sb3-vpcpm agent ({config.get('algo')}, {config.get('task', 'pixels')})"
    sha = _commit(repo_id, operations, message, revision=revision, private=private, token=token, api=api)
    logger.info("Pushed %s to %s: commit %s", folder, repo_id, sha)
    return sha


def _check_push(path: str | os.PathLike[str], repo_id: str, revision: str | None, what: str) -> None:
    if os.fspath(path).startswith(HUB_PREFIX):
        raise InvalidArgumentError(f"{what}, got the hub spec {os.fspath(path)!r}.")
    if not _is_org_name(repo_id) or repo_id.startswith(HUB_PREFIX) or "@" in repo_id:
        raise InvalidArgumentError(
            f"repo_id (--repo) must be ORG/NAME, without {HUB_PREFIX!r} or @REVISION (--revision "
            f"names the branch), got {repo_id!r}.")
    problem = _repo_id_problem(repo_id)  # the hub's naming rules, before any file is read
    if problem is not None:
        raise InvalidArgumentError(f"repo_id (--repo) {problem}.")
    if revision is not None and (is_pinned(revision) or not revision.strip()):
        raise InvalidArgumentError(f"revision must be a branch name to commit to, got {revision!r}.")


def _commit(repo_id: str, operations: list[CommitOperationAdd], message: str, *, revision: str | None,
            private: bool, token: str | None, api: HfApi | None) -> str:
    """One commit of ``operations`` to ``repo_id`` (repo and branch created if missing); its sha."""
    api = api if api is not None else HfApi(token=token, library_name=LIBRARY_NAME, library_version=__version__)
    try:
        api.create_repo(repo_id, private=private, exist_ok=True)
        if revision not in (None, constants.DEFAULT_REVISION):
            api.create_branch(repo_id, branch=revision, exist_ok=True)
        commit = api.create_commit(repo_id, operations=operations, commit_message=message, revision=revision)
    except HfHubHTTPError as exc:
        status = getattr(exc.response, "status_code", None)
        if status in (401, 403):
            raise HubAccessError(
                f"The hub at {endpoint()} refused the push to {repo_id} ({status}): log in with a token that can "
                f"write to {repo_id!r} (`hf auth login`, or set HF_TOKEN)."
            ) from exc
        raise HubConnectionError(f"Pushing to {repo_id} at {endpoint()} failed: {exc}") from exc
    except Exception as exc:
        if not _is_http_error(exc):
            raise
        raise HubConnectionError(f"Pushing to {repo_id} at {endpoint()} failed ({type(exc).__name__}: {exc}); "
                              "check your connection and HF_ENDPOINT.") from exc
    return str(commit.oid)


# --- resolution ---------------------------------------------------------------------------------------------


def endpoint() -> str:
    """The hub URL in use (``HF_ENDPOINT``)."""
    return constants.ENDPOINT


def _is_http_error(exc: BaseException) -> bool:
    # huggingface_hub raises its HTTP client's exceptions as they are (httpx2 in 2.x, httpx in 1.x, requests
    # before, whose errors are OSError): recognise them without importing a client it may not use.
    if isinstance(exc, OSError):
        return exc.errno is None  # an errno means a local I/O error (disk full, permissions), not the network
    return any(cls.__module__.split(".")[0] in ("httpx", "httpx2") for cls in type(exc).__mro__)


def _cached_snapshot(repo_id: str, revision: str | None, kind: ArtifactKind) -> Path | None:
    try:
        folder = Path(snapshot_download(repo_id, revision=revision, allow_patterns=list(kind.files),
                                        local_files_only=True))
    except LocalEntryNotFoundError:
        return None
    if not (folder / kind.weights).is_file() or not (folder / CONFIG_NAME).is_file():
        return None
    return folder


def _cached_any(repo_id: str, revision: str | None, kind: ArtifactKind | None, spec: str
                ) -> tuple[Path | None, ArtifactKind | None]:
    """The cached snapshot of a spec and its kind (``kind``, or whichever the cache holds when None); a cached
    artifact of the other kind is refused, naming what loads it."""
    for found in (ENCODER, AGENT):
        cached = _cached_snapshot(repo_id, revision, found)
        if cached is not None:
            if kind is not None and found is not kind:
                raise _wrong_kind(spec, found, kind)
            return cached, found
    return None, kind


def _wrong_kind(spec: str, found: ArtifactKind, wanted: ArtifactKind) -> InvalidArgumentError:
    return InvalidArgumentError(
        f"{spec} is an sb3_vpcpm {found.name}, not an {wanted.name}: load it with {found.loader}.")


def _offline_error(spec: str, repo_id: str, revision: str | None, *, evicted: bool) -> NotFoundError:
    state = ("was corrupted in the cache and has been removed" if evicted
             else f"is not in the Hugging Face cache ({constants.HF_HUB_CACHE})")
    return NotFoundError(
        f"{spec} (repo {repo_id}, revision {revision or constants.DEFAULT_REVISION}) {state}, and HF_HUB_OFFLINE=1 "
        f"forbids downloading it. Run once online, with HF_HUB_OFFLINE unset: `sb3-vpcpm download {spec} --out DIR` "
        "(it fills the cache for every later offline run)."
    )


def _check_repo_files(repo_id: str, revision: str | None, spec: str, kind: ArtifactKind | None
                      ) -> tuple[str, ArtifactKind]:
    """Refuse, before any download, a repo that is not an artifact of ``kind`` (any kind when None), holds only
    pickled weights or oversized files, or names its commit with anything but 40 hex digits; return that commit
    and the repo's kind."""
    api = HfApi(library_name=LIBRARY_NAME, library_version=__version__)
    try:
        info = api.model_info(repo_id, revision=revision, files_metadata=True, timeout=constants.HF_HUB_ETAG_TIMEOUT)
    except Exception as exc:
        raise _hub_error(exc, spec, repo_id, revision) from exc
    if not isinstance(info.sha, str) or not _COMMIT_RE.fullmatch(info.sha):
        raise IntegrityError(
            f"{spec}: the hub at {endpoint()} names the commit {info.sha!r}, not a 40-hex sha: refused.")
    files = sorted(sibling.rfilename for sibling in info.siblings or [])
    found = next((candidate for candidate in (AGENT, ENCODER) if candidate.weights in files), None)
    if kind is not None and found is not None and found is not kind:
        raise _wrong_kind(spec, found, kind)
    expected = found or kind or ENCODER
    pickled = [name for name in files if name.lower().endswith(PICKLE_SUFFIXES)]
    if found is None and pickled:
        raise InvalidRecordError(
            f"{spec} is refused: the repo holds only pickled weights ({', '.join(pickled)}) and no "
            f"{expected.weights}. sb3_vpcpm never downloads or loads pickle files, since unpickling can run arbitrary "
            f"code. Ask the author to publish the {expected.name} as safetensors (`sb3-vpcpm push`), or pick "
            "another repo."
        )
    missing = [name for name in (expected.weights, CONFIG_NAME) if name not in files]
    if missing:
        raise InvalidRecordError(
            f"{spec} is not an sb3_vpcpm {expected.name} artifact: the repo lacks {', '.join(missing)} (it has: "
            f"{', '.join(files) or 'no files'}). They are published with `sb3-vpcpm push`."
        )
    for sibling in info.siblings or []:
        limit = expected.max_bytes.get(sibling.rfilename)
        if limit is not None and not isinstance(sibling.size, int):
            raise InvalidRecordError(
                f"{spec}: the hub at {endpoint()} gives no size for {sibling.rfilename}, so its download "
                "cannot be bounded: refused.")
        if limit is not None and sibling.size > limit:
            raise InvalidRecordError(f"{spec}: {sibling.rfilename} is {sibling.size} bytes, more than the {limit} an "
                             f"{expected.name}'s may have: refused before downloading it.")
    return info.sha, expected


def _hub_error(exc: BaseException, spec: str, repo_id: str, revision: str | None) -> BaseException:
    where = endpoint()
    if isinstance(exc, RevisionNotFoundError):
        return InvalidArgumentError(f"{spec}: repo {repo_id} at {where} has no revision {revision!r}; use a "
                                    "branch, tag or full commit sha from its history.")
    if isinstance(exc, RepositoryNotFoundError):
        return InvalidArgumentError(f"{spec}: no model repo {repo_id} at {where}, or it is private or gated and "
                                    "no valid token was sent (`hf auth login`, or set HF_TOKEN).")
    if isinstance(exc, LocalEntryNotFoundError) or _is_http_error(exc):
        status = getattr(getattr(exc, "response", None), "status_code", None)
        answer = f"answered HTTP {status}" if status else f"could not be reached ({type(exc).__name__}: {exc})"
        return HubConnectionError(
            f"Downloading {spec} (repo {repo_id}) failed: the hub at {where} {answer}. Check your connection "
            "and HF_ENDPOINT; partial downloads are discarded, so running again is safe. Once downloaded, the "
            "artifact also loads with HF_HUB_OFFLINE=1."
        )
    return exc


def _download_snapshot(repo_id: str, revision: str | None, spec: str, kind: ArtifactKind) -> Path:
    try:
        return Path(snapshot_download(repo_id, revision=revision, allow_patterns=list(kind.files),
                                      library_name=LIBRARY_NAME, library_version=__version__))
    except Exception as exc:
        error = _hub_error(exc, spec, repo_id, revision)
        if error is exc:
            raise
        raise error from exc


def _verified_or_evicted(folder: Path, spec: str, kind: ArtifactKind) -> str | None:
    """None if the snapshot's weights match its config; else remove them from the cache and say why.

    A config that is valid JSON but not a config of that kind raises: downloading again cannot fix it.
    """
    if kind is AGENT:
        return _agent_verified_or_evicted(folder, spec)
    config, problem = None, None
    try:
        # the same file checks as a local artifact (regular files, links into the repo's blobs, bounded sizes)
        raw = artifacts.artifact_file(folder, CONFIG_NAME, MAX_DOWNLOAD_BYTES[CONFIG_NAME]).read_bytes()
        artifacts.artifact_file(folder, WEIGHTS_NAME, MAX_DOWNLOAD_BYTES[WEIGHTS_NAME])
    except (OSError, ValueError) as exc:
        problem = f"{spec} (commit {folder.name}): {exc}"
    else:
        try:
            config = json.loads(raw)
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            problem = f"{spec}: {CONFIG_NAME} (commit {folder.name}) is not valid JSON ({exc})."
    if problem is None:
        parse_encoder_config(config, source=f"{spec} {CONFIG_NAME} (commit {folder.name})")
        digest = sha256_file(folder / WEIGHTS_NAME)
        if digest == config["weights_sha256"]:
            return None
        problem = (f"{spec}: {WEIGHTS_NAME} (commit {folder.name}) has sha256 {digest}, but {CONFIG_NAME} records "
                   f"{config['weights_sha256']}; the file was removed from the cache and is not used.")
    logger.warning(problem)
    _evict(folder, ENCODER)
    return problem


def _agent_verified_or_evicted(folder: Path, spec: str) -> str | None:
    """As :func:`_verified_or_evicted`, for an agent: every listed file matches its sha256, and the snapshot holds
    no shared file its config does not list (nothing unverified is ever used or copied)."""
    source = f"{spec} {CONFIG_NAME} (commit {folder.name})"
    try:
        raw = agent_format.agent_file(folder, CONFIG_NAME).read_bytes()
        json.loads(raw)
    except (OSError, ValueError, RecursionError) as exc:  # unreadable or not JSON: a damaged download, fetch again
        problem = f"{source}: {str(exc)[:300]}"
    else:
        config = agent_format.parse_agent_config(raw, source)
        extra = sorted(set(config["files"]) - set(AGENT.files))
        unlisted = sorted(name for name in AGENT.files if name not in (CONFIG_NAME, MODEL_CARD_NAME)
                          and name not in config["files"] and (folder / name).exists())
        if extra:
            raise InvalidRecordError(
                f"{source} lists {', '.join(extra)}, which a shared agent does not hold: refused; ask "
                "its author to push an `sb3-vpcpm export` folder.")
        if unlisted:
            raise InvalidRecordError(
                f"{source} does not list {', '.join(unlisted)}, which the repo holds, so they cannot be "
                "verified: refused; ask its author to push an `sb3-vpcpm export` folder.")
        if agent_format.agent_encoder_weights(config) == "referenced":  # and so do its downloaded copies
            check_encoder_source(str(agent_format.agent_encoder_reference(config).get("source")), source,
                                 shared=True, fix=RECEIVED_FIX)
        problem = agent_format.agent_problem(folder, config)
        if problem is None:
            return None
        problem = f"{spec} (commit {folder.name}): {problem} The files were removed from the cache."
    logger.warning(problem)
    _evict(folder, AGENT)
    return problem


def _evict(folder: Path, kind: ArtifactKind) -> None:
    """Remove a snapshot's files (and the blobs they link to) so the next call downloads them."""
    blobs = (folder.parent.parent / "blobs").resolve()
    for name in kind.files:
        pointer = folder / name
        blob = pointer.resolve()
        if pointer.is_symlink() and blob.parent == blobs:
            blob.unlink(missing_ok=True)
        pointer.unlink(missing_ok=True)


def _log_resolution(spec: str, repo_id: str, revision: str | None, commit: str) -> None:
    if is_pinned(revision):
        logger.info("%s is in the Hugging Face cache.", spec)
    else:
        logger.info("%s resolved to commit %s; pin it for reproducible runs: %s%s@%s",
                    spec, commit, HUB_PREFIX, repo_id, commit)


# --- download to a folder -----------------------------------------------------------------------------------


def _download_to(spec: str | os.PathLike[str], out: str | os.PathLike[str], *, overwrite: bool,
                 kind: str | None = "encoder") -> tuple[Path, str]:
    spec = os.fspath(spec)
    parse_hub_spec(spec)
    out = Path(out).expanduser().absolute()
    if out.exists():
        if not out.is_dir():
            raise AlreadyExistsError(f"{out} is a file; choose a folder for --out.")
        if any(out.iterdir()) and not overwrite:
            raise AlreadyExistsError(f"{out} exists and is not empty; pass overwrite=True (--overwrite) to replace it.")
        if any(out.iterdir()) and not (out / CONFIG_NAME).is_file():
            # Replacing means deleting the folder: never do that to something that is not an artifact.
            raise AlreadyExistsError(
                f"{out} is not an artifact folder (an encoder or an agent), so it is not replaced; "
                "choose another.")
    snapshot = resolve(spec, kind=kind)
    found = KINDS[_local_kind(snapshot)]
    if out.exists() and any(out.iterdir()):
        try:
            existing = _local_kind(out)
        except FileNotFoundError:
            existing = None
        if existing != found.name:  # an agent never replaces an encoder (agents may reference it), nor the reverse
            raise AlreadyExistsError(f"{out} holds {'an ' + existing if existing else 'no artifact'}, not an "
                                  f"{found.name}, so it is not replaced by {spec}: choose another folder.")
    staging = _staging_dir(out)
    try:
        for name in found.files:
            if (snapshot / name).is_file():
                _copy_fsync(snapshot / name, staging / name)
        # the copy, not only the cache, must verify
        if found is ENCODER:
            artifacts.load_encoder(staging)
        else:
            config = agent_format.parse_agent_config((staging / CONFIG_NAME).read_bytes(), staging / CONFIG_NAME)
            problem = agent_format.agent_problem(staging, config)
            if problem is not None:
                raise IntegrityError(problem)
            if agent_format.agent_encoder_weights(config) == "referenced":  # into the cache too: it loads offline
                reference = agent_format.agent_encoder_reference(config)
                referenced_artifact(out, str(reference.get("source")), str(reference.get("sha256")), shared=True)
        _swap_in(staging, out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return out, snapshot.name


def _copy_fsync(source: Path, destination: Path) -> None:
    with open(source, "rb") as src, open(destination, "wb") as dst:
        shutil.copyfileobj(src, dst)
        dst.flush()
        os.fsync(dst.fileno())
