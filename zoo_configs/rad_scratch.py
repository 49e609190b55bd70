"""rl-zoo3 config: RAD from scratch (the encoder fine-tuned from a random init), the paper's settings (Table 1).

    sb3-vpcpm zoo --algo rad --env VPCPM/cartpole-swingup-v0 --gym-packages sb3_vpcpm \
        -conf zoo_configs/rad_scratch.py

``sb3-vpcpm zoo`` is rl-zoo3's ``train`` with RAD and DrQ registered, so the run is the same update as
``sb3-vpcpm train --algo rad``. A Python config, because YAML cannot name the features extractor.
"""

from sb3_vpcpm.zoo import zoo_hyperparams

hyperparams = zoo_hyperparams("rad", models_dir=None)
