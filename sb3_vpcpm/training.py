"""Train, resume and evaluate RAD/DrQ agents on DMC pixels: the ``sb3-vpcpm train`` / ``evaluate`` jobs.

A run folder holds everything about one run:

- ``run.json``: task, algo, mode, encoder (spec, label, sha256), seed, the effective settings, eval protocol
- ``eval.csv``: the paper's evaluation protocol (:class:`~sb3_vpcpm.callbacks.PaperEvalCallback`)
- ``tb/``: TensorBoard logs; ``checkpoint/``: model zip + replay buffer + step counter, to resume
- ``model.zip``: the final agent (loads with ``RAD.load`` / ``DrQ.load`` without the encoder artifact)
- ``results.md`` and ``curves.png``: the run's table and learning curve

:func:`train_agent` goes in steps: settings -> envs -> model (new or resumed) -> run -> finalize.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from stable_baselines3.common.callbacks import CallbackList
from stable_baselines3.common.vec_env import VecCheckNan, VecEnv

from sb3_vpcpm.algorithms import RAD, DrQ, PixelSAC
from sb3_vpcpm.callbacks import CheckpointCallback, PaperEvalCallback, ProgressCallback
from sb3_vpcpm.envs import make_dmc_vec_env, parse_task
from sb3_vpcpm.fileio import atomic_write_text, fsync_tree, staging_dir, swap_in
from sb3_vpcpm.hub import read_encoder_config
from sb3_vpcpm.report import build_report
from sb3_vpcpm.settings import ALGOS, AgentSettings, paper_settings
from sb3_vpcpm.torch_layers import vpcpm_policy_kwargs
from sb3_vpcpm.version import __version__

logger = logging.getLogger("sb3_vpcpm")

ALGO_CLASSES: dict[str, type[PixelSAC]] = {"rad": RAD, "drq": DrQ}
MODES = ("frozen", "finetune")
CHECKPOINT_DIR = "checkpoint"
RUN_FILE = "run.json"


def save_checkpoint(model: PixelSAC, folder: str | os.PathLike[str]) -> None:
    """Write model, replay buffer and counters to ``folder``: built next to it, fsynced, swapped in
    (:func:`sb3_vpcpm.fileio.swap_in`), so a crash leaves the previous checkpoint intact."""
    staging = staging_dir(folder)
    try:
        model.save(staging / "model.zip")
        model.save_replay_buffer(staging / "replay_buffer.pkl")
        (staging / "state.json").write_text(json.dumps({"num_timesteps": int(model.num_timesteps)}))
        fsync_tree(staging)
        swap_in(staging, folder)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise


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


def _prepare_out(out: Path, resume: bool, overwrite: bool) -> bool:
    """Return whether to resume; refuse to clobber an existing run."""
    if resume and overwrite:
        raise ValueError("Pass either --resume or --overwrite, not both.")
    if out.exists() and any(out.iterdir()):
        if resume:
            if not (out / CHECKPOINT_DIR / "model.zip").exists():
                raise FileNotFoundError(f"--resume: {out} has no checkpoint ({out / CHECKPOINT_DIR}) to resume.")
            return True
        if not overwrite:
            raise FileExistsError(
                f"The run folder {out} exists. Pass --resume to continue it, --overwrite to replace it, or "
                "choose another --out."
            )
        shutil.rmtree(out)
    elif resume:
        raise FileNotFoundError(f"--resume: no run at {out}.")
    out.mkdir(parents=True, exist_ok=True)
    return False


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
        eval_env = make_dmc_vec_env(domain, task, n_envs=1, seed=seed + 10_000, **env_kwargs)
    except BaseException:
        env.close()
        raise
    return _Envs(VecCheckNan(env, raise_exception=True) if debug else env, eval_env)


def _new_model(algo: str, envs: _Envs, settings: AgentSettings, encoder: str | None, mode: str, seed: int,
               out: Path, device: str, cache_features: bool, extra_algo: dict[str, Any],
               extra_policy: dict[str, Any], verbose: int) -> PixelSAC:
    extractor_kwargs = dict(extra_policy.pop("features_extractor_kwargs", {}))
    if encoder is None and settings.augmentation == "crop":
        extractor_kwargs.setdefault("image_size", settings.crop_size)
    policy_kwargs = vpcpm_policy_kwargs(encoder, freeze=mode == "frozen", features_extractor_kwargs=extractor_kwargs,
                                        **settings.policy_kwargs(), **extra_policy)
    return ALGO_CLASSES[algo](
        "RADSACPolicy", envs.train, policy_kwargs=policy_kwargs, seed=seed, device=device,
        tensorboard_log=str(out / "tb"), cache_features=cache_features and mode == "frozen", verbose=verbose,
        **settings.algo_kwargs(), **extra_algo,
    )


def _resumed_model(algo: str, envs: _Envs, out: Path, device: str) -> PixelSAC:
    model = ALGO_CLASSES[algo].load(out / CHECKPOINT_DIR / "model.zip", env=envs.train, device=device)
    model.load_replay_buffer(out / CHECKPOINT_DIR / "replay_buffer.pkl")
    logger.info("Resuming %s at %d agent steps", out, model.num_timesteps)
    return model


def _run_record(model: PixelSAC, task: str, algo: str, mode: str, encoder: str | None, config: dict | None,
                label: str | None, seed: int, env_steps: int, envs: _Envs, eval_freq: int, eval_episodes: int,
                extra_algo: dict[str, Any]) -> dict[str, Any]:
    return {
        "task": task,
        "algo": algo,
        "mode": mode,
        "encoder": encoder,
        "encoder_label": encoder_label(encoder),
        "encoder_weights_sha256": (config or {}).get("weights_sha256"),
        "label": label or default_label(algo, mode, encoder),
        "seed": seed,
        "env_steps": env_steps,
        "pixel_spec": envs.train.get_attr("pixel_spec")[0].to_dict(),
        "settings": model.settings.to_dict(),
        "algo_extras": {k: (list(v) if isinstance(v, tuple) else v) for k, v in extra_algo.items()},
        "cache_features": bool(model.cache_features),
        "eval_freq": eval_freq,
        "eval_episodes": eval_episodes,
        "package_version": __version__,
    }


def _learn(model: PixelSAC, envs: _Envs, out: Path, env_steps: int, resuming: bool, eval_freq: int,
           eval_episodes: int, checkpoint_every: int, progress_bar: bool, task: str, verbose: int) -> float:
    """Train up to ``env_steps``; return the wall time."""
    action_repeat = envs.train.get_attr("pixel_spec")[0].action_repeat
    callbacks = [
        PaperEvalCallback(envs.eval, out / "eval.csv", eval_freq=eval_freq, n_eval_episodes=eval_episodes,
                          action_repeat=action_repeat, verbose=1),
        CheckpointCallback(out / CHECKPOINT_DIR, checkpoint_every, action_repeat, save=save_checkpoint),
    ]
    if progress_bar:
        callbacks.append(ProgressCallback(env_steps, desc=f"train {task}", action_repeat=action_repeat))
    remaining = -(-env_steps // action_repeat) - model.num_timesteps
    start = time.perf_counter()
    if remaining > 0:
        model.learn(remaining, callback=CallbackList(callbacks), reset_num_timesteps=not resuming, tb_log_name="run")
    return time.perf_counter() - start


def _finalize(model: PixelSAC, out: Path, wall: float, eval_freq: int, env_steps: int) -> None:
    model.save(out / "model.zip")
    save_checkpoint(model, out / CHECKPOINT_DIR)
    meta = json.loads((out / RUN_FILE).read_text())
    meta["wall_time_s"] = meta.get("wall_time_s", 0.0) + wall
    atomic_write_text(out / RUN_FILE, json.dumps(meta, indent=2))
    if (out / "eval.csv").exists():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            build_report([out], out, at_steps=sorted({eval_freq * (env_steps // eval_freq), env_steps}))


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
    eval_freq: int = 10_000,
    eval_episodes: int = 10,
    checkpoint_every: int = 50_000,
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
    :param seed: seed of the agent and of the training env (the eval env uses ``seed + 10_000``)
    :param out: run folder
    :param resume: continue the run in ``out`` from its checkpoint
    :param overwrite: replace the run in ``out``
    :param eval_freq: environment steps between evaluations
    :param eval_episodes: episodes per evaluation
    :param checkpoint_every: environment steps between checkpoints
    :param render_profile: ``"paper"`` or ``"fast"``; default: the encoder's, else ``"paper"``
    :param device: torch device
    :param cache_features: with a frozen encoder, cache its features in the replay buffer
    :param debug: wrap the env in ``VecCheckNan`` (NaN/inf in observations, rewards or actions raise)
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
        raise ValueError(f"Unknown algo {algo!r}; valid: {', '.join(ALGOS)}")
    if mode not in MODES:
        raise ValueError(f"Unknown mode {mode!r}; valid: {', '.join(MODES)}")
    if env_steps < 1 or eval_freq < 1:
        raise ValueError("env_steps and eval_freq must be >= 1")
    out = Path(out)
    if torch_threads is not None:
        import torch as th

        th.set_num_threads(torch_threads)
    settings, extra_algo, extra_policy = _settings(domain, algo, dict(algo_overrides or {}),
                                                   dict(policy_overrides or {}))
    config = read_encoder_config(encoder) if encoder is not None else None
    if render_profile is None:
        render_profile = (config or {}).get("pixel_spec", {}).get("render_profile", "paper")
    resuming = _prepare_out(out, resume, overwrite)

    envs = _make_envs(domain, task_name, settings, render_profile, seed, debug)
    try:
        if resuming:
            model = _resumed_model(algo, envs, out, device)
        else:
            model = _new_model(algo, envs, settings, encoder, mode, seed, out, device, cache_features, extra_algo,
                               extra_policy, verbose)
            record = _run_record(model, f"{domain}-{task_name}", algo, mode, encoder, config, label, seed,
                                 env_steps, envs, eval_freq, eval_episodes, extra_algo)
            atomic_write_text(out / RUN_FILE, json.dumps(record, indent=2))
        wall = _learn(model, envs, out, env_steps, resuming, eval_freq, eval_episodes, checkpoint_every,
                      progress_bar, f"{domain}-{task_name}", verbose)
        _finalize(model, out, wall, eval_freq, env_steps)
    finally:
        envs.close()
    return model


def load_run(path: str | os.PathLike[str], device: str = "auto") -> tuple[PixelSAC, dict[str, Any]]:
    """Load a run folder's final model (or a model zip next to its ``run.json``) and its metadata."""
    path = Path(path)
    run_dir, model_path = (path, path / "model.zip") if path.is_dir() else (path.parent, path)
    meta_path = run_dir / RUN_FILE
    if not model_path.exists():
        raise FileNotFoundError(f"No model at {model_path}; pass a run folder of `sb3-vpcpm train` or its model.zip.")
    if not meta_path.exists():
        raise FileNotFoundError(f"No run.json next to {model_path}: evaluate needs it to rebuild the env.")
    meta = json.loads(meta_path.read_text())
    model = ALGO_CLASSES[meta["algo"]].load(model_path, device=device)
    return model, meta


def evaluate_run(path: str | os.PathLike[str], episodes: int = 10, seed: int = 12345, video: str | None = None,
                 device: str = "auto") -> list[float]:
    """Run ``episodes`` deterministic episodes of a trained agent; optionally write a video of the first one.

    :return: the episode returns
    """
    import numpy as np

    model, meta = load_run(path, device=device)
    spec = meta["pixel_spec"]
    env = make_dmc_vec_env(spec["domain"], spec["task"], n_envs=1, seed=seed,
                           **{k: spec[k] for k in ("image_size", "frame_stack", "action_repeat", "camera_id",
                                                   "render_profile")})
    returns, frames = [], []
    try:
        for episode in range(episodes):
            obs, done, total = env.reset(), False, 0.0
            while not done:
                if video and episode == 0:
                    frames.append(obs[0, -3:].transpose(1, 2, 0))
                action, _ = model.predict(obs, deterministic=True)
                obs, reward, dones, _ = env.step(action)
                total += float(reward[0])
                done = bool(dones[0])
            returns.append(total)
    finally:
        env.close()
    if video:
        write_video(video, np.stack(frames), fps=max(1, 50 // int(spec["action_repeat"])))
    return returns


def write_video(path: str | os.PathLike[str], frames: Any, fps: int = 30) -> Path:
    """Write (T, H, W, 3) uint8 frames as .mp4 (needs ``imageio-ffmpeg``: ``pip install sb3-vpcpm[video]``)
    or .gif."""
    import imageio.v2 as imageio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".mp4":
        try:
            import imageio_ffmpeg  # noqa: F401
        except ImportError as exc:
            raise ImportError("Writing .mp4 needs imageio-ffmpeg: pip install 'sb3-vpcpm[video]', or use a "
                              ".gif path.") from exc
        imageio.mimwrite(path, list(frames), fps=fps, macro_block_size=1)
    else:
        imageio.mimwrite(path, list(frames), duration=1000 / fps, loop=0)
    return path
