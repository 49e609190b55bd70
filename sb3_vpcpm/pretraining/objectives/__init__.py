"""Pretraining objectives, selectable by name (``--objective``).

``vpcpm`` is the paper's method; ``cfdm`` and ``idm`` are its ablations (Figure 6); ``pm``, ``atc``,
``curl``, ``ae`` and ``vae`` the baselines of Figure 5; ``classification`` the domain classifier of
Figure 9. PC3 (the remaining Figure 5 baseline, which the authors ran from PC3's own code) is not
implemented.

To add an objective, subclass :class:`Objective` and add it to :data:`OBJECTIVES`.
"""

from __future__ import annotations

from sb3_vpcpm.pretraining.objectives.base import (
    Batch,
    BilinearSimilarity,
    Objective,
    View,
    default_pretraining_lr,
    feature_stats,
    info_nce,
    mlp,
)
from sb3_vpcpm.pretraining.objectives.classification import Classification
from sb3_vpcpm.pretraining.objectives.contrastive import CURL
from sb3_vpcpm.pretraining.objectives.dynamics import ATC, CFDM, IDM, PM, VPCPM, DynamicsObjective
from sb3_vpcpm.pretraining.objectives.reconstruction import AE, VAE, PixelDecoder

#: Objective classes by ``--objective`` name.
OBJECTIVES: dict[str, type[Objective]] = {
    cls.name: cls for cls in (VPCPM, CFDM, IDM, PM, ATC, CURL, AE, VAE, Classification)
}


def get_objective_class(name: str) -> type[Objective]:
    """The objective class registered under ``name``."""
    try:
        return OBJECTIVES[name]
    except KeyError:
        raise ValueError(f"Unknown objective {name!r}; choose one of {sorted(OBJECTIVES)}.") from None


__all__ = [
    "AE",
    "ATC",
    "CFDM",
    "CURL",
    "IDM",
    "OBJECTIVES",
    "PM",
    "VAE",
    "VPCPM",
    "Batch",
    "BilinearSimilarity",
    "Classification",
    "DynamicsObjective",
    "Objective",
    "PixelDecoder",
    "View",
    "default_pretraining_lr",
    "feature_stats",
    "get_objective_class",
    "info_nce",
    "mlp",
]
