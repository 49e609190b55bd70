"""Memory and sampling cost of PixelReplayBuffer against SB3's ReplayBuffer; prints Markdown tables.

    python benchmarks/bench_buffer.py                    # memory + sampling, batch 512, 5000 transitions
    python benchmarks/bench_buffer.py --sac-update       # also one SAC gradient step, for scale
    python benchmarks/bench_buffer.py --device cuda      # sampling and augmentation on a GPU
"""

from __future__ import annotations

import argparse
import platform
import statistics
from collections.abc import Callable

import gymnasium as gym
import numpy as np
import torch as th
from _timing import time_calls  # benchmarks/ is on sys.path when a script runs
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer

from sb3_vpcpm.buffers import PixelReplayBuffer


def per_slot_bytes(buffer: ReplayBuffer) -> float:
    """Bytes per stored transition: arrays indexed by ring slot, divided by the number of slots."""
    arrays = [value for value in vars(buffer).values()
              if isinstance(value, np.ndarray) and value.ndim >= 2 and value.shape[0] == buffer.buffer_size]
    return sum(array.nbytes for array in arrays) / (buffer.buffer_size * buffer.n_envs)


def spaces_for(size: int, action_dim: int) -> tuple[spaces.Box, spaces.Box]:
    return (spaces.Box(0, 255, (9, size, size), dtype=np.uint8),
            spaces.Box(-1, 1, (action_dim,), dtype=np.float32))


def fill(buffer: ReplayBuffer, transitions: int, episode_length: int, seed: int = 0) -> None:
    """Add episodes of random frames, stacked like DMCPixelEnv (reset fills the stack with frame 0)."""
    rng = np.random.default_rng(seed)
    frame_shape = (3, *buffer.obs_shape[1:])
    pool = rng.integers(0, 256, (257, *frame_shape), dtype=np.uint8)
    action_dim = buffer.action_dim
    step = 0
    stack = [pool[0]] * 3
    for t in range(transitions):
        new_frame = pool[(t + 1) % len(pool)]
        next_stack = [*stack[1:], new_frame]
        step += 1
        done = step == episode_length
        buffer.add(np.concatenate(stack)[None], np.concatenate(next_stack)[None],
                   rng.uniform(-1, 1, (1, action_dim)).astype(np.float32), rng.normal(size=1).astype(np.float32),
                   np.array([done]), [{"TimeLimit.truncated": done}])
        stack = [new_frame] * 3 if done else next_stack
        step = 0 if done else step


def time_ms(fn: Callable[[], object], repeats: int, device: th.device) -> tuple[float, float]:
    """Median and minimum wall time of ``fn`` in milliseconds, after one warm-up call."""
    times = time_calls(fn, repeats, device)
    return statistics.median(times), min(times)


def memory_table(action_dim: int, slots: int) -> list[str]:
    rows = ["| observation | SB3 ReplayBuffer (B/transition) | PixelReplayBuffer (B/transition) | ratio "
            "| 100k transitions: SB3 / ours (GB) |", "|---|---|---|---|---|"]
    for size in (84, 100):
        obs_space, action_space = spaces_for(size, action_dim)
        # np.zeros is lazy: these buffers cost no physical memory until written
        sb3 = per_slot_bytes(ReplayBuffer(slots, obs_space, action_space, device="cpu"))
        ours = per_slot_bytes(PixelReplayBuffer(slots, obs_space, action_space, device="cpu"))
        rows.append(f"| 9x{size}x{size} uint8 | {sb3:,.0f} | {ours:,.0f} | 1/{sb3 / ours:.2f} "
                    f"| {sb3 * 1e5 / 1e9:.1f} / {ours * 1e5 / 1e9:.2f} |")
    return rows


def sampling_table(args: argparse.Namespace, device: th.device) -> list[str]:
    cases = [  # (rendered size, augmentation, kwargs)
        (100, "crop", dict(image_size=84)),
        (84, "shift", dict(pad=4)),
        (84, None, {}),
        (100, None, {}),
    ]
    rows = [f"| buffer | rendered | augmentation | output | sample {args.batch_size} (ms, median / min) |",
            "|---|---|---|---|---|"]
    for size, augmentation, kwargs in cases:
        obs_space, action_space = spaces_for(size, args.action_dim)
        buffer = PixelReplayBuffer(args.transitions, obs_space, action_space, device=device,
                                   augmentation=augmentation, **kwargs)
        fill(buffer, args.transitions, args.episode_length)
        median, fastest = time_ms(lambda b=buffer: b.sample(args.batch_size), args.repeats, device)
        label = {"crop": f"crop {size}->{buffer.image_size}", "shift": f"shift pad {buffer.pad}"}.get(
            augmentation, "none")
        out = "x".join(map(str, buffer.sample_shape))
        rows.append(f"| PixelReplayBuffer | {size} | {label} | {out} | {median:.1f} / {fastest:.1f} |")
    if args.sb3_transitions > 0:
        obs_space, action_space = spaces_for(84, args.action_dim)
        sb3 = ReplayBuffer(args.sb3_transitions, obs_space, action_space, device=device)
        fill(sb3, args.sb3_transitions, args.episode_length)
        median, fastest = time_ms(lambda: sb3.sample(args.batch_size), args.repeats, device)
        rows.append(f"| SB3 ReplayBuffer | 84 | none | 9x84x84 | {median:.1f} / {fastest:.1f} |")
    return rows


class _RandomPixels(gym.Env):
    """Just enough env for SAC to build its networks on 9x84x84 observations."""

    def __init__(self, action_dim: int) -> None:
        self.observation_space, self.action_space = spaces_for(84, action_dim)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}


def sac_update_row(args: argparse.Namespace, device: th.device) -> list[str]:
    from stable_baselines3 import SAC
    from stable_baselines3.common.logger import Logger

    model = SAC("CnnPolicy", _RandomPixels(args.action_dim), buffer_size=args.transitions, device=device,
                batch_size=args.batch_size, replay_buffer_class=PixelReplayBuffer,
                replay_buffer_kwargs=dict(augmentation="shift"))
    model.set_logger(Logger(folder=None, output_formats=[]))
    fill(model.replay_buffer, args.transitions, args.episode_length)
    median, fastest = time_ms(lambda: model.train(gradient_steps=1, batch_size=args.batch_size),
                              max(2, args.repeats // 4), device)
    return ["", f"One SAC gradient step (SB3 CnnPolicy, NatureCNN, batch {args.batch_size}, 9x84x84, "
                f"sampling with shift included): {median:.0f} ms median, {fastest:.0f} ms min."]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--transitions", type=int, default=5000, help="transitions in each sampled buffer")
    parser.add_argument("--sb3-transitions", type=int, default=5000,
                        help="transitions in the SB3 ReplayBuffer sampled for reference (0 to skip)")
    parser.add_argument("--batch-size", type=int, default=512)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--episode-length", type=int, default=125, help="cartpole: 1000 steps / repeat 8")
    parser.add_argument("--action-dim", type=int, default=6, help="6: cheetah and walker")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--sac-update", action="store_true", help="also time one SAC gradient step")
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    args = parser.parse_args()
    device = th.device(args.device)
    if args.threads is not None:
        th.set_num_threads(args.threads)

    print(f"Machine: {platform.processor() or platform.machine()}, torch {th.__version__}, "
          f"{th.get_num_threads()} threads, device {device}"
          + (f" ({th.cuda.get_device_name(device)})" if device.type == "cuda" else ""))
    print()
    print("\n".join(memory_table(args.action_dim, slots=1000)))
    print()
    print(f"Sampling, {args.transitions} stored transitions, episodes of {args.episode_length}:")
    print()
    print("\n".join(sampling_table(args, device)))
    if args.sac_update:
        print("\n".join(sac_update_row(args, device)))


if __name__ == "__main__":
    main()
