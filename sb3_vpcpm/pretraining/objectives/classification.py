"""Domain classification (Section 5.6 / Figure 9 of the paper): which dataset does a frame come from?

The paper trains the encoder and a classifier on six domains (expert data, 50k frames each) with Adam
3e-4, random crops and SimCLR-style augmentations; this objective uses random crops only. The trainer
gives it several datasets together; labels are the dataset's position in that list.
"""

from __future__ import annotations

from typing import Any

import torch as th
import torch.nn.functional as F

from sb3_vpcpm.encoder import PixelEncoder
from sb3_vpcpm.errors import InvalidArgumentError
from sb3_vpcpm.pretraining.objectives.base import Batch, Objective, View, feature_stats, mlp


class Classification(Objective):
    """Cross-entropy of a classifier on the encoder's features over the dataset index.

    :param encoder: the online encoder
    :param action_dim: unused
    :param n_classes: number of datasets (at least 2)
    :param hidden_dims: hidden widths of the classifier; empty for a linear classifier
    """

    name = "classification"
    needs_transitions = False

    def __init__(self, encoder: PixelEncoder, action_dim: int, n_classes: int = 2, *,
                 hidden_dims: tuple[int, ...] | list[int] = ()) -> None:
        super().__init__(encoder, action_dim, n_classes)
        if n_classes < 2:
            raise InvalidArgumentError(f"Classification needs at least 2 datasets (classes), got {n_classes}; "
                             "pass several --data paths.")
        self.views = {"obs": View("obs")}
        self.steps = ("classification",)
        self.classifier = mlp(encoder.features_dim, list(hidden_dims), n_classes)
        self._record(hidden_dims=list(hidden_dims), n_classes=n_classes)

    @classmethod
    def default_lr(cls, domain: str | None) -> float:
        return 3e-4

    def param_groups(self, lr: float) -> dict[str, list[dict[str, Any]]]:
        params = list(self.encoder.parameters()) + list(self.classifier.parameters())
        return {"classification": [{"params": params, "lr": lr}]}

    def losses(self, step: str, batch: Batch) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        z = self.encoder(batch["obs"])
        logits = self.classifier(z).float()
        labels = batch["labels"]
        loss = F.cross_entropy(logits, labels)
        accuracy = (logits.detach().argmax(dim=1) == labels).float().mean()
        return loss, {"loss/classification": loss.detach(), "classification/accuracy": accuracy,
                      **feature_stats(z)}
