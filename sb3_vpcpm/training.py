"""Train, resume and evaluate RAD/DrQ agents on DMC pixels: the ``sb3-vpcpm train`` / ``evaluate`` jobs.

A run folder holds everything about one run:

- ``run.json``: task, algo, mode, encoder (spec, label, sha256), seed, env settings, command settings
- ``eval.csv``: the paper's evaluation protocol (:class:`~sb3_vpcpm.callbacks.PaperEvalCallback`)
- ``tb/``: TensorBoard logs; ``checkpoint/``: model zip + replay buffer + step counter, to resume
- ``model.zip``: the final agent (loads with ``RAD.load`` / ``DrQ.load`` without the encoder artifact)
- ``results.md`` and ``curves.png``: the run's table and learning curve
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
import warnings
from pathlib import Path
from typing import Any

from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.vec_env import VecCheckNan

from sb3_vpcpm.algorithms import RAD, DrQ, PixelSAC
from sb3_vpcpm.artifacts import check_encoder_compatibility, read_encoder_config, resolve_encoder_path
from sb3_vpcpm.callbacks import PaperEvalCallback
from sb3_vpcpm.envs import make_dmc_vec_env, parse_task
from sb3_vpcpm.fileio import atomic_write_text
from sb3_vpcpm.hyperparams import ALGOS, paper_hyperparameters
from sb3_vpcpm.torch_layers import vpcpm_policy_kwargs
from sb3_vpcpm.version import __version__

logger = logging.getLogger("sb3_vpcpm")

ALGO_CLASSES: dict[str, type[PixelSAC]] = {"rad": RAD, "drq": DrQ}
MODES = ("frozen", "finetune")
CHECKPOINT_DIR = "checkpoint"


class CheckpointEveryCallback(BaseCallback):
    """Every ``every`` environment steps, save model + replay buffer + counters into ``folder`` atomically.

    The new checkpoint is written next to the old one and swapped in with renames, so a crash leaves the
    previous checkpoint intact.
    """

    def __init__(self, folder: Path, every: int, action_repeat: int, verbose: int = 0) -> None:
        super().__init__(verbose)
        self.folder, self.every, self.action_repeat = Path(folder), every, action_repeat
        self._next = every

    def _init_callback(self) -> None:
        self._next = (self.model.num_timesteps * self.action_repeat // self.every + 1) * self.every

    def _on_step(self) -> bool:
        if self.model.num_timesteps * self.action_repeat >= self._next:
            save_checkpoint(self.model, self.folder)
            self._next += self.every
        return True


def save_checkpoint(model: PixelSAC, folder: Path) -> None:
    """Write model, replay buffer and counters to ``folder`` (atomic swap of the whole folder)."""
    folder = Path(folder)
    tmp = folder.with_name(folder.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    model.save(tmp / "model.zip")
    model.save_replay_buffer(tmp / "replay_buffer.pkl")
    atomic_write_text(tmp / "state.json", json.dumps({"num_timesteps": int(model.num_timesteps)}))
    old = folder.with_name(folder.name + ".old")
    if folder.exists():
        shutil.rmtree(old, ignore_errors=True)
        os.replace(folder, old)
    os.replace(tmp, folder)
    shutil.rmtree(old, ignore_errors=True)


def encoder_label(spec: str | None) -> str:
    """Short label of an encoder spec for tables: ``none`` -> ``scratch``, a folder -> its name."""
    if spec is None:
        return "scratch"
    return spec.split("/")[-1].split("@")[0] if spec.startswith("hub:") else Path(spec).name


def _prepare_out(out: Path, resume: bool, overwrite: bool) -> bool:
    """Return whether to resume; refuse to clobber an existing run."""
    if resume and overwrite:
        raise ValueError("Pass either --resume or --overwrite, not both.")
    if out.exists() and any(out.iterdir()):
        if resume:
            if not (out / CHECKPOINT_DIR / "model.zip").exists():
                raise FileNotFoundError(f"--resume: {out} has no checkpoint ({out / CHECKPOINT_DIR}) to resume.")
            return True
        if overwrite:
            shutil.rmtree(out)
        else:
            raise FileExistsError(
                f"The run folder {out} exists. Pass --resume to continue it, --overwrite to replace it, or "
                "choose another --out."
            )
    elif resume:
        raise FileNotFoundError(f"--resume: no run at {out}.")
    out.mkdir(parents=True, exist_ok=True)
    return False


def train_agent(
    task: str,
    algo: str = "rad",
    encoder: str | None = None,
    mode: str = "frozen",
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
    :param encoder: encoder artifact folder, ``"hub:ORG/NAME[@REV]"``, or None (random init, "scratch")
    :param mode: ``"frozen"`` (encoder fixed) or ``"finetune"`` (trained by the critic loss)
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
    :param progress_bar: show SB3's progress bar
    :param label: configuration label for reports (default: ``"RAD frozen <encoder>"``)
    :param algo_overrides: algorithm kwargs that replace the paper's (e.g. ``batch_size``)
    :param policy_overrides: policy kwargs that replace the paper's (e.g. ``net_arch``)
    :param torch_threads: torch CPU threads (one per run when several runs share a machine: small batches
        scale badly across threads that compete for cores)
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
    hp = paper_hyperparameters(domain, algo)
    config = None
    if encoder is not None:
        config = read_encoder_config(resolve_encoder_path(encoder))
    if render_profile is None:
        render_profile = (config or {}).get("pixel_spec", {}).get("render_profile", "paper")
    env_kwargs = dict(hp["env"], render_profile=render_profile)
    resuming = _prepare_out(out, resume, overwrite)

    env = make_dmc_vec_env(domain, task_name, n_envs=1, seed=seed, **env_kwargs)
    if debug:
        env = VecCheckNan(env, raise_exception=True)
    eval_env = make_dmc_vec_env(domain, task_name, n_envs=1, seed=seed + 10_000, **env_kwargs)
    pixel_spec = env.get_attr("pixel_spec")[0]
    if config is not None:
        # Refuse what the encoder cannot take, warn about transfer and rendering differences, before any pass.
        check_encoder_compatibility(config, env.observation_space, pixel_spec)

    algo_kwargs = dict(hp["algo"], **(algo_overrides or {}))
    crop = algo_kwargs.get("crop_size", 84) if algo_kwargs.get("augmentation") == "crop" else None
    policy_kwargs = dict(hp["policy"], **(policy_overrides or {}))
    extractor_kwargs = dict(policy_kwargs.pop("features_extractor_kwargs", {}))
    if encoder is None and crop is not None:
        extractor_kwargs.setdefault("image_size", crop)
    policy_kwargs = vpcpm_policy_kwargs(
        encoder, freeze=mode == "frozen", features_extractor_kwargs=extractor_kwargs, **policy_kwargs
    )
    algo_cls = ALGO_CLASSES[algo]
    if resuming:
        model = algo_cls.load(out / CHECKPOINT_DIR / "model.zip", env=env, device=device)
        model.load_replay_buffer(out / CHECKPOINT_DIR / "replay_buffer.pkl")
        logger.info("Resuming %s at %d agent steps", out, model.num_timesteps)
    else:
        model = algo_cls(
            "RADSACPolicy",
            env,
            policy_kwargs=policy_kwargs,
            seed=seed,
            device=device,
            tensorboard_log=str(out / "tb"),
            cache_features=cache_features and mode == "frozen",
            verbose=verbose,
            **algo_kwargs,
        )
        meta = {
            "task": f"{domain}-{task_name}",
            "algo": algo,
            "mode": mode,
            "encoder": encoder,
            "encoder_label": encoder_label(encoder),
            "encoder_weights_sha256": (config or {}).get("weights_sha256"),
            "label": label or f"{algo.upper()} {mode} {encoder_label(encoder)}",
            "seed": seed,
            "env_steps": env_steps,
            "pixel_spec": pixel_spec.to_dict(),
            "algo_kwargs": {k: (list(v) if isinstance(v, tuple) else v) for k, v in algo_kwargs.items()},
            "eval_freq": eval_freq,
            "eval_episodes": eval_episodes,
            "package_version": __version__,
        }
        atomic_write_text(out / "run.json", json.dumps(meta, indent=2))

    action_repeat = pixel_spec.action_repeat
    callbacks = CallbackList([
        PaperEvalCallback(eval_env, out / "eval.csv", eval_freq=eval_freq, n_eval_episodes=eval_episodes,
                          action_repeat=action_repeat, verbose=verbose),
        CheckpointEveryCallback(out / CHECKPOINT_DIR, checkpoint_every, action_repeat),
    ])
    total_agent_steps = -(-env_steps // action_repeat)
    remaining = total_agent_steps - model.num_timesteps
    start = time.perf_counter()
    if remaining > 0:
        model.learn(remaining, callback=callbacks, reset_num_timesteps=not resuming, progress_bar=progress_bar,
                    tb_log_name="run")
    wall = time.perf_counter() - start
    model.save(out / "model.zip")
    save_checkpoint(model, out / CHECKPOINT_DIR)
    meta = json.loads((out / "run.json").read_text())
    meta.setdefault("wall_time_s", 0.0)
    meta["wall_time_s"] += wall
    atomic_write_text(out / "run.json", json.dumps(meta, indent=2))
    if (out / "eval.csv").exists():
        from sb3_vpcpm.report import build_report

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            build_report([out], out, at_steps=sorted({eval_freq * (env_steps // eval_freq), env_steps}))
    env.close()
    eval_env.close()
    return model


def load_run(path: str | os.PathLike[str], device: str = "auto") -> tuple[PixelSAC, dict[str, Any]]:
    """Load a run folder's final model (or a model zip next to its ``run.json``) and its metadata."""
    path = Path(path)
    run_dir, model_path = (path, path / "model.zip") if path.is_dir() else (path.parent, path)
    meta_path = run_dir / "run.json"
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
