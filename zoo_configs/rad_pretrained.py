"""rl-zoo3 config: RAD on the frozen encoders of models/, the paper's settings (``sb3-vpcpm zoo --algo rad``, see
sb3_vpcpm.zoo)."""

from pathlib import Path

from sb3_vpcpm.zoo import zoo_hyperparams

_ROOT = Path(__file__).resolve().parent.parent if "__file__" in globals() else Path.cwd()
hyperparams = zoo_hyperparams("rad", models_dir=_ROOT / "models")
