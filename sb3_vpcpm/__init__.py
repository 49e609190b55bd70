"""sb3_vpcpm: VPCPM pretrained pixel encoders for Stable-Baselines3.

Importing the package registers the ``VPCPM/<domain>-<task>-v0`` gymnasium ids (rl-zoo3's
``--gym-packages sb3_vpcpm``) and nothing else: dm_control and OpenGL load when an env is made, and each name
below loads its module on first use (``from sb3_vpcpm import RAD``), so ``import sb3_vpcpm.pretraining``
never loads the RL side. The ``"RADSACPolicy"`` policy name is registered with SB3's ``SAC`` when
:mod:`sb3_vpcpm.policies` loads (``RADSACPolicy``, ``RAD``, ``DrQ`` and the zoo configs load it).

Two sub-systems meet at one seam, the encoder artifact (``save_encoder`` / ``load_encoder``):
``sb3_vpcpm.pretraining`` (datasets, objectives, trainer, probe) produces it, and the RL side
(``VPCPMExtractor``, ``RADSACPolicy``, ``PixelReplayBuffer``, ``RAD``, ``DrQ``) consumes it.
"""

from __future__ import annotations

import importlib
from typing import Any

# Loaded eagerly: light (gymnasium and numpy), and needed to register the env ids.
from sb3_vpcpm.envs import PAPER_TASKS as PAPER_TASKS
from sb3_vpcpm.envs import TRANSFER_TASKS as TRANSFER_TASKS
from sb3_vpcpm.envs import DMCPixelEnv as DMCPixelEnv
from sb3_vpcpm.envs import PixelSpec as PixelSpec
from sb3_vpcpm.envs import make_dmc_env as make_dmc_env
from sb3_vpcpm.envs import make_dmc_vec_env as make_dmc_vec_env
from sb3_vpcpm.envs import register_envs as register_envs
from sb3_vpcpm.settings import AgentSettings as AgentSettings
from sb3_vpcpm.settings import default_action_repeat as default_action_repeat
from sb3_vpcpm.settings import paper_settings as paper_settings
from sb3_vpcpm.version import __version__ as __version__

#: Public names that load their module when first used.
_LAZY = {
    "RAD": "sb3_vpcpm.algorithms",
    "DrQ": "sb3_vpcpm.algorithms",
    "PixelSAC": "sb3_vpcpm.algorithms",
    "FeatureCacheReplayBuffer": "sb3_vpcpm.buffers",
    "PixelReplayBuffer": "sb3_vpcpm.buffers",
    "PaperEvalCallback": "sb3_vpcpm.callbacks",
    "PixelEncoder": "sb3_vpcpm.encoder",
    "check_encoder_compatibility": "sb3_vpcpm.artifacts",
    "save_encoder": "sb3_vpcpm.artifacts",
    "load_encoder": "sb3_vpcpm.hub",
    "resolve_encoder_path": "sb3_vpcpm.hub",
    "download_encoder": "sb3_vpcpm.hub",
    "push_encoder": "sb3_vpcpm.hub",
    "push_agent": "sb3_vpcpm.hub",
    "load_agent": "sb3_vpcpm.agents",
    "save_agent": "sb3_vpcpm.agents",
    "export_run": "sb3_vpcpm.training",
    "RADSACPolicy": "sb3_vpcpm.policies",
    "VPCPMExtractor": "sb3_vpcpm.torch_layers",
    "vpcpm_policy_kwargs": "sb3_vpcpm.torch_layers",
    "train_agent": "sb3_vpcpm.training",
}

register_envs()


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'sb3_vpcpm' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))


__all__ = sorted([
    "PAPER_TASKS",
    "TRANSFER_TASKS",
    "AgentSettings",
    "DMCPixelEnv",
    "PixelSpec",
    "__version__",
    "default_action_repeat",
    "make_dmc_env",
    "make_dmc_vec_env",
    "paper_settings",
    "register_envs",
    *_LAZY,
])
