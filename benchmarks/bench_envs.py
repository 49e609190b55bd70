"""Agent steps per second of the DMC pixel envs against shimmy's stock dm_control env.

    python benchmarks/bench_envs.py [--steps 300]

The reference is ``gymnasium.make("dm_control/<domain>-<task>-v0", render_mode="rgb_array",
render_kwargs=...)`` with one ``render()`` per step (shimmy's way to get pixels). Every row is measured in
the same run, after a warm-up, with random actions. Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import SubprocVecEnv

from sb3_vpcpm.envs import make_dmc_env, make_dmc_vec_env

TASKS = (("cartpole", "swingup"), ("cheetah", "run"))


def _time_env(env, steps: int) -> float:
    env.reset(seed=0)
    for _ in range(10):  # warm-up: GL context creation, first renders
        env.step(env.action_space.sample())
    start = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - start)


class _RenderEveryStep(gym.Wrapper):
    def step(self, action):
        out = self.env.step(action)
        self.env.render()
        return out


def reference_steps_per_s(domain: str, task: str, image_size: int, steps: int) -> float:
    import shimmy

    gym.register_envs(shimmy)
    env = gym.make(f"dm_control/{domain}-{task}-v0", render_mode="rgb_array",
                   render_kwargs=dict(height=image_size, width=image_size, camera_id=0))
    rate = _time_env(_RenderEveryStep(env), steps)
    env.close()
    return rate


def vec_steps_per_s(domain: str, task: str, image_size: int, profile: str, steps: int) -> float:
    venv = make_dmc_vec_env(domain, task, n_envs=2, vec_env_cls=SubprocVecEnv, image_size=image_size,
                            render_profile=profile)
    venv.reset()
    actions = np.zeros((2, *venv.action_space.shape), np.float32)
    for _ in range(10):
        venv.step(actions)
    rng = np.random.default_rng(0)
    start = time.perf_counter()
    for _ in range(steps):
        venv.step(rng.uniform(-1, 1, actions.shape).astype(np.float32))
    rate = 2 * steps / (time.perf_counter() - start)
    venv.close()
    return rate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=300, help="timed agent steps per row")
    args = parser.parse_args()
    print(f"MUJOCO_GL={os.environ['MUJOCO_GL']}, {os.cpu_count()} CPUs, {args.steps} steps per row\n")
    print("| task | size | shimmy stock (steps/s) | paper (steps/s) | fast (steps/s) | paper x2 subproc | "
          "fast x2 subproc | fast / stock | paper / stock |")
    print("|---|---|---|---|---|---|---|---|---|")
    for domain, task in TASKS:
        for size in (84, 100):
            ref = reference_steps_per_s(domain, task, size, args.steps)
            rates = {}
            for profile in ("paper", "fast"):
                env = make_dmc_env(domain, task, seed=0, image_size=size, render_profile=profile)
                rates[profile] = _time_env(env, args.steps)
                env.close()
                rates[profile + "_vec"] = vec_steps_per_s(domain, task, size, profile, args.steps // 2)
            print(f"| {domain}-{task} | {size} | {ref:.0f} | {rates['paper']:.0f} | {rates['fast']:.0f} | "
                  f"{rates['paper_vec']:.0f} | {rates['fast_vec']:.0f} | {rates['fast'] / ref:.1f}x | "
                  f"{rates['paper'] / ref:.1f}x |", flush=True)


if __name__ == "__main__":
    main()
