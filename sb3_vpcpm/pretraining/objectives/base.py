"""The contract between the pretraining loop and an objective, and the pieces objectives share.

An objective owns its heads, its losses and its metrics. The trainer owns everything else: sampling,
cropping, device placement, autocast, ``backward``, optimizer steps, EMA updates, logging and
checkpoints. One iteration of the trainer is::

    batch = crops of the sampled transitions, one per entry of ``objective.views``
    (every ``objective.target_update_interval`` iterations, before the optimizer steps:)
    for online, target, tau in objective.ema_pairs():
        target <- (1 - tau) * target + tau * online
    for step in objective.steps:                # e.g. ("forward", "inverse") for VPCPM
        loss, metrics = objective.losses(step, batch)
        loss.backward(); optimizers[step].step()

so adding an objective means writing a subclass, never copying the loop.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any, ClassVar

import torch as th
import torch.nn.functional as F
from torch import nn

from sb3_vpcpm.encoder import PixelEncoder
from sb3_vpcpm.errors import InvalidArgumentError
from sb3_vpcpm.precision import fp32_context

#: Learning rates of the paper's pretraining stage (Section 5.1), by domain; every other domain uses 1e-3.
_DOMAIN_LR = {"walker": 1e-4, "cheetah": 2e-4}
DEFAULT_LR = 1e-3


def default_pretraining_lr(domain: str | None) -> float:
    """The paper's pretraining learning rate: 1e-4 walker, 2e-4 cheetah, 1e-3 otherwise."""
    return _DOMAIN_LR.get(domain or "", DEFAULT_LR)


@dataclass(frozen=True)
class View:
    """One image input of an objective: which frame stack it is cut from and how.

    :param source: ``"obs"`` (``s_t``) or ``"next_obs"`` (``s_t+1``)
    :param crop: ``"random"`` (an independent random window per sample and per view) or ``"center"``
    """

    source: str = "obs"
    crop: str = "random"

    def __post_init__(self) -> None:
        if self.source not in ("obs", "next_obs"):
            raise InvalidArgumentError(f"View source must be 'obs' or 'next_obs', got {self.source!r}")
        if self.crop not in ("random", "center"):
            raise InvalidArgumentError(f"View crop must be 'random' or 'center', got {self.crop!r}")


Batch = dict[str, th.Tensor]
"""Per iteration: one ``(B, C, H, W)`` tensor in [0, 1] per view name (float32, or bfloat16 under bf16
autocast; channels_last memory by default), ``"actions"`` ``(B, A)`` float32 in [-1, 1] for transition
objectives, and ``"labels"`` ``(B,)`` int64 (index of the dataset each sample comes from)."""


class Objective(nn.Module):
    """Base class of pretraining objectives.

    Subclasses build their heads in ``__init__`` from ``encoder.features_dim``, ``encoder.conv_output_shape``
    and ``action_dim``, set :attr:`views` and :attr:`steps`, and implement :meth:`losses`.

    :param encoder: the online pixel encoder being pretrained (the one the artifact will hold)
    :param action_dim: size of the action vectors in the data
    :param n_classes: number of datasets trained on together (only classification uses it)
    """

    #: Name used by ``--objective`` and recorded in the artifact.
    name: ClassVar[str] = ""
    #: Whether batches are transitions ``(s_t, a_t, s_t+1)`` or single frames (sampled uniformly over every
    #: stored frame, the last of each episode included; the batch then has no ``"actions"``).
    needs_transitions: ClassVar[bool] = True
    #: Keywords of a base class's ``__init__`` that this objective sets itself (so they are not its options).
    fixed_options: ClassVar[dict[str, Any]] = {}
    #: Iterations between two EMA updates of :meth:`ema_pairs` (the authors' ``critic_target_update_freq``).
    target_update_interval: int = 1

    def __init__(self, encoder: PixelEncoder, action_dim: int, n_classes: int = 1) -> None:
        super().__init__()
        self.encoder = encoder
        self.action_dim = int(action_dim)
        self.n_classes = int(n_classes)
        #: Image inputs, by name (see :class:`View`).
        self.views: dict[str, View] = {"obs": View("obs")}
        #: Optimizer names in the order they step within one iteration; each names a key of
        #: :meth:`param_groups` and a ``step`` accepted by :meth:`losses`.
        self.steps: tuple[str, ...] = ()
        self._hyperparameters: dict[str, Any] = {}

    # ----------------------------------------------------------------------------------------------
    # What subclasses provide
    def param_groups(self, lr: float) -> dict[str, list[dict[str, Any]]]:
        """Parameter groups of each optimizer (Adam), keyed by step name. Extra group keys (for example
        ``weight_decay``) are passed to Adam."""
        raise NotImplementedError

    def losses(self, step: str, batch: Batch) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        """The loss that ``step``'s optimizer minimises and detached scalar metrics to log.

        Called under the trainer's autocast; losses are computed in float32.
        """
        raise NotImplementedError

    def ema_pairs(self) -> list[tuple[nn.Module, nn.Module, float]]:
        """``(online, target, tau)`` triples that the trainer updates every :attr:`target_update_interval`
        iterations (at iterations ``0, k, 2k, ...``, before that iteration's optimizer steps, as in the authors'
        code)."""
        return []

    @classmethod
    def default_lr(cls, domain: str | None) -> float:
        """Learning rate used when the trainer is given none."""
        return default_pretraining_lr(domain)

    def hyperparameters(self) -> dict[str, Any]:
        """JSON-serialisable settings of this objective (recorded in the artifact's config)."""
        return dict(self._hyperparameters)

    # ----------------------------------------------------------------------------------------------
    # Shared helpers
    def _record(self, **hyperparameters: Any) -> None:
        self._hyperparameters.update(hyperparameters)

    def _set_target_update_interval(self, interval: int) -> None:
        if not isinstance(interval, int) or isinstance(interval, bool) or interval < 1:
            raise InvalidArgumentError(f"target_update_interval must be an integer >= 1, got {interval!r}")
        self.target_update_interval = interval

    def _make_target_encoder(self) -> PixelEncoder:
        """A momentum copy of the encoder that receives no gradient (CURL / RAD ``encoder_target``)."""
        target = copy.deepcopy(self.encoder)
        target.requires_grad_(False)
        return target


def mlp(input_dim: int, hidden_dims: list[int] | tuple[int, ...], output_dim: int,
        output_activation: nn.Module | None = None) -> nn.Sequential:
    """Linear layers with ReLU between them and ``output_activation`` (or nothing) after the last."""
    layers: list[nn.Module] = []
    last = input_dim
    for hidden in hidden_dims:
        layers += [nn.Linear(last, hidden), nn.ReLU()]
        last = hidden
    layers.append(nn.Linear(last, output_dim))
    if output_activation is not None:
        layers.append(output_activation)
    return nn.Sequential(*layers)


class BilinearSimilarity(nn.Module):
    """CURL's similarity ``f(a, b) = a^T W b`` with a learned square ``W`` initialised uniform in [0, 1)."""

    def __init__(self, features_dim: int) -> None:
        super().__init__()
        self.W = nn.Parameter(th.rand(features_dim, features_dim))

    def forward(self, anchors: th.Tensor, positives: th.Tensor) -> th.Tensor:
        """``(B, B)`` float32 logits, row ``i`` scoring anchor ``i`` against every positive, minus the row max
        (a shift that leaves the softmax unchanged but keeps ``exp`` in range; no temperature).

        Computed in float32 with autocast off, even inside a bf16 region: without a temperature the logits of
        near-identical early features differ by less than bf16's spacing at their magnitude, so bf16 logits
        tie and InfoNCE sits at chance for hundreds of iterations longer (docs/results.md, "Pretraining
        numerics: fp32 InfoNCE logits")."""
        with fp32_context(anchors.device):
            logits = anchors.float() @ (self.W.float() @ positives.float().T)
            return logits - logits.max(dim=1, keepdim=True).values.detach()


def info_nce(logits: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
    """InfoNCE over the batch (positives on the diagonal): cross-entropy and top-1 accuracy."""
    labels = th.arange(logits.shape[0], device=logits.device)
    with fp32_context(logits.device):
        loss = F.cross_entropy(logits.float(), labels)
    top1 = (logits.detach().argmax(dim=1) == labels).float().mean()
    return loss, top1


def feature_stats(features: th.Tensor) -> dict[str, th.Tensor]:
    """Per-dimension std of features over the batch, its mean and min: a min near 0 flags collapse."""
    std = features.detach().float().std(dim=0, correction=0)
    return {"features/std_mean": std.mean(), "features/std_min": std.min()}
