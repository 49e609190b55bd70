"""Collection throughput against the render + physics floor, measured in the same run.

The floor is what collecting cannot beat: the dm_control physics steps (action repeat included) and one render
per agent step by the env's own camera, nothing else (no gymnasium wrappers, no frame copies, no saving). The
``physics.render`` column is dm_control's own call, which builds and frees a camera and its scene each time (what
the env did before it kept one camera).
``collect_dataset`` adds the env wrappers, the uniform random policy, compression, sha256 and atomic
writes. Its wall time includes starting the workers and building each env and OpenGL context once; the
``steady`` column leaves that out by subtracting the wall time of a 1-transition collection.

Each figure is the best of ``--repeats`` runs, floor and collection interleaved, because the
machine may be shared.

    MUJOCO_GL=egl python benchmarks/bench_collect.py [--transitions 375] [--repeats 3] [--workers 1 2]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from sb3_vpcpm.envs import make_dmc_env
from sb3_vpcpm.pretraining.collect import collect_dataset


def measure_floor(domain: str, task: str, image_size: int, profile: str, steps: int) -> dict[str, float]:
    """Seconds per agent step of physics, of rendering with the env's camera, and of ``physics.render``."""
    env = make_dmc_env(domain, task, image_size=image_size, frame_stack=1, render_profile=profile)
    env.reset(seed=0)  # builds the OpenGL context and renders once, outside the timing
    pixel_env = env.unwrapped
    # The bare dm_control Environment and the exact render call DMCPixelEnv makes.
    dm_env, camera, flags = pixel_env._dmc._env, pixel_env._render_camera(), pixel_env._render_flags
    physics, repeat, spec = dm_env.physics, pixel_env.pixel_spec.action_repeat, pixel_env.pixel_spec
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, env.action_space.shape[0]))
    physics_s = render_s = fresh_s = 0.0
    for action in actions:
        t0 = time.perf_counter()
        for _ in range(repeat):
            if dm_env.step(action).last():
                dm_env.reset()
        t1 = time.perf_counter()
        camera.render(render_flag_overrides=dict(flags))
        t2 = time.perf_counter()
        physics.render(height=spec.image_size, width=spec.image_size, camera_id=spec.camera_id,
                       render_flag_overrides=dict(flags))
        fresh_s += time.perf_counter() - t2
        render_s += t2 - t1
        physics_s += t1 - t0
    env.close()
    return {"physics": physics_s / steps, "render": render_s / steps, "physics.render": fresh_s / steps}


def measure_collect(domain: str, task: str, image_size: int, profile: str, transitions: int,
                    workers: int) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        collect_dataset(domain, task, Path(tmp) / "data", transitions=transitions, image_size=image_size,
                        render_profile=profile, workers=workers, progress=False)
        return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="cartpole-swingup")
    parser.add_argument("--image-size", type=int, default=100)
    parser.add_argument("--transitions", type=int, default=375, help="per measurement (3 cartpole episodes)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--profiles", nargs="+", default=["fast", "paper"], choices=["fast", "paper"])
    parser.add_argument("--workers", nargs="+", type=int, default=[1])
    args = parser.parse_args()
    domain, task = args.task.split("-", 1)

    rows = []
    for profile in args.profiles:
        for workers in args.workers:
            physics = render = fresh = setup = wall = float("inf")
            for _ in range(args.repeats):
                floor = measure_floor(domain, task, args.image_size, profile, args.transitions)
                physics, render = min(physics, floor["physics"]), min(render, floor["render"])
                fresh = min(fresh, floor["physics.render"])
                setup = min(setup, measure_collect(domain, task, args.image_size, profile, 1, workers))
                wall = min(wall, measure_collect(domain, task, args.image_size, profile, args.transitions,
                                                 workers))
            floor_rate = 1.0 / (physics + render)
            steady = (args.transitions - 1) / max(wall - setup, 1e-9)
            rows.append((profile, workers, physics * 1e3, render * 1e3, fresh * 1e3, floor_rate,
                         args.transitions / wall, steady, steady / floor_rate))

    print(f"\n{args.task} at {args.image_size}x{args.image_size}, {args.transitions} transitions per run, "
          f"best of {args.repeats}\n")
    print("| profile | workers | physics ms/step | render ms/step | physics.render ms/step | floor transitions/s "
          "| collect transitions/s | collect steady transitions/s | steady / floor |")
    print("|---|---|---|---|---|---|---|---|---|")
    for profile, workers, phys, rend, fresh, floor_rate, rate, steady, ratio in rows:
        print(f"| {profile} | {workers} | {phys:.2f} | {rend:.2f} | {fresh:.2f} | {floor_rate:.0f} | {rate:.0f} "
              f"| {steady:.0f} | {ratio:.2f} |")


if __name__ == "__main__":
    main()
