"""sb3_vpcpm: VPCPM pretrained pixel encoders for Stable-Baselines3.

Importing the package registers the ``VPCPM/<domain>-<task>-v0`` gymnasium ids (rl-zoo3's
``--gym-packages sb3_vpcpm``); it does not import dm_control or OpenGL until an env is made.
"""

from sb3_vpcpm.envs import (
    PAPER_TASKS,
    TRANSFER_TASKS,
    DMCPixelEnv,
    PixelSpec,
    default_action_repeat,
    make_dmc_env,
    make_dmc_vec_env,
    register_envs,
)
from sb3_vpcpm.version import __version__

register_envs()

__all__ = [
    "PAPER_TASKS",
    "TRANSFER_TASKS",
    "DMCPixelEnv",
    "PixelSpec",
    "__version__",
    "default_action_repeat",
    "make_dmc_env",
    "make_dmc_vec_env",
    "register_envs",
]
