"""CURL (Laskin et al., 2020) as a pretraining baseline (Figure 5 of the paper).

Two independent random crops of the same ``s_t``: the query goes through the online encoder, the key
through an EMA copy (``encoder_tau=0.05``, no gradient); bilinear InfoNCE with positives on the diagonal.
"""

from __future__ import annotations

from typing import Any

import torch as th
from torch import nn

from sb3_vpcpm.encoder import PixelEncoder
from sb3_vpcpm.errors import InvalidArgumentError
from sb3_vpcpm.pretraining.objectives.base import (
    Batch,
    BilinearSimilarity,
    Objective,
    View,
    feature_stats,
    info_nce,
)


class CURL(Objective):
    """Contrastive learning between two crops of one observation, CURL's bilinear form and momentum key.

    :param encoder: the online encoder
    :param action_dim: unused (CURL ignores actions)
    :param n_classes: unused
    :param encoder_tau: EMA rate of the key encoder
    :param target_update_interval: iterations between EMA updates of the key encoder (2, as CURL's code)
    """

    name = "curl"
    needs_transitions = False

    def __init__(self, encoder: PixelEncoder, action_dim: int, n_classes: int = 1, *,
                 encoder_tau: float = 0.05, target_update_interval: int = 2) -> None:
        super().__init__(encoder, action_dim, n_classes)
        if not 0.0 < encoder_tau <= 1.0:
            raise InvalidArgumentError(f"encoder_tau must be in (0, 1], got {encoder_tau}")
        self.encoder_tau = encoder_tau
        self._set_target_update_interval(target_update_interval)
        self.views = {"query": View("obs"), "key": View("obs")}
        self.steps = ("curl",)
        self.target_encoder = self._make_target_encoder()
        self.similarity = BilinearSimilarity(encoder.features_dim)
        self._record(encoder_tau=encoder_tau, target_update_interval=target_update_interval)

    def param_groups(self, lr: float) -> dict[str, list[dict[str, Any]]]:
        params = list(self.encoder.parameters()) + list(self.similarity.parameters())
        return {"curl": [{"params": params, "lr": lr}]}

    def ema_pairs(self) -> list[tuple[nn.Module, nn.Module, float]]:
        return [(self.encoder, self.target_encoder, self.encoder_tau)]

    def losses(self, step: str, batch: Batch) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        z_query = self.encoder(batch["query"])
        with th.no_grad():
            z_key = self.target_encoder(batch["key"])
        loss, top1 = info_nce(self.similarity(z_query, z_key))
        return loss, {"loss/curl": loss.detach(), "infonce/top1": top1, **feature_stats(z_query)}
