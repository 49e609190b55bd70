"""rl-zoo3 config: RAD on the frozen pretrained encoders shipped in models/ (features cached), the paper's
settings (Table 1).

    sb3-vpcpm zoo --algo rad --env VPCPM/cartpole-swingup-v0 --gym-packages sb3_vpcpm \
        -conf zoo_configs/rad_pretrained.py

``sb3-vpcpm zoo`` is rl-zoo3's ``train`` with RAD and DrQ registered, so the run is the same update as
``sb3-vpcpm train --algo rad --mode frozen``. A Python config, because YAML cannot name the features extractor.
"""

from pathlib import Path

from sb3_vpcpm.zoo import zoo_hyperparams

_ROOT = Path(__file__).resolve().parent.parent if "__file__" in globals() else Path.cwd()
hyperparams = zoo_hyperparams("rad", models_dir=_ROOT / "models")
