"""Pretraining throughput: the trainer's path against a plain fp32 NCHW loop of the same objective.

    python benchmarks/bench_pretrain.py [--iterations 3] [--warmup 1] [--batch-size 512] [--data PATH]

Both rows run the same objective (``vpcpm`` by default: forward step, inverse step, EMA update) at the
same batch size on ``--image-size`` crops of ``--render-size`` frames, in the same process:

- **trainer**: :class:`VPCPMPretrainer` as shipped: channels_last, bf16 autocast where the device runs it
  natively (``precision="auto"``), sampling and cropping prefetched in a background thread.
- **plain**: the textbook loop: sample, crop with :func:`sb3_vpcpm.augmentations.random_crop`, convert,
  then fp32 NCHW forward/backward and the same two Adam steps, all in the training thread.

Both rows share the process, hence its allocator settings (huge pages, see below). Without ``--data``
a synthetic dataset of random frames is written to a temporary folder (the cost of an iteration does
not depend on what the pixels show). The load average is printed before and after, since other
processes on a small machine change the numbers. Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import tempfile
import time
from pathlib import Path

# Transparent huge pages for tensors >= 2 MB (read by torch once, at its first allocation): the
# activations here are 50-100 MB each, and 4 KB page faults on every fresh one cost ~20% of an iteration.
os.environ.setdefault("THP_MEM_ALLOC_ENABLE", "1")

import numpy as np
import torch as th

from sb3_vpcpm.augmentations import random_crop
from sb3_vpcpm.encoder import PixelEncoder
from sb3_vpcpm.pretraining.dataset import load_dataset, write_dataset
from sb3_vpcpm.pretraining.objectives import get_objective_class
from sb3_vpcpm.pretraining.trainer import VPCPMPretrainer


def synthetic_dataset(folder: Path, render_size: int, episodes: int, length: int, action_dim: int) -> Path:
    rng = np.random.default_rng(0)
    spec = dict(domain="cartpole", task="swingup", image_size=render_size, frame_stack=3, action_repeat=8,
                camera_id=0, render_profile="fast")
    eps = ({"frames": rng.integers(0, 256, (length + 1, 3, render_size, render_size), dtype=np.uint8),
            "actions": rng.uniform(-1, 1, (length, action_dim)).astype(np.float32)} for _ in range(episodes))
    return write_dataset(folder, eps, spec)


def time_trainer(data, objective: str, batch_size: int, image_size: int, warmup: int, iterations: int) -> dict:
    """The shipped trainer; per-iteration times come from its own ``metrics.csv`` rows (log_interval=1),
    so the warm-up iterations (oneDNN primitive creation, the first batch) are left out."""
    with tempfile.TemporaryDirectory() as log_dir:
        trainer = VPCPMPretrainer(data, objective, iterations=warmup + iterations, batch_size=batch_size,
                                  image_size=image_size, progress=False, log_interval=1, log_dir=log_dir,
                                  checkpoint_every=0)
        trainer.train()
        with open(Path(log_dir) / "metrics.csv", newline="") as handle:
            rows = [row for row in csv.DictReader(handle) if int(row["iteration"]) > warmup]
    ms = [float(row["time/ms_per_iteration"]) for row in rows]
    waits = [float(row["time/data_wait_fraction"]) * m for row, m in zip(rows, ms)]
    return {"path": f"trainer ({trainer.precision}, channels_last={trainer.channels_last}, prefetch=2)",
            "ms_per_iteration": sum(ms) / len(ms), "it_per_s": 1000 * len(ms) / sum(ms),
            "data_wait_fraction": sum(waits) / sum(ms), "metrics": trainer.last_metrics}


def time_plain(data, objective: str, batch_size: int, image_size: int, warmup: int, iterations: int) -> dict:
    """The same objective in a plain synchronous fp32 NCHW loop."""
    dataset = load_dataset(data)
    th.manual_seed(0)
    encoder = PixelEncoder((3 * dataset.frame_stack, image_size, image_size))
    model = get_objective_class(objective)(encoder, dataset.action_dim)
    lr = model.default_lr(dataset.pixel_spec.get("domain"))
    optimizers = {step: th.optim.Adam(groups, lr=lr) for step, groups in model.param_groups(lr).items()}
    rng = np.random.default_rng(0)
    wall = wait = 0.0
    for i in range(warmup + iterations):
        start = time.perf_counter()
        obs, actions, next_obs = dataset.sample(batch_size, rng)
        sources = {"obs": th.from_numpy(obs), "next_obs": th.from_numpy(next_obs)}
        batch = {name: random_crop(sources[view.source], image_size).float() / 255
                 for name, view in model.views.items()}
        batch["actions"] = th.from_numpy(actions)
        data_time = time.perf_counter() - start
        for step in model.steps:
            model.zero_grad(set_to_none=True)
            loss, _ = model.losses(step, batch)
            loss.backward()
            optimizers[step].step()
        with th.no_grad():
            for online, target, tau in model.ema_pairs():
                for p, q in zip(online.parameters(), target.parameters()):
                    q.lerp_(p, tau)
        if i >= warmup:
            wall += time.perf_counter() - start
            wait += data_time
    return {"path": "plain (fp32, NCHW, synchronous data)", "ms_per_iteration": 1000 * wall / iterations,
            "it_per_s": iterations / wall, "data_wait_fraction": wait / wall}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--objective", default="vpcpm")
    parser.add_argument("--iterations", type=int, default=3, help="timed iterations per row")
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--batch-size", type=int, default=512)
    parser.add_argument("--image-size", type=int, default=84, help="crop size")
    parser.add_argument("--render-size", type=int, default=100, help="stored frame size (synthetic data)")
    parser.add_argument("--data", default=None, help="a dataset folder instead of synthetic frames")
    parser.add_argument("--json", default=None, help="also write the results to this file")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        data = args.data or synthetic_dataset(Path(tmp) / "data", args.render_size, episodes=10, length=100,
                                              action_dim=1)
        load_before = os.getloadavg()
        rows = [time_plain(data, args.objective, args.batch_size, args.image_size, args.warmup, args.iterations),
                time_trainer(data, args.objective, args.batch_size, args.image_size, args.warmup,
                             args.iterations)]
        load_after = os.getloadavg()
    speedup = rows[0]["ms_per_iteration"] / rows[1]["ms_per_iteration"]
    print(f"{args.objective}, batch {args.batch_size}, {args.image_size}x{args.image_size} crops of "
          f"{args.render_size}x{args.render_size}, {args.iterations} timed iterations after {args.warmup} warm-up; "
          f"torch {th.__version__}, {th.get_num_threads()} threads, {platform.machine()}, "
          f"load average {load_before[0]:.2f} before / {load_after[0]:.2f} after on {os.cpu_count()} CPUs")
    print("\n| path | ms/iteration | iterations/s | data wait |\n|---|---|---|---|")
    for row in rows:
        print(f"| {row['path']} | {row['ms_per_iteration']:.0f} | {row['it_per_s']:.3f} | "
              f"{100 * row['data_wait_fraction']:.1f}% |")
    print(f"\nspeed-up of the trainer over the plain loop: {speedup:.2f}x")
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "speedup": speedup, "load_before": load_before,
                                               "load_after": load_after, "args": vars(args)}, indent=2))


if __name__ == "__main__":
    main()
