"""``sb3-vpcpm check-env``: smoke-test a DMC pixel env."""

from __future__ import annotations

from pathlib import Path

import click

from sb3_vpcpm.cli._common import parse_task_option, user_errors


@click.command("check-env")
@click.option("--task", default="cartpole-swingup", show_default=True, help="DOMAIN-TASK of dm_control.")
@click.option("--steps", type=click.IntRange(min=1), default=200, show_default=True,
              help="Agent steps to run with random actions.")
@click.option("--image-size", type=click.IntRange(min=16), default=84, show_default=True)
@click.option("--render-profile", type=click.Choice(["paper", "fast"]), default="fast", show_default=True)
@click.option("--out", type=click.Path(dir_okay=False), default=None, help="Write the last frame stack as PNG.")
@user_errors
def check_env_command(task: str, steps: int, image_size: int, render_profile: str, out: str | None) -> None:
    """Smoke-test a DMC pixel env: random actions, steps/s, episode returns (sb3_vpcpm.envs.check_env)."""
    from sb3_vpcpm.envs import check_env

    parse_task_option(task)
    result = check_env(task, steps, image_size=image_size, render_profile=render_profile)
    obs = result["observation"]
    click.echo(f"{task}: obs {obs.shape} {obs.dtype}, action {result['action_shape']}, spec {result['pixel_spec']}")
    click.echo(f"{steps} agent steps: {result['steps_per_s']:.1f} steps/s, finished episode returns: "
               f"{[round(r, 1) for r in result['returns']]}")
    if out:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        frames = [obs[i : i + 3] for i in range(0, obs.shape[0], 3)]
        fig, axes = plt.subplots(1, len(frames), figsize=(3 * len(frames), 3), squeeze=False)
        for ax, frame in zip(axes[0], frames):
            ax.imshow(frame.transpose(1, 2, 0))
            ax.axis("off")
        Path(out).parent.mkdir(parents=True, exist_ok=True)  # like the other commands' outputs
        fig.savefig(out, bbox_inches="tight")
        click.echo(f"wrote {out}")


COMMANDS = (check_env_command,)
