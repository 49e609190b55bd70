"""rl-baselines3-zoo with the paper's algorithms: RAD and DrQ as zoo algorithms, and their hyperparameters.

``sb3-vpcpm zoo ARGS`` is ``python -m rl_zoo3.train ARGS`` with ``rad`` and ``drq`` added to the zoo's
algorithms (:func:`register_zoo_algos`), so that a zoo run is the same update as ``sb3-vpcpm train``::

    sb3-vpcpm zoo --algo rad --env VPCPM/cartpole-swingup-v0 --gym-packages sb3_vpcpm \\
        -conf zoo_configs/rad_pretrained.py

The configs in ``zoo_configs/`` come from :func:`zoo_hyperparams`, which spells out every setting of
:func:`sb3_vpcpm.settings.paper_settings` (so the zoo prints them all).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from sb3_vpcpm.algorithms import RAD, DrQ
from sb3_vpcpm.artifacts import CONFIG_NAME, read_encoder_config
from sb3_vpcpm.envs import PAPER_TASKS, env_id
from sb3_vpcpm.errors import InvalidArgumentError, MissingDependencyError
from sb3_vpcpm.settings import paper_settings
from sb3_vpcpm.torch_layers import vpcpm_policy_kwargs

ZOO_ALGOS = {"rad": RAD, "drq": DrQ}


def zoo_hyperparams(algo: str, models_dir: str | Path | None = None, freeze: bool = True,
                    n_timesteps: int = 100_000) -> dict[str, dict[str, Any]]:
    """``hyperparams`` of an rl-zoo3 Python config for ``--algo rad|drq``, keyed by ``VPCPM/<domain>-<task>-v0``.

    :param algo: ``"rad"`` (crop 100 -> 84) or ``"drq"`` (shift, pad 4)
    :param models_dir: folder of encoder artifacts named ``<domain>-<task>`` (pretrained), or None (scratch,
        encoder fine-tuned); tasks without an artifact there are left out
    :param freeze: keep pretrained encoders frozen (their features cached in the replay buffer)
    :param n_timesteps: **environment** steps; converted to agent steps with each task's action repeat
    """
    out: dict[str, dict[str, Any]] = {}
    for domain, task in PAPER_TASKS:
        settings = paper_settings(domain, algo)
        env_kwargs = settings.env_kwargs()
        encoder, frozen = None, False
        if models_dir is not None:
            encoder = Path(models_dir) / f"{domain}-{task}"
            if not (encoder / CONFIG_NAME).exists():
                continue
            frozen = freeze
            env_kwargs["render_profile"] = read_encoder_config(encoder)["pixel_spec"]["render_profile"]
        extractor = {"image_size": settings.crop_size} if encoder is None and settings.augmentation == "crop" else {}
        out[env_id(domain, task)] = {
            "policy": "RADSACPolicy",
            "n_timesteps": n_timesteps // settings.action_repeat,
            "env_kwargs": env_kwargs,
            **settings.algo_kwargs(),
            "cache_features": frozen,
            # RADSACPolicy's own kwargs, output_activation among them (vpcpm_policy_kwargs' would set the extractor's)
            "policy_kwargs": {**vpcpm_policy_kwargs(None if encoder is None else str(encoder), freeze=frozen,
                                                    features_extractor_kwargs=extractor),
                              **settings.policy_kwargs()},
        }
    return out


def register_zoo_algos() -> None:
    """Add ``rad`` and ``drq`` to rl-zoo3's algorithms (``rl_zoo3.ALGOS``); idempotent."""
    try:
        from rl_zoo3.utils import ALGOS
    except ImportError as exc:
        raise MissingDependencyError("sb3-vpcpm zoo needs rl-zoo3: pip install rl_zoo3") from exc
    ALGOS.update(ZOO_ALGOS)


def zoo_train(args: Sequence[str]) -> None:
    """Run rl-zoo3's training (``python -m rl_zoo3.train``) with ``args``, RAD and DrQ registered."""
    import argparse

    args = list(args)
    # the two options as rl-zoo3's own parser reads them (--algo=rad, --conf abbreviated, ...)
    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("--algo")
    parser.add_argument("-conf", "--conf-file")
    parser.add_argument("--env")
    parser.add_argument("--gym-packages", nargs="+", default=[])
    known, _ = parser.parse_known_args(args)
    algo = known.algo
    if algo in ZOO_ALGOS and known.conf_file is None:
        # rl-zoo3 would look for its own hyperparams/<algo>.yml, which it does not have for these
        raise InvalidArgumentError(
            f"--algo {algo} takes its hyperparameters from this package's zoo configs: pass -conf "
            f"zoo_configs/{algo}_scratch.py (encoder learnt from scratch) or -conf "
            f"zoo_configs/{algo}_pretrained.py (the shipped encoders, frozen).")
    register_zoo_algos()
    _check_env_id(known.env, known.gym_packages)
    from rl_zoo3.train import train

    argv = sys.argv
    sys.argv = ["rl_zoo3.train", *args]
    try:
        train()
    finally:
        sys.argv = argv


def _check_env_id(name: str | None, gym_packages: Sequence[str]) -> None:
    """Refuse an ``--env`` that no imported package registers, in one line, before rl-zoo3 starts (it raises a
    ValueError deep in its own code)."""
    if name is None:
        return
    import importlib

    import gymnasium as gym

    for package in gym_packages:
        importlib.import_module(package)
    if name not in gym.registry:
        ours = sorted(name for name in gym.registry if name.startswith("VPCPM/"))
        raise InvalidArgumentError(
            f"--env {name} is not a registered env (with --gym-packages {' '.join(gym_packages) or 'none'}); "
            f"sb3_vpcpm registers {ours[0]} ... {ours[-1]} (VPCPM/DOMAIN-TASK-v0, {len(ours)} of them).")
