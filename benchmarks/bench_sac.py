"""SAC from pixels: update time, training throughput and replay memory, stock SB3 vs RAD/DrQ; Markdown tables.

    python benchmarks/bench_sac.py            # everything (about 10 minutes on a 2-core CPU)
    python benchmarks/bench_sac.py --quick    # fewer repetitions and shorter training runs
    python benchmarks/bench_sac.py --sections updates memory --device cuda
    python benchmarks/bench_sac.py --threads 1    # on a CPU shared with other jobs (see below)

1. ``updates``: milliseconds per gradient step at batch 512 on 9x84x84 (hidden 1024, 50 features, the
   paper's 32-filter x 4-layer encoder), all in one run, after a warm-up call. Buffers are filled through
   ``model.learn`` (``learning_starts`` out of reach, so no update happens) on a synthetic env of random
   uint8 frames with consistent frame stacks; each repetition is then ``model.train(gradient_steps=2,
   batch_size=512)``, one actor/target cycle of RAD (SB3's SAC updates its actor every step), sampling
   and augmentation included. Rows: SB3's stock ``SAC("CnnPolicy")`` (NatureCNN, its ReplayBuffer), the
   same with our encoder (``vpcpm_policy_kwargs``, SB3's train loop: where the speed-up comes from), RAD
   and DrQ fine-tuned, RAD frozen (convs) without and with the conv-map cache, sb3_vpcpm 0.2's frozen cached
   update (the whole encoder fixed, 4 crops' features cached) beside it, DrQ frozen cached.
2. ``run``: environment steps per second (action repeat counted) of short training runs on the real
   ``cartpole-swingup`` at 100x100, ``render_profile="fast"``, built like ``train_agent`` does (the paper's
   hyperparameters, batch 512), without evaluation: random steps until ``learning_starts``, then one update
   per agent step.
3. ``memory``: bytes of a 100k-transition buffer: PixelReplayBuffer's arrays against SB3 ReplayBuffer's
   (scaled from a small instance's array shapes, not allocated), and the conv-map cache on top.

The CPU may be shared: every row records the 1-minute load average while it was measured; compare rows of
one run only. When other jobs keep the cores busy, pass ``--threads 1``: torch's OpenMP threads spin-wait on
oversubscribed cores (a 300-transition cached fill took 164 s with 2 threads against 3.4 s with 1, load 6 on
2 cores).
"""

from __future__ import annotations

import argparse
import gc
import os
import platform
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from _timing import time_calls  # benchmarks/ is on sys.path when a script runs
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.torch_layers import NatureCNN

from sb3_vpcpm.algorithms import RAD, DrQ, PixelSAC
from sb3_vpcpm.artifacts import save_encoder
from sb3_vpcpm.buffers import CachedConvSamples, FeatureCacheReplayBuffer, PixelReplayBuffer
from sb3_vpcpm.encoder import PixelEncoder
from sb3_vpcpm.precision import resolve_precision
from sb3_vpcpm.settings import paper_settings
from sb3_vpcpm.torch_layers import VPCPMExtractor, vpcpm_policy_kwargs

SECTIONS = ("updates", "run", "memory")
CROP = 84
#: Gradient steps per timed call: one full cycle of RAD's actor and target updates (both every 2 steps).
STEPS_PER_CALL = 2


def load() -> float:
    return os.getloadavg()[0]


class RandomPixelEnv(gym.Env):
    """Random uint8 frames stacked like :class:`~sb3_vpcpm.envs.DMCPixelEnv` (newest last, reset repeats the
    first frame), so PixelReplayBuffer's shift check holds; episodes end with ``truncated=True``."""

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, image_size: int = 84, action_dim: int = 6, frame_stack: int = 3,
                 episode_length: int = 125, seed: int = 0) -> None:
        self.observation_space = spaces.Box(0, 255, (3 * frame_stack, image_size, image_size), np.uint8)
        self.action_space = spaces.Box(-1.0, 1.0, (action_dim,), np.float32)
        self.frame_stack, self.episode_length = frame_stack, episode_length
        self._rng = np.random.default_rng(seed)
        # Drawing frames from a pool keeps the env cheap; the buffers never see two equal consecutive stacks.
        self._pool = self._rng.integers(0, 256, (97, 3, image_size, image_size), dtype=np.uint8)
        self._frames: list[np.ndarray] = []
        self._t = 0

    def _frame(self) -> np.ndarray:
        return self._pool[self._rng.integers(len(self._pool))]

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._t = 0
        self._frames = [self._frame()] * self.frame_stack
        return np.concatenate(self._frames), {}

    def step(self, action: np.ndarray):
        self._t += 1
        self._frames = [*self._frames[1:], self._frame()]
        return np.concatenate(self._frames), float(self._rng.normal()), False, self._t >= self.episode_length, {}


# ---------------------------------------------------------------------------------------------- 1. updates
def random_artifact() -> str:
    """A randomly initialised encoder of the paper's architecture (9x84x84) saved as an artifact: what the stock
    path loads (the weights do not change the timings)."""
    folder = Path(tempfile.mkdtemp(prefix="bench-encoder-")) / "encoder"
    th.manual_seed(0)
    return str(save_encoder(PixelEncoder((9, CROP, CROP)), folder))


def extractor_precision(model: SAC) -> str:
    extractor = model.critic.features_extractor
    if isinstance(extractor, VPCPMExtractor):
        return "bf16" if resolve_precision(extractor.precision, model.device) == "bf16" else "fp32"
    return "bf16" if getattr(model, "_bf16", False) else "fp32"

class LegacyCachedRAD(RAD):
    """The update of sb3_vpcpm 0.2's frozen cached RAD, for comparison: the whole encoder fixed (``freeze="all"``),
    features of 4 crops per stored stack cached (50 floats each), one drawn per sample; the update is the heads'
    alone (the actor reads the critic's features). The cache is a table of random features of that shape."""

    def _setup_model(self) -> None:
        super()._setup_model()
        self._table = th.randn(self.buffer_size, 4, self.critic.features_extractor.features_dim).tanh()

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        self.policy.set_training_mode(True)
        metrics: dict[str, list[float]] = {k: [] for k in ("critic_loss", "actor_loss", "ent_coef", "ent_coef_loss")}
        for _ in range(gradient_steps):
            rows = th.randint(0, len(self._table), (2, batch_size))
            views = th.randint(0, 4, (2, batch_size))
            features = self._table[rows, views]
            actions = th.rand(batch_size, self.action_space.shape[0])
            data = CachedConvSamples(conv_features=features[:1], actions=actions, next_conv_features=features[1:],
                                     dones=th.zeros(batch_size, 1), rewards=th.randn(batch_size, 1))
            self._train_step(data, metrics)

    @staticmethod
    def _project(extractor: th.nn.Module, conv_features: th.Tensor) -> th.Tensor:
        return conv_features  # the cached features are the whole encoder's output

    def _actor_features(self, conv_features: th.Tensor) -> th.Tensor:
        return conv_features


def legacy_cached(env: Callable[[], gym.Env], n: int, args: argparse.Namespace) -> SAC:
    model = LegacyCachedRAD("RADSACPolicy", env(), device=args.device, seed=0, buffer_size=n,
                            batch_size=args.batch_size, learning_starts=10**9,
                            policy_kwargs=vpcpm_policy_kwargs(None, freeze="all",
                                                              features_extractor_kwargs={"image_size": CROP}))
    model.cache_features = True  # its train() samples the table
    return model


def update_configs(args: argparse.Namespace) -> list[tuple[str, str, Callable[[], SAC]]]:
    """(key, label, builder) of each configuration, at batch 512, with a buffer of ``args.transitions``."""
    device, n = args.device, args.transitions
    never = 10**9  # learn() only collects: updates are timed separately
    artifact = random_artifact()
    env84 = lambda: RandomPixelEnv(84, args.action_dim)  # noqa: E731
    env100 = lambda: RandomPixelEnv(100, args.action_dim)  # noqa: E731
    stock = dict(buffer_size=n, batch_size=args.batch_size, learning_starts=never, device=device, seed=0)

    def ours(algo_cls: type[RAD], algo: str, env: Callable[[], gym.Env], freeze: bool, cache: bool,
             heads: str = "fp32") -> SAC:
        # The env is synthetic (no domain): the paper's settings that hold for most domains (lr 1e-3).
        extractor = {"image_size": CROP} if algo == "rad" else {}
        policy_kwargs = vpcpm_policy_kwargs(None, freeze=freeze, features_extractor_kwargs=extractor)
        return algo_cls("RADSACPolicy", env(), policy_kwargs=policy_kwargs, device=device, seed=0,
                        cache_features=cache, head_precision=heads, buffer_size=n, batch_size=args.batch_size,
                        learning_starts=never)

    def stock_vpcpm(freeze: bool, cache: bool = False, share: bool = False) -> SAC:
        """The design card's path: SB3's own SAC("CnnPolicy") on the paper's encoder (an artifact), crops 100 -> 84."""
        policy_kwargs = vpcpm_policy_kwargs(artifact, freeze=freeze, share_features_extractor=share)
        buffer_kwargs: dict[str, Any] = dict(augmentation="crop", image_size=CROP)
        if cache:
            buffer_kwargs["encoder"] = artifact
        return SAC("CnnPolicy", env100(), policy_kwargs=policy_kwargs, **stock,
                   replay_buffer_class=FeatureCacheReplayBuffer if cache else PixelReplayBuffer,
                   replay_buffer_kwargs=buffer_kwargs)

    def ours_nature_cnn() -> SAC:  # stock's network (NatureCNN, 512 features, heads [256, 256]) in our update loop
        policy_kwargs = dict(features_extractor_class=NatureCNN, net_arch=[256, 256])
        return PixelSAC("RADSACPolicy", env84(), augmentation="shift", policy_kwargs=policy_kwargs, device=device,
                        seed=0, buffer_size=n, batch_size=args.batch_size, learning_starts=never)

    return [
        ("stock", "SB3 SAC CnnPolicy (NatureCNN, SB3 defaults)", lambda: SAC("CnnPolicy", env84(), **stock)),
        ("ours_nature", "PixelSAC fine-tune (shift, K=M=1), NatureCNN + heads [256, 256] like stock",
         ours_nature_cnn),
        ("stock_finetune", "SB3 SAC CnnPolicy + vpcpm_policy_kwargs, fine-tune (separate encoders)",
         lambda: stock_vpcpm(freeze=False)),
        ("stock_finetune_shared", "SB3 SAC CnnPolicy + vpcpm_policy_kwargs, fine-tune, share_features_extractor",
         lambda: stock_vpcpm(freeze=False, share=True)),
        ("stock_frozen", "SB3 SAC CnnPolicy + vpcpm_policy_kwargs, frozen, uncached", lambda: stock_vpcpm(freeze=True)),
        ("stock_cached", "SB3 SAC CnnPolicy + vpcpm_policy_kwargs, frozen, FeatureCacheReplayBuffer(encoder=...)",
         lambda: stock_vpcpm(freeze=True, cache=True)),
        ("rad", "RAD fine-tune (crop 100->84)", lambda: ours(RAD, "rad", env100, freeze=False, cache=False)),
        ("rad_bf16", "RAD fine-tune, bf16 heads",
         lambda: ours(RAD, "rad", env100, freeze=False, cache=False, heads="bf16")),
        ("drq", "DrQ fine-tune (shift, K=M=2)", lambda: ours(DrQ, "drq", env84, freeze=False, cache=False)),
        ("frozen", "RAD frozen (convs), uncached", lambda: ours(RAD, "rad", env100, freeze=True, cache=False)),
        ("cached", "RAD frozen (convs), conv-map cache", lambda: ours(RAD, "rad", env100, freeze=True, cache=True)),
        ("cached_legacy", "RAD frozen whole, 4 cached crops' features (sb3_vpcpm 0.2's update)",
         lambda: legacy_cached(env100, n, args)),
        ("cached_bf16", "RAD frozen (convs), conv-map cache, bf16 heads",
         lambda: ours(RAD, "rad", env100, freeze=True, cache=True, heads="bf16")),
        ("drq_cached", "DrQ frozen (convs), conv-map cache",
         lambda: ours(DrQ, "drq", env84, freeze=True, cache=True)),
        ("drq_cached_bf16", "DrQ frozen (convs), conv-map cache, bf16 heads",
         lambda: ours(DrQ, "drq", env84, freeze=True, cache=True, heads="bf16")),
    ]


def measure_updates(args: argparse.Namespace) -> dict[str, dict[str, Any]]:
    device = th.device(args.device)
    results: dict[str, dict[str, Any]] = {}
    for key, label, build in update_configs(args):
        if args.only and key not in args.only:
            continue
        start = time.perf_counter()
        model = build()
        model.learn(args.transitions)
        fill_s = time.perf_counter() - start
        times = time_calls(lambda m=model: m.train(gradient_steps=STEPS_PER_CALL, batch_size=args.batch_size),
                           args.repeats, device)
        per_step = [t / STEPS_PER_CALL for t in times]
        results[key] = dict(
            label=label, median=statistics.median(per_step), min=min(per_step), fill_s=fill_s, load=load(),
            precision=extractor_precision(model),
            heads="bf16" if getattr(model, "_heads_bf16", False) else "fp32",
            channels_last=isinstance(model.critic.features_extractor, VPCPMExtractor) or model.device.type == "cpu",
            buffer=type(model.replay_buffer).__name__,
        )
        print(f"  measured {label}: {results[key]['median']:.0f} ms/step (load {results[key]['load']:.2f})",
              flush=True)
        del model
        gc.collect()
    return results


def updates_tables(results: dict[str, dict[str, Any]], args: argparse.Namespace) -> list[str]:
    rows = ["| configuration | buffer | encoder precision | head precision | channels_last "
            "| ms / gradient step, median (min) | load avg |", "|---|---|---|---|---|---|---|"]
    for r in results.values():
        layout = "yes" if r["channels_last"] else "no"
        rows.append(f"| {r['label']} | {r['buffer']} | {r['precision']} | {r['heads']} | {layout} "
                    f"| {r['median']:.0f} ({r['min']:.0f}) | {r['load']:.2f} |")

    ratios = [("stock", "ours_nature", "> 1 (ours faster), same network"),
              ("stock", "rad", "> 1 (ours faster)"), ("stock", "drq", "> 1 (ours faster)"),
              ("stock_finetune", "drq", "same encoder"),
              ("rad", "cached", ">= 20x"), ("rad_bf16", "cached_bf16", ">= 20x, both bf16 heads"),
              ("rad", "cached_bf16", ">= 20x"), ("frozen", "cached", ">= 5x"), ("cached", "cached_legacy", "<= 2x"),
              ("drq", "drq_cached", ">= 20x"), ("drq", "drq_cached_bf16", ">= 20x"),
              ("stock_cached", "cached", "<= 2x"), ("stock_frozen", "frozen", "<= 1.5x"),
              ("stock_finetune", "rad", "<= 2.5x"), ("stock_finetune_shared", "rad", "")]
    rows += ["", "| ratio (median ms/step) | value | target |", "|---|---|---|"]
    for slow, fast, target in ratios:
        if slow in results and fast in results:
            value = results[slow]["median"] / results[fast]["median"]
            rows.append(f"| {results[slow]['label']} / {results[fast]['label']} | {value:.1f}x | {target} |")
    return rows


# ---------------------------------------------------------------------------------------------- 2. run
class PhaseTimer(BaseCallback):
    """Records the wall clock when the random-action phase ends (``learning_starts`` agent steps)."""

    def __init__(self, learning_starts: int) -> None:
        super().__init__()
        self.learning_starts = learning_starts
        self.start = self.switch = time.perf_counter()

    def _on_training_start(self) -> None:
        self.start = self.switch = time.perf_counter()

    def _on_step(self) -> bool:
        if self.num_timesteps == self.learning_starts:
            self.switch = time.perf_counter()
        return True


def training_run(label: str, agent_steps: int, learning_starts: int, freeze: bool, args: argparse.Namespace
                 ) -> dict[str, Any]:
    from sb3_vpcpm.envs import make_dmc_vec_env

    settings = paper_settings("cartpole", "rad")
    env = make_dmc_vec_env("cartpole", "swingup", n_envs=1, seed=0, render_profile="fast", **settings.env_kwargs())
    policy_kwargs = vpcpm_policy_kwargs(None, freeze=freeze, features_extractor_kwargs={"image_size": CROP})
    with tempfile.TemporaryDirectory() as tmp:
        model = RAD("RADSACPolicy", env, policy_kwargs=policy_kwargs, device=args.device, seed=0,
                    cache_features=freeze, tensorboard_log=tmp, learning_starts=learning_starts)
        timer = PhaseTimer(learning_starts)
        model.learn(agent_steps, callback=timer)
        end = time.perf_counter()
    env.close()
    repeat = settings.action_repeat
    collect_s, train_s = timer.switch - timer.start, end - timer.switch
    updates = agent_steps - learning_starts
    result = dict(label=label, agent_steps=agent_steps, learning_starts=learning_starts, repeat=repeat,
                  wall=end - timer.start, collect=learning_starts * repeat / collect_s,
                  train=updates * repeat / train_s, overall=agent_steps * repeat / (end - timer.start),
                  ms_per_update=1000 * train_s / max(updates, 1), load=load())
    print(f"  ran {label}: {result['overall']:.0f} env steps/s (load {result['load']:.2f})", flush=True)
    del model
    gc.collect()
    return result


def run_table(args: argparse.Namespace) -> list[str]:
    runs = [training_run("RAD frozen, conv-map cache", args.frozen_steps, args.frozen_learning_starts, True, args),
            training_run("RAD fine-tune", args.finetune_steps, args.finetune_learning_starts, False, args)]
    rows = ["| run (cartpole-swingup 100px fast, repeat 8, batch 512) | agent steps (random) | env steps | wall (s) "
            "| env steps/s: random phase | env steps/s: training phase | ms per agent step while training "
            "| env steps/s overall | load avg |", "|---|---|---|---|---|---|---|---|---|"]
    for r in runs:
        rows.append(f"| {r['label']} | {r['agent_steps']} ({r['learning_starts']}) | {r['agent_steps'] * r['repeat']} "
                    f"| {r['wall']:.0f} | {r['collect']:.0f} | {r['train']:.0f} | {r['ms_per_update']:.0f} "
                    f"| {r['overall']:.0f} | {r['load']:.2f} |")
    return rows


# ---------------------------------------------------------------------------------------------- 3. memory
def sb3_bytes(size: int, capacity: int, action_dim: int, optimize_memory_usage: bool) -> int:
    """Bytes of SB3's ReplayBuffer of ``capacity`` transitions, from the arrays of a 1000-slot instance."""
    obs_space, action_space = RandomPixelEnv(size, action_dim).observation_space, spaces.Box(-1, 1, (action_dim,))
    small = ReplayBuffer(1000, obs_space, action_space, device="cpu", optimize_memory_usage=optimize_memory_usage,
                         handle_timeout_termination=not optimize_memory_usage)
    per_slot = sum(a.nbytes for a in vars(small).values() if isinstance(a, np.ndarray) and a.shape[0] == 1000)
    return per_slot * capacity // 1000


def memory_table(args: argparse.Namespace) -> list[str]:
    capacity, gb = 100_000, 1e9
    rows = ["| 100k transitions | SB3 ReplayBuffer (GB) | SB3, optimize_memory_usage (GB) | PixelReplayBuffer (GB) "
            "| conv-map cache on top (GB) |", "|---|---|---|---|---|"]
    for size in (100, 84):
        env = RandomPixelEnv(size, args.action_dim)
        # np.zeros maps pages lazily: building the 100k buffer costs no physical memory until it is written.
        pixel = PixelReplayBuffer(capacity, env.observation_space, env.action_space, device="cpu")
        cached = FeatureCacheReplayBuffer(capacity, env.observation_space, env.action_space, device="cpu")
        # RAD caches the 100-px frame's map (crops of 84), DrQ the 84-px frame padded by 4 (th.empty: no pages taken)
        cached.attach_encoder(lambda stacks: stacks, n_filters=32, n_layers=4,
                              augmentation="crop" if size == 100 else "shift", crop_size=CROP, pad=4)
        per = cached.bytes_per_observation
        rows.append(f"| 9x{size}x{size} uint8 | {sb3_bytes(size, capacity, args.action_dim, False) / gb:.2f} "
                    f"| {sb3_bytes(size, capacity, args.action_dim, True) / gb:.2f} | {pixel.nbytes / gb:.2f} "
                    f"| {per * capacity / gb:.1f} ({per / 1e3:.0f} KB an observation: 32x{cached.map_size}x"
                    f"{cached.map_size} bf16) |")
        del pixel, cached
    return rows


# ---------------------------------------------------------------------------------------------- main
def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="fewer repetitions, shorter training runs")
    parser.add_argument("--sections", nargs="+", choices=SECTIONS, default=list(SECTIONS))
    parser.add_argument("--batch-size", type=int, default=512)
    parser.add_argument("--transitions", type=int, default=2000, help="random transitions in each update buffer")
    parser.add_argument("--repeats", type=int, default=None, help="timed calls of train(2) (default 3, quick 2)")
    parser.add_argument("--action-dim", type=int, default=6, help="action size of the synthetic env (6: cheetah)")
    parser.add_argument("--frozen-steps", type=int, default=None, help="agent steps, frozen run (default 1500)")
    parser.add_argument("--frozen-learning-starts", type=int, default=500)
    parser.add_argument("--finetune-steps", type=int, default=None, help="agent steps, fine-tune run (default 150)")
    parser.add_argument("--finetune-learning-starts", type=int, default=100)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--only", nargs="+", default=None, metavar="KEY",
                        help="update configurations to measure (default: all): "
                             + " ".join(key for key, _, _ in update_configs(argparse.Namespace(
                                 device="cpu", transitions=1, action_dim=1, batch_size=1))))
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    args = parser.parse_args()
    args.repeats = args.repeats or (2 if args.quick else 3)
    args.frozen_steps = args.frozen_steps or (800 if args.quick else 1500)
    args.finetune_steps = args.finetune_steps or (120 if args.quick else 150)
    if args.quick:
        args.transitions = min(args.transitions, 1000)
        args.frozen_learning_starts = min(args.frozen_learning_starts, 300)
    if args.threads is not None:
        th.set_num_threads(args.threads)
    device = th.device(args.device)

    print(f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, torch {th.__version__}, "
          f"{th.get_num_threads()} threads, device {device}"
          + (f" ({th.cuda.get_device_name(device)})" if device.type == "cuda" else "")
          + f"; load average at start {load():.2f}" + (" (--quick)" if args.quick else ""), flush=True)
    start = time.perf_counter()
    out: list[str] = []
    if "updates" in args.sections:
        results = measure_updates(args)
        out += ["", f"### SAC update, batch {args.batch_size}, 9x84x84, {args.transitions} stored transitions, "
                    f"{args.repeats} x train(gradient_steps={STEPS_PER_CALL}) after a warm-up", "",
                *updates_tables(results, args)]
    if "run" in args.sections:
        out += ["", "### Training throughput", "", *run_table(args)]
    if "memory" in args.sections:
        out += ["", "### Replay buffer memory", "", *memory_table(args)]
    print("\n".join(out))
    print(f"\nTotal {time.perf_counter() - start:.0f} s; load average at the end {load():.2f}")


if __name__ == "__main__":
    main()
