"""Paper-scale encoders within one device call: collect, pretrain, probe and (as time allows) RAD, per task.

Run by ``scripts/paper_scale.sh`` after it installed the bundle. For each task of ``--tasks``: collect the paper's
transitions with the paper's rendering (``--workers`` processes), pretrain VPCPM at batch 512 for as many
iterations as transitions, or as many as the remaining time allows (measured: a short first stretch times one
iteration, then training resumes up to what fits), probe against a random encoder, and, with time left, a short
RAD fine-tuning run on the new encoder. Everything goes under ``--out``, with ``timings.md`` (a row per step) and
``timings.json``. ``--scale tiny`` runs the same steps at test sizes (for a CPU).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

from sb3_vpcpm.envs import parse_task
from sb3_vpcpm.fileio import atomic_write_text
from sb3_vpcpm.pretraining.collect import collect_dataset, default_transitions
from sb3_vpcpm.pretraining.probe import probe_encoder
from sb3_vpcpm.pretraining.trainer import pretrain_encoder
from sb3_vpcpm.training import train_agent

#: Per scale: collection, pretraining and RL arguments (paper: the paper's; tiny: seconds on a CPU).
SCALES = {
    "paper": dict(collect=dict(image_size=100, render_profile="paper"), pretrain=dict(batch_size=512),
                  train=dict(eval_freq=10_000, eval_episodes=10), first=50, rad_env_steps=20_000, rad_needs_s=240),
    "tiny": dict(collect=dict(image_size=48, render_profile="fast", transitions=1100),
                 pretrain=dict(batch_size=8, image_size=40, n_filters=4, n_layers=2),
                 train=dict(eval_freq=80, eval_episodes=1,
                            algo_overrides=dict(batch_size=8, buffer_size=500, learning_starts=10, image_size=48,
                                                crop_size=40),
                            policy_overrides=dict(net_arch=[16])), first=2, rad_env_steps=160, rad_needs_s=5),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tasks", nargs="+", required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--budget-s", type=float, default=480, help="wall time for everything (a device call: 9 min)")
    parser.add_argument("--workers", type=int, default=max((os.cpu_count() or 2) - 1, 1))
    parser.add_argument("--device", default="auto")
    parser.add_argument("--scale", choices=sorted(SCALES), default="paper")
    args = parser.parse_args()
    scale = SCALES[args.scale]
    start, rows = time.perf_counter(), []

    def left() -> float:
        return args.budget_s - (time.perf_counter() - start)

    def record(task: str, step: str, seconds: float, **facts) -> None:
        rows.append({"task": task, "step": step, "seconds": round(seconds, 1), **facts})
        atomic_write_text(args.out / "timings.json", json.dumps(rows, indent=2) + "\n")
        table = ["| task | step | seconds | facts |", "|---|---|---|---|"]
        table += [f"| {r['task']} | {r['step']} | {r['seconds']} | "
                  + ", ".join(f"{k} {v}" for k, v in r.items() if k not in ("task", "step", "seconds")) + " |"
                  for r in rows]
        atomic_write_text(args.out / "timings.md", "\n".join(table) + "\n")

    args.out.mkdir(parents=True, exist_ok=True)
    for task in args.tasks:
        domain, name = parse_task(task)
        data, encoder = args.out / "data" / task, args.out / "models" / task
        t = time.perf_counter()
        collect_kwargs = {"transitions": default_transitions(domain), **scale["collect"]}
        collect_dataset(domain, name, data, workers=args.workers, progress=False, resume=data.exists(),
                        **collect_kwargs)
        transitions = collect_kwargs["transitions"]
        record(task, "collect", time.perf_counter() - t, transitions=transitions, workers=args.workers)

        # A first stretch times an iteration; training then resumes up to what fits (at most the paper's count).
        t = time.perf_counter()
        log_dir = encoder.with_name(task + ".train")
        first = min(scale["first"], transitions)
        trainer = pretrain_encoder(data, encoder, "vpcpm", log_dir=log_dir, iterations=first, overwrite=True,
                                   device=args.device, progress=False, checkpoint_every=0, **scale["pretrain"])
        per_iteration = trainer.stats["wall_time_s"] / max(first, 1)
        fit = int(max(left() - 90, 0) / max(per_iteration, 1e-6))  # 90 s kept for the probe and the files
        iterations = max(first, min(transitions, first + fit))
        if iterations > first:
            trainer = pretrain_encoder(data, encoder, "vpcpm", log_dir=log_dir, iterations=iterations, resume=True,
                                       overwrite=True, device=args.device, progress=False, checkpoint_every=0,
                                       **scale["pretrain"])
        record(task, "pretrain", time.perf_counter() - t, iterations=trainer.iteration, of=transitions,
               ms_per_iteration=round(1000 * per_iteration, 1), device=str(trainer.device))

        t = time.perf_counter()
        result = probe_encoder(encoder, data, device=args.device)
        atomic_write_text(encoder.with_name(task + ".probe.json"), json.dumps(result.to_dict(), indent=2) + "\n")
        record(task, "probe", time.perf_counter() - t, r2=round(result.r2_mean, 3),
               random_r2=round(result.random_r2_mean or float("nan"), 3))

        if left() > scale["rad_needs_s"]:  # RAD fine-tuned on the new encoder, when the call has time left
            t = time.perf_counter()
            train_agent(task, "rad", str(encoder), "finetune", env_steps=scale["rad_env_steps"],
                        out=args.out / "runs" / task, overwrite=True, device=args.device, progress_bar=False,
                        render_profile=scale["collect"]["render_profile"], **scale["train"])
            record(task, "rad finetune", time.perf_counter() - t, env_steps=scale["rad_env_steps"])


if __name__ == "__main__":
    main()
