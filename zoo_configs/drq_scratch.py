"""rl-zoo3 config: DrQ from scratch (encoder fine-tuned from a random init), the paper's settings
(``sb3-vpcpm zoo --algo drq``, see sb3_vpcpm.zoo)."""

from sb3_vpcpm.zoo import zoo_hyperparams

hyperparams = zoo_hyperparams("drq", models_dir=None)
