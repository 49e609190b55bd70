"""Pretraining objectives, selectable by name (``--objective``).

``vpcpm`` is the paper's method; ``cfdm`` and ``idm`` are its ablations (Figure 6); ``pm``, ``atc``,
``curl``, ``ae`` and ``vae`` the baselines of Figure 5; ``classification`` the domain classifier of
Figure 9. PC3 (the remaining Figure 5 baseline, which the authors ran from PC3's own code) is not
implemented.

To add an objective, subclass :class:`Objective` and add it to :data:`OBJECTIVES`.
"""

from __future__ import annotations

import inspect
from typing import Any

from sb3_vpcpm.errors import InvalidArgumentError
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
        raise InvalidArgumentError(f"Unknown objective {name!r}; choose one of {sorted(OBJECTIVES)}.") from None


def objective_options(cls: type[Objective]) -> tuple[str, ...]:
    """The keyword options of an objective class (``-O KEY=VALUE``): its ``__init__``'s, and those its
    ``**kwargs`` pass on to its bases', without the encoder, ``action_dim`` and ``n_classes`` the trainer gives
    and the base's keywords it sets itself (:attr:`~sb3_vpcpm.pretraining.objectives.Objective.fixed_options`)."""
    names: list[str] = []
    for klass in cls.__mro__:
        if "__init__" not in vars(klass):
            continue
        parameters = inspect.signature(vars(klass)["__init__"]).parameters.values()
        names += [p.name for p in parameters if p.name not in ("self", "encoder", "action_dim", "n_classes")
                  and p.name not in cls.fixed_options and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)]
        if not any(p.kind is p.VAR_KEYWORD for p in parameters):
            break
    return tuple(dict.fromkeys(names))


def check_objective_kwargs(cls: type[Objective], kwargs: dict[str, Any]) -> None:
    """Refuse keywords the objective does not take, by name, before any work."""
    options = objective_options(cls)
    unknown = [key for key in kwargs if key not in options]
    if unknown:
        raise InvalidArgumentError(
            f"Objective {cls.name!r} has no option {', '.join(map(repr, unknown))} (-O KEY=VALUE); "
            f"its options: {', '.join(options) or 'none'}.")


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
    "check_objective_kwargs",
    "default_pretraining_lr",
    "feature_stats",
    "get_objective_class",
    "info_nce",
    "mlp",
    "objective_options",
]
