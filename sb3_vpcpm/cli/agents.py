"""Stage 2 commands: ``train``, ``evaluate``, ``export``, ``report`` and ``zoo``."""

from __future__ import annotations

from pathlib import Path

import click

from sb3_vpcpm.cli._common import LazyChoice, encoder_spec, parse_task_option, user_errors
from sb3_vpcpm.settings import OUTPUT_ACTIVATIONS, VIDEO_SIZE

#: ``--video-size`` of ``evaluate`` and ``export`` (0 on the command line is None in the API).
video_size_option = click.option(
    "--video-size", type=click.IntRange(min=0, max=1024), default=VIDEO_SIZE, show_default=True,
    help="Height of the video's view of the episode (16 to 1024 px), rendered again beside the agent's own frames; 0 "
         "for the agent's frames alone (the smallest file).")


@click.command("train")
@click.option("--task", required=True, help="DOMAIN-TASK, e.g. cartpole-swingup.")
@click.option("--algo", type=click.Choice(["rad", "drq"]), default="rad", show_default=True)
@click.option("--encoder", default="none", show_default=True,
              help="Encoder artifact folder, hub:ORG/NAME[@REV], or none (random init).")
@click.option("--mode", type=click.Choice(["finetune", "frozen"]), default="finetune", show_default=True,
              help="finetune: the critic loss trains the encoder (with --encoder none: RAD/DrQ from scratch); "
                   "frozen: fixed weights (with --encoder none: a frozen random encoder, a control).")
@click.option("--env-steps", type=click.IntRange(min=1), default=100_000, show_default=True,
              help="Environment steps, action repeat counted.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--out", type=click.Path(file_okay=False), required=True, help="Run folder.")
@click.option("--resume", is_flag=True, help="Continue the run in --out from its checkpoint (same options).")
@click.option("--extend", is_flag=True, help="With --resume: allow a larger --env-steps than the run started with.")
@click.option("--overwrite", is_flag=True,
              help="Replace the run in --out (only a run folder, and only the files the run wrote, are deleted).")
@click.option("--eval-freq", type=click.IntRange(min=1), default=10_000, show_default=True,
              help="Environment steps between evaluations.")
@click.option("--eval-episodes", type=click.IntRange(min=1), default=10, show_default=True)
@click.option("--checkpoint-every", type=click.IntRange(min=1), default=None,
              help="Environment steps between checkpoints  [default: a tenth of --env-steps]")
@click.option("--keep-buffer", is_flag=True,
              help="Keep the last checkpoint (replay buffer included) when the run ends, to --extend it later.")
@click.option("--sb3-zip", is_flag=True, help="Also write the final agent as an SB3 model.zip (for RAD.load).")
@click.option("--render-profile", type=click.Choice(["paper", "fast"]), default=None,
              help="Default: the encoder's, else paper.")
@click.option("--batch-size", type=click.IntRange(min=1), default=None, help="Default: the paper's (512).")
@click.option("--buffer-size", type=click.IntRange(min=1), default=None, help="Default: the paper's (100000).")
@click.option("--learning-starts", type=click.IntRange(min=0), default=None, help="Default: the paper's (1000).")
@click.option("--lr", type=click.FloatRange(min=0, min_open=True, max=1), default=None,
              help="Learning rate of actor, critic and encoder  [default: the paper's, by task]")
@click.option("--hidden", type=click.IntRange(min=1), default=None, help="Actor/critic width (default 1024).")
@click.option("--output-activation", type=click.Choice(list(OUTPUT_ACTIVATIONS)), default=None,
              help="How the encoder's projections end: none (their LayerNorm) or tanh  [default: the algorithm's, "
                   "RAD none, DrQ tanh; a run of sb3_vpcpm before the choice existed resumes with tanh]")
@click.option("--no-cache", is_flag=True, help="Frozen mode: run the encoder in every update (no feature cache).")
@click.option("--head-precision", type=click.Choice(["fp32", "bf16", "auto"]), default="fp32", show_default=True,
              help="Hidden layers of the actor/Q heads in bf16 (outputs, losses, optimizers stay fp32).")
@click.option("--device", default="auto", show_default=True)
@click.option("--torch-threads", type=click.IntRange(min=1), default=None,
              help="Torch CPU threads (use 1 per run when several runs share a CPU).")
@click.option("--label", default=None, help="Configuration label used by reports.")
@click.option("--debug", is_flag=True, help="Raise on NaN/inf in observations, rewards and actions.")
@click.option("--quiet", is_flag=True, help="No progress.")
@user_errors
def train_command(task, algo, encoder, mode, env_steps, seed, out, resume, extend, overwrite, eval_freq,
                  eval_episodes, checkpoint_every, keep_buffer, sb3_zip, render_profile, batch_size, buffer_size,
                  learning_starts, lr, hidden, output_activation, no_cache, head_precision, device, torch_threads,
                  label, debug, quiet) -> None:
    """Train a RAD/DrQ agent on a DMC task with the paper's settings (sb3_vpcpm.training.train_agent)."""
    from sb3_vpcpm.training import train_agent

    parse_task_option(task)
    overrides = {k: v for k, v in dict(batch_size=batch_size, buffer_size=buffer_size, learning_rate=lr,
                                       learning_starts=learning_starts).items() if v is not None}
    overrides["head_precision"] = head_precision
    policy_overrides = {**({"net_arch": [hidden, hidden]} if hidden else {}),
                        **({"output_activation": output_activation} if output_activation else {})} or None
    train_agent(task, algo, encoder_spec(encoder), mode, env_steps, seed, out, resume=resume, extend=extend,
                overwrite=overwrite, eval_freq=eval_freq, eval_episodes=eval_episodes,
                checkpoint_every=checkpoint_every, keep_buffer=keep_buffer, sb3_zip=sb3_zip,
                render_profile=render_profile,
                device=device,
                cache_features=not no_cache, debug=debug, progress_bar=not quiet, label=label,
                algo_overrides=overrides, policy_overrides=policy_overrides, torch_threads=torch_threads)
    results = Path(out) / "results.md"
    click.echo(results.read_text() if results.exists() else f"done: {out}")


@click.command("evaluate")
@click.argument("run")
@click.option("--episodes", type=click.IntRange(min=1), default=10, show_default=True)
@click.option("--seed", type=int, default=12345, show_default=True)
@click.option("--video", type=click.Path(dir_okay=False), default=None, help="Write the first episode (.mp4/.gif).")
@video_size_option
@click.option("--device", default="auto", show_default=True)
@click.option("--trust-pickle", is_flag=True,
              help="Allow RUN to be an SB3 model.zip: loading one unpickles it, which runs any code it holds.")
@user_errors
def evaluate_command(run, episodes, seed, video, video_size, device, trust_pickle) -> None:
    """Evaluate a trained agent with deterministic actions: RUN is a run folder (its pickle-free agent/ is
    loaded), a shared agent folder or hub:ORG/NAME@REV (sb3_vpcpm.training.evaluate_run)."""
    import numpy as np

    from sb3_vpcpm.training import evaluate_run

    returns = evaluate_run(run, episodes=episodes, seed=seed, video=video, device=device, trust_pickle=trust_pickle,
                           video_size=video_size or None)
    click.echo(f"{episodes} episodes: {np.mean(returns):.1f} ± {np.std(returns):.1f} "
               f"(returns {[round(r, 1) for r in returns]})")
    if video:
        click.echo(f"wrote {video}")


def _weights_dtypes() -> tuple[str, ...]:
    from sb3_vpcpm.serialization import WEIGHTS_DTYPES

    return tuple(WEIGHTS_DTYPES)


@click.command("export")
@click.argument("run", type=click.Path(exists=True, file_okay=False))
@click.option("--out", required=True, type=click.Path(file_okay=False), help="The shared agent folder to write.")
@click.option("--episodes", type=click.IntRange(min=1), default=10, show_default=True,
              help="Deterministic evaluation episodes recorded in its config and card.")
@click.option("--seed", type=int, default=12345, show_default=True, help="Seed of the evaluation env.")
@click.option("--gif/--no-gif", default=True, show_default=True, help="Write episode.gif (the first episode).")
@video_size_option
@click.option("--overwrite", is_flag=True, help="Replace an agent folder at --out.")
@click.option("--device", default="auto", show_default=True)
@click.option("--weights-dtype", type=LazyChoice(_weights_dtypes), default="float32", show_default=True,
              help="How the weights are stored; float16 halves the folder, and the agent is then evaluated both as "
                   "trained and as shipped.")
@click.option("--actor-only", is_flag=True,
              help="Leave out the critics: an agent for acting (a third of the size at 1024-wide heads, a ninth "
                   "with --encoder-source) that cannot continue training.")
@click.option("--encoder-source", metavar="SPEC",
              help="Leave out the frozen encoder and reference its artifact: a pinned hub:ORG/NAME@COMMIT, or its "
                   "folder relative to --out (../../cartpole-swingup in models/agents/; ../../<task>-drq for the "
                   "DrQ-matched encoders). Loading checks its sha256.")
@user_errors
def export_command(run, out, episodes, seed, gif, video_size, overwrite, device, weights_dtype, actor_only,
                   encoder_source) -> None:
    """Write a finished run's agent as a shared folder (weights, evaluation, learning curve, GIF, model card),
    ready for `sb3-vpcpm push` (sb3_vpcpm.training.export_run)."""
    import json

    from sb3_vpcpm.training import export_run

    folder = export_run(run, out, episodes=episodes, seed=seed, gif=gif, overwrite=overwrite, device=device,
                        weights_dtype=weights_dtype, critics=not actor_only, encoder_source=encoder_source,
                        video_size=video_size or None)
    config = json.loads((folder / "config.json").read_text())
    evaluation, reference = config["evaluation"], config.get("evaluation_float32")
    click.echo(f"Wrote {folder}: {evaluation['mean']:.1f} ± {evaluation['std']:.1f} over {episodes} episodes"
               + (f" with {weights_dtype} weights ({reference['mean']:.1f} ± {reference['std']:.1f} as trained)."
                  if reference else "."))


@click.command("report")
@click.argument("runs", nargs=-1, required=True, type=click.Path(exists=True))
@click.option("--out", type=click.Path(file_okay=False), required=True, help="Folder for results.md and curves.png.")
@click.option("--at", "at_steps", multiple=True, type=click.IntRange(min=0),
              help="Environment steps of the table rows (repeatable); default: the last evaluation.")
@click.option("--references/--no-references", default=True, show_default=True,
              help="Show the published results (the paper's Table 2, state SAC) of the runs' algorithms and tasks.")
@user_errors
def report_command(runs, out, at_steps, references) -> None:
    """Aggregate runs (seeds of configurations) into the paper's table and learning curves
    (sb3_vpcpm.report.build_report)."""
    from sb3_vpcpm.report import build_report

    md, png = build_report(list(runs), out, at_steps=sorted(at_steps) or None, references=references)
    click.echo(md.read_text())
    click.echo(f"wrote {md} and {png}")


@click.command("zoo", context_settings={"ignore_unknown_options": True, "help_option_names": []})
@click.argument("args", nargs=-1, type=click.UNPROCESSED)
@user_errors
def zoo_command(args: tuple[str, ...]) -> None:
    """rl-zoo3's training (python -m rl_zoo3.train ARGS) with --algo rad and --algo drq added
    (sb3_vpcpm.zoo.zoo_train). `sb3-vpcpm zoo --help` shows rl-zoo3's options."""
    from sb3_vpcpm.zoo import zoo_train

    zoo_train(args)


COMMANDS = (train_command, evaluate_command, export_command, report_command, zoo_command)
