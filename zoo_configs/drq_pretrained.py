"""rl-zoo3 config: DRQ settings (METHOD.md Table 1) with the frozen pretrained encoders shipped in models/.

    python -m rl_zoo3.train --algo sac --env VPCPM/cartpole-swingup-v0 --gym-packages sb3_vpcpm \
        -conf zoo_configs/drq_pretrained.py

A Python config, because YAML cannot name the features extractor, the policy and the buffer.
"""

from pathlib import Path

from sb3_vpcpm.zoo import zoo_hyperparams

_ROOT = Path(__file__).resolve().parent.parent if "__file__" in globals() else Path.cwd()
hyperparams = zoo_hyperparams("drq", models_dir=_ROOT / "models")
