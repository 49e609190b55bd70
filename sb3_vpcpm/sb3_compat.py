"""Every use of Stable-Baselines3's private API in sb3_vpcpm, in one place.

What this package needs from SB3 beyond its public API is reached here only, through small named functions, each
checked against SB3 2.9.2 (:data:`CHECKED_AGAINST`): building an algorithm before its spaces are known
(``_init_setup_model=False`` and ``_setup_model()``, as SB3's own ``BaseAlgorithm.load`` does), the counters that SB3
keeps private (``_n_updates``, ``_episode_num``), a policy name registered with an algorithm (``policy_aliases``),
a logger that leaves no empty ``SB3-<date>`` folder in the temp dir (``_custom_logger``), and the gradient steps
that ``OffPolicyAlgorithm.learn`` makes after a rollout (``collect_rollouts``' locals).

The subclasses of this package also override SB3's extension hooks (``_setup_model``, ``_get_samples``, ...) and
read attributes their SB3 bases keep private (``_vec_normalize_env``, ...), as SB3's own subclasses and sb3-contrib
do: those cannot move here, so :data:`OVERRIDDEN_HOOKS` and :data:`INHERITED_PRIVATE` list them.
``tests/test_sb3_compat.py`` pins every function and every listed name against the installed SB3, so that an SB3
release that changes one fails a test named after it, not a user's load.

This module imports only SB3 and torch.
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Iterator
from typing import Any

from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import HumanOutputFormat, Logger
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.sac import SAC
from stable_baselines3.sac.policies import Actor, SACPolicy

#: The SB3 release every function and name of this module was checked against (read from its source).
CHECKED_AGAINST = "2.9.2"


def build_unset(cls: type[BaseAlgorithm], policy: str | type[BasePolicy], env: Any, *, observation_space: Any,
                action_space: Any, **kwargs: Any) -> Any:
    """``cls(policy, env, **kwargs)`` with nothing built yet: SB3's ``_init_setup_model=False``, what
    ``BaseAlgorithm.load`` passes. Without an env its spaces are the given ones (one env); with one, the env's
    (compare them with the given ones before :func:`setup_model`). Set what the build needs, then call
    :func:`setup_model`. Checked against SB3 2.9.2.

    :param cls: an SB3 algorithm class (``SAC``, ``RAD``, ...)
    :param policy: policy name or class
    :param env: env or None
    :param observation_space: the observation space to build for when ``env`` is None
    :param action_space: the action space to build for when ``env`` is None
    :param kwargs: the other arguments of ``cls``
    :return: the model, without policy or replay buffer
    """
    model = cls(policy, env, _init_setup_model=False, **kwargs)
    if env is None:
        model.observation_space, model.action_space, model.n_envs = observation_space, action_space, 1
    return model


def setup_model(model: BaseAlgorithm) -> None:
    """Build what :func:`build_unset` left out: SB3's ``_setup_model()`` (learning-rate schedule, seeding, replay
    buffer, policy, and SAC's entropy coefficient and aliases ``actor``/``critic``). Checked against SB3 2.9.2."""
    model._setup_model()


def counters(model: BaseAlgorithm) -> dict[str, int]:
    """A model's progress counters: ``num_timesteps`` (public), ``n_updates`` (SB3's ``_n_updates``, which
    ``SAC.train`` advances and logs as ``train/n_updates``) and ``episode_num`` (``_episode_num``, counted by
    ``OffPolicyAlgorithm.collect_rollouts`` and logged as ``time/episodes``). Checked against SB3 2.9.2."""
    return {"num_timesteps": int(model.num_timesteps), "n_updates": int(model._n_updates),
            "episode_num": int(model._episode_num)}


def set_counters(model: BaseAlgorithm, *, num_timesteps: int, n_updates: int, episode_num: int) -> None:
    """Restore the counters of :func:`counters` (a loaded agent continues where it was saved). Checked against
    SB3 2.9.2."""
    model.num_timesteps, model._n_updates, model._episode_num = int(num_timesteps), int(n_updates), int(episode_num)


def register_policy(algo_cls: type[BaseAlgorithm], name: str, policy_cls: type[BasePolicy]) -> None:
    """Make ``algo_cls(name, env)`` build ``policy_cls``: SB3 resolves policy names in the class dict
    ``policy_aliases`` (``BaseAlgorithm._get_policy_from_name``). The class attribute is rebound to a copy with
    ``name`` added, so the dict SB3 defined is never mutated. Checked against SB3 2.9.2."""
    if algo_cls.policy_aliases.get(name) is not policy_cls:
        algo_cls.policy_aliases = {**algo_cls.policy_aliases, name: policy_cls}


def folderless_logger(verbose: int = 0) -> Logger:
    """The logger SB3 configures for a model without ``tensorboard_log`` (``utils.configure_logger``: stdout at
    ``verbose >= 1``, else nothing), without the empty ``SB3-<date>`` folder that ``logger.configure`` makes for it
    in the temp dir. Checked against SB3 2.9.2."""
    return Logger(folder=None, output_formats=[HumanOutputFormat(sys.stdout)] if verbose >= 1 else [])


@contextlib.contextmanager
def no_log_folder(model: BaseAlgorithm) -> Iterator[None]:
    """Around SB3's ``_setup_learn``: where SB3 would configure its default logger without ``tensorboard_log``
    (no logger set by ``set_logger``), it gets :func:`folderless_logger` instead. SB3's own choice is left as it
    was (``_custom_logger`` false), so a later ``learn`` with ``tensorboard_log`` set configures SB3's logger as
    usual. Checked against SB3 2.9.2."""
    default = not model._custom_logger and model.tensorboard_log is None
    if default:
        model.set_logger(folderless_logger(model.verbose))
    try:
        yield
    finally:
        if default:
            model._custom_logger = False


def gradient_steps_after_rollout(model: OffPolicyAlgorithm, callback_locals: dict[str, Any], num_envs: int) -> int:
    """The gradient steps ``OffPolicyAlgorithm.learn`` makes right after the rollout now ending, read in a
    callback's ``_on_rollout_end``: none until ``num_timesteps`` passes ``learning_starts``, then
    ``gradient_steps``, or with ``gradient_steps=-1`` the steps the rollout collected (``collect_rollouts``' local
    ``num_collected_steps``, which the callback's ``locals`` hold, times the envs). Checked against SB3 2.9.2.

    :param model: the model being trained
    :param callback_locals: the callback's ``locals``
    :param num_envs: envs of the training env
    """
    if not (model.num_timesteps > 0 and model.num_timesteps > model.learning_starts):
        return 0
    collected = int(callback_locals.get("num_collected_steps", 1)) * num_envs
    return max(int(model.gradient_steps if model.gradient_steps >= 0 else collected), 0)


#: SB3's extension hooks that classes of this package override: SB3 class -> its private methods overridden
#: (public ones such as ``train`` or ``add`` are SB3's public API). Checked against SB3 2.9.2.
OVERRIDDEN_HOOKS: dict[type, tuple[str, ...]] = {
    SAC: ("_setup_model", "_setup_learn", "_sample_action"),
    SACPolicy: ("_build", "_get_constructor_parameters"),
    Actor: ("_get_constructor_parameters",),
    ReplayBuffer: ("_get_samples",),
    BaseCallback: ("_init_callback", "_on_step", "_on_training_start", "_on_training_end", "_on_rollout_end"),
}

#: Private members of SB3 classes that subclasses of this package read or call without overriding them: SB3 class
#: -> names (attributes an instance sets, or methods). Checked against SB3 2.9.2.
INHERITED_PRIVATE: dict[type, tuple[str, ...]] = {
    SAC: ("_n_updates", "_vec_normalize_env", "_total_timesteps", "_update_learning_rate",
          "_update_current_progress_remaining"),
    SACPolicy: ("_update_features_extractor",),
    ReplayBuffer: ("_normalize_reward", "_maybe_cast_dtype"),
}
