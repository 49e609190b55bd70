"""VPCPM and the dynamics-model objectives it is compared with: cFDM, IDM, PM and ATC.

All five are one model with switches (Section 4.2 and Figures 5-6 of the paper):

==========  =====================================  ========================  ==============
objective   forward model                          forward loss              inverse model
==========  =====================================  ========================  ==============
vpcpm       ``F(z_t, a_bar_t)``                    bilinear InfoNCE          L1 (or MSE)
cfdm        ``F(z_t, a_bar_t)``                    bilinear InfoNCE          --
idm         --                                     --                        L1 (or MSE)
pm          ``F(z_t, a_bar_t)``                    MSE to the target         MSE
atc         ``F(z_t)`` (no action input)           bilinear InfoNCE          --
==========  =====================================  ========================  ==============

The target ``z_bar_t+1`` never receives a gradient. By default it comes from an EMA copy of the encoder
(``encoder_tau=0.05``, as in the authors' code); ``target="online_detached"`` uses the online encoder
under ``no_grad``, the literal reading of "without encoder parameter update" in the paper.
The two steps are separate Adam optimizers, stepped one after the other every iteration: the forward
step (encoder + action encoder + F + W), then the inverse step (encoder + I).
"""

from __future__ import annotations

from typing import Any

import torch as th
import torch.nn.functional as F
from torch import nn

from sb3_vpcpm.encoder import PixelEncoder
from sb3_vpcpm.errors import InvalidArgumentError
from sb3_vpcpm.precision import fp32_context
from sb3_vpcpm.pretraining.objectives.base import (
    Batch,
    BilinearSimilarity,
    Objective,
    View,
    feature_stats,
    info_nce,
    mlp,
)

TARGETS = ("ema", "online_detached")
FORWARD_LOSSES = ("contrastive", "mse")
INVERSE_LOSSES = ("l1", "mse")


class DynamicsObjective(Objective):
    """Forward and/or inverse dynamics models on the encoder's latent space.

    Sizes follow Section 5.1 of the paper as docs/paper.md reads it (the inverse model has one layer more than the
    authors' code): the action encoder is ``A -> 50 -> 50`` (ReLU between), the
    forward model maps ``concat(z_t, a_bar_t)`` through three 50-d hidden layers to ``z_hat_t+1`` (four
    linear layers, ReLU except after the last), the inverse model maps ``concat(z_t, z_t+1)`` through
    three 1024-d hidden layers (ReLU) to a tanh action.

    :param encoder: the online encoder
    :param action_dim: action size
    :param n_classes: unused
    :param forward_loss: ``"contrastive"``, ``"mse"`` or ``None`` (no forward model)
    :param inverse_loss: ``"l1"``, ``"mse"`` or ``None`` (no inverse model)
    :param action_conditioned: feed the encoded action to the forward model (``False`` is ATC)
    :param target: ``"ema"`` or ``"online_detached"`` (where ``z_bar_t+1`` comes from)
    :param encoder_tau: EMA rate of the target encoder
    :param target_update_interval: iterations between EMA updates of the target encoder (2: the authors'
        ``critic_target_update_freq``)
    :param action_hidden_dim: width of the action encoder (its output size too)
    :param forward_hidden_dims: hidden widths of the forward model
    :param inverse_hidden_dims: hidden widths of the inverse model
    """

    def __init__(
        self,
        encoder: PixelEncoder,
        action_dim: int,
        n_classes: int = 1,
        *,
        forward_loss: str | None = "contrastive",
        inverse_loss: str | None = "l1",
        action_conditioned: bool = True,
        target: str = "ema",
        encoder_tau: float = 0.05,
        target_update_interval: int = 2,
        action_hidden_dim: int = 50,
        forward_hidden_dims: tuple[int, ...] | list[int] = (50, 50, 50),
        inverse_hidden_dims: tuple[int, ...] | list[int] = (1024, 1024, 1024),
    ) -> None:
        super().__init__(encoder, action_dim, n_classes)
        if forward_loss is None and inverse_loss is None:
            raise InvalidArgumentError("A dynamics objective needs a forward model, an inverse model or both.")
        if forward_loss not in (*FORWARD_LOSSES, None):
            raise InvalidArgumentError(f"forward_loss must be one of {FORWARD_LOSSES} or None, got {forward_loss!r}")
        if inverse_loss not in (*INVERSE_LOSSES, None):
            raise InvalidArgumentError(f"inverse_loss must be one of {INVERSE_LOSSES} or None, got {inverse_loss!r}")
        if target not in TARGETS:
            raise InvalidArgumentError(f"target must be one of {TARGETS}, got {target!r}")
        if not 0.0 < encoder_tau <= 1.0:
            raise InvalidArgumentError(f"encoder_tau must be in (0, 1], got {encoder_tau}")
        self._set_target_update_interval(target_update_interval)
        z_dim = encoder.features_dim
        self.forward_loss, self.inverse_loss = forward_loss, inverse_loss
        self.action_conditioned, self.target, self.encoder_tau = action_conditioned, target, encoder_tau
        self.views = {"obs": View("obs"), "next_obs": View("next_obs")}
        self.steps = tuple(s for s, on in (("forward", forward_loss), ("inverse", inverse_loss)) if on)

        if forward_loss is not None:
            if action_conditioned:
                self.action_encoder = mlp(action_dim, [action_hidden_dim], action_hidden_dim)
            in_dim = z_dim + (action_hidden_dim if action_conditioned else 0)
            self.forward_model = mlp(in_dim, list(forward_hidden_dims), z_dim)
            if forward_loss == "contrastive":
                self.similarity = BilinearSimilarity(z_dim)
            if target == "ema":
                self.target_encoder = self._make_target_encoder()
        if inverse_loss is not None:
            self.inverse_model = mlp(2 * z_dim, list(inverse_hidden_dims), action_dim, nn.Tanh())
        self._record(
            forward_loss=forward_loss, inverse_loss=inverse_loss, action_conditioned=action_conditioned,
            target=target, encoder_tau=encoder_tau if target == "ema" and forward_loss else None,
            target_update_interval=target_update_interval if target == "ema" and forward_loss else None,
            action_hidden_dim=action_hidden_dim if forward_loss and action_conditioned else None,
            forward_hidden_dims=list(forward_hidden_dims) if forward_loss else None,
            inverse_hidden_dims=list(inverse_hidden_dims) if inverse_loss else None,
        )

    def param_groups(self, lr: float) -> dict[str, list[dict[str, Any]]]:
        groups = {}
        if self.forward_loss is not None:
            heads = [self.forward_model]
            if self.action_conditioned:
                heads.append(self.action_encoder)
            if self.forward_loss == "contrastive":
                heads.append(self.similarity)
            params = list(self.encoder.parameters()) + [p for head in heads for p in head.parameters()]
            groups["forward"] = [{"params": params, "lr": lr}]
        if self.inverse_loss is not None:
            params = list(self.encoder.parameters()) + list(self.inverse_model.parameters())
            groups["inverse"] = [{"params": params, "lr": lr}]
        return groups

    def ema_pairs(self) -> list[tuple[nn.Module, nn.Module, float]]:
        if self.forward_loss is not None and self.target == "ema":
            return [(self.encoder, self.target_encoder, self.encoder_tau)]
        return []

    # ----------------------------------------------------------------------------------------------
    def encode_target(self, next_obs: th.Tensor) -> th.Tensor:
        """``z_bar_t+1``: features of ``s_t+1`` that no gradient flows into."""
        with th.no_grad():
            encoder = self.target_encoder if self.target == "ema" else self.encoder
            return encoder(next_obs)

    def predict_next(self, z_t: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """``z_hat_t+1 = F(z_t, a_bar_t)`` (``F(z_t)`` without action conditioning)."""
        inputs = th.cat([z_t, self.action_encoder(actions)], dim=1) if self.action_conditioned else z_t
        return self.forward_model(inputs)

    def compute_logits(self, z_hat: th.Tensor, z_bar: th.Tensor) -> th.Tensor:
        """``(B, B)`` logits ``f(z_hat_i, z_bar_j)``: positives on the diagonal."""
        return self.similarity(z_hat, z_bar)

    def losses(self, step: str, batch: Batch) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        if step == "forward":
            return self._forward_losses(batch)
        if step == "inverse":
            return self._inverse_losses(batch)
        raise InvalidArgumentError(f"{self.name} has no step {step!r}; its steps are {self.steps}")

    def _forward_losses(self, batch: Batch) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        z_t = self.encoder(batch["obs"])
        z_hat = self.predict_next(z_t, batch["actions"])
        z_bar = self.encode_target(batch["next_obs"])
        metrics = feature_stats(z_t)
        if self.forward_loss == "contrastive":
            loss, top1 = info_nce(self.compute_logits(z_hat, z_bar))
            metrics["infonce/top1"] = top1
        else:
            with fp32_context(z_hat.device):
                loss = F.mse_loss(z_hat.float(), z_bar.float())
        metrics["loss/forward"] = loss.detach()
        return loss, metrics

    def _inverse_losses(self, batch: Batch) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        # Two calls rather than one on their concatenation: no copy of both batches.
        z_t, z_next = self.encoder(batch["obs"]), self.encoder(batch["next_obs"])
        predicted = self.inverse_model(th.cat([z_t, z_next], dim=1))
        with fp32_context(predicted.device):
            error = (predicted.float() - batch["actions"].float()).abs()
            loss = error.mean() if self.inverse_loss == "l1" else error.square().mean()
        metrics = {"loss/inverse": loss.detach(), "inverse/mae": error.detach().mean()}
        if self.forward_loss is None:
            metrics.update(feature_stats(z_t))
        return loss, metrics


class VPCPM(DynamicsObjective):
    """VPCPM: contrastive forward model conditioned on the action, plus an L1 inverse model (Algorithm 1)."""

    name = "vpcpm"
    fixed_options = {"forward_loss": "contrastive", "action_conditioned": True}

    def __init__(self, encoder: PixelEncoder, action_dim: int, n_classes: int = 1, *,
                 inverse_loss: str = "l1", **kwargs: Any) -> None:
        super().__init__(encoder, action_dim, n_classes, inverse_loss=inverse_loss, **self.fixed_options, **kwargs)


class CFDM(DynamicsObjective):
    """cFDM ablation (Figure 6): VPCPM's contrastive forward model alone."""

    name = "cfdm"
    fixed_options = {"forward_loss": "contrastive", "inverse_loss": None, "action_conditioned": True}

    def __init__(self, encoder: PixelEncoder, action_dim: int, n_classes: int = 1, **kwargs: Any) -> None:
        super().__init__(encoder, action_dim, n_classes, **self.fixed_options, **kwargs)


class IDM(DynamicsObjective):
    """IDM ablation (Figure 6): VPCPM's inverse model alone (L1 by default)."""

    name = "idm"
    fixed_options = {"forward_loss": None}

    def __init__(self, encoder: PixelEncoder, action_dim: int, n_classes: int = 1, *,
                 inverse_loss: str = "l1", **kwargs: Any) -> None:
        super().__init__(encoder, action_dim, n_classes, inverse_loss=inverse_loss, **self.fixed_options, **kwargs)


class PM(DynamicsObjective):
    """PM baseline (Figure 5): forward and inverse models, both trained with MSE, no contrast.

    Without negatives the forward loss alone admits a constant encoder; watch ``features/std_min``.
    """

    name = "pm"
    fixed_options = {"forward_loss": "mse", "inverse_loss": "mse", "action_conditioned": True}

    def __init__(self, encoder: PixelEncoder, action_dim: int, n_classes: int = 1, **kwargs: Any) -> None:
        super().__init__(encoder, action_dim, n_classes, **self.fixed_options, **kwargs)


class ATC(DynamicsObjective):
    """ATC as the paper ran it (Figure 5): VPCPM's contrastive forward model without the action input
    and without the inverse model ("our implementation with the modification ...")."""

    name = "atc"
    fixed_options = {"forward_loss": "contrastive", "inverse_loss": None, "action_conditioned": False}

    def __init__(self, encoder: PixelEncoder, action_dim: int, n_classes: int = 1, **kwargs: Any) -> None:
        super().__init__(encoder, action_dim, n_classes, **self.fixed_options, **kwargs)
