"""Train, resume and evaluate RAD/DrQ agents on DMC pixels: the ``sb3-vpcpm train`` / ``evaluate`` jobs.

A run folder holds everything about one run, and nothing in it needs unpickling to be read:

- ``run.json``: task, algo, mode, encoder (spec, label, sha256), seed, the effective settings, eval protocol,
  wall time (over all sessions, counted up to each checkpoint) and the folder's size
- ``eval.csv``: the paper's evaluation protocol (:class:`~sb3_vpcpm.callbacks.PaperEvalCallback`)
- ``tb/``: TensorBoard logs
- ``checkpoint/``: an agent folder with optimizers and the filled part of the replay buffer
  (:func:`sb3_vpcpm.agents.save_agent`), every ``checkpoint_every`` env steps, to resume; dropped when the run
  ends unless ``keep_buffer``
- ``agent/``: the final agent folder (``sb3-vpcpm evaluate`` loads it); with ``sb3_zip``, ``model.zip``: the same
  agent as an SB3 zip, for SB3 users (``RAD.load``); this package opens a zip only when told to trust it
  (``--trust-pickle``)
- ``results.md`` and ``curves.png``: the run's table and learning curve

:func:`train_agent` goes in steps: settings -> envs -> model (new or resumed) -> run -> finalize.
:func:`export_run` turns a finished run into a shared agent folder (``sb3-vpcpm export``): the final agent's
weights, its evaluation, learning curve, a GIF of one episode and a model card, ready for ``sb3-vpcpm push``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import logging
import os
import shutil
import tempfile
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import CallbackList
from stable_baselines3.common.vec_env import VecCheckNan, VecEnv

from sb3_vpcpm import hub
from sb3_vpcpm.agent_format import CONFIG_NAME, CURVES_NAME, EPISODE_NAME, with_encoder_source
from sb3_vpcpm.agents import (
    ALGO_CLASSES,
    agent_config,
    check_replaceable,
    load_agent,
    read_agent_config,
    referenced_artifact,
    referenced_encoder,
    round_weights,
    save_agent,
)
from sb3_vpcpm.algorithms import PixelSAC
from sb3_vpcpm.artifact_format import ARTIFACT_FORMAT
from sb3_vpcpm.artifacts import HUB_PREFIX, read_encoder_config
from sb3_vpcpm.callbacks import CheckpointCallback, PaperEvalCallback, ProgressCallback, read_eval_csv
from sb3_vpcpm.envs import MAX_IMAGE_SIZE, PixelSpec, default_camera_id, make_dmc_vec_env, parse_task
from sb3_vpcpm.errors import (
    AlreadyExistsError,
    IncompatibleError,
    InvalidArgumentError,
    MissingDependencyError,
    NotFoundError,
)
from sb3_vpcpm.fileio import (
    atomic_write_bytes,
    declared_format,
    exclusive,
    recover_swapped,
    remove,
    write_leftovers,
)
from sb3_vpcpm.precision import resolve_device
from sb3_vpcpm.report import build_report
from sb3_vpcpm.run_format import (
    EVAL_SEED_OFFSET,
    MAX_ENV_STEPS,
    MAX_EVAL_EPISODES,
    MAX_SEED,
    MODES,
    RESUMED_FIELDS,
    RUN_FILE,
    RUN_FORMAT,
    RunRecord,
    parse_run_record,
    read_run_record,
    write_run_record,
)
from sb3_vpcpm.serialization import weights_torch_dtype
from sb3_vpcpm.settings import ALGOS, VIDEO_SIZE, AgentSettings, paper_settings
from sb3_vpcpm.torch_layers import VPCPMExtractor, vpcpm_policy_kwargs
from sb3_vpcpm.version import __version__

logger = logging.getLogger("sb3_vpcpm")

CHECKPOINT_DIR = "checkpoint"
AGENT_DIR = "agent"
SB3_ZIP = "model.zip"
#: Everything a run writes into its folder: the only names ``overwrite`` deletes.
RUN_OUTPUTS = (RUN_FILE, "eval.csv", "tb", CHECKPOINT_DIR, AGENT_DIR, SB3_ZIP, "results.md", "curves.png")


def save_checkpoint(model: PixelSAC, folder: str | os.PathLike[str], wall_time_s: float | None = None,
                    pending_gradient_steps: int = 0) -> None:
    """The model, its optimizers and the filled part of its replay buffer, without pickle
    (:func:`sb3_vpcpm.agents.save_agent`): written next to ``folder``, fsynced, swapped in. Weights that are not
    finite are refused (:class:`~sb3_vpcpm.errors.TrainingDivergedError`), so the previous checkpoint stays
    the last good state.

    :param wall_time_s: the run's training time up to this checkpoint (recorded in its ``config.json``, where a
        resume continues the count from: the time a killed session spent after its last checkpoint is not kept,
        as its work is not)
    :param pending_gradient_steps: saved at the end of a rollout, before the gradient steps SB3 makes after it:
        their number, which the model loaded from it makes first
        (:attr:`~sb3_vpcpm.algorithms.PixelSAC.pending_gradient_steps`), so a resumed run makes the updates of an
        uninterrupted one
    """
    model.check_finite_weights(", so they were not saved")
    metadata: dict[str, Any] = {} if wall_time_s is None else {"wall_time_s": wall_time_s}
    if pending_gradient_steps:
        metadata["pending_gradient_steps"] = int(pending_gradient_steps)
    save_agent(model, folder, optimizers=True, replay_buffer=True, metadata=metadata or None)


def encoder_label(spec: str | None) -> str:
    """Short label of an encoder spec for tables: ``none`` -> ``scratch``, a folder -> its name."""
    if spec is None:
        return "scratch"
    return spec.split("/")[-1].split("@")[0] if spec.startswith("hub:") else Path(spec).name


def default_label(algo: str, mode: str, encoder: str | None) -> str:
    """``"RAD finetune scratch"``; a frozen random encoder is labelled as the control it is."""
    if encoder is None and mode == "frozen":
        return f"{algo.upper()} frozen random (control)"
    return f"{algo.upper()} {mode} {encoder_label(encoder)}"


@dataclass
class _Envs:
    train: VecEnv
    eval: VecEnv

    def close(self) -> None:
        self.train.close()
        self.eval.close()


def is_run_folder(path: Path) -> bool:
    """Whether ``path`` holds a ``run.json`` that ``sb3-vpcpm train`` wrote."""
    return declared_format(path / RUN_FILE) == RUN_FORMAT


def clear_run_folder(out: Path) -> None:
    """Delete what a run wrote in ``out`` (:data:`RUN_OUTPUTS` and its staging leftovers), nothing else; refuse a
    folder that is not recognisably a run folder of this package."""
    if not is_run_folder(out):
        raise AlreadyExistsError(
            f"{out} is not a run folder of sb3-vpcpm train (it has no {RUN_FILE} written by it), so --overwrite does "
            "not delete anything in it; choose another --out."
        )
    for path in [*(out / name for name in RUN_OUTPUTS), *write_leftovers(out, RUN_OUTPUTS)]:
        if path.exists() or path.is_symlink():
            remove(path)


def _checkpoint_steps(folder: Path) -> int | None:
    """Agent steps of a complete checkpoint folder, None for anything else."""
    try:
        config = read_agent_config(folder)
        if all((folder / name).is_file() for name in config.files):
            return config.counters.num_timesteps
    except (OSError, ValueError, KeyError, TypeError):
        pass
    return None


def run_settings(task: str, algo: str, algo_overrides: dict[str, Any] | None = None,
                 policy_overrides: dict[str, Any] | None = None) -> AgentSettings:
    """The settings :func:`train_agent` runs ``algo`` on ``task`` with, given these overrides (what its ``run.json``
    records as ``settings``)."""
    return _settings(parse_task(task)[0], algo, dict(algo_overrides or {}), dict(policy_overrides or {}))[0]


def recorded_settings(settings: dict[str, Any], source: str) -> dict[str, Any]:
    """A run record's settings as this release reads them: a setting added after the record was written takes the
    value it had before (its default), so a run recorded without it is the run that had it."""
    return AgentSettings.from_dict(settings, source).to_dict()


def _normalised(resumed: dict[str, Any], out: Path) -> dict[str, Any]:
    """``resumed`` with its settings as this release reads them: a setting added after the record was written takes
    the value it had before (its default), so a run recorded without it is the run that had it."""
    settings = resumed.get("settings")
    if isinstance(settings, dict):
        resumed = {**resumed, "settings": recorded_settings(settings, f"{out / 'run.json'}: settings")}
    return resumed


def _check_resumable(out: Path, record: RunRecord, extend: bool) -> RunRecord:
    """The recorded run, after checking that ``record`` asks for the same run (refusing a mismatch by name)."""
    if not is_run_folder(out):
        raise NotFoundError(f"--resume: {out} is not a run folder of sb3-vpcpm train.")
    # A crash between swap_in's two renames left the last checkpoint aside: put back the most advanced complete one
    # (the rest of what interrupted writes left is deleted once the run is known to be this one).
    if recover_swapped(out / CHECKPOINT_DIR, _checkpoint_steps):
        logger.warning("%s: put back the checkpoint an interrupted save had set aside.", out / CHECKPOINT_DIR)
    saved = read_run_record(out)
    before, asked = _normalised(saved.resumed(), out), _normalised(record.resumed(), out)
    differ = [key for key in RESUMED_FIELDS if before[key] != asked[key]]
    if differ:
        details = "; ".join(_differences(key, before[key], asked[key]) for key in differ)
        raise IncompatibleError(
            f"--resume: {out} is another run ({details}). Resume with the same options, or train into "
            "another --out.")
    if record.env_steps != saved.env_steps:
        if record.env_steps < saved.env_steps or not extend:
            raise IncompatibleError(f"--resume: {out} was started for {saved.env_steps} env steps, now "
                                    f"{record.env_steps}; pass --extend to train it further (the same run, more "
                                    "steps).")
    if not (out / CHECKPOINT_DIR / "config.json").is_file():
        raise NotFoundError(
            f"--resume: {out} has no checkpoint ({out / CHECKPOINT_DIR}): a finished run drops its replay buffer; "
            "train with --keep-buffer to be able to extend it."
        )
    return saved


_ABSENT = object()


def _differences(key: str, saved: Any, asked: Any) -> str:
    """``key: the run has A, now B``, for each differing entry of a dict (``settings.batch_size: ...``)."""
    if isinstance(saved, dict) and isinstance(asked, dict):
        return "; ".join(_differences(f"{key}.{name}", saved.get(name, _ABSENT), asked.get(name, _ABSENT))
                         for name in dict.fromkeys([*saved, *asked])
                         if saved.get(name, _ABSENT) != asked.get(name, _ABSENT))
    return f"{key}: the run has {'no such entry' if saved is _ABSENT else repr(saved)}, now " + (
        "no such entry" if asked is _ABSENT else repr(asked))


def _prepare_out(out: Path, resume: bool, overwrite: bool, record: RunRecord, extend: bool) -> RunRecord | None:
    """The recorded run when resuming (checked against ``record``), None for a new run; refuse to clobber."""
    if resume and overwrite:
        raise InvalidArgumentError("Pass either --resume or --overwrite, not both.")
    if extend and not resume:
        raise InvalidArgumentError("--extend trains a run further: pass it with --resume (and the larger --env-steps).")
    if out.exists() and not out.is_dir():
        raise AlreadyExistsError(f"--out {out} is a file; choose a folder.")
    if resume:
        if not out.is_dir():
            raise NotFoundError(f"--resume: no run at {out}.")
        saved = _check_resumable(out, record, extend)
        for path in write_leftovers(out, RUN_OUTPUTS):
            remove(path)
        return saved
    if out.exists() and any(out.iterdir()):
        if not is_run_folder(out):
            raise AlreadyExistsError(f"{out} is not empty and is not a run folder of sb3-vpcpm train (it has no "
                                  f"{RUN_FILE} written by it); choose another --out, a new or empty folder.")
        if not overwrite:
            raise AlreadyExistsError(
                f"The run folder {out} exists. Pass --resume to continue it, --overwrite to replace it, or "
                "choose another --out."
            )
        clear_run_folder(out)
    out.mkdir(parents=True, exist_ok=True)
    return None


def _validate(env_steps: int, seed: int, device: str, eval_freq: int, eval_episodes: int,
              checkpoint_every: int | None) -> None:
    checks = (("env_steps", env_steps, 1, MAX_ENV_STEPS), ("seed", seed, 0, MAX_SEED),
              ("eval_freq", eval_freq, 1, MAX_ENV_STEPS), ("eval_episodes", eval_episodes, 1, MAX_EVAL_EPISODES),
              ("checkpoint_every", checkpoint_every or 1, 1, MAX_ENV_STEPS))
    for name, value, low, high in checks:
        if not isinstance(value, int) or isinstance(value, bool) or not low <= value <= high:
            raise InvalidArgumentError(f"{name} must be an integer in [{low}, {high}], got {value!r}.")
    resolve_device(device)


def _settings(domain: str, algo: str, algo_overrides: dict[str, Any], policy_overrides: dict[str, Any]
              ) -> tuple[AgentSettings, dict[str, Any], dict[str, Any]]:
    """The paper's settings with the overrides applied, and the overrides that are not settings (algorithm
    and policy extras such as ``head_precision`` or ``features_extractor_kwargs``)."""
    names = set(AgentSettings.names())
    changes = {k: v for k, v in {**algo_overrides, **policy_overrides}.items() if k in names}
    settings = paper_settings(domain, algo).replace(**changes)
    extra_algo = {k: v for k, v in algo_overrides.items() if k not in names}
    extra_policy = {k: v for k, v in policy_overrides.items() if k not in names}
    return settings, extra_algo, extra_policy


def _make_envs(domain: str, task: str, settings: AgentSettings, render_profile: str, seed: int,
               debug: bool) -> _Envs:
    env_kwargs = dict(settings.env_kwargs(), render_profile=render_profile)
    env = make_dmc_vec_env(domain, task, n_envs=1, seed=seed, **env_kwargs)
    try:
        eval_env = make_dmc_vec_env(domain, task, n_envs=1, seed=seed + EVAL_SEED_OFFSET, **env_kwargs)
    except BaseException:
        env.close()
        raise
    return _Envs(VecCheckNan(env, raise_exception=True) if debug else env, eval_env)


def _new_model(algo: str, envs: _Envs, settings: AgentSettings, encoder: str | None, mode: str, seed: int,
               out: Path, device: str, cache_features: bool, extra_algo: dict[str, Any],
               extra_policy: dict[str, Any], verbose: int) -> PixelSAC:
    extractor_kwargs = dict(extra_policy.pop("features_extractor_kwargs", {}))
    # the settings' policy kwargs are RADSACPolicy's (output_activation among them: vpcpm_policy_kwargs' own would
    # set the extractor's, which the policy then refuses to see differ)
    policy_kwargs = {**vpcpm_policy_kwargs(encoder, freeze=mode == "frozen", features_extractor_kwargs=extractor_kwargs,
                                           **extra_policy), **settings.policy_kwargs()}
    return ALGO_CLASSES[algo](
        "RADSACPolicy", envs.train, policy_kwargs=policy_kwargs, seed=seed, device=device,
        tensorboard_log=str(out / "tb"), cache_features=cache_features and mode == "frozen", verbose=verbose,
        **settings.algo_kwargs(), **extra_algo,
    )


def resume_seed(seed: int | None, num_timesteps: int) -> int:
    """The seed a run resumed after ``num_timesteps`` agent steps continues with: fixed by the checkpoint, and
    unrelated to the seed the run started with."""
    return int(np.random.SeedSequence([seed or 0, num_timesteps]).generate_state(1)[0] % (MAX_SEED + 1))


def _resumed_model(envs: _Envs, out: Path, device: str) -> PixelSAC:
    model = load_agent(out / CHECKPOINT_DIR, envs.train, device=device, replay_buffer=True)
    # load_agent seeded everything (RNGs, action space, env) with the run's seed, as at its start: a resumed run
    # would replay the first episodes' initial states and draws. Seed from (seed, steps done) instead.
    model.set_random_seed(resume_seed(model.seed, model.num_timesteps))
    model.tensorboard_log = str(out / "tb")
    logger.info("Resuming %s at %d agent steps", out, model.num_timesteps)
    return model


def _run_record(domain: str, task: str, algo: str, mode: str, encoder: str | None, config: dict | None,
                settings: AgentSettings, render_profile: str, **fields: Any) -> RunRecord:
    """The record of a new run (``run.json``) of ``task`` on ``encoder`` (``config`` its artifact config); resuming
    must repeat its :meth:`~sb3_vpcpm.run_format.RunRecord.resumed` fields. ``fields``: the rest of
    :class:`~sb3_vpcpm.run_format.RunRecord`'s (``seed``, ``env_steps``, ``eval_freq``, ...)."""
    spec = PixelSpec(domain=domain, task=task, camera_id=default_camera_id(domain), render_profile=render_profile,
                     **settings.env_kwargs())
    return RunRecord(task=f"{domain}-{task}", algo=algo, mode=mode, encoder=encoder,
                     encoder_label=encoder_label(encoder), encoder_weights_sha256=(config or {}).get("weights_sha256"),
                     pixel_spec=spec.to_dict(), settings=settings.to_dict(), package_version=__version__, **fields)


def _learn(model: PixelSAC, envs: _Envs, out: Path, run: RunRecord, *, resuming: bool, checkpoint_every: int,
           progress_bar: bool, wall_before: float) -> float:
    """Train up to the run's ``env_steps``, evaluating and checkpointing as its record says; return the run's wall
    time (``wall_before``, that of the checkpoint resumed from, plus this session's), which each checkpoint
    records."""
    action_repeat = envs.train.get_attr("pixel_spec")[0].action_repeat
    env_steps = run.env_steps

    def save(model: PixelSAC, folder: Path, pending: int) -> None:
        save_checkpoint(model, folder, wall_time_s=wall_before + time.perf_counter() - start,
                        pending_gradient_steps=pending)

    callbacks = [
        PaperEvalCallback(envs.eval, out / "eval.csv", eval_freq=run.eval_freq, n_eval_episodes=run.eval_episodes,
                          action_repeat=action_repeat, verbose=1),
        CheckpointCallback(out / CHECKPOINT_DIR, checkpoint_every, action_repeat, save=save, last=env_steps),
    ]
    if progress_bar:
        callbacks.append(ProgressCallback(env_steps, desc=f"train {run.task}", action_repeat=action_repeat))
    total = -(-env_steps // action_repeat)
    if model.learning_starts >= total and model.num_timesteps < total:
        warnings.warn(f"learning_starts={model.learning_starts} agent steps is not below the run's {total} agent steps "
                      f"({env_steps} env steps at action repeat {action_repeat}): no update will happen. Lower "
                      "--learning-starts or raise --env-steps.", UserWarning, stacklevel=3)
    start = time.perf_counter()
    if total > model.num_timesteps:
        model.learn(total - model.num_timesteps, callback=CallbackList(callbacks), reset_num_timesteps=not resuming,
                    tb_log_name="run")
    return wall_before + time.perf_counter() - start


def folder_bytes(path: Path, exclude: tuple[str, ...] = ()) -> int:
    """Bytes of the files under ``path`` (but the top-level names in ``exclude``)."""
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file() and not p.is_symlink()
               and p.relative_to(path).parts[0] not in exclude)


def _finalize(model: PixelSAC, out: Path, wall: float, keep_buffer: bool, sb3_zip: bool) -> None:
    """The final agent (a pickle-free folder of its weights; an SB3 zip too with ``sb3_zip``), the checkpoint
    kept only with ``keep_buffer``, the report, and ``run.json`` with the run's wall time ``wall`` and the
    folder's size."""
    model.check_finite_weights(", so they were not saved")
    meta = read_run_record(out)
    save_agent(model, out / AGENT_DIR, optimizers=False, replay_buffer=False,
               metadata={"pixel_spec": dict(meta.pixel_spec)})
    if sb3_zip:
        atomic_write_bytes(out / SB3_ZIP, _sb3_zip(model))
    if keep_buffer:
        save_checkpoint(model, out / CHECKPOINT_DIR, wall_time_s=wall)
    else:
        shutil.rmtree(out / CHECKPOINT_DIR, ignore_errors=True)
    meta = dataclasses.replace(meta, wall_time_s=wall)
    write_run_record(out, meta)  # first: the report gives the wall time
    if (out / "eval.csv").exists():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            build_report([out], out, at_steps=sorted({meta.eval_freq * (meta.env_steps // meta.eval_freq),
                                                      meta.env_steps}))
    meta = dataclasses.replace(meta, folder_bytes=folder_bytes(out, exclude=(RUN_FILE,)))  # run.json aside
    write_run_record(out, meta)
    logger.info("%s holds %.1f MB", out, meta.folder_bytes / 1e6)


def _sb3_zip(model: PixelSAC) -> bytes:
    buffer = io.BytesIO()
    model.save(buffer)
    return buffer.getvalue()


def train_agent(
    task: str,
    algo: str = "rad",
    encoder: str | None = None,
    mode: str = "finetune",
    env_steps: int = 100_000,
    seed: int = 0,
    out: str | os.PathLike[str] = "runs/run",
    *,
    resume: bool = False,
    overwrite: bool = False,
    extend: bool = False,
    eval_freq: int = 10_000,
    eval_episodes: int = 10,
    checkpoint_every: int | None = None,
    keep_buffer: bool = False,
    sb3_zip: bool = False,
    render_profile: str | None = None,
    device: str = "auto",
    cache_features: bool = True,
    debug: bool = False,
    progress_bar: bool = True,
    label: str | None = None,
    algo_overrides: dict[str, Any] | None = None,
    policy_overrides: dict[str, Any] | None = None,
    torch_threads: int | None = None,
    verbose: int = 0,
) -> PixelSAC:
    """Train a RAD or DrQ agent with the paper's settings; see the module docstring for the run folder.

    :param task: ``DOMAIN-TASK``, e.g. ``"cartpole-swingup"``
    :param algo: ``"rad"`` or ``"drq"``
    :param encoder: encoder artifact folder, ``"hub:ORG/NAME[@REV]"``, or None (a random init)
    :param mode: ``"finetune"`` (trained by the critic loss; with ``encoder=None`` this is RAD/DrQ from
        scratch, the paper's baseline) or ``"frozen"`` (fixed; with ``encoder=None``, a frozen random encoder:
        a control, labelled so)
    :param env_steps: environment steps (action repeat counted), 100k / 500k in the paper
    :param seed: seed of the agent and of the training env (the eval env uses ``seed + EVAL_SEED_OFFSET``, 10000)
    :param out: run folder
    :param resume: continue the run in ``out`` from its checkpoint; every recorded setting must be the same
    :param overwrite: replace the run in ``out`` (only a run folder, and only what the run wrote, is deleted)
    :param extend: with ``resume``, allow a larger ``env_steps`` than the run was started with
    :param eval_freq: environment steps between evaluations
    :param eval_episodes: episodes per evaluation
    :param checkpoint_every: environment steps between checkpoints (default a tenth of the run, so a kill loses
        at most that)
    :param keep_buffer: keep the last checkpoint, replay buffer included, when the run ends (to extend it later);
        by default a finished run keeps its agent and drops the buffer
    :param sb3_zip: also write the final agent as an SB3 zip (``model.zip``, for ``RAD.load``); it holds pickles
        and the optimizers' states, so it is off by default
    :param render_profile: ``"paper"`` or ``"fast"``; default: the encoder's, else ``"paper"``
    :param device: torch device
    :param cache_features: with a frozen encoder, cache its features in the replay buffer
    :param debug: wrap the env in ``VecCheckNan`` and check every gradient for NaN/inf
    :param progress_bar: show progress (a bar on a terminal, a line every 5% in a log file)
    :param label: configuration label for reports (default :func:`default_label`)
    :param algo_overrides: settings (:class:`~sb3_vpcpm.settings.AgentSettings`, e.g. ``batch_size``) and other
        algorithm kwargs (e.g. ``head_precision``) that replace the paper's
    :param policy_overrides: policy settings (e.g. ``net_arch``) and other policy kwargs
    :param torch_threads: torch CPU threads (one per run when several runs share a machine: small batches
        scale badly across threads that compete for cores)
    :param verbose: SB3's verbosity
    :return: the trained model
    """
    domain, task_name = parse_task(task)
    if algo not in ALGOS:
        raise InvalidArgumentError(f"Unknown algo {algo!r}; valid: {', '.join(ALGOS)}")
    if mode not in MODES:
        raise InvalidArgumentError(f"Unknown mode {mode!r}; valid: {', '.join(MODES)}")
    _validate(env_steps, seed, device, eval_freq, eval_episodes, checkpoint_every)
    out = Path(out)
    if torch_threads is not None:
        import torch as th

        th.set_num_threads(torch_threads)
    settings, extra_algo, extra_policy = _settings(domain, algo, dict(algo_overrides or {}),
                                                   dict(policy_overrides or {}))
    config = hub.read_encoder_config(encoder) if encoder is not None else None
    if render_profile is None:
        render_profile = (config.render_profile if config is not None else None) or "paper"
    record = _run_record(domain, task_name, algo, mode, encoder, config, settings, render_profile,
                         label=label or default_label(algo, mode, encoder), seed=seed, env_steps=env_steps,
                         algo_extras=extra_algo, cache_features=bool(cache_features and mode == "frozen"),
                         eval_freq=eval_freq, eval_episodes=eval_episodes)
    parse_run_record(record.to_dict(), "the run's record")  # what it could not read back is refused before any file
    with exclusive(out, "train"):  # from the checks of the folder to the final agent: one process at a time
        created = not out.exists()
        saved = _prepare_out(out, resume, overwrite, record, extend)
        checkpoint_every = checkpoint_every or max(env_steps // 10, 1)
        try:
            envs = _make_envs(domain, task_name, settings, render_profile, seed, debug)
        except BaseException:
            _remove_if_never_started(out, created)
            raise
        try:
            wall_before = 0.0
            if saved is not None:
                model = _resumed_model(envs, out, device)
                # The training time up to the checkpoint resumed from (a checkpoint without one, from an older
                # version: run.json's, the sum of the sessions that finished).
                wall_before = float(read_agent_config(out / CHECKPOINT_DIR).get("wall_time_s",
                                                                                 saved.wall_time_s or 0.0))
                record = dataclasses.replace(  # the agent steps at each resume
                    saved, env_steps=env_steps, resumes=(*saved.resumes, int(model.num_timesteps)))
                write_run_record(out, record)
            else:
                try:
                    model = _new_model(algo, envs, settings, encoder, mode, seed, out, device, cache_features,
                                       dict(extra_algo, debug=debug), extra_policy, verbose)
                    agent_config(model)  # what the agent folder cannot hold fails now, not at the first checkpoint
                except BaseException:
                    _remove_if_never_started(out, created)
                    raise
                # what "auto" resolved to on this machine (bf16 where the CPU or GPU runs it natively)
                record = dataclasses.replace(record, precision={"encoder": "bf16" if model._bf16 else "fp32",
                                                                "heads": "bf16" if model._heads_bf16 else "fp32"})
                write_run_record(out, record)
            model.debug = debug
            wall = _learn(model, envs, out, record, resuming=saved is not None, checkpoint_every=checkpoint_every,
                          progress_bar=progress_bar, wall_before=wall_before)
            _finalize(model, out, wall, keep_buffer, sb3_zip)
        finally:
            envs.close()
        return model


def _remove_if_never_started(out: Path, created: bool) -> None:
    """A run that could not start leaves no empty folder behind: ``out`` goes if this call created it and it is
    still empty (nothing else is ever touched)."""
    if created:
        with contextlib.suppress(OSError):
            out.rmdir()


def load_run(path: str | os.PathLike[str], device: str = "auto", *, trust_pickle: bool = False
             ) -> tuple[PixelSAC, RunRecord]:
    """Load a run folder's final agent (its pickle-free ``agent/`` folder) and its record (``run.json``).

    :param path: the run folder, or its ``model.zip`` (an SB3 zip: only with ``trust_pickle``)
    :param trust_pickle: open an SB3 zip, which unpickles (runs) whatever code it holds: only for files you made
    """
    path = Path(path)
    run_dir = path if path.is_dir() else path.parent
    meta_path = run_dir / RUN_FILE
    if not is_run_folder(run_dir):
        raise NotFoundError(f"{run_dir} is not a run folder of `sb3-vpcpm train` (it has no {RUN_FILE} written by "
                                "it); pass the --out folder of a training run.")
    meta = read_run_record(meta_path)
    if path.is_dir():
        if not (path / AGENT_DIR).is_dir():
            if (path / CHECKPOINT_DIR).is_dir():
                raise NotFoundError(f"No trained agent in {path} ({path / AGENT_DIR} is missing): the run has "
                                        "not finished; --resume it.")
            raise NotFoundError(f"No trained agent in {path}: {path / AGENT_DIR} is missing and there is no "
                                    "checkpoint to resume. A copy of a run's record (its run.json and eval.csv): "
                                    "evaluate the folder the run was trained in; a run stopped before its first "
                                    "checkpoint: train it again with --overwrite.")
        return load_agent(path / AGENT_DIR, device=device, optimizers=False), meta
    if not trust_pickle:
        raise InvalidArgumentError(
            f"{path} is an SB3 zip: loading one unpickles it, which runs whatever code it holds. Pass the run folder "
            f"({run_dir}) to load its pickle-free agent, or --trust-pickle if you made this file yourself."
        )
    return ALGO_CLASSES[meta.algo].load(path, device=device), meta


def load_trained(target: str | os.PathLike[str], device: str = "auto", *, trust_pickle: bool = False
                 ) -> tuple[PixelSAC, dict[str, Any]]:
    """A trained agent and the pixels it sees, from a run folder (see :func:`load_run`), an agent folder or
    ``"hub:ORG/NAME@REVISION"`` (a shared agent, downloaded and verified by :func:`sb3_vpcpm.hub.resolve`).

    :return: the model and its pixel spec (a dict of :class:`~sb3_vpcpm.envs.PixelSpec`'s fields)
    """
    name = os.fspath(target)
    folder = Path(name)
    if not name.startswith(HUB_PREFIX) and (is_run_folder(folder) or folder.suffix == ".zip"):
        model, meta = load_run(folder, device=device, trust_pickle=trust_pickle)
        return model, dict(meta.pixel_spec)
    if not name.startswith(HUB_PREFIX) and not (folder / CONFIG_NAME).is_file():
        raise NotFoundError(f"{name} is not a run folder, an agent folder or a hub:ORG/NAME@REV spec.")
    if not name.startswith(HUB_PREFIX) and declared_format(folder / CONFIG_NAME) == ARTIFACT_FORMAT:
        raise InvalidArgumentError(
            f"{name} is an encoder artifact, not an agent: train an agent on it (`sb3-vpcpm train "
            f"--encoder {name} ...`), or pass a run folder, an agent folder or hub:ORG/NAME@REV.")
    folder = hub.resolve(name, kind="agent") if name.startswith(HUB_PREFIX) else folder
    config = read_agent_config(folder)
    if config.pixel_spec is None:
        raise InvalidArgumentError(
            f"{folder / CONFIG_NAME} records no pixel_spec, so its env cannot be built: evaluate the run "
            "folder it came from, or write a shared folder with `sb3-vpcpm export RUN`.")
    return load_agent(folder, device=device, optimizers=False), dict(config.pixel_spec)


def _evaluation_env(pixel_spec: dict[str, Any], seed: int) -> VecEnv:
    """One env built from ``pixel_spec``, seeded with ``seed``: what evaluations and action checks play on."""
    return make_dmc_vec_env(pixel_spec["domain"], pixel_spec["task"], n_envs=1, seed=seed,
                            **{k: pixel_spec[k] for k in ("image_size", "frame_stack", "action_repeat", "camera_id",
                                                          "render_profile")})


#: Observations of the action check an export records (:func:`fp32_records`).
ACTION_CHECK_STEPS = 8


def action_check_observations(pixel_spec: dict[str, Any], actions: list[list[float]], seed: int) -> list[np.ndarray]:
    """The observations of an action check: one env built from ``pixel_spec``, reset with ``seed``, then stepped with
    the recorded ``actions`` (open loop, so that every machine sees the same observations)."""
    env = _evaluation_env(pixel_spec, seed)
    try:
        observations = [env.reset()]
        for action in actions[:-1]:
            observations.append(env.step(np.asarray([action], dtype=np.float32))[0])
    finally:
        env.close()
    return observations


@contextlib.contextmanager
def fp32_encoder(model: Any) -> Any:
    """A context in which the encoders of ``model`` (a RAD/DrQ or SB3 SAC) compute in fp32, whatever their
    precision."""
    extractors = [m for m in model.policy.modules() if isinstance(m, VPCPMExtractor)]
    saved = [(e.precision, dict(e._bf16)) for e in extractors]
    for extractor in extractors:
        extractor.precision, extractor._bf16 = "fp32", {}
    try:
        yield
    finally:
        for extractor, (precision, resolved) in zip(extractors, saved, strict=True):
            extractor.precision, extractor._bf16 = precision, resolved


def fp32_records(model: PixelSAC, pixel_spec: dict[str, Any], episodes: int, seed: int,
                 returns: list[float] | None = None) -> dict[str, Any]:
    """What any CPU reproduces of an agent: ``evaluation_fp32``, the evaluation protocol with the encoder in fp32
    (bf16 rounds otherwise on each kind of CPU, and is emulated on one without it), and ``action_check``, the
    deterministic actions of :data:`ACTION_CHECK_STEPS` observations (:func:`action_check_observations`) in fp32.

    :param returns: the evaluation's returns when it already ran in fp32 (not run again)
    """
    with fp32_encoder(model):
        if returns is None or model._bf16:
            returns = evaluate_agent(model, pixel_spec, episodes, seed)[0]
        env = _evaluation_env(pixel_spec, seed)
        actions = []
        try:
            obs = env.reset()
            for _ in range(ACTION_CHECK_STEPS):
                action, _ = model.predict(obs, deterministic=True)
                actions.append([float(a) for a in np.asarray(action, dtype=np.float64).reshape(-1)])
                obs = env.step(action)[0]
        finally:
            env.close()
    return {"evaluation_fp32": {"episodes": episodes, "env_seed": seed, "encoder_precision": "fp32",
                                **_returns_record(returns)},
            "action_check": {"env_seed": seed, "encoder_precision": "fp32", "actions": actions}}


#: At most this many frames a video: a longer episode keeps every n-th frame, played at its real-time rate.
MAX_VIDEO_FRAMES = 250


def evaluate_agent(model: PixelSAC, pixel_spec: dict[str, Any], episodes: int = 10, seed: int = 12345,
                   *, record: bool = False, video_size: int | None = VIDEO_SIZE
                   ) -> tuple[list[float], np.ndarray | None]:
    """Run ``episodes`` deterministic episodes, one after another, on one env built from ``pixel_spec`` and
    seeded with ``seed``.

    :param record: also return the first episode's video frames (see :func:`episode_video`)
    :param video_size: the height of the watchable view in the video; None for the agent's view alone (the newest
        frame of each observation)
    :return: the episode returns, and the frames (T, H, W, 3) uint8 or None
    """
    env = _evaluation_env(pixel_spec, seed)
    returns, frames, actions = [], [], []
    try:
        for episode in range(episodes):
            obs, done, total = env.reset(), False, 0.0
            while not done:
                action, _ = model.predict(obs, deterministic=True)
                if record and episode == 0:
                    frames.append(obs[0, -3:].transpose(1, 2, 0))
                    actions.append(np.asarray(action[0], dtype=np.float32).tolist())
                obs, reward, dones, _ = env.step(action)
                total += float(reward[0])
                done = bool(dones[0])
            returns.append(total)
    finally:
        env.close()
    if not record:
        return returns, None
    return returns, episode_video(pixel_spec, actions, np.stack(frames), seed, video_size)


def check_video_size(size: int | None) -> None:
    """Refuse a video size the replay env cannot render (16 to :data:`~sb3_vpcpm.envs.MAX_IMAGE_SIZE` px, or None)."""
    if size is not None and (not isinstance(size, int) or isinstance(size, bool) or not 16 <= size <= MAX_IMAGE_SIZE):
        raise InvalidArgumentError(f"video_size (--video-size) must be an integer in [16, {MAX_IMAGE_SIZE}] or None "
                                   f"(0 on the command line) for the agent's frames alone, got {size!r}.")


def episode_video(pixel_spec: dict[str, Any], actions: list[list[float]], agent_frames: np.ndarray, seed: int,
                  size: int | None = VIDEO_SIZE) -> np.ndarray:
    """The frames of an episode's video: the episode replayed from its ``actions`` on an env of ``pixel_spec``
    rendered at ``size`` (reset with the same ``seed``, the physics take the same path), with the agent's own
    frames ``agent_frames`` (T, h, w, 3) beside it, top right. ``size=None``: the agent's frames alone."""
    check_video_size(size)
    frames = agent_frames
    if size is not None:
        spec = {**pixel_spec, "image_size": int(size), "frame_stack": 1}
        view = np.stack([obs[0].transpose(1, 2, 0) for obs in action_check_observations(spec, actions, seed)])
        height, width = agent_frames.shape[1:3]
        frames = np.zeros((len(view), max(size, height), size + width, 3), dtype=np.uint8)
        frames[:, :size, :size] = view
        frames[:, :height, size:] = agent_frames
    return frames


def playable(frames: np.ndarray, pixel_spec: dict[str, Any]) -> tuple[np.ndarray, int]:
    """What a video of an episode's ``frames`` (one per agent step) holds and plays at: at most
    :data:`MAX_VIDEO_FRAMES` (every n-th frame of a longer episode), at the rate that plays them in real time."""
    stride = -(-len(frames) // MAX_VIDEO_FRAMES)
    return frames[::stride], max(1, video_fps(pixel_spec) // stride)


def evaluate_run(path: str | os.PathLike[str], episodes: int = 10, seed: int = 12345, video: str | None = None,
                 device: str = "auto", *, trust_pickle: bool = False, video_size: int | None = VIDEO_SIZE
                 ) -> list[float]:
    """Run ``episodes`` deterministic episodes of a trained agent; optionally write a video of the first one.

    :param path: a run folder, an agent folder or ``"hub:ORG/NAME@REVISION"`` (see :func:`load_trained`); with
        ``trust_pickle``, a run's ``model.zip``
    :param video_size: the height of the watchable view of the video (the agent's own view beside it); None for
        the agent's view alone
    :return: the episode returns
    """
    if video:
        check_video_path(video)  # these before the episodes, not after them
        check_video_size(video_size)
    model, spec = load_trained(path, device=device, trust_pickle=trust_pickle)
    returns, frames = evaluate_agent(model, spec, episodes, seed, record=bool(video), video_size=video_size)
    if video:
        write_video(video, *playable(frames, spec))
    return returns


def _versions() -> dict[str, str | None]:
    """Versions of what an evaluation's returns depend on. This package's own is the code's (``__version__``):
    the metadata of an editable install keeps the version it was installed at."""
    from importlib.metadata import PackageNotFoundError, version

    found: dict[str, str | None] = {"sb3-vpcpm": __version__}
    for name in ("torch", "stable-baselines3", "mujoco", "dm-control", "gymnasium", "shimmy"):
        try:
            found[name] = version(name)
        except PackageNotFoundError:
            found[name] = None
    return found


def video_fps(pixel_spec: dict[str, Any]) -> int:
    """Frames per second that play an episode in real time (dm_control's 50 Hz control, one frame per
    ``action_repeat`` steps)."""
    return max(1, 50 // int(pixel_spec["action_repeat"]))


def _encoder_objective(spec: str | None) -> str | None:
    """The pretraining objective of the encoder a run used (``"vpcpm"``...), read from its artifact where this
    machine has it (no download), else None."""
    folder = None if spec is None else hub.local_encoder_path(spec)
    if folder is None:
        return None
    return read_encoder_config(folder).objective


def _returns_record(returns: list[float]) -> dict[str, Any]:
    return {"returns": returns, "mean": float(np.mean(returns)), "std": float(np.std(returns))}


def export_run(run: str | os.PathLike[str], out: str | os.PathLike[str], *, episodes: int = 10,
               seed: int = 12345, gif: bool = True, overwrite: bool = False, device: str = "auto",
               weights_dtype: str = "float32", critics: bool = True, encoder_source: str | None = None,
               video_size: int | None = VIDEO_SIZE) -> Path:
    """Write a finished run's agent as a shared agent folder: the policy's weights (actor and critics, no
    optimizer states or replay buffer), ``config.json`` with the pixel spec, the encoder (label, spec, sha256),
    the training record, a fresh evaluation and the learning curve, ``curves.png``, ``episode.gif`` (one
    evaluation episode) and a model card rendered from the config (:func:`sb3_vpcpm.cards.agent_card_text`).

    :param run: a finished run folder of :func:`train_agent`
    :param out: the agent folder to write (atomically)
    :param episodes: deterministic evaluation episodes, one after another on one env seeded with ``seed``
    :param gif: also write ``episode.gif`` (the first evaluation episode)
    :param overwrite: replace an agent folder at ``out``
    :param video_size: the height of the GIF's watchable view (the agent's own frames beside it); None for the
        agent's frames alone, the smallest file
    :param weights_dtype: ``"float32"``, or ``"float16"`` for half the size: the agent is then evaluated twice on
        the same env seed, as trained and with the float16 weights it ships (``config.json``'s ``evaluation``,
        what a user loads, and ``evaluation_float32``)
    :param critics: include the critics (to continue training); False writes an agent for acting only (a third of
        the size at the paper's 1024-wide heads; a ninth with the encoder referenced too)
    :param encoder_source: leave the frozen encoder out and reference its artifact instead: a pinned
        ``"hub:ORG/NAME@COMMIT"`` or a folder relative to ``out`` (``"../../cartpole-swingup"`` in
        ``models/agents/``), which must hold the weights the agent was trained with (checked here and at load time)
    :return: the folder
    """
    from sb3_vpcpm.cards import agent_card_text

    run, out = Path(run), Path(out)
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise AlreadyExistsError(f"{out} exists and is not empty; pass overwrite=True (--overwrite) to replace it.")
    check_replaceable(out)  # these are refused before the evaluations, not after
    weights_torch_dtype(weights_dtype)
    if gif:
        check_video_size(video_size)
    contents = {"critics": critics, "encoder_weights": "stored" if encoder_source is None else "referenced"}
    model, meta = load_run(run, device=device)
    if encoder_source is not None:
        # checked before the evaluations, not after them (save_agent checks it again when it writes)
        referenced_artifact(out, encoder_source, referenced_encoder(model).sha256, shared=False, given=True)
    spec = dict(meta.pixel_spec)
    curve = []
    if (run / "eval.csv").is_file():  # a damaged one fails before the evaluations
        curve = [{"env_steps": row["env_steps"], "mean": row["mean"], "std": row["std"],
                  "episodes": len(row["returns"])} for row in read_eval_csv(run / "eval.csv")]
    reference = None
    if weights_dtype != "float32":
        reference = _returns_record(evaluate_agent(model, spec, episodes, seed)[0])
        round_weights(model, weights_dtype, **contents)
    returns, frames = evaluate_agent(model, spec, episodes, seed, record=gif, video_size=video_size)
    reproducible = fp32_records(model, spec, episodes, seed, returns)
    files = {}
    if (run / "curves.png").is_file():
        files[CURVES_NAME] = (run / "curves.png").read_bytes()
    if gif:
        with tempfile.TemporaryDirectory() as scratch:
            files[EPISODE_NAME] = write_video(Path(scratch) / EPISODE_NAME, *playable(frames, spec)).read_bytes()
    encoder = meta.encoder
    portable = encoder if encoder is None or encoder.startswith(HUB_PREFIX) else meta.encoder_label
    if encoder_source is not None:
        portable = encoder_source
    metadata = {
        "pixel_spec": spec,
        "task": meta.task,
        "mode": meta.mode,
        "label": meta.label,
        # a local folder of the trainer's machine means nothing elsewhere: its label, and the weights' sha256
        "encoder": {"label": meta.encoder_label, "spec": portable, "objective": _encoder_objective(encoder),
                    "weights_sha256": meta.encoder_weights_sha256},
        # local folders of the trainer's machine become portable (save_agent writes a given encoder_source)
        "policy_kwargs": with_encoder_source(agent_config(model)["policy_kwargs"], str(portable),
                                             keep_hub_specs=True),
        "training": {"seed": meta.seed, "env_steps": int(model.num_timesteps) * int(spec["action_repeat"]),
                     "wall_time_s": meta.wall_time_s, "eval_episodes": meta.eval_episodes,
                     "eval_env_seed": meta.seed + EVAL_SEED_OFFSET, "package_version": meta.package_version,
                     # what "auto" resolved to where it trained (None: a run from before the record kept it)
                     **({"precision": dict(meta.precision)} if meta.precision else {})},
        "evaluation": {"episodes": episodes, "deterministic": True, "env_seed": seed, **_returns_record(returns),
                       "device": str(model.device), "encoder_precision": "bf16" if model._bf16 else "fp32",
                       "mujoco_gl": os.environ.get("MUJOCO_GL"), "versions": _versions()},
        **reproducible,
        "curve": curve,
    }
    if reference is not None:
        metadata["evaluation_float32"] = reference
    return save_agent(model, out, optimizers=False, metadata=metadata, files=files, weights_dtype=weights_dtype,
                      card=lambda config: agent_card_text(config, os.fspath(out)), encoder_source=encoder_source,
                      **contents)


#: The video formats :func:`write_video` writes, by suffix.
VIDEO_SUFFIXES = (".gif", ".mp4")


def check_video_path(path: str | os.PathLike[str]) -> Path:
    """``path`` as a :class:`~pathlib.Path` if :func:`write_video` can write it (a ``.gif``, or an ``.mp4`` with
    ``imageio-ffmpeg`` installed); else a one-line error saying what to pass."""
    path = Path(path)
    if path.suffix.lower() not in VIDEO_SUFFIXES:
        raise InvalidArgumentError(
            f"Cannot write a video to {path}: its name must end in {' or '.join(VIDEO_SUFFIXES)}.")
    if path.suffix.lower() == ".mp4":
        try:
            import imageio_ffmpeg  # noqa: F401
        except ImportError as exc:
            raise MissingDependencyError("Writing .mp4 needs imageio-ffmpeg: pip install 'sb3-vpcpm[video]', or use a "
                              ".gif path.") from exc
    return path


def write_video(path: str | os.PathLike[str], frames: Any, fps: int = 30) -> Path:
    """Write (T, H, W, 3) uint8 frames as .mp4 (needs ``imageio-ffmpeg``: ``pip install sb3-vpcpm[video]``)
    or .gif (see :func:`check_video_path`)."""
    import imageio.v2 as imageio

    path = check_video_path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".mp4":
        imageio.mimwrite(path, list(frames), fps=fps, macro_block_size=1)
    else:
        imageio.mimwrite(path, list(frames), duration=1000 / fps, loop=0)
    return path
