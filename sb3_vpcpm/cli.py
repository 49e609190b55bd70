"""The ``sb3-vpcpm`` command line: collect, pretrain, probe, train, evaluate, report, push, download."""

from __future__ import annotations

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


if __name__ == "__main__":
    main()
