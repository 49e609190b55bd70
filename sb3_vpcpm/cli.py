"""The ``sb3-vpcpm`` command line: collect, pretrain, probe, train, evaluate, report, push, download."""

from __future__ import annotations

from pathlib import Path

import click

from sb3_vpcpm.version import __version__


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="sb3-vpcpm")
def main() -> None:
    """VPCPM pretrained pixel encoders for Stable-Baselines3.

    Stage 1 pretrains a conv encoder offline on reward-free random-policy data (collect, pretrain,
    probe); stage 2 trains RAD/DrQ agents on top of it, frozen or fine-tuned (train, evaluate, report).
    """


@main.command("demo")
@click.option("--task", default="cartpole-swingup", show_default=True, help="DOMAIN-TASK of dm_control.")
@click.option("--steps", default=200, show_default=True, help="Agent steps to run with random actions.")
@click.option("--image-size", default=84, show_default=True)
@click.option("--render-profile", type=click.Choice(["paper", "fast"]), default="fast", show_default=True)
@click.option("--out", type=click.Path(dir_okay=False), default=None, help="Write the last frame stack as PNG.")
def demo(task: str, steps: int, image_size: int, render_profile: str, out: str | None) -> None:
    """Smoke-test a DMC pixel env: random actions, steps/s, episode returns."""
    import os
    import time

    import numpy as np

    from sb3_vpcpm.envs import make_dmc_env, parse_task

    try:
        domain, task_name = parse_task(task)
    except ValueError as exc:
        raise click.BadParameter(str(exc), param_hint="--task") from exc
    env = make_dmc_env(domain, task_name, seed=0, image_size=image_size, render_profile=render_profile)
    obs, info = env.reset(seed=0)
    click.echo(f"{task}: obs {obs.shape} {obs.dtype}, action {env.action_space.shape}, "
               f"spec {env.unwrapped.pixel_spec.to_dict()}")
    returns, ret, start = [], 0.0, time.perf_counter()
    for _ in range(steps):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        ret += reward
        if terminated or truncated:
            returns.append(ret)
            ret = 0.0
            obs, info = env.reset()
    elapsed = time.perf_counter() - start
    click.echo(f"{steps} agent steps in {elapsed:.2f}s: {steps / elapsed:.1f} steps/s, "
               f"finished episode returns: {[round(r, 1) for r in returns]}")
    if out:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        frames = np.split(obs, obs.shape[0] // 3, axis=0)
        os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
        fig, axes = plt.subplots(1, len(frames), figsize=(3 * len(frames), 3))
        for ax, frame in zip(np.atleast_1d(axes), frames):
            ax.imshow(frame.transpose(1, 2, 0))
            ax.axis("off")
        fig.savefig(out, bbox_inches="tight")
        click.echo(f"wrote {out}")
    env.close()


def _split_encoder(spec: str) -> str | None:
    return None if spec.lower() in ("none", "scratch", "") else spec


@main.command("train")
@click.option("--task", required=True, help="DOMAIN-TASK, e.g. cartpole-swingup.")
@click.option("--algo", type=click.Choice(["rad", "drq"]), default="rad", show_default=True)
@click.option("--encoder", default="none", show_default=True,
              help="Encoder artifact folder, hub:ORG/NAME[@REV], or none (random init).")
@click.option("--mode", type=click.Choice(["frozen", "finetune"]), default="frozen", show_default=True)
@click.option("--env-steps", type=click.IntRange(min=1), default=100_000, show_default=True,
              help="Environment steps, action repeat counted.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--out", type=click.Path(file_okay=False), required=True, help="Run folder.")
@click.option("--resume", is_flag=True, help="Continue the run in --out from its checkpoint.")
@click.option("--overwrite", is_flag=True, help="Replace the run in --out.")
@click.option("--eval-freq", type=click.IntRange(min=1), default=10_000, show_default=True,
              help="Environment steps between evaluations.")
@click.option("--eval-episodes", type=click.IntRange(min=1), default=10, show_default=True)
@click.option("--checkpoint-every", type=click.IntRange(min=1), default=50_000, show_default=True,
              help="Environment steps between checkpoints.")
@click.option("--render-profile", type=click.Choice(["paper", "fast"]), default=None,
              help="Default: the encoder's, else paper.")
@click.option("--batch-size", type=click.IntRange(min=1), default=None, help="Default 512 (paper).")
@click.option("--buffer-size", type=click.IntRange(min=1), default=None, help="Default 100000 (paper).")
@click.option("--learning-starts", type=click.IntRange(min=0), default=None, help="Default 1000 (paper).")
@click.option("--hidden", type=click.IntRange(min=1), default=None, help="Actor/critic width (default 1024).")
@click.option("--no-cache", is_flag=True, help="Frozen mode: run the encoder in every update (no feature cache).")
@click.option("--head-precision", type=click.Choice(["fp32", "bf16", "auto"]), default="fp32", show_default=True,
              help="Hidden layers of the actor/Q heads in bf16 (outputs, losses, optimizers stay fp32).")
@click.option("--device", default="auto", show_default=True)
@click.option("--torch-threads", type=click.IntRange(min=1), default=None,
              help="Torch CPU threads (use 1 per run when several runs share a CPU).")
@click.option("--label", default=None, help="Configuration label used by reports.")
@click.option("--debug", is_flag=True, help="Raise on NaN/inf in observations, rewards and actions.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
def train(task, algo, encoder, mode, env_steps, seed, out, resume, overwrite, eval_freq, eval_episodes,
          checkpoint_every, render_profile, batch_size, buffer_size, learning_starts, hidden, no_cache,
          head_precision, device, torch_threads, label, debug, quiet) -> None:
    """Train a RAD/DrQ agent on a DMC task with the paper's settings, frozen or fine-tuned encoder."""
    from sb3_vpcpm.envs import parse_task
    from sb3_vpcpm.training import train_agent

    try:
        parse_task(task)
    except ValueError as exc:
        raise click.BadParameter(str(exc), param_hint="--task") from exc
    overrides = {k: v for k, v in dict(batch_size=batch_size, buffer_size=buffer_size,
                                       learning_starts=learning_starts).items() if v is not None}
    overrides["head_precision"] = head_precision
    policy_overrides = {"net_arch": [hidden, hidden]} if hidden else None
    try:
        train_agent(task, algo, _split_encoder(encoder), mode, env_steps, seed, out, resume=resume,
                    overwrite=overwrite, eval_freq=eval_freq, eval_episodes=eval_episodes,
                    checkpoint_every=checkpoint_every, render_profile=render_profile, device=device,
                    cache_features=not no_cache, debug=debug, progress_bar=not quiet, label=label,
                    algo_overrides=overrides, policy_overrides=policy_overrides, torch_threads=torch_threads)
    except (FileExistsError, FileNotFoundError, ValueError) as exc:
        raise click.ClickException(str(exc)) from exc
    click.echo((Path(out) / "results.md").read_text() if (Path(out) / "results.md").exists() else f"done: {out}")


@main.command("evaluate")
@click.argument("run", type=click.Path(exists=True))
@click.option("--episodes", type=click.IntRange(min=1), default=10, show_default=True)
@click.option("--seed", type=int, default=12345, show_default=True)
@click.option("--video", type=click.Path(dir_okay=False), default=None, help="Write the first episode (.mp4/.gif).")
@click.option("--device", default="auto", show_default=True)
def evaluate(run, episodes, seed, video, device) -> None:
    """Evaluate a trained agent (a run folder or its model.zip) with deterministic actions."""
    import numpy as np

    from sb3_vpcpm.training import evaluate_run

    try:
        returns = evaluate_run(run, episodes=episodes, seed=seed, video=video, device=device)
    except (FileNotFoundError, ImportError, ValueError) as exc:
        raise click.ClickException(str(exc)) from exc
    click.echo(f"{episodes} episodes: {np.mean(returns):.1f} ± {np.std(returns):.1f} "
               f"(returns {[round(r, 1) for r in returns]})")
    if video:
        click.echo(f"wrote {video}")


@main.command("report")
@click.argument("runs", nargs=-1, required=True, type=click.Path(exists=True))
@click.option("--out", type=click.Path(file_okay=False), required=True, help="Folder for results.md and curves.png.")
@click.option("--at", "at_steps", multiple=True, type=click.IntRange(min=0),
              help="Environment steps of the table rows (repeatable); default: the last evaluation.")
def report(runs, out, at_steps) -> None:
    """Aggregate runs (seeds of configurations) into the paper's table and learning curves."""
    from sb3_vpcpm.report import build_report

    try:
        md, png = build_report(list(runs), out, at_steps=sorted(at_steps) or None)
    except FileNotFoundError as exc:
        raise click.ClickException(str(exc)) from exc
    click.echo(md.read_text())
    click.echo(f"wrote {md} and {png}")


def _register_stage_commands() -> None:
    from sb3_vpcpm.hub import download_command, push_command
    from sb3_vpcpm.pretraining.collect import collect_command
    from sb3_vpcpm.pretraining.probe import probe_command
    from sb3_vpcpm.pretraining.trainer import pretrain_command

    main.add_command(collect_command, "collect")
    main.add_command(pretrain_command, "pretrain")
    main.add_command(push_command, "push")
    main.add_command(download_command, "download")
    main.add_command(probe_command, "probe")


_register_stage_commands()

if __name__ == "__main__":
    main()
