"""rl-zoo3 config: RAD from scratch (encoder fine-tuned from a random init), the paper's settings
(``sb3-vpcpm zoo --algo rad``, see sb3_vpcpm.zoo)."""

from sb3_vpcpm.zoo import zoo_hyperparams

hyperparams = zoo_hyperparams("rad", models_dir=None)
