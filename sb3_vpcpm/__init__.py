"""sb3_vpcpm: VPCPM pretrained pixel encoders for Stable-Baselines3.

Importing the package registers the ``VPCPM/<domain>-<task>-v0`` gymnasium ids (rl-zoo3's
``--gym-packages sb3_vpcpm``) and the ``"RADSACPolicy"`` policy name; it does not import dm_control or
OpenGL until an env is made.

Two sub-systems meet at one seam, the encoder artifact (``save_encoder`` / ``load_encoder``):
``sb3_vpcpm.pretraining`` (datasets, objectives, trainer, probe) produces it, and the RL side
(``VPCPMExtractor``, ``RADSACPolicy``, ``PixelReplayBuffer``, ``RAD``, ``DrQ``) consumes it.
"""

from sb3_vpcpm.algorithms import RAD, DrQ, PixelSAC
from sb3_vpcpm.artifacts import check_encoder_compatibility, load_encoder, resolve_encoder_path, save_encoder
from sb3_vpcpm.buffers import FeatureCacheReplayBuffer, PixelReplayBuffer
from sb3_vpcpm.callbacks import PaperEvalCallback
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
from sb3_vpcpm.hub import download_encoder, push_encoder
from sb3_vpcpm.policies import RADSACPolicy
from sb3_vpcpm.torch_layers import PixelEncoder, VPCPMExtractor, vpcpm_policy_kwargs
from sb3_vpcpm.version import __version__

register_envs()

__all__ = [
    "PAPER_TASKS",
    "RAD",
    "TRANSFER_TASKS",
    "DMCPixelEnv",
    "DrQ",
    "FeatureCacheReplayBuffer",
    "PaperEvalCallback",
    "PixelEncoder",
    "PixelReplayBuffer",
    "PixelSAC",
    "PixelSpec",
    "RADSACPolicy",
    "VPCPMExtractor",
    "__version__",
    "check_encoder_compatibility",
    "default_action_repeat",
    "download_encoder",
    "load_encoder",
    "make_dmc_env",
    "make_dmc_vec_env",
    "push_encoder",
    "register_envs",
    "resolve_encoder_path",
    "save_encoder",
    "vpcpm_policy_kwargs",
]
