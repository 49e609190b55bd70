"""rl-baselines3-zoo hyperparameters for the paper's six tasks (used by the files in ``zoo_configs/``).

rl-zoo3 runs SB3's own algorithms (``--algo sac``), so a zoo run is SAC + :class:`RADSACPolicy` +
:class:`PixelReplayBuffer` with the paper's Table 1 numbers where SAC has them. What stock SAC cannot do
(actor updates every 2 steps, a separate encoder tau, DrQ's K/M averaging, the temperature's own learning
rate) needs ``sb3-vpcpm train``, which uses :class:`~sb3_vpcpm.algorithms.RAD` / ``DrQ``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from sb3_vpcpm.buffers import PixelReplayBuffer
from sb3_vpcpm.envs import PAPER_TASKS, env_id
from sb3_vpcpm.hyperparams import paper_hyperparameters
from sb3_vpcpm.torch_layers import vpcpm_policy_kwargs

#: SAC's arguments among the paper's algorithm settings.
_SAC_KEYS = ("learning_rate", "buffer_size", "learning_starts", "batch_size", "gamma", "tau",
             "target_update_interval", "ent_coef")


def zoo_hyperparams(algo: str, models_dir: str | Path | None = None, freeze: bool = True,
                    n_timesteps: int = 100_000) -> dict[str, dict[str, Any]]:
    """``hyperparams`` of an rl-zoo3 Python config, keyed by ``VPCPM/<domain>-<task>-v0``.

    :param algo: ``"rad"`` (crop 100 -> 84) or ``"drq"`` (shift, pad 4)
    :param models_dir: folder of encoder artifacts named ``<domain>-<task>`` (pretrained), or None (scratch);
        tasks without an artifact there are left out
    :param freeze: keep pretrained encoders frozen
    :param n_timesteps: **environment** steps; converted to agent steps with each task's action repeat
    """
    out: dict[str, dict[str, Any]] = {}
    for domain, task in PAPER_TASKS:
        hp = paper_hyperparameters(domain, algo)
        encoder = None
        if models_dir is not None:
            encoder = Path(models_dir) / f"{domain}-{task}"
            if not (encoder / "config.json").exists():
                continue
        policy = {k: v for k, v in hp["policy"].items() if k in ("encoder_tau", "net_arch")}
        extractor = {"image_size": 84} if encoder is None else {}
        buffer_kwargs: dict[str, Any] = {"augmentation": hp["algo"]["augmentation"]}
        if hp["algo"]["augmentation"] == "crop":
            buffer_kwargs["image_size"] = hp["algo"]["crop_size"]
        out[env_id(domain, task)] = {
            "policy": "sb3_vpcpm.policies.RADSACPolicy",
            "n_timesteps": n_timesteps // hp["env"]["action_repeat"],
            "env_kwargs": dict(hp["env"]),
            **{k: hp["algo"][k] for k in _SAC_KEYS},
            "replay_buffer_class": PixelReplayBuffer,
            "replay_buffer_kwargs": buffer_kwargs,
            "policy_kwargs": vpcpm_policy_kwargs(
                None if encoder is None else str(encoder), freeze=freeze,
                features_extractor_kwargs=extractor, **policy,
            ),
        }
    return out
