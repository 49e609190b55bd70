"""RAD/CURL-style SAC policy: conv layers shared by actor and critic, trained by the critic loss only; each network
projects their output with its own Linear and LayerNorm (and tanh where the encoder ends with one).

Importing this module registers the policy by name: ``SAC("RADSACPolicy", env, ...)``.
"""

from __future__ import annotations

import copy
from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.policies import ContinuousCritic
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from stable_baselines3.common.utils import polyak_update
from stable_baselines3.sac.policies import LOG_STD_MAX, LOG_STD_MIN, Actor, SACPolicy
from torch import nn

from sb3_vpcpm import sb3_compat
from sb3_vpcpm.encoder import weight_init
from sb3_vpcpm.errors import InvalidArgumentError
from sb3_vpcpm.settings import ENCODER_TAU, LOG_STD_BOUNDS, NET_ARCH, check_output_activation
from sb3_vpcpm.torch_layers import VPCPMExtractor, default_optimizer_kwargs


class DetachedFeatures(nn.Module):
    """A parameter-free view of a features extractor that runs it under ``th.no_grad()``.

    The extractor is kept outside ``nn.Module``'s registry, so the module holding the view (the actor)
    neither optimises nor saves the shared encoder: its parameters and ``state_dict`` stay the critic's.

    :param extractor: the shared features extractor (owned by the critic)
    """

    def __init__(self, extractor: BaseFeaturesExtractor) -> None:
        super().__init__()
        self.__dict__["extractor"] = extractor

    @property
    def features_dim(self) -> int:
        return self.extractor.features_dim

    def forward(self, observations: th.Tensor) -> th.Tensor:
        with th.no_grad():
            return self.extractor(observations)


class ActorProjection(nn.Module):
    """The actor's features in RAD/CURL: the critic's conv layers, detached (the actor loss never reaches them), then
    a projection of the actor's own (Linear, LayerNorm and the critic's output activation), trained by the actor loss.

    RAD/CURL and the authors' code give the actor an encoder whose conv weights are tied to the critic's
    (``copy_conv_weights_from``) and call it with ``detach=True``, which detaches after the convs. Here the conv
    layers stay the critic's alone (kept outside ``nn.Module``'s registry, as in :class:`DetachedFeatures`); the
    projection starts as a copy of the critic's (the pretrained encoder's).

    :param extractor: the critic's :class:`~sb3_vpcpm.torch_layers.VPCPMExtractor`
    """

    def __init__(self, extractor: VPCPMExtractor) -> None:
        super().__init__()
        self.__dict__["extractor"] = extractor
        self.head = copy.deepcopy(extractor.encoder.head)
        for param in self.head.parameters():
            param.requires_grad_(True)

    @property
    def features_dim(self) -> int:
        return self.extractor.features_dim

    def project(self, conv_features: th.Tensor) -> th.Tensor:
        """The actor's features of (detached) flattened conv features."""
        return self.extractor.project(conv_features, self.head)

    def forward(self, observations: th.Tensor) -> th.Tensor:
        with th.no_grad():
            conv_features = self.extractor.conv_features(observations)
        return self.project(conv_features)


class RADCritic(ContinuousCritic):
    """Critic whose encoder is detached when Q is evaluated for the actor's loss.

    SAC differentiates Q with respect to actions only in the actor loss; the critic loss and the target
    use replay actions or run under ``no_grad``. So by default (``detach_features=None``) the encoder is
    detached exactly when ``actions.requires_grad``, as in RAD/CURL
    (``critic(obs, pi, detach_encoder=True)``),
    and it works with SB3's stock ``SAC.train``.
    """

    def forward(
        self, obs: th.Tensor, actions: th.Tensor, detach_features: bool | None = None
    ) -> tuple[th.Tensor, ...]:
        if detach_features is None:
            detach_features = actions.requires_grad
        with th.set_grad_enabled(th.is_grad_enabled() and not detach_features):
            features = self.extract_features(obs, self.features_extractor)
        qvalue_input = th.cat([features, actions], dim=1)
        return tuple(q_net(qvalue_input) for q_net in self.q_networks)


class RADActor(Actor):
    """SAC actor that also works from precomputed features, with optional RAD/CURL log-std bounds.

    :param log_std_bounds: ``(min, max)``: squash the log std with tanh into this range, as SAC-AE, CURL
        and RAD do (the paper: ``(-10, 2)``); None keeps SB3's clamp to ``[-20, 2]``
    :param kwargs: the arguments of :class:`~stable_baselines3.sac.policies.Actor`
    """

    def __init__(self, *args: Any, log_std_bounds: tuple[float, float] | None = None, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        if log_std_bounds is not None:
            low, high = (float(bound) for bound in log_std_bounds)
            if not low < high:
                raise InvalidArgumentError(f"log_std_bounds must be (min, max) with min < max, got {log_std_bounds}")
            log_std_bounds = (low, high)
        self.log_std_bounds = log_std_bounds

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(log_std_bounds=self.log_std_bounds)
        return data

    def dist_params_from_features(
        self, features: th.Tensor
    ) -> tuple[th.Tensor, th.Tensor, dict[str, th.Tensor]]:
        """Mean, log std and extra kwargs of the action distribution, from extracted features."""
        return self.dist_params_from_latent(self.latent_pi(features))

    def dist_params_from_latent(
        self, latent_pi: th.Tensor
    ) -> tuple[th.Tensor, th.Tensor, dict[str, th.Tensor]]:
        """Mean, log std and extra kwargs of the action distribution, from the output of ``latent_pi``."""
        mean_actions = self.mu(latent_pi)
        if self.use_sde:
            return mean_actions, self.log_std, dict(latent_sde=latent_pi)
        log_std = self.log_std(latent_pi)  # type: ignore[operator]
        if self.log_std_bounds is None:
            return mean_actions, th.clamp(log_std, LOG_STD_MIN, LOG_STD_MAX), {}
        low, high = self.log_std_bounds
        return mean_actions, low + 0.5 * (high - low) * (th.tanh(log_std) + 1.0), {}

    def get_action_dist_params(self, obs: PyTorchObs) -> tuple[th.Tensor, th.Tensor, dict[str, th.Tensor]]:
        return self.dist_params_from_features(self.extract_features(obs, self.features_extractor))

    def action_log_prob_from_features(self, features: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """Squashed actions and their log probabilities from features (e.g. the critic's, detached)."""
        mean_actions, log_std, kwargs = self.dist_params_from_features(features)
        return self.action_dist.log_prob_from_params(mean_actions, log_std, **kwargs)

    def action_log_prob_from_latent(self, latent_pi: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """Squashed actions and their log probabilities from the output of ``latent_pi``."""
        mean_actions, log_std, kwargs = self.dist_params_from_latent(latent_pi)
        return self.action_dist.log_prob_from_params(mean_actions, log_std, **kwargs)


class RADSACPolicy(SACPolicy):
    """SAC policy with RAD's encoder sharing (Laskin et al. 2020; CURL's and the VPCPM authors' code).

    The conv layers, owned by the critic's encoder, are shared with the actor. The critic loss trains them (they
    are in the critic optimizer) unless they are frozen; the actor reads them detached and projects their output
    with its own Linear and LayerNorm (then tanh for DrQ: :class:`ActorProjection`), which the actor loss trains.
    The critic's projection trains under the critic loss, frozen convs or not (RAD/CURL's ``detach_encoder``); the
    actor loss's Q evaluation detaches the critic's encoder (:class:`RADCritic`). ``critic_target`` has its own copy.
    This is the reverse of SB3's ``share_features_extractor=True``, where the actor loss trains the shared extractor.

    With ``actor_projection=False`` (agents of sb3_vpcpm < 0.3), or an encoder frozen whole (``freeze="all"``), or
    an extractor other than :class:`~sb3_vpcpm.torch_layers.VPCPMExtractor`, the actor reads the critic's whole
    encoder output instead, detached (:class:`DetachedFeatures`).

    Targets: :meth:`soft_update_targets` applies ``tau`` to the Q heads and ``encoder_tau`` to the
    encoder's trained weights (RAD: 0.01 and 0.05; the projection alone when the convs are frozen). SB3's stock
    ``SAC.train`` does not call it: its own polyak update applies ``tau`` to every critic parameter, encoder
    included; algorithms of this package call :meth:`soft_update_targets` instead.

    :param encoder_tau: soft update coefficient of the target encoder (default RAD's, 0.05)
    :param actor_projection: give the actor its own projection of the shared convs (RAD/CURL's; default)
    :param log_std_bounds: see :class:`RADActor`; default the paper's ``(-10, 2)``, None for SB3's clamp
    :param net_arch: hidden layers of actor and critic; default ``[1024, 1024]`` (the paper's)
    :param output_activation: how a :class:`~sb3_vpcpm.torch_layers.VPCPMExtractor`'s projection ends (and the
        actor's, its copy): ``"tanh"`` or ``"none"`` (its LayerNorm, RAD/CURL's); default the extractor's (the
        artifact's, else tanh). Algorithms of this package pass their settings' (RAD ``"none"``, DrQ ``"tanh"``)
    :param features_extractor_class: default :class:`~sb3_vpcpm.torch_layers.VPCPMExtractor`
    :param share_features_extractor: must stay False (the sharing here is RAD's, not SB3's)
    :param optimizer_class: as in SB3 (default Adam)
    :param optimizer_kwargs: as in SB3; for Adam/AdamW without ``fused`` or ``foreach`` given, ``fused=True``
        (one kernel per step instead of a dozen per tensor: 2-5x faster steps on CPU, the same update)
    :param kwargs: the other arguments of :class:`~stable_baselines3.sac.policies.SACPolicy`
    """

    actor: RADActor
    critic: RADCritic
    critic_target: RADCritic

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        features_extractor_class: type[BaseFeaturesExtractor] = VPCPMExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        share_features_extractor: bool = False,
        encoder_tau: float = ENCODER_TAU["rad"],
        log_std_bounds: tuple[float, float] | None = LOG_STD_BOUNDS,
        actor_projection: bool = True,
        output_activation: str | None = None,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        **kwargs: Any,
    ) -> None:
        if share_features_extractor:
            raise InvalidArgumentError(
                "RADSACPolicy always shares one encoder between actor and critic, trained by the critic "
                "loss; share_features_extractor=True (SB3's actor-trained sharing) does not apply. Drop it, "
                "or use 'CnnPolicy' for SB3's behaviour."
            )
        if not 0.0 <= encoder_tau <= 1.0:
            raise InvalidArgumentError(f"encoder_tau must be in [0, 1], got {encoder_tau}")
        # make_actor and _build run inside SACPolicy.__init__ and need them.
        self.log_std_bounds = None if log_std_bounds is None else tuple(log_std_bounds)
        self.actor_projection = bool(actor_projection)
        self.output_activation = None if output_activation is None else check_output_activation(output_activation)
        if self.output_activation is not None and isinstance(features_extractor_class, type) and \
                issubclass(features_extractor_class, VPCPMExtractor):
            extractor_kwargs = dict(features_extractor_kwargs or {})
            if extractor_kwargs.get("output_activation", self.output_activation) != self.output_activation:
                raise InvalidArgumentError(
                    f"output_activation={self.output_activation!r} but features_extractor_kwargs has "
                    f"output_activation={extractor_kwargs['output_activation']!r}; give it once, as a policy kwarg.")
            features_extractor_kwargs = {**extractor_kwargs, "output_activation": self.output_activation}
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            net_arch=list(NET_ARCH) if net_arch is None else net_arch,
            features_extractor_class=features_extractor_class,
            features_extractor_kwargs=features_extractor_kwargs,
            share_features_extractor=False,
            optimizer_class=optimizer_class,
            optimizer_kwargs=default_optimizer_kwargs(optimizer_class, optimizer_kwargs),
            **kwargs,
        )
        self.encoder_tau = encoder_tau

    def _build(self, lr_schedule: Schedule) -> None:
        self.critic = self.make_critic()
        self.actor = self.make_actor(features_extractor=self._actor_features(self.critic.features_extractor))
        # RAD's and DrQ's init (``weight_init``): orthogonal weights, zero biases in every Linear of the heads.
        # The encoder keeps its own (PixelEncoder's, the same for Linear layers, or the artifact's weights).
        for head in (*self.critic.q_networks, self.actor.latent_pi, self.actor.mu, self.actor.log_std):
            if isinstance(head, nn.Module):  # with gSDE, log_std is a parameter
                head.apply(weight_init)
        self.actor.optimizer = self.optimizer_class(
            self.actor.parameters(),
            lr=lr_schedule(1),  # type: ignore[call-arg]
            **self.optimizer_kwargs,
        )
        self.critic_target = self.make_critic()
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic.optimizer = self.optimizer_class(
            self.critic.parameters(),
            lr=lr_schedule(1),  # type: ignore[call-arg]
            **self.optimizer_kwargs,
        )
        self.critic_target.set_training_mode(False)

    def _actor_features(self, extractor: BaseFeaturesExtractor) -> nn.Module:
        if self.actor_projection and isinstance(extractor, VPCPMExtractor) and extractor.freeze != "all":
            return ActorProjection(extractor)
        return DetachedFeatures(extractor)

    @property
    def has_actor_projection(self) -> bool:
        """Whether the actor projects the shared convs with its own weights (:class:`ActorProjection`)."""
        return isinstance(self.actor.features_extractor, ActorProjection)

    def make_actor(self, features_extractor: BaseFeaturesExtractor | None = None) -> RADActor:
        actor_kwargs = self._update_features_extractor(self.actor_kwargs, features_extractor)
        return RADActor(**actor_kwargs, log_std_bounds=self.log_std_bounds).to(self.device)

    def make_critic(self, features_extractor: BaseFeaturesExtractor | None = None) -> RADCritic:
        critic_kwargs = self._update_features_extractor(self.critic_kwargs, features_extractor)
        return RADCritic(**critic_kwargs).to(self.device)

    @property
    def encoder(self) -> BaseFeaturesExtractor:
        """The shared features extractor (owned by the critic)."""
        return self.critic.features_extractor

    def _split_parameters(self, critic: ContinuousCritic) -> tuple[list[th.Tensor], list[th.Tensor]]:
        heads, encoder = [], []
        for name, param in critic.named_parameters():
            (encoder if name.startswith("features_extractor.") else heads).append(param)
        return heads, encoder

    def soft_update_targets(self, tau: float) -> None:
        """Polyak-average the target critic: Q heads with ``tau``, the encoder with ``encoder_tau``.

        Frozen weights are buffers, not parameters (see :class:`~sb3_vpcpm.torch_layers.VPCPMExtractor`), so the
        target's frozen convs stay bit-identical; a frozen encoder's projection still trains and is averaged.

        :param tau: soft update coefficient of the Q heads (RAD: 0.01)
        """
        heads, encoder = self._split_parameters(self.critic)
        target_heads, target_encoder = self._split_parameters(self.critic_target)
        polyak_update(heads, target_heads, tau)
        polyak_update(encoder, target_encoder, self.encoder_tau)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(encoder_tau=self.encoder_tau, log_std_bounds=self.log_std_bounds,
                    actor_projection=self.actor_projection, output_activation=self.output_activation)
        return data


sb3_compat.register_policy(SAC, "RADSACPolicy", RADSACPolicy)  # SAC("RADSACPolicy", env, ...)
