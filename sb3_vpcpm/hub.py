"""Encoder artifacts on the Hugging Face hub: ``hub:ORG/NAME@REVISION`` specs, push and download.

``load_encoder("hub:ORG/NAME@REV")`` and ``vpcpm_policy_kwargs("hub:ORG/NAME@REV")`` come here through
:func:`sb3_vpcpm.artifacts.resolve_encoder_path`. Downloads go into the standard Hugging Face cache
(``HF_HOME`` / ``HF_HUB_CACHE``), through ``huggingface_hub`` only:

- only ``encoder.safetensors``, ``config.json`` and ``README.md`` are ever fetched; a repo that holds only
  pickled weights is refused before anything is downloaded;
- ``encoder.safetensors`` is checked against the sha256 recorded in ``config.json``; a mismatch removes
  the file from the cache and the encoder is not used;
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
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import click
from huggingface_hub import CommitOperationAdd, HfApi, ModelCard, ModelCardData, constants, snapshot_download
from huggingface_hub.errors import (
    HfHubHTTPError,
    LocalEntryNotFoundError,
    RepositoryNotFoundError,
    RevisionNotFoundError,
)
from huggingface_hub.repocard import REGEX_YAML_BLOCK
from huggingface_hub.utils import HFValidationError, validate_repo_id

from sb3_vpcpm.artifacts import (
    CONFIG_NAME,
    HUB_PREFIX,
    MODEL_CARD_NAME,
    WEIGHTS_NAME,
    load_encoder,
    resolve_encoder_path,
    validate_encoder_config,
)
from sb3_vpcpm.fileio import swap_in as _swap_in
from sb3_vpcpm.version import __version__

logger = logging.getLogger(__name__)

LIBRARY_NAME = "sb3-vpcpm"
#: The only files ever downloaded from a repo.
ARTIFACT_FILES = (WEIGHTS_NAME, CONFIG_NAME, MODEL_CARD_NAME)
#: Weight formats that unpickle on load (SB3 ``.zip`` models hold pickled parameters too).
PICKLE_SUFFIXES = (".bin", ".pt", ".pth", ".pkl", ".pickle", ".ckpt", ".joblib", ".zip")
BASE_TAGS = ("reinforcement-learning", "stable-baselines3", "dm-control", "vpcpm", "pixel-encoder")
_COMMIT_RE = re.compile(r"[0-9a-f]{40}")
_CARD_START = "<!-- sb3-vpcpm:card:start (generated from config.json by `sb3-vpcpm push`) -->"
_CARD_END = "<!-- sb3-vpcpm:card:end -->"


def parse_hub_spec(spec: str | os.PathLike[str]) -> tuple[str, str | None]:
    """Split ``"hub:ORG/NAME@REVISION"`` into ``("ORG/NAME", "REVISION")``.

    :param spec: the spec; ``@REVISION`` may be left out (the ``main`` branch, unpinned)
    :return: the repo id and the revision (None when left out)
    """
    text = os.fspath(spec)
    usage = "expected 'hub:ORG/NAME@REVISION' (REVISION: a 40-hex commit to pin, or a branch or tag)"
    if not text.startswith(HUB_PREFIX):
        raise ValueError(f"{text!r} is not a hub spec: {usage}.")
    repo_id, at, revision = text[len(HUB_PREFIX) :].partition("@")
    if repo_id.count("/") != 1 or not all(repo_id.split("/")):
        raise ValueError(f"{text!r}: the repo must be ORG/NAME, got {repo_id!r}; {usage}.")
    try:
        validate_repo_id(repo_id)
    except HFValidationError as exc:
        raise ValueError(f"{text!r}: {repo_id!r} is not a valid hub repo id ({exc}); {usage}.") from None
    if at and (not revision or any(char.isspace() for char in revision)):
        raise ValueError(f"{text!r}: empty or malformed revision {revision!r} after '@'; {usage}.")
    return repo_id, (revision if at else None)


def is_pinned(revision: str | None) -> bool:
    """Whether a revision is a full commit sha (immutable), as opposed to a branch or tag."""
    return revision is not None and _COMMIT_RE.fullmatch(revision) is not None


def resolve(spec: str | os.PathLike[str]) -> Path:
    """Local folder of a hub encoder artifact, downloaded into the Hugging Face cache if needed.

    A pinned spec found complete and verified in the cache makes no network call; a branch or tag makes
    one metadata call (the repo's file list), then downloads what the cache lacks. With ``HF_HUB_OFFLINE=1``
    only the cache is used.

    :param spec: ``"hub:ORG/NAME@REVISION"``
    :return: the snapshot folder in the cache (holds ``encoder.safetensors`` and ``config.json``)
    :raises ValueError: malformed spec, unknown repo or revision, a repo that is not an encoder artifact
        or holds only pickled weights, a sha256 mismatch
    :raises FileNotFoundError: offline with a cold cache
    :raises ConnectionError: the hub (``HF_ENDPOINT``) cannot be reached or the download broke off
    """
    spec = os.fspath(spec)
    repo_id, revision = parse_hub_spec(spec)
    offline = bool(constants.HF_HUB_OFFLINE)
    if offline or is_pinned(revision):
        cached = _cached_snapshot(repo_id, revision)
        if cached is not None and _verified_or_evicted(cached, spec) is None:
            return cached
        if offline:
            raise _offline_error(spec, repo_id, revision, evicted=cached is not None)
    try:
        _check_repo_files(repo_id, revision, spec)
    except ConnectionError:
        # Like huggingface_hub itself: an unreachable hub falls back to what the cache has for a branch.
        cached = None if is_pinned(revision) else _cached_snapshot(repo_id, revision)
        if cached is None or _verified_or_evicted(cached, spec) is not None:
            raise
        logger.warning("%s: the hub at %s is unreachable; using the cached commit %s.", spec, _endpoint(), cached.name)
        return cached
    problem = None
    # A second download repairs a corrupted cache entry or a transfer altered on the way; a repo whose
    # config disagrees with its own weights fails both times.
    for _ in range(2):
        folder = _download_snapshot(repo_id, revision, spec)
        problem = _verified_or_evicted(folder, spec)
        if problem is None:
            _log_resolution(spec, repo_id, revision, folder.name)
            return folder
    raise ValueError(
        f"{problem} It failed twice, so the repo itself is inconsistent (or something between you and "
        f"{_endpoint()} alters downloads): ask its author to re-push it with `sb3-vpcpm push`."
    )


def download_encoder(spec: str | os.PathLike[str], out: str | os.PathLike[str], *, overwrite: bool = False) -> Path:
    """Download a hub encoder artifact and copy its files into a folder of your own.

    :param spec: ``"hub:ORG/NAME@REVISION"``
    :param out: destination folder; it must not exist or be empty, unless ``overwrite``
    :param overwrite: replace an existing artifact folder at ``out``
    :return: the folder
    """
    return _download_to(spec, out, overwrite=overwrite)[0]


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
    ``encoder.safetensors``, ``config.json`` and ``README.md``; the card is generated from ``config.json``
    (see :func:`make_model_card`), or, if the folder has a ``README.md``, that card with the hub metadata
    and the usage section updated. The local folder is not modified.

    :param path: local artifact folder
    :param repo_id: ``ORG/NAME`` (created if missing)
    :param revision: branch to commit to (created from ``main`` if missing); default ``main``
    :param private: create the repo private (an existing repo keeps its visibility)
    :param commit_message: default ``"Upload sb3-vpcpm encoder (<objective>, <task>)"``
    :param token: hub token with write access; default the saved login or ``HF_TOKEN``
    :param api: the ``HfApi`` to use (default ``HfApi(token=token)``)
    :return: the commit sha; load it pinned with ``"hub:<repo_id>@<sha>"``
    """
    if os.fspath(path).startswith(HUB_PREFIX):
        raise ValueError(f"push_encoder uploads a local artifact folder, got the hub spec {os.fspath(path)!r}.")
    parse_hub_spec(f"{HUB_PREFIX}{repo_id}")
    if revision is not None and (is_pinned(revision) or not revision.strip()):
        raise ValueError(f"revision must be a branch name to commit to, got {revision!r}.")
    _, config = load_encoder(path)
    folder = resolve_encoder_path(path)
    weights, config_bytes = (folder / WEIGHTS_NAME).read_bytes(), (folder / CONFIG_NAME).read_bytes()
    if hashlib.sha256(weights).hexdigest() != config["weights_sha256"]:
        raise ValueError(f"{folder / WEIGHTS_NAME} changed while it was being pushed; push again.")
    readme = folder / MODEL_CARD_NAME
    card = make_model_card(config, repo_id, revision, existing=readme.read_text() if readme.is_file() else None)
    operations = [
        CommitOperationAdd(path_in_repo=WEIGHTS_NAME, path_or_fileobj=weights),
        CommitOperationAdd(path_in_repo=CONFIG_NAME, path_or_fileobj=config_bytes),
        CommitOperationAdd(path_in_repo=MODEL_CARD_NAME, path_or_fileobj=card.encode()),
    ]
    message = commit_message or f"Upload sb3-vpcpm encoder ({_objective(config)}, {_task_name(config) or 'pixels'})"
    api = api if api is not None else HfApi(token=token, library_name=LIBRARY_NAME, library_version=__version__)
    try:
        api.create_repo(repo_id, private=private, exist_ok=True)
        if revision not in (None, constants.DEFAULT_REVISION):
            api.create_branch(repo_id, branch=revision, exist_ok=True)
        commit = api.create_commit(repo_id, operations=operations, commit_message=message, revision=revision)
    except HfHubHTTPError as exc:
        status = getattr(exc.response, "status_code", None)
        if status in (401, 403):
            raise PermissionError(
                f"The hub at {_endpoint()} refused the push to {repo_id} ({status}): log in with a token that can "
                f"write to {repo_id!r} (`hf auth login`, or set HF_TOKEN)."
            ) from exc
        raise ConnectionError(f"Pushing to {repo_id} at {_endpoint()} failed: {exc}") from exc
    except Exception as exc:
        if not _is_http_error(exc):
            raise
        raise ConnectionError(f"Pushing to {repo_id} at {_endpoint()} failed ({type(exc).__name__}: {exc}); "
                              "check your connection and HF_ENDPOINT.") from exc
    logger.info("Pushed %s to %s: %s", folder, repo_id, getattr(commit, "commit_url", commit))
    return str(commit.oid)


def make_model_card(
    config: Mapping[str, Any], repo_id: str, revision: str | None = None, *, existing: str | None = None
) -> str:
    """The ``README.md`` of a hub artifact: hub metadata (YAML front matter) and a card built from its config.

    The card lists task, objective, data, iterations, batch size, hardware, precision, wall time, the
    probe's R^2 against a random encoder, how to use the encoder in three lines, and the license.
    ``config["probe"]`` is read as ``{"r2_mean": float, "random_r2_mean": float}`` (nested
    ``{"encoder": {"r2_mean": ...}, "random": {...}}`` works too). With ``existing`` (the artifact's own
    card, e.g. the one ``sb3-vpcpm pretrain`` writes), its metadata is merged and its text kept below the
    generated card; a card made by this function is updated in place (the generated block between the
    ``sb3-vpcpm:card`` markers is replaced), so calling it again gives the same card.

    :param config: the artifact's ``config.json``
    :param repo_id: ``ORG/NAME`` the card is for
    :param revision: branch the usage lines point at (default ``main``)
    :param existing: text of a card to update
    :return: the card text
    """
    spec = f"{HUB_PREFIX}{repo_id}@{revision or constants.DEFAULT_REVISION}"
    generated = f"{_CARD_START}\n{_card_body(config, spec, repo_id)}{_CARD_END}"
    base = ModelCardData(library_name=LIBRARY_NAME, license="mit", pipeline_tag="reinforcement-learning")
    if existing is None:
        card = ModelCard(f"---\n{base.to_yaml()}\n---\n{generated}\n")
    else:
        has_metadata = REGEX_YAML_BLOCK.search(existing) is not None
        card = ModelCard(existing if has_metadata else f"---\n{base.to_yaml()}\n---\n{existing}")
        start, end = card.text.find(_CARD_START), card.text.find(_CARD_END)
        if 0 <= start < end:
            card.text = card.text[:start] + generated + card.text[end + len(_CARD_END) :]
        elif card.text.strip():
            card.text = f"{generated}\n\n## Notes from the artifact folder\n\n{_demote_headings(card.text.strip())}\n"
        else:
            card.text = f"{generated}\n"
    data: ModelCardData = card.data
    data.library_name = LIBRARY_NAME
    data.license = data.license or "mit"
    data.pipeline_tag = data.pipeline_tag or "reinforcement-learning"
    data.tags = list(dict.fromkeys([*(data.tags or []), *BASE_TAGS, *_task_tags(config)]))
    return str(card)


@click.command("push")
@click.argument("path", type=click.Path(exists=True, file_okay=False))
@click.option("--repo", "repo_id", required=True, help="Hub repo ORG/NAME (created if missing).")
@click.option("--revision", default=None, help="Branch to commit to (created if missing).  [default: main]")
@click.option("--private", is_flag=True, help="Create the repo private.")
@click.option("--message", "commit_message", default=None, help="Commit message.")
def push_command(path: str, repo_id: str, revision: str | None, private: bool, commit_message: str | None) -> None:
    """Upload the encoder artifact at PATH to the Hugging Face hub, with a generated model card."""
    try:
        sha = push_encoder(path, repo_id, revision=revision, private=private, commit_message=commit_message)
    except (ValueError, OSError) as exc:
        raise click.ClickException(str(exc)) from exc
    click.echo(f"Pushed {path} to {_endpoint()}/{repo_id} (commit {sha}).")
    click.echo(f"Use it pinned: vpcpm_policy_kwargs(\"{HUB_PREFIX}{repo_id}@{sha}\")")


@click.command("download")
@click.argument("spec")
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Folder to copy the artifact into.")
@click.option("--overwrite", is_flag=True, help="Replace an existing artifact folder at --out.")
def download_command(spec: str, out: str, overwrite: bool) -> None:
    """Download the encoder artifact SPEC (hub:ORG/NAME@REVISION) into the cache and copy it to --out."""
    try:
        folder, commit = _download_to(spec, out, overwrite=overwrite)
    except (ValueError, OSError) as exc:
        raise click.ClickException(str(exc)) from exc
    repo_id, revision = parse_hub_spec(spec)
    click.echo(f"Downloaded {spec} (commit {commit}) to {folder}.")
    if not is_pinned(revision):
        click.echo(f"Pin it for reproducible runs: {HUB_PREFIX}{repo_id}@{commit}")


# --- resolution ---------------------------------------------------------------------------------------------


def _endpoint() -> str:
    return constants.ENDPOINT


def _is_http_error(exc: BaseException) -> bool:
    # huggingface_hub raises its HTTP client's exceptions as they are (httpx2 in 2.x, httpx in 1.x, requests
    # before, whose errors are OSError): recognise them without importing a client it may not use.
    if isinstance(exc, OSError):
        return exc.errno is None  # an errno means a local I/O error (disk full, permissions), not the network
    return any(cls.__module__.split(".")[0] in ("httpx", "httpx2") for cls in type(exc).__mro__)


def _cached_snapshot(repo_id: str, revision: str | None) -> Path | None:
    try:
        folder = Path(snapshot_download(repo_id, revision=revision, allow_patterns=list(ARTIFACT_FILES),
                                        local_files_only=True))
    except LocalEntryNotFoundError:
        return None
    if not (folder / WEIGHTS_NAME).is_file() or not (folder / CONFIG_NAME).is_file():
        return None
    return folder


def _offline_error(spec: str, repo_id: str, revision: str | None, *, evicted: bool) -> FileNotFoundError:
    state = ("was corrupted in the cache and has been removed" if evicted
             else f"is not in the Hugging Face cache ({constants.HF_HUB_CACHE})")
    return FileNotFoundError(
        f"{spec} (repo {repo_id}, revision {revision or constants.DEFAULT_REVISION}) {state}, and HF_HUB_OFFLINE=1 "
        f"forbids downloading it. Run once online: `sb3-vpcpm download {spec} --out DIR` (it fills the cache), "
        "or unset HF_HUB_OFFLINE."
    )


def _check_repo_files(repo_id: str, revision: str | None, spec: str) -> None:
    """Refuse, before any download, a repo that is not an encoder artifact or holds only pickled weights."""
    api = HfApi(library_name=LIBRARY_NAME, library_version=__version__)
    try:
        info = api.model_info(repo_id, revision=revision, files_metadata=False, timeout=constants.HF_HUB_ETAG_TIMEOUT)
    except Exception as exc:
        raise _hub_error(exc, spec, repo_id, revision) from exc
    files = sorted(sibling.rfilename for sibling in info.siblings or [])
    pickled = [name for name in files if name.lower().endswith(PICKLE_SUFFIXES)]
    if WEIGHTS_NAME not in files and pickled:
        raise ValueError(
            f"{spec} is refused: the repo holds only pickled weights ({', '.join(pickled)}) and no {WEIGHTS_NAME}. "
            "sb3_vpcpm never downloads or loads pickle files, since unpickling can run arbitrary code. Ask the "
            f"author to publish the encoder as safetensors (`sb3-vpcpm push`), or pick another repo."
        )
    missing = [name for name in (WEIGHTS_NAME, CONFIG_NAME) if name not in files]
    if missing:
        raise ValueError(
            f"{spec} is not an sb3_vpcpm encoder artifact: the repo lacks {', '.join(missing)} (it has: "
            f"{', '.join(files) or 'no files'}). Artifacts are published with `sb3-vpcpm push`."
        )


def _hub_error(exc: BaseException, spec: str, repo_id: str, revision: str | None) -> BaseException:
    endpoint = _endpoint()
    if isinstance(exc, RevisionNotFoundError):
        return ValueError(f"{spec}: repo {repo_id} at {endpoint} has no revision {revision!r}; use a branch, tag "
                          "or full commit sha from its history.")
    if isinstance(exc, RepositoryNotFoundError):
        return ValueError(f"{spec}: no model repo {repo_id} at {endpoint}, or it is private or gated and no valid "
                          "token was sent (`hf auth login`, or set HF_TOKEN).")
    if isinstance(exc, LocalEntryNotFoundError) or _is_http_error(exc):
        status = getattr(getattr(exc, "response", None), "status_code", None)
        answer = f"answered HTTP {status}" if status else f"could not be reached ({type(exc).__name__}: {exc})"
        return ConnectionError(
            f"Downloading {spec} (repo {repo_id}) failed: the hub at {endpoint} {answer}. Check your connection "
            "and HF_ENDPOINT; partial downloads are discarded, so running again is safe. Once downloaded, the "
            "artifact also loads with HF_HUB_OFFLINE=1."
        )
    return exc


def _download_snapshot(repo_id: str, revision: str | None, spec: str) -> Path:
    try:
        return Path(snapshot_download(repo_id, revision=revision, allow_patterns=list(ARTIFACT_FILES),
                                      library_name=LIBRARY_NAME, library_version=__version__))
    except Exception as exc:
        error = _hub_error(exc, spec, repo_id, revision)
        if error is exc:
            raise
        raise error from exc


def _verified_or_evicted(folder: Path, spec: str) -> str | None:
    """None if the snapshot's weights match its config; else remove them from the cache and say why.

    A config that is valid JSON but not an encoder config raises: downloading again cannot fix it.
    """
    try:
        config = json.loads((folder / CONFIG_NAME).read_bytes())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        problem = f"{spec}: {CONFIG_NAME} (commit {folder.name}) is not valid JSON ({exc})."
    else:
        validate_encoder_config(config, source=f"{spec} {CONFIG_NAME} (commit {folder.name})")
        digest = _sha256(folder / WEIGHTS_NAME)
        if digest == config["weights_sha256"]:
            return None
        problem = (f"{spec}: {WEIGHTS_NAME} (commit {folder.name}) has sha256 {digest}, but {CONFIG_NAME} records "
                   f"{config['weights_sha256']}; the file was removed from the cache and is not used.")
    logger.warning(problem)
    _evict(folder)
    return problem


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as file:
        for block in iter(lambda: file.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _evict(folder: Path) -> None:
    """Remove a snapshot's weights and config (and the blobs they link to) so the next call downloads them."""
    blobs = (folder.parent.parent / "blobs").resolve()
    for name in (WEIGHTS_NAME, CONFIG_NAME):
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


def _download_to(spec: str | os.PathLike[str], out: str | os.PathLike[str], *, overwrite: bool) -> tuple[Path, str]:
    spec = os.fspath(spec)
    parse_hub_spec(spec)
    out = Path(out).expanduser().absolute()
    if out.exists():
        if not out.is_dir():
            raise FileExistsError(f"{out} is a file; choose a folder for --out.")
        if any(out.iterdir()) and not overwrite:
            raise FileExistsError(f"{out} exists and is not empty; pass overwrite=True (--overwrite) to replace it.")
        if any(out.iterdir()) and not (out / CONFIG_NAME).is_file():
            # Replacing means deleting the folder: never do that to something that is not an artifact.
            raise FileExistsError(f"{out} is not an encoder artifact folder, so it is not replaced; choose another.")
    snapshot = resolve(spec)
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        for name in ARTIFACT_FILES:
            if (snapshot / name).is_file():
                _copy_fsync(snapshot / name, staging / name)
        load_encoder(staging)  # the copy, not only the cache, must verify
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


def _pixel_spec(config: Mapping[str, Any]) -> dict[str, Any]:
    spec = config.get("pixel_spec")
    return dict(spec) if isinstance(spec, Mapping) else {}


def _task_name(config: Mapping[str, Any]) -> str | None:
    spec = _pixel_spec(config)
    return f"{spec['domain']}-{spec['task']}" if spec.get("domain") and spec.get("task") else None


def _task_tags(config: Mapping[str, Any]) -> list[str]:
    spec = _pixel_spec(config)
    return [tag for tag in (spec.get("domain"), _task_name(config)) if tag]


def _objective(config: Mapping[str, Any]) -> str:
    objective = config.get("objective", "unknown")
    if isinstance(objective, Mapping):
        objective = objective.get("name", "unknown")
    return str(objective)


def _number(value: Any) -> float | None:
    return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else None


def _mean_r2(entry: Any) -> float | None:
    if isinstance(entry, Mapping):
        for key in ("r2_mean", "mean_r2", "mean", "r2"):
            if _number(entry.get(key)) is not None:
                return _number(entry.get(key))
        return None
    return _number(entry)


def _probe_summary(probe: Any) -> str | None:
    if not isinstance(probe, Mapping):
        return None
    encoder = _mean_r2(probe.get("encoder", probe))
    random = _mean_r2(probe.get("random"))
    if random is None:
        random = _number(probe.get("random_r2_mean", probe.get("random_mean_r2")))
    if encoder is None:
        return None
    versus = "" if random is None else f" vs {random:.3f} for a random encoder of the same architecture"
    return f"{encoder:.3f}{versus}: mean over state dimensions, ridge probe on held-out episodes"


def _describe(value: Any) -> str:
    if isinstance(value, Mapping):
        return ", ".join(f"{key} {_describe(item)}" for key, item in value.items() if not isinstance(item, Mapping))
    if isinstance(value, (list, tuple)):
        return ", ".join(_describe(item) for item in value)
    return str(value)


def _setting(config: Mapping[str, Any], key: str) -> Any:
    """A training setting, at the top level of the config or in its ``training`` / ``hyperparameters``."""
    if key in config:
        return config[key]
    for section in ("training", "hyperparameters"):
        nested = config.get(section)
        if isinstance(nested, Mapping) and key in nested:
            return nested[key]
    return None


def _hardware(config: Mapping[str, Any]) -> str | None:
    device, name = config.get("device"), _setting(config, "device_name")
    if device is None:
        return name
    return f"{device} ({name})" if name and name != device else str(device)


def _dataset_summary(dataset: Any) -> Any:
    """What the data was, without local paths (a public card should not show someone's home folder)."""
    if not isinstance(dataset, Mapping):
        return dataset
    parts = [f"{key} {_describe(dataset[key])}" for key in ("transitions", "episodes", "task", "policy")
             if key in dataset]
    fingerprint = dataset.get("fingerprint") or dataset.get("manifest_sha256")
    if fingerprint:
        parts.append(f"fingerprint {str(fingerprint)[:16]}")
    return ", ".join(parts)


def _card_rows(config: Mapping[str, Any]) -> list[tuple[str, str]]:
    spec = _pixel_spec(config)
    architecture = config.get("architecture", {})
    shape = "x".join(str(size) for size in architecture.get("observation_shape", []))
    rows = [("Task", _task_name(config) or "unknown")]
    if spec:
        rows.append(("Pixels", ", ".join(f"{key} {spec[key]}" for key in
                                         ("image_size", "frame_stack", "action_repeat", "camera_id", "render_profile")
                                         if key in spec)))
    rows.append(("Encoder", f"input {shape} uint8 frames, {architecture.get('features_dim')} features, "
                            f"{architecture.get('n_layers')} conv layers x {architecture.get('n_filters')} filters"))
    rows.append(("Objective", _objective(config)))
    for label, value in (("Data", _dataset_summary(config.get("dataset"))),
                         ("Iterations", config.get("iterations")),
                         ("Batch size", _setting(config, "batch_size")),
                         ("Hardware", _hardware(config)),
                         ("Wall time (s)", _setting(config, "wall_time_s"))):
        if value not in (None, "", {}):
            rows.append((label, _describe(value)))
    precision = config.get("precision")
    dtype = config.get("weights_dtype")
    stored = f"weights stored as {dtype}" + ("" if dtype == "float32" else " (cast to float32 when loaded)")
    rows.append(("Precision", f"trained in {_describe(precision)}, {stored}" if precision else stored))
    rows.append(("Probe R^2", _probe_summary(config.get("probe")) or "not measured (`sb3-vpcpm probe`)"))
    rows.append(("License", "MIT"))
    return [(label, value.replace("|", "\\|")) for label, value in rows]


def _card_body(config: Mapping[str, Any], spec: str, repo_id: str) -> str:
    task = _task_name(config) or "DeepMind Control pixels"
    table = "\n".join(f"| {label} | {value} |" for label, value in _card_rows(config))
    return (
        f"# VPCPM pixel encoder: {task} ({_objective(config)})\n\n"
        "A pretrained convolutional pixel encoder for Stable-Baselines3 agents on DeepMind Control, made with "
        "[sb3-vpcpm](https://pypi.org/project/sb3-vpcpm/) (VPCPM: visual pretraining via a contrastive predictive "
        "model, Luu et al., Sensors 2022). It was pretrained offline on reward-free random-policy data.\n\n"
        f"| | |\n|---|---|\n{table}\n\n"
        "## How to use\n\n"
        "```python\n"
        "from stable_baselines3 import SAC\n"
        "from sb3_vpcpm import make_dmc_env, vpcpm_policy_kwargs\n"
        f'model = SAC("CnnPolicy", {_env_call(config)}, policy_kwargs=vpcpm_policy_kwargs("{spec}"))\n'
        "```\n\n"
        f"Pin a commit for reproducible runs: `{HUB_PREFIX}{repo_id}@<commit sha>` (\"Files and versions\" lists "
        f"them). The files go to the Hugging Face cache and are checked against the sha256 in `{CONFIG_NAME}`; "
        f"once cached, `HF_HUB_OFFLINE=1` works. `sb3-vpcpm download {spec} --out DIR` copies them into a "
        "folder.\n\n"
        "## Files\n\n"
        f"- `{WEIGHTS_NAME}`: the encoder's state dict (safetensors, no pickle), sha256 "
        f"`{config.get('weights_sha256')}`, verified on every load\n"
        f"- `{CONFIG_NAME}`: architecture, pixel spec of the pretraining data, objective, dataset and training "
        "settings\n\n"
        "## License\n\nMIT\n"
    )


def _demote_headings(text: str) -> str:
    """Nest another card's headings under ours (two levels down), leaving code blocks alone."""
    lines, in_code = [], False
    for line in text.splitlines():
        if line.lstrip().startswith("```"):
            in_code = not in_code
        lines.append(f"##{line}" if line.startswith("#") and not in_code else line)
    return "\n".join(lines)


def _env_call(config: Mapping[str, Any]) -> str:
    from sb3_vpcpm.envs import default_action_repeat, default_camera_id

    spec = _pixel_spec(config)
    if not spec.get("domain") or not spec.get("task"):
        return 'make_dmc_env("cartpole", "swingup")'
    defaults = {"image_size": 84, "frame_stack": 3, "render_profile": "paper",
                "action_repeat": default_action_repeat(spec["domain"]), "camera_id": default_camera_id(spec["domain"])}
    extra = "".join(f", {key}={json.dumps(spec[key])}" for key, default in defaults.items()
                    if key in spec and spec[key] != default)
    return f'make_dmc_env("{spec["domain"]}", "{spec["task"]}"{extra})'
