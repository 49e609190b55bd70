"""rl-zoo3 config: RAD settings (METHOD.md Table 1) with randomly initialised encoders (trained by the critic loss).

    python -m rl_zoo3.train --algo sac --env VPCPM/cartpole-swingup-v0 --gym-packages sb3_vpcpm \
        -conf zoo_configs/rad_scratch.py

A Python config, because YAML cannot name the features extractor, the policy and the buffer.
"""

from sb3_vpcpm.zoo import zoo_hyperparams

hyperparams = zoo_hyperparams("rad", models_dir=None)
