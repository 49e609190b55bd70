"""Stage 1 commands: ``collect``, ``pretrain``, ``probe``.

Options left out take the Python function's default (written once, there).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import click

from sb3_vpcpm.cli._common import LazyChoice, parse_task_option, user_errors
from sb3_vpcpm.settings import OUTPUT_ACTIVATIONS, Augmentation


def _given(**options: Any) -> dict[str, Any]:
    return {key: value for key, value in options.items() if value is not None}


def _objective_names() -> list[str]:
    from sb3_vpcpm.pretraining.objectives import OBJECTIVES

    return sorted(OBJECTIVES)


def _parse_objective_options(options: tuple[str, ...]) -> dict[str, Any]:
    parsed = {}
    for option in options:
        key, sep, value = option.partition("=")
        if not sep or not key:
            raise click.BadParameter(f"{option!r} is not KEY=VALUE", param_hint="--objective-option")
        try:
            parsed[key] = json.loads(value)
        except ValueError:
            parsed[key] = value
    return parsed


@click.command("collect")
@click.option("--task", required=True, help="DOMAIN-TASK of dm_control, e.g. cartpole-swingup.")
@click.option("--transitions", type=click.IntRange(min=1), default=None,
              help="Transitions to collect  [default: the paper's 25000, 50000 for cheetah and walker]")
@click.option("--out", type=click.Path(file_okay=False), required=True, help="Dataset folder to create.")
@click.option("--image-size", type=click.IntRange(min=16), default=None,
              help="Height and width of the stored frames  [default: 100: training crops 84x84 from 100]")
@click.option("--render-profile", type=click.Choice(["paper", "fast"]), default=None,
              help="'fast' turns off shadows, reflections and multisampling (several times faster)  "
                   "[default: paper]")
@click.option("--seed", type=int, default=None, help="Episode i uses seed + i  [default: 0]")
@click.option("--workers", type=click.IntRange(min=1), default=None,
              help="Parallel processes (the dataset is the same for any number)  [default: 1]")
@click.option("--resume", is_flag=True, help="Continue an interrupted collection in --out.")
@click.option("--action-repeat", type=click.IntRange(min=1), default=None,
              help="Physics steps per action  [default: the paper's per domain]")
@click.option("--frame-stack", type=click.IntRange(min=1), default=None,
              help="Frames per observation at training time (recorded; frames are stored once)  [default: 3]")
@user_errors
def collect_command(task: str, transitions: int | None, out: str, image_size: int | None,
                    render_profile: str | None, seed: int | None, workers: int | None, resume: bool,
                    action_repeat: int | None, frame_stack: int | None) -> None:
    """Collect reward-free transitions with a uniform random policy (sb3_vpcpm.pretraining.collect_dataset)."""
    from sb3_vpcpm.pretraining.collect import collect_dataset
    from sb3_vpcpm.pretraining.dataset import dataset_fingerprint, read_manifest

    domain, task_name = parse_task_option(task)
    folder = collect_dataset(domain, task_name, out, resume=resume, **_given(
        transitions=transitions, image_size=image_size, render_profile=render_profile, seed=seed, workers=workers,
        frame_stack=frame_stack, action_repeat=action_repeat))
    manifest, _ = read_manifest(folder)
    click.echo(f"{folder}: {manifest['transitions']} transitions in {len(manifest['episodes'])} episodes, "
               f"fingerprint {dataset_fingerprint(folder)[:16]}")


@click.command("pretrain")
@click.option("--data", "data", multiple=True, required=True, type=click.Path(file_okay=False),
              help="Dataset folder (`sb3-vpcpm collect`); repeat it for --objective classification.")
@click.option("--objective", type=LazyChoice(_objective_names), default="vpcpm", show_default=True)
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Encoder artifact folder to write.")
@click.option("--iterations", type=click.IntRange(min=1), default=None,
              help="Iterations  [default: the number of transitions, as in the paper]")
@click.option("--batch-size", type=click.IntRange(min=1), default=None, help="[default: 512, the paper's]")
@click.option("--lr", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Learning rate  [default: 1e-4 walker, 2e-4 cheetah, 1e-3 otherwise; 3e-4 classification]")
@click.option("--image-size", type=click.IntRange(min=8), default=None,
              help="Size the encoder sees (crops of the stored frames)  [default: 84; the frames' size for shift]")
@click.option("--augmentation", type=click.Choice([a.value for a in Augmentation]), default=None,
              help="crop: RAD's random crop (the paper's; 100-px data); shift: DrQ's pad-and-crop-back (84-px data, "
                   "for DrQ agents); none: center crops  [default: crop]")
@click.option("--pad", type=click.IntRange(min=1), default=None, help="Padding of --augmentation shift  [default: 4]")
@click.option("--output-activation", type=click.Choice(list(OUTPUT_ACTIVATIONS)), default=None,
              help="How the encoder's projection ends: tanh, or none (its LayerNorm)  [default: RAD's, none, for crop "
                   "and none; DrQ's, tanh, for shift]")
@click.option("--device", default=None, help="auto, cpu, cuda, cuda:1, ...  [default: auto]")
@click.option("--precision", type=click.Choice(["auto", "fp32", "bf16"]), default=None, help="[default: auto]")
@click.option("--seed", type=int, default=None, help="[default: 0]")
@click.option("--checkpoint-every", type=click.IntRange(min=0), default=None,
              help="[default: a tenth of --iterations, at most 1000]")
@click.option("--log-dir", type=click.Path(file_okay=False), default=None,
              help="Metrics, TensorBoard and checkpoints  [default: OUT.train next to OUT]")
@click.option("--log-interval", type=click.IntRange(min=1), default=None, help="[default: 10 iterations]")
@click.option("--objective-option", "-O", "objective_options", multiple=True, metavar="KEY=VALUE",
              help="Objective keyword (JSON value), e.g. -O target=online_detached -O inverse_loss=mse.")
@click.option("--resume", is_flag=True, help="Continue from the checkpoint in --log-dir.")
@click.option("--overwrite", is_flag=True, help="Replace an existing artifact at --out (and a stale log dir).")
@click.option("--no-progress", is_flag=True, help="No progress bar.")
@user_errors
def pretrain_command(data: tuple[str, ...], objective: str, out: str, iterations: int | None,
                     batch_size: int | None, lr: float | None, image_size: int | None, augmentation: str | None,
                     pad: int | None, output_activation: str | None, device: str | None,
                     precision: str | None, seed: int | None, checkpoint_every: int | None, log_dir: str | None,
                     log_interval: int | None, objective_options: tuple[str, ...], resume: bool, overwrite: bool,
                     no_progress: bool) -> None:
    """Pretrain a pixel encoder on reward-free transitions and write it as an artifact
    (sb3_vpcpm.pretraining.pretrain_encoder)."""
    from sb3_vpcpm.pretraining.trainer import pretrain_encoder

    trainer = pretrain_encoder(
        list(data), out, objective, log_dir=log_dir, resume=resume, overwrite=overwrite, progress=not no_progress,
        objective_kwargs=_parse_objective_options(objective_options), **_given(
            iterations=iterations, batch_size=batch_size, lr=lr, image_size=image_size, augmentation=augmentation,
            pad=pad, output_activation=output_activation, device=device,
            precision=precision, seed=seed, checkpoint_every=checkpoint_every, log_interval=log_interval))
    click.echo(f"wrote {out}: {objective}, {trainer.iteration} iterations at batch {trainer.batch_size}, lr "
               f"{trainer.lr:g}, {trainer.device} {trainer.precision}, {trainer.stats['wall_time_s']:.0f} s, "
               f"data wait {100 * trainer.data_wait_fraction:.1f}%; logs in {trainer.log_dir}")


@click.command("probe")
@click.option("--encoder", required=True,
              help="Encoder artifact folder, hub:ORG/NAME@REV spec, or a pretraining run's log dir (its latest "
                   "checkpoint: a run probed part way).")
@click.option("--data", required=True, type=click.Path(file_okay=False), help="Dataset folder (`sb3-vpcpm collect`).")
@click.option("--holdout", type=click.FloatRange(0, 1, min_open=True, max_open=True), default=None,
              help="Share of the episodes held out for R^2  [default: 0.2]")
@click.option("--alpha", type=click.FloatRange(min=0), default=None,
              help="Ridge penalty  [default: cross-validated over training episodes]")
@click.option("--device", default=None, help="auto, cpu, cuda, cuda:1, ...  [default: auto]")
@click.option("--precision", type=click.Choice(["auto", "fp32", "bf16"]), default=None, help="[default: auto]")
@click.option("--batch-size", type=click.IntRange(min=1), default=None, help="[default: 256]")
@click.option("--max-frames", type=click.IntRange(min=2), default=None,
              help="At most this many frames per split, evenly spaced  [default: all]")
@click.option("--seed", type=int, default=None, help="Seed of the split and the random encoder  [default: 0]")
@click.option("--no-random", is_flag=True, help="Skip the random-encoder baseline.")
@click.option("--write-card", is_flag=True, help="Record the result in the artifact's config.json and README.md.")
@click.option("--json", "json_out", type=click.Path(dir_okay=False), default=None, help="Write the result as JSON.")
@user_errors
def probe_command(encoder: str, data: str, holdout: float | None, alpha: float | None, device: str | None,
                  precision: str | None, batch_size: int | None, max_frames: int | None, seed: int | None,
                  no_random: bool, write_card: bool, json_out: str | None) -> None:
    """Ridge probe of a frozen encoder: held-out R^2 of the true state, against a random encoder
    (sb3_vpcpm.pretraining.probe_encoder, then write_probe_to_artifact with --write-card)."""
    from sb3_vpcpm.artifacts import HUB_PREFIX
    from sb3_vpcpm.fileio import atomic_write_text
    from sb3_vpcpm.pretraining.dataset import load_dataset
    from sb3_vpcpm.pretraining.probe import is_checkpoint, probe_encoder, write_probe_to_artifact

    if write_card and encoder.startswith(HUB_PREFIX):
        raise click.UsageError("--write-card needs a local artifact folder; download the hub artifact first.")
    if write_card and is_checkpoint(encoder):
        raise click.UsageError("--write-card needs an encoder artifact, not a checkpoint: write it with --json, "
                               "or probe the artifact the finished run writes.")
    dataset = load_dataset(data)
    result = probe_encoder(encoder, dataset, random_baseline=not no_random, **_given(
        holdout_fraction=holdout, ridge_alpha=alpha, batch_size=batch_size, device=device, precision=precision,
        seed=seed, max_frames=max_frames))
    click.echo(result.to_markdown())
    if result.checkpoint_iteration is not None:
        click.echo(f"(the online encoder of {encoder} at iteration {result.checkpoint_iteration})")
    click.echo(f"{result.wall_time_s:.1f} s on {result.device} ({result.precision})")
    if json_out is not None:
        Path(json_out).parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(json_out, json.dumps(result.to_dict(), indent=2, allow_nan=False) + "\n")
        click.echo(f"wrote {json_out}")
    if write_card:
        folder = write_probe_to_artifact(encoder, result, dataset)
        click.echo(f"recorded the probe in {folder}")


COMMANDS = (collect_command, pretrain_command, probe_command)
