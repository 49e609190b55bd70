"""The paper's RL hyperparameters (METHOD.md, Table 1) for RAD and DrQ, per task.

``paper_hyperparameters("cheetah", "rad")`` returns the env settings and the algorithm kwargs; the
``train`` CLI and ``zoo_configs/`` are built on it, so every place uses the same numbers.
"""

from __future__ import annotations

from typing import Any

from sb3_vpcpm.envs import default_action_repeat

ALGOS = ("rad", "drq")

#: Render size of the env: RAD crops 84 out of 100, DrQ shifts 84 within 84 (pad 4).
RENDER_SIZE = {"rad": 100, "drq": 84}


def paper_hyperparameters(domain: str, algo: str) -> dict[str, Any]:
    """Env and algorithm settings of the paper for ``algo`` (``"rad"`` or ``"drq"``) on ``domain``.

    :return: ``{"env": make_dmc_env kwargs, "algo": RAD/DrQ kwargs, "policy": RADSACPolicy kwargs}``
    """
    if algo not in ALGOS:
        raise ValueError(f"Unknown algo {algo!r}; valid: {', '.join(ALGOS)}")
    lr = 2e-4 if (algo == "rad" and domain == "cheetah") else 1e-3
    algo_kwargs: dict[str, Any] = dict(
        learning_rate=lr,
        buffer_size=100_000,
        learning_starts=1000,
        batch_size=512,
        gamma=0.99,
        tau=0.01,
        target_update_interval=2,
        actor_update_interval=2,
        ent_coef="auto_0.1",
        ent_coef_lr=1e-4,
    )
    if algo == "rad":
        algo_kwargs.update(augmentation="crop", crop_size=84, ent_coef_betas=(0.5, 0.999))
        policy_kwargs = dict(encoder_tau=0.05, net_arch=[1024, 1024], log_std_bounds=(-10.0, 2.0))
    else:
        algo_kwargs.update(augmentation="shift", pad=4, n_target_augmentations=2, n_q_augmentations=2,
                           ent_coef_betas=(0.9, 0.999))
        # DrQ soft-updates the whole critic, encoder included, with the critic tau.
        policy_kwargs = dict(encoder_tau=0.01, net_arch=[1024, 1024], log_std_bounds=(-10.0, 2.0))
    env_kwargs = dict(image_size=RENDER_SIZE[algo], frame_stack=3, action_repeat=default_action_repeat(domain))
    return {"env": env_kwargs, "algo": algo_kwargs, "policy": policy_kwargs}
