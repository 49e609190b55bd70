"""The paper's evaluation protocol as an SB3 callback.

Every ``eval_freq`` **environment** steps (action repeat counted, all training envs together), run
``n_eval_episodes`` deterministic episodes on a separate env and append a row to a CSV file:
``env_steps, agent_steps, mean, std, return_0, ..., return_{n-1}``.
"""

from __future__ import annotations

import csv
import io
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_vpcpm import sb3_compat
from sb3_vpcpm.envs import pixel_spec_of
from sb3_vpcpm.errors import InvalidArgumentError, InvalidRecordError
from sb3_vpcpm.fileio import atomic_write_text, naming
from sb3_vpcpm.progress import progress_bar

EVAL_FIELDS = ("env_steps", "agent_steps", "mean", "std")


def action_repeat_of(env: Any) -> int:
    """Action repeat of a DMC pixel env or VecEnv (1 for envs without a ``pixel_spec``)."""
    spec = pixel_spec_of(env)
    return 1 if spec is None else int(spec.action_repeat)


def read_eval_csv(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """Rows of an evaluation CSV as dicts (``returns`` holds the per-episode returns)."""
    rows = []
    try:
        with open(path, newline="") as handle:
            text = handle.read()
    except UnicodeDecodeError:
        raise InvalidRecordError(f"{path} is not UTF-8 text, so not an evaluation CSV of sb3-vpcpm train; restore "
                                 "it from the run.") from None
    try:
        for line, row in enumerate(csv.DictReader(io.StringIO(text, newline="")), start=2):
            try:
                returns = [float(v) for k, v in row.items() if k and k.startswith("return_") and v not in ("", None)]
                rows.append({
                    "env_steps": int(row["env_steps"]),
                    "agent_steps": int(row["agent_steps"]),
                    "mean": float(row["mean"]),
                    "std": float(row["std"]),
                    "returns": returns,
                })
            except (KeyError, TypeError, ValueError) as exc:
                what = f"no {exc} column" if isinstance(exc, KeyError) else str(exc)
                raise InvalidRecordError(f"{path}, line {line}, is not an evaluation CSV of sb3-vpcpm train "
                                         f"({what}); restore it from the run.") from None
    except csv.Error as exc:
        raise InvalidRecordError(f"{path} is not an evaluation CSV of sb3-vpcpm train ({exc}); restore it from the "
                                 "run.") from None
    return rows


class PaperEvalCallback(BaseCallback):
    """Evaluate every ``eval_freq`` environment steps and write the results to ``log_path`` (CSV).

    Environment steps are ``model.num_timesteps * action_repeat`` (``num_timesteps`` already counts every
    training env). An evaluation happens when that count reaches a multiple of ``eval_freq``, and once at
    the start (``env_steps = 0``) when ``eval_at_start``. The eval env must be separate from the training
    env; with RAD's 100x100 renders the agent's extractor center-crops, as when acting.

    On resume, rows at or beyond the model's current step are dropped first, so a resumed run never has
    duplicated or stale rows.

    :param eval_env: evaluation env (gymnasium env or VecEnv)
    :param log_path: CSV file to append rows to
    :param eval_freq: environment steps between evaluations (10k in the paper)
    :param n_eval_episodes: episodes per evaluation (10 in the paper)
    :param action_repeat: action repeat of the training env; None reads it from the training env
    :param deterministic: act with the mean action
    :param eval_at_start: also evaluate before training (step 0)
    :param verbose: 1 prints each evaluation
    """

    def __init__(
        self,
        eval_env: Any,
        log_path: str | os.PathLike[str],
        eval_freq: int = 10_000,
        n_eval_episodes: int = 10,
        action_repeat: int | None = None,
        deterministic: bool = True,
        eval_at_start: bool = True,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        if eval_freq < 1 or n_eval_episodes < 1:
            raise InvalidArgumentError(
                f"eval_freq and n_eval_episodes must be >= 1, got {eval_freq}, {n_eval_episodes}")
        self.eval_env = eval_env
        self.log_path = Path(log_path)
        self.eval_freq = eval_freq
        self.n_eval_episodes = n_eval_episodes
        self.action_repeat = action_repeat
        self.deterministic = deterministic
        self.eval_at_start = eval_at_start
        self.last_mean: float | None = None
        self._next_eval = 0

    def env_steps(self) -> int:
        """Environment steps so far (the model's count: the callback's own is stale until its first step)."""
        return int(self.model.num_timesteps) * int(self.action_repeat or 1)

    def _init_callback(self) -> None:
        if self.action_repeat is None:
            self.action_repeat = action_repeat_of(self.training_env)
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        done = self._truncate_rows(self.env_steps())
        # next multiple of eval_freq not evaluated yet
        self._next_eval = (self.env_steps() // self.eval_freq + 1) * self.eval_freq
        if self.eval_at_start and self.env_steps() == 0 and 0 not in done:
            self._evaluate()
        elif self.env_steps() % self.eval_freq == 0 and self.env_steps() > 0 and self.env_steps() not in done:
            self._evaluate()

    def _truncate_rows(self, env_steps: int) -> set[int]:
        """Keep the rows up to ``env_steps`` (inclusive); return the steps that stay."""
        if not self.log_path.exists():
            return set()
        with open(self.log_path, newline="") as handle:
            rows = list(csv.reader(handle))
        if not rows:
            return set()
        header, body = rows[0], [r for r in rows[1:] if r and int(r[0]) <= env_steps]
        text = io.StringIO()
        csv.writer(text).writerows([header, *body])
        atomic_write_text(self.log_path, text.getvalue())
        return {int(r[0]) for r in body}

    def _on_step(self) -> bool:
        if self.env_steps() >= self._next_eval:
            self._evaluate()
            self._next_eval = (self.env_steps() // self.eval_freq + 1) * self.eval_freq
        return True

    def _evaluate(self) -> None:
        returns, _ = evaluate_policy(
            self.model,
            self.eval_env,
            n_eval_episodes=self.n_eval_episodes,
            deterministic=self.deterministic,
            return_episode_rewards=True,
            warn=False,
        )
        returns = np.asarray(returns, dtype=np.float64)
        self.last_mean = float(returns.mean())
        row = [self.env_steps(), int(self.model.num_timesteps), self.last_mean, float(returns.std())]
        row += [float(r) for r in returns]
        new_file = not self.log_path.exists() or self.log_path.stat().st_size == 0
        with naming(self.log_path), open(self.log_path, "a", newline="") as handle:
            writer = csv.writer(handle)
            if new_file:
                writer.writerow([*EVAL_FIELDS, *(f"return_{i}" for i in range(self.n_eval_episodes))])
            writer.writerow(row)
            handle.flush()
            os.fsync(handle.fileno())
        if self.logger is not None:
            self.logger.record("eval/mean_return", self.last_mean)
            self.logger.record("eval/std_return", float(returns.std()))
            self.logger.record("eval/env_steps", self.env_steps())
        if self.verbose:
            print(f"eval at {self.env_steps():,} env steps: {self.last_mean:.1f} ± {returns.std():.1f} "
                  f"over {len(returns)} episodes", flush=True)


class ProgressCallback(BaseCallback):
    """Training progress in environment steps (see :func:`sb3_vpcpm.progress.progress_bar`): a bar on a
    terminal, one line every 5% in a log file.

    :param total_env_steps: environment steps at the end of training
    :param desc: label of the bar
    :param action_repeat: action repeat of the training env; None reads it from the training env
    """

    def __init__(self, total_env_steps: int, desc: str = "train", action_repeat: int | None = None) -> None:
        super().__init__()
        self.total_env_steps, self.desc, self.action_repeat = total_env_steps, desc, action_repeat
        self._bar: Any = None
        self._shown = 0

    def _on_training_start(self) -> None:
        if self.action_repeat is None:
            self.action_repeat = action_repeat_of(self.training_env)
        self._shown = int(self.model.num_timesteps) * self.action_repeat
        self._bar = progress_bar(self.total_env_steps, self._shown, desc=self.desc, unit="env steps")

    def _on_step(self) -> bool:
        env_steps = min(int(self.model.num_timesteps) * int(self.action_repeat or 1), self.total_env_steps)
        self._bar.update(env_steps - self._shown)
        self._shown = env_steps
        return True

    def _on_training_end(self) -> None:
        if self._bar is not None:
            self._bar.close()


class CheckpointCallback(BaseCallback):
    """Every ``every`` environment steps, call ``save(model, folder)`` (e.g. an atomic checkpoint writer), at the
    end of a rollout: that step's transition is in the replay buffer.

    :param folder: where the checkpoint goes
    :param every: environment steps between checkpoints
    :param action_repeat: action repeat of the training env
    :param save: ``save(model, folder, pending)``, which must leave the previous checkpoint intact if it fails;
        ``pending`` is the number of gradient steps SB3 makes right after this rollout (0 before
        ``learning_starts``), which the checkpoint does not hold yet
    :param last: environment steps at which the run ends: no checkpoint there (the run's end saves what it keeps)
    """

    def __init__(self, folder: str | os.PathLike[str], every: int, action_repeat: int,
                 save: Callable[[Any, Path, int], None], last: int | None = None) -> None:
        super().__init__()
        if every < 1:
            raise InvalidArgumentError(f"every must be >= 1 environment step, got {every}")
        self.folder, self.every, self.action_repeat, self.save = Path(folder), every, action_repeat, save
        self.last = last
        self._next = every

    def _init_callback(self) -> None:
        self._next = (self.model.num_timesteps * self.action_repeat // self.every + 1) * self.every

    def _on_step(self) -> bool:
        return True

    def _pending_gradient_steps(self) -> int:
        """The gradient steps ``OffPolicyAlgorithm.learn`` makes right after the rollout now ending."""
        return sb3_compat.gradient_steps_after_rollout(self.model, self.locals, self.training_env.num_envs)

    def _on_rollout_end(self) -> None:
        env_steps = self.model.num_timesteps * self.action_repeat
        if env_steps >= self._next:
            if self.last is None or env_steps < self.last:
                self.save(self.model, self.folder, self._pending_gradient_steps())
            self._next = (env_steps // self.every + 1) * self.every
