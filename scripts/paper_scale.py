"""Paper-scale encoders on a GPU node: collect, pretrain, probe and RAD fine-tuning, task after task.

Run by ``scripts/paper_scale.sh`` after it installed the wheelhouse. For each task of ``--tasks``: collect the
paper's transitions with the paper's rendering (``--workers`` processes), pretrain VPCPM at batch 512 for as many
iterations as transitions (the paper's count), probe against a random encoder, and fine-tune RAD on the new encoder
for ``--rad-env-steps``. With ``--time-limit-s`` (a job's wall-time limit) each task gets its share of the time left
(split evenly over the tasks still to do) and pretrains for as many iterations as fit in it (a short first stretch
times an iteration, then training resumes up to what fits), and RAD runs only where the share leaves time for it.
The bulk (datasets, logs, checkpoints, run folders) stays in ``--work``; ``--out`` gets what to bring back: one
``<task>.tar`` per task (the encoder artifact in ``models/<task>/``, its probe, the RAD run's results and
evaluations; ``--max-tar-mib`` refuses a larger one), ``timings.md`` (a row per step) and ``timings.json``.
``--scale tiny`` runs the same steps at test sizes (for a CPU).
"""

from __future__ import annotations

import argparse
import io
import json
import math
import os
import shutil
import tarfile
import time
from pathlib import Path

from sb3_vpcpm.envs import parse_task
from sb3_vpcpm.fileio import atomic_write_bytes, atomic_write_text
from sb3_vpcpm.pretraining.collect import collect_dataset, default_transitions
from sb3_vpcpm.pretraining.probe import probe_encoder
from sb3_vpcpm.pretraining.trainer import pretrain_encoder
from sb3_vpcpm.training import train_agent

#: Per scale: collection, pretraining and RL arguments (paper: the paper's; tiny: seconds on a CPU).
SCALES = {
    "paper": dict(collect=dict(image_size=100, render_profile="paper"), pretrain=dict(batch_size=512),
                  train=dict(eval_freq=10_000, eval_episodes=10), first=50, rad_env_steps=20_000, rad_needs_s=240,
                  reserve_s=90, min_task_s=150),
    "tiny": dict(collect=dict(image_size=48, render_profile="fast", transitions=1100),
                 pretrain=dict(batch_size=8, image_size=40, n_filters=4, n_layers=2),
                 train=dict(eval_freq=80, eval_episodes=1,
                            algo_overrides=dict(batch_size=8, buffer_size=500, learning_starts=10, image_size=48,
                                                crop_size=40),
                            policy_overrides=dict(net_arch=[16])), first=2, rad_env_steps=160, rad_needs_s=5,
                 reserve_s=0, min_task_s=0),
}
#: The files of a RAD run that travel back in its task's tar (the run's weights and logs stay in --work).
RUN_FILES = ("run.json", "eval.csv", "results.md")


def pack(task: str, encoder: Path, probe: Path, run: Path, out: Path, max_mib: float | None = None) -> Path:
    """``out/<task>.tar``: the encoder artifact (``models/<task>/``), its probe and the RAD run's records,
    written atomically; refused over ``max_mib`` (a limit of the transfer that brings it back), where given."""
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode="w") as archive:
        archive.add(encoder, arcname=f"models/{task}")
        archive.add(probe, arcname=f"models/{task}.probe.json")
        for name in RUN_FILES:
            if (run / name).is_file():
                archive.add(run / name, arcname=f"runs/{task}/{name}")
    data = buffer.getvalue()
    if max_mib is not None and len(data) > max_mib * 2**20:
        raise ValueError(f"{task}.tar would be {len(data) / 2**20:.1f} MiB, more than --max-tar-mib {max_mib:g}: "
                         "raise it, or bring the task's folders back from --work instead.")
    atomic_write_bytes(out / f"{task}.tar", data)
    return out / f"{task}.tar"


def preflight(task: str, device: str, scale: str) -> str:
    """Fail in seconds, not minutes into the job: the env renders (EGL), the package imports, and at the paper's
    scale the GPU is there (``--device auto`` falling back to the CPU would spend the job for nothing)."""
    import torch as th
    from dm_control import suite

    domain, name = parse_task(task)
    env = suite.load(domain, name)
    env.reset()
    env.physics.render(16, 16)
    resolved = ("cuda" if th.cuda.is_available() else "cpu") if device == "auto" else device
    if scale == "paper" and resolved == "cpu":
        raise SystemExit("No GPU: the paper's scale needs one (pass --device cpu to run it on a CPU anyway).")
    return resolved


def seconds_per_iteration(trainer, iterations: int) -> float:
    """The last logged window's time per iteration (past cuDNN's autotuning and start-up), else the run's mean."""
    window_ms = trainer.last_metrics.get("time/ms_per_iteration")
    return window_ms / 1000 if window_ms else trainer.stats["wall_time_s"] / max(iterations, 1)


def iterations_that_fit(done: int, most: int, per_iteration_s: float, seconds: float) -> int:
    """How many iterations to train in all, ``done`` of them already, at most ``most``, in ``seconds`` more
    (``math.inf``: no limit)."""
    if math.isinf(seconds):
        return most
    return max(done, min(most, done + int(max(seconds, 0) / max(per_iteration_s, 1e-6))))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tasks", nargs="+", required=True)
    parser.add_argument("--out", type=Path, required=True, help="what comes back: a tar per task and the timings")
    parser.add_argument("--work", type=Path, required=True, help="the bulk: datasets, logs, run folders")
    parser.add_argument("--time-limit-s", type=float, default=None,
                        help="wall time for everything, e.g. a few minutes under the job's limit (none by default: "
                             "each task trains the paper's count)")
    parser.add_argument("--max-tar-mib", type=float, default=None,
                        help="refuse a task's tar larger than this (a limit of the transfer back; none by default)")
    parser.add_argument("--rad-env-steps", type=int, default=None,
                        help="environment steps of the RAD fine-tuning run (the scale's by default; 0 skips it)")
    parser.add_argument("--workers", type=int, default=max((os.cpu_count() or 2) - 1, 1))
    parser.add_argument("--device", default="auto")
    parser.add_argument("--scale", choices=sorted(SCALES), default="paper")
    args = parser.parse_args()
    scale = SCALES[args.scale]
    if args.rad_env_steps is not None:
        scale = {**scale, "rad_env_steps": args.rad_env_steps}
    start, rows = time.perf_counter(), []

    def left() -> float:
        return math.inf if args.time_limit_s is None else args.time_limit_s - (time.perf_counter() - start)

    def record(task: str, step: str, seconds: float, **facts) -> None:
        rows.append({"task": task, "step": step, "seconds": round(seconds, 1), **facts})
        atomic_write_text(args.out / "timings.json", json.dumps(rows, indent=2) + "\n")
        table = ["| task | step | seconds | facts |", "|---|---|---|---|"]
        table += [f"| {r['task']} | {r['step']} | {r['seconds']} | "
                  + ", ".join(f"{k} {v}" for k, v in r.items() if k not in ("task", "step", "seconds")) + " |"
                  for r in rows]
        atomic_write_text(args.out / "timings.md", "\n".join(table) + "\n")

    args.out.mkdir(parents=True, exist_ok=True)
    t = time.perf_counter()
    device = preflight(args.tasks[0], args.device, args.scale)
    record("all", "preflight", time.perf_counter() - t, device=device)
    for index, task in enumerate(args.tasks):
        share = left() / (len(args.tasks) - index)  # the task's share of what is left
        if share < scale["min_task_s"]:
            record(task, "skipped", 0.0, reason=f"{share:.0f} s left for it, under {scale['min_task_s']} s")
            continue
        try:
            run_task(task, share, device, args, scale, record)
        except Exception as exc:  # the next task still gets its share, and the timings say why
            record(task, "failed", 0.0, error=f"{type(exc).__name__}: {str(exc)[:300]}")


def run_task(task: str, share: float, device: str, args: argparse.Namespace, scale: dict, record) -> None:
    """One task within ``share`` seconds (``math.inf``: no limit): collect, pretrain (to what fits), probe, pack
    (then RAD, packed again, where the share plans for it from the start)."""
    deadline = time.perf_counter() + share

    def task_left() -> float:
        return deadline - time.perf_counter()

    domain, name = parse_task(task)
    data, encoder = args.work / "data" / task, args.work / "models" / task
    run = args.work / "runs" / task
    shutil.rmtree(run, ignore_errors=True)  # an earlier job's run in the same --work must not be packed as this one's
    # RAD's time is kept out of the pretraining from the start
    with_rad = scale["rad_env_steps"] > 0 and share > 2 * scale["rad_needs_s"]
    t = time.perf_counter()
    collect_kwargs = {"transitions": default_transitions(domain), **scale["collect"]}
    collect_dataset(domain, name, data, workers=args.workers, progress=False, resume=data.exists(), **collect_kwargs)
    transitions = collect_kwargs["transitions"]
    record(task, "collect", time.perf_counter() - t, transitions=transitions, workers=args.workers)

    # A first stretch times an iteration (its last window: cuDNN autotuning and start-up are in the first ones);
    # training then resumes up to what fits in the share (at most the paper's count; all of it without a limit).
    t = time.perf_counter()
    settings = dict(log_dir=encoder.with_name(task + ".train"), overwrite=True, device=device, progress=False,
                    checkpoint_every=0, **scale["pretrain"])
    first = min(scale["first"], transitions)
    trainer = pretrain_encoder(data, encoder, "vpcpm", iterations=first, **settings)
    per_iteration = seconds_per_iteration(trainer, first)
    reserve = scale["reserve_s"] + (scale["rad_needs_s"] if with_rad else 0)
    iterations = iterations_that_fit(first, transitions, per_iteration, task_left() - reserve)
    if iterations > first:
        trainer = pretrain_encoder(data, encoder, "vpcpm", iterations=iterations, resume=True, **settings)
    record(task, "pretrain", time.perf_counter() - t, iterations=trainer.iteration, of=transitions,
           ms_per_iteration=round(1000 * per_iteration, 1), device=str(trainer.device))

    t = time.perf_counter()
    result = probe_encoder(encoder, data, device=device)
    probe = encoder.with_name(task + ".probe.json")
    atomic_write_text(probe, json.dumps(result.to_dict(), indent=2) + "\n")
    record(task, "probe", time.perf_counter() - t, r2=round(result.r2_mean, 3),
           random_r2=round(result.random_r2_mean or float("nan"), 3))
    t = time.perf_counter()
    archive = pack(task, encoder, probe, run, args.out, args.max_tar_mib)  # the encoder, even if RAD is cut short
    record(task, "pack", time.perf_counter() - t, mib=round(archive.stat().st_size / 2**20, 1))

    if with_rad:  # RAD fine-tuned on the new encoder, in the time kept for it
        t = time.perf_counter()
        train_agent(task, "rad", str(encoder), "finetune", env_steps=scale["rad_env_steps"], out=run,
                    overwrite=True, device=device, progress_bar=False,
                    render_profile=scale["collect"]["render_profile"], **scale["train"])
        record(task, "rad finetune", time.perf_counter() - t, env_steps=scale["rad_env_steps"])
        t = time.perf_counter()
        archive = pack(task, encoder, probe, run, args.out, args.max_tar_mib)
        record(task, "pack", time.perf_counter() - t, mib=round(archive.stat().st_size / 2**20, 1))


if __name__ == "__main__":
    main()
