"""Reward-free data collection with a uniform random policy (stage 1 of VPCPM).

``collect_dataset("cartpole", "swingup", "data/cartpole-swingup")`` writes the paper's 25k transitions
(50k for cheetah and walker) rendered at 100x100 with the task's default action repeat, in the format of
:mod:`sb3_vpcpm.pretraining.dataset`.

Reproducibility: episode ``i`` resets the env with seed ``seed + i`` and draws its actions from
``np.random.default_rng(seed + i)``, and which episodes exist and how long each may run is planned up
front from the episode length the task allows. The bytes written therefore depend on the options only:
not on ``workers``, nor on where an interrupted collection was resumed.
"""

from __future__ import annotations

import hashlib
import math
import multiprocessing
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Any

import numpy as np

from sb3_vpcpm.envs import make_dmc_env
from sb3_vpcpm.errors import AlreadyExistsError, InvalidArgumentError, NotFoundError
from sb3_vpcpm.fileio import TEMP_SUFFIX, exclusive
from sb3_vpcpm.pretraining.dataset import (
    MANIFEST_NAME,
    DatasetError,
    build_manifest,
    episode_filename,
    read_manifest,
    write_episode,
    write_manifest,
)
from sb3_vpcpm.progress import progress_bar

POLICY = "uniform_random"
#: Transitions of the paper's datasets: 25k, 50k for the two domains with the longest training.
_PAPER_TRANSITIONS = {"cheetah": 50_000, "walker": 50_000}
PAPER_TRANSITIONS = 25_000


def default_transitions(domain: str) -> int:
    """Transitions the paper collects for a domain: 50k for cheetah and walker, 25k otherwise."""
    return _PAPER_TRANSITIONS.get(domain, PAPER_TRANSITIONS)


def collect_dataset(
    domain: str,
    task: str,
    out: str | Path,
    *,
    transitions: int | None = None,
    image_size: int = 100,
    render_profile: str = "paper",
    seed: int = 0,
    workers: int = 1,
    resume: bool = False,
    frame_stack: int = 3,
    action_repeat: int | None = None,
    camera_id: int | None = None,
    progress: bool = True,
) -> Path:
    """Collect a reward-free dataset with a uniform random policy.

    :param domain: dm_control domain, e.g. ``"cartpole"``
    :param task: task of the domain, e.g. ``"swingup"``
    :param out: dataset folder; must not exist or be empty unless ``resume``
    :param transitions: exact number of transitions; None for the paper's (see :func:`default_transitions`).
        The last episode is cut short to hit it.
    :param image_size: height and width of the stored frames (100: training takes 84x84 crops)
    :param render_profile: ``"paper"`` or ``"fast"`` (see :class:`sb3_vpcpm.envs.DMCPixelEnv`)
    :param seed: base seed; episode ``i`` uses ``seed + i``
    :param workers: parallel processes, each with its own env (same bytes as one worker). They are
        started with ``spawn``, so a script calling this needs an ``if __name__ == "__main__":`` guard.
    :param resume: continue an interrupted collection in ``out`` (same options; ``transitions`` may grow)
    :param frame_stack: stack size training should rebuild, recorded in the manifest (frames are stored
        one by one)
    :param action_repeat: None for the paper's per-domain default
    :param camera_id: None for the domain's default
    :param progress: show a progress bar
    :return: the dataset folder
    """
    transitions = default_transitions(domain) if transitions is None else int(transitions)
    if transitions < 1:
        raise InvalidArgumentError(f"transitions must be >= 1, got {transitions}")
    if int(workers) < 1:
        raise InvalidArgumentError(f"workers must be >= 1, got {workers}")
    if int(frame_stack) < 1:
        raise InvalidArgumentError(f"frame_stack must be >= 1, got {frame_stack}")
    out = Path(out)
    with exclusive(out, "collect"):  # from the checks of the folder to the last episode: one process at a time
        _check_out(out, resume)  # before building an env: a wrong --out should fail at once
        # Single frames on disk: stacks are rebuilt when sampling, so each frame is stored once.
        env_kwargs = dict(image_size=image_size, frame_stack=1, action_repeat=action_repeat, camera_id=camera_id,
                          render_profile=render_profile)
        env = make_dmc_env(domain, task, **env_kwargs)
        try:
            spec = {**env.unwrapped.pixel_spec.to_dict(), "frame_stack": int(frame_stack)}
            max_length = _max_episode_length(env)
            entries = _prepare_folder(out, spec, seed, transitions, resume)
            collector = _Collection(out, spec, seed, transitions, entries)
            if workers == 1:
                collector.run(max_length, _InProcess(env), progress)
            else:
                env.close()  # the workers render; this process only plans
                with _WorkerPool(int(workers), domain, task, env_kwargs) as pool:
                    collector.run(max_length, pool, progress)
        finally:
            env.close()
        return out


# ---------------------------------------------------------------------------------------------- episodes
def _run_episode(env: Any, folder: Path, index: int, seed: int, cap: int,
                 on_step: Callable[[int], Any] | None = None) -> dict[str, Any]:
    """Run episode ``index`` for at most ``cap`` steps with uniform random actions and write its file."""
    rng = np.random.default_rng(seed)
    n_actions = env.action_space.shape[0]
    obs, info = env.reset(seed=seed)
    frames, states, actions, rewards = [obs], [info["state"]], [], []
    complete = False
    while len(actions) < cap:
        action = rng.uniform(-1.0, 1.0, size=n_actions).astype(np.float32)
        obs, reward, terminated, truncated, info = env.step(action)
        frames.append(obs)
        states.append(info["state"])
        actions.append(action)
        rewards.append(reward)
        if on_step is not None:
            on_step(1)
        if terminated or truncated:
            complete = True
            break
    return write_episode(folder, index, np.stack(frames), np.stack(actions), np.asarray(rewards, np.float32),
                         np.stack(states), seed=seed, complete=complete)


def _max_episode_length(env: Any) -> float:
    """Agent steps the task's time limit allows (``inf`` when unknown or unlimited, e.g. lqr)."""
    spec = env.unwrapped.pixel_spec
    # dm_control keeps the time limit as a step count on its Environment; shimmy wraps that.
    step_limit = getattr(getattr(getattr(env.unwrapped, "_dmc", None), "_env", None), "_step_limit", math.inf)
    return math.ceil(step_limit / spec.action_repeat) if math.isfinite(step_limit) else math.inf


def _plan_round(first_index: int, deficit: int, max_length: float) -> list[tuple[int, int]]:
    """Episodes ``(index, cap)`` that give ``deficit`` transitions if none ends before its cap."""
    plan = []
    while deficit > 0:
        cap = int(min(max_length, deficit))
        plan.append((first_index + len(plan), cap))
        deficit -= cap
    return plan


def _reusable(folder: Path, entry: dict[str, Any] | None, cap: int) -> bool:
    """Whether an episode already on disk is exactly what running it with ``cap`` would write."""
    if entry is None:
        return False
    length = entry.get("length")
    same_length = length == cap or (entry.get("complete") is True and isinstance(length, int) and length <= cap)
    path = folder / str(entry.get("file"))
    return same_length and path.is_file() and hashlib.sha256(path.read_bytes()).hexdigest() == entry.get("sha256")


class _InProcess:
    """Runs episodes one after another in this process, with a per-step progress bar."""

    def __init__(self, env: Any) -> None:
        self.env = env

    def run(self, folder: Path, seed: int, todo: list[tuple[int, int]], pbar: Any, done: Callable) -> None:
        for index, cap in todo:
            done(_run_episode(self.env, folder, index, seed + index, cap, on_step=pbar.update), counted=True)


_WORKER_ENV: Any = None


def _worker_init(domain: str, task: str, env_kwargs: dict[str, Any]) -> None:
    global _WORKER_ENV
    _WORKER_ENV = make_dmc_env(domain, task, **env_kwargs)


def _worker_episode(folder: str, index: int, seed: int, cap: int) -> dict[str, Any]:
    return _run_episode(_WORKER_ENV, Path(folder), index, seed, cap)


class _WorkerPool:
    """Runs episodes in ``workers`` processes, each with its own env.

    ``spawn``: an OpenGL context does not survive ``fork``, so workers start from a fresh interpreter.
    """

    def __init__(self, workers: int, domain: str, task: str, env_kwargs: dict[str, Any]) -> None:
        self._args = (workers, domain, task, env_kwargs)
        self._executor: ProcessPoolExecutor | None = None

    def __enter__(self) -> _WorkerPool:
        return self

    def __exit__(self, *exc: Any) -> None:
        if self._executor is not None:
            self._executor.shutdown(wait=True, cancel_futures=True)

    def run(self, folder: Path, seed: int, todo: list[tuple[int, int]], pbar: Any, done: Callable) -> None:
        if self._executor is None:
            workers, domain, task, env_kwargs = self._args
            self._executor = ProcessPoolExecutor(
                max_workers=min(workers, len(todo)), mp_context=multiprocessing.get_context("spawn"),
                initializer=_worker_init, initargs=(domain, task, env_kwargs),
            )
        pending = {self._executor.submit(_worker_episode, str(folder), index, seed + index, cap)
                   for index, cap in todo}
        try:
            while pending:
                finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                for future in finished:
                    done(future.result(), counted=False)
        finally:
            for future in pending:
                future.cancel()


class _Collection:
    """Plans episodes in rounds, skips those already on disk, runs the rest, keeps the manifest current."""

    def __init__(self, folder: Path, spec: dict[str, Any], seed: int, transitions: int,
                 entries: dict[int, dict[str, Any]]) -> None:
        self.folder, self.spec, self.seed, self.transitions = folder, spec, seed, transitions
        self.entries = entries
        self.pbar: Any = None

    def run(self, max_length: float, runner: Any, progress: bool) -> None:
        self._write_manifest("collecting")
        first_index, deficit, planned = 0, self.transitions, set()
        try:
            # Usually one round; another only when episodes end before their cap (a task terminating early).
            while deficit > 0:
                plan = _plan_round(first_index, deficit, max_length)
                todo = [(i, cap) for i, cap in plan if not _reusable(self.folder, self.entries.get(i), cap)]
                for i, _ in todo:
                    self.entries.pop(i, None)
                planned.update(i for i, _ in plan)
                reused = sum(self.entries[i]["length"] for i, _ in plan if i in self.entries)
                self._progress(progress, reused)
                if todo:
                    runner.run(self.folder, self.seed, todo, self.pbar, self._episode_done)
                deficit -= sum(self.entries[i]["length"] for i, _ in plan)
                first_index += len(plan)
        finally:
            if self.pbar is not None:
                self.pbar.close()
        self.entries = {i: e for i, e in self.entries.items() if i in planned}
        self._write_manifest("complete")

    def _progress(self, progress: bool, reused: int) -> None:
        if self.pbar is None:
            self.pbar = progress_bar(self.transitions, reused, unit="transitions", disable=not progress,
                                     desc=f"collect {self.spec['domain']}-{self.spec['task']}")
        elif reused:
            self.pbar.update(reused)

    def _episode_done(self, entry: dict[str, Any], *, counted: bool) -> None:
        index = int(entry["file"][len("episode_"):-len(".npz")])
        self.entries[index] = entry
        self._write_manifest("collecting")
        if not counted:
            self.pbar.update(entry["length"])

    def _write_manifest(self, status: str) -> None:
        episodes = [self.entries[i] for i in sorted(self.entries)]
        write_manifest(self.folder, build_manifest(self.spec, episodes, transitions=self.transitions,
                                                   seed=self.seed, policy=POLICY, status=status))


# ---------------------------------------------------------------------------------------------- folder
def _check_out(out: Path, resume: bool) -> None:
    if out.exists() and not out.is_dir():
        raise AlreadyExistsError(f"--out {out} is a file; choose a folder")
    if resume and not out.exists():  # a mistyped --out would otherwise start another collection
        raise NotFoundError(f"--resume: there is no collection at {out} to continue; check --out, or drop "
                                "--resume to start one there.")
    if not resume and out.exists() and any(out.iterdir()):
        raise AlreadyExistsError(f"{out} already exists and is not empty; pass --resume to continue or choose "
                              "another --out")


def _prepare_folder(out: Path, spec: dict[str, Any], seed: int, transitions: int,
                    resume: bool) -> dict[int, dict[str, Any]]:
    """Check ``out`` and return the episode entries a resumed collection may reuse (by index)."""
    _check_out(out, resume)
    contents = sorted(out.iterdir()) if out.exists() else []
    out.mkdir(parents=True, exist_ok=True)
    # A crash can leave temp files behind; they are never part of a dataset.
    for path in contents:
        if _is_temp_file(path.name):
            path.unlink()
    if not (out / MANIFEST_NAME).exists():
        if not all(_is_temp_file(p.name) or _is_episode_file(p.name) for p in contents):
            raise DatasetError(f"{out} holds files but no {MANIFEST_NAME}: not a dataset folder; choose "
                               "another --out")
        return {}
    manifest, _ = read_manifest(out)
    expected = {"pixel_spec": spec, "seed": seed, "policy": POLICY}
    differs = [f"{key}: {manifest.get(key)!r} on disk, {value!r} now"
               for key, value in expected.items() if manifest.get(key) != value]
    if differs:
        raise DatasetError(f"Cannot resume {out}: it was collected with other options ({'; '.join(differs)}). "
                           "Pass the same options as the first run or choose another --out.")
    if int(manifest["transitions"]) > transitions:
        raise DatasetError(f"Cannot resume {out} to {transitions} transitions: it was started with "
                           f"{manifest['transitions']}. Pass --transitions {manifest['transitions']} or more.")
    entries = {}
    for entry in manifest["episodes"]:
        name = entry.get("file", "") if isinstance(entry, dict) else ""
        if _is_episode_file(name):
            entries[int(name[len("episode_"):-len(".npz")])] = entry
    return entries


def _is_temp_file(name: str) -> bool:
    return name.startswith(".") and name.endswith(TEMP_SUFFIX)


def _is_episode_file(name: str) -> bool:
    if not (name.startswith("episode_") and name.endswith(".npz")):
        return False
    stem = name[len("episode_"):-len(".npz")]
    return stem.isdigit() and name == episode_filename(int(stem))
