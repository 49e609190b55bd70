"""RAD and DrQ on Stable-Baselines3: SAC from pixels with data augmentation and a shared conv encoder.

:class:`PixelSAC` subclasses SB3's ``SAC`` and overrides ``train`` only, to do what SAC-from-pixels
needs and stock SAC does not:

- the conv layers are shared by actor and critic and trained by the critic loss only; each network projects
  them with its own Linear and LayerNorm (then tanh for DrQ) (:class:`~sb3_vpcpm.policies.RADSACPolicy`), and a frozen
  encoder freezes the convs only, as RAD/CURL's ``detach_encoder`` does; each sampled observation goes through
  the conv layers once for the critic (with gradient), and the actor reuses their output detached;
- the actor and temperature are updated every ``actor_update_interval`` gradient steps, the target
  critic every ``target_update_interval`` (Q heads with ``tau``, encoder with the policy's
  ``encoder_tau``);
- DrQ's averaging: the target is averaged over ``n_target_augmentations`` (K) augmented next
  observations and the Q loss over ``n_q_augmentations`` (M) augmented observations;
- the temperature has its own learning rate (``ent_coef_lr``, 1e-4 in the paper) and Adam betas;
- the conv encoder runs in channels_last memory layout, under bf16 autocast on CPUs with native bf16
  (``encoder_precision="auto"``); the MLP heads stay in fp32 unless ``head_precision="bf16"`` (hidden
  layers in bf16, output layers, losses and optimizer state in fp32);
- the actor loss evaluates Q without computing gradients for the critic's weights (SB3 computes them and
  throws them away);
- frozen conv layers with ``cache_features=True`` skip the conv net in updates: the replay buffer caches the conv map
  of each stored stack, uncropped, and every sample takes the window of a fresh random crop from it, exactly
  (:class:`~sb3_vpcpm.buffers.FeatureCacheReplayBuffer`).

:class:`RAD` and :class:`DrQ` take the paper's settings (Table 1 of the paper, :mod:`sb3_vpcpm.settings`)
for the env's domain.
"""

from __future__ import annotations

import warnings
from typing import Any, ClassVar

import numpy as np
import torch as th
import torch.nn.functional as F
from stable_baselines3 import SAC
from stable_baselines3.common.base_class import maybe_make_env
from stable_baselines3.common.preprocessing import preprocess_obs
from stable_baselines3.common.type_aliases import GymEnv, Schedule

from sb3_vpcpm import sb3_compat
from sb3_vpcpm.artifacts import check_encoder_compatibility
from sb3_vpcpm.augmentations import random_crop, random_shift
from sb3_vpcpm.buffers import FeatureCacheReplayBuffer, PixelReplayBuffer
from sb3_vpcpm.envs import check_env_spec, pixel_spec_of
from sb3_vpcpm.errors import InvalidArgumentError, TrainingDivergedError
from sb3_vpcpm.policies import ActorProjection, RADSACPolicy
from sb3_vpcpm.precision import autocast_context, cpu_has_native_bf16, resolve_precision, run_encoder
from sb3_vpcpm.settings import AgentSettings, Augmentation, paper_settings, parse_augmentation
from sb3_vpcpm.torch_layers import VPCPMExtractor

DIVERGED_HINT = ("Nothing was updated with it and the last checkpoint is untouched: resume from it with a lower "
                 "--lr (learning_rate), or train with --debug to find the first bad gradient.")


#: How weights become NaN/inf under finite losses (each loss is checked before its step).
AFTER_BAD_GRADIENT = ", after a finite loss gave a NaN/inf gradient"




#: Why an agent loaded from a folder without critics does not learn, and what to do instead.
ACTING_ONLY_MESSAGE = ("This agent was loaded from a folder without critics (exported with --actor-only): it acts but "
                       "cannot learn. Continue training from an agent folder with critics (the run's own, or "
                       "`sb3-vpcpm export RUN --out DIR` without --actor-only).")


class PixelSAC(SAC):
    """SAC from pixels with RAD/DrQ-style updates (see the module docstring).

    Arguments are SAC's (same names and meaning), plus the ones below. Every argument that defaults to None
    takes the paper's value (Table 1, :func:`sb3_vpcpm.settings.paper_settings`) for the env's domain and
    this class's algorithm (:attr:`paper_algo`); ``model.settings`` holds the effective values. The policy's
    ``encoder_tau``, ``net_arch`` and ``log_std_bounds`` come from there too unless ``policy_kwargs`` sets them.

    :param policy: ``"RADSACPolicy"``, or ``"CnnPolicy"``, which names :class:`~sb3_vpcpm.policies.RADSACPolicy`
        here too (not SB3's ``CnnPolicy``): RAD and DrQ need its encoder shared by actor and critic
    :param actor_update_interval: gradient steps between actor (and temperature) updates
    :param n_target_augmentations: K, augmented next observations the target is averaged over
    :param n_q_augmentations: M, augmented observations the Q loss is averaged over
    :param augmentation: ``"crop"`` (RAD), ``"shift"`` (DrQ) or ``"none"``; every view is drawn here, on the
        device, from the raw frames the replay buffer returns (the buffer itself is set to ``augmentation=None``)
    :param crop_size: output size of ``"crop"`` (84 in the paper, from 100x100 renders)
    :param pad: padding of ``"shift"`` (4 in the paper)
    :param ent_coef_lr: learning rate of the temperature
    :param ent_coef_betas: Adam betas of the temperature optimizer
    :param encoder_precision: ``"auto"`` (bf16 autocast for the encoder on CUDA or bf16-capable CPUs),
        ``"bf16"`` or ``"fp32"``; default the ``precision`` of ``features_extractor_kwargs``, else ``"auto"``
    :param head_precision: ``"fp32"``, ``"bf16"`` (the hidden layers of the actor and Q heads under bf16
        autocast; their output layers, the losses and the optimizers stay fp32) or ``"auto"`` (bf16 where the
        hardware runs it natively). With cached features the heads are nearly all that is left of an update.
    :param cache_features: frozen encoders only: cache the conv map of every stored stack, uncropped, in a
        :class:`~sb3_vpcpm.buffers.FeatureCacheReplayBuffer`, so updates skip the conv net; each sample's crop
        (RAD) or shift (DrQ) is drawn afresh, at an even pixel offset (81 of RAD's 289 crops, 25 of DrQ's 81
        shifts), and its conv features are exactly that crop's
    :param debug: also check every gradient for NaN/inf (losses and actions are always checked)
    """

    #: Policy names (SB3 resolves them here): "CnnPolicy" is RADSACPolicy for RAD and DrQ, on purpose (see ``policy``).
    policy_aliases: ClassVar[dict[str, type]] = {"RADSACPolicy": RADSACPolicy, "CnnPolicy": RADSACPolicy}
    policy: RADSACPolicy
    #: Whose paper settings fill the arguments left as None.
    paper_algo: ClassVar[str] = "rad"

    def __init__(
        self,
        policy: str | type[RADSACPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule | None = None,
        buffer_size: int | None = None,
        learning_starts: int | None = None,
        batch_size: int | None = None,
        tau: float | None = None,
        gamma: float | None = None,
        train_freq: int | tuple[int, str] = 1,
        gradient_steps: int = 1,
        replay_buffer_class: type[PixelReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        ent_coef: str | float | None = None,
        target_update_interval: int | None = None,
        target_entropy: str | float = "auto",
        actor_update_interval: int | None = None,
        n_target_augmentations: int | None = None,
        n_q_augmentations: int | None = None,
        augmentation: str | None = None,
        crop_size: int | None = None,
        pad: int | None = None,
        ent_coef_lr: float | None = None,
        ent_coef_betas: tuple[float, float] | None = None,
        encoder_precision: str | None = None,
        head_precision: str = "fp32",
        cache_features: bool = False,
        debug: bool = False,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        **kwargs: Any,
    ) -> None:
        if kwargs.get("use_sde"):
            raise InvalidArgumentError(f"{type(self).__name__} does not support use_sde; drop it.")
        env = maybe_make_env(env, verbose)
        spec = pixel_spec_of(env)
        given = dict(learning_rate=learning_rate, buffer_size=buffer_size, learning_starts=learning_starts,
                     batch_size=batch_size, tau=tau, gamma=gamma, ent_coef=ent_coef,
                     target_update_interval=target_update_interval, actor_update_interval=actor_update_interval,
                     n_target_augmentations=n_target_augmentations, n_q_augmentations=n_q_augmentations,
                     augmentation=augmentation, crop_size=crop_size, pad=pad, ent_coef_lr=ent_coef_lr,
                     ent_coef_betas=ent_coef_betas)
        policy_kwargs = dict(policy_kwargs or {})
        given.update({key: policy_kwargs[key] for key in AgentSettings.names("policy") if key in policy_kwargs})
        if spec is not None:
            given.update(image_size=spec.image_size, frame_stack=spec.frame_stack, action_repeat=spec.action_repeat)
        settings = paper_settings(None if spec is None else spec.domain, self.paper_algo).replace(
            **{key: value for key, value in given.items() if value is not None})
        #: The effective settings: the paper's (Table 1) for the env's domain, with every explicit argument applied.
        self.settings = settings
        policy_kwargs = {**settings.policy_kwargs(), "actor_projection": True, **policy_kwargs}
        if settings.actor_update_interval < 1 or settings.n_target_augmentations < 1 or settings.n_q_augmentations < 1:
            raise InvalidArgumentError(
                "actor_update_interval, n_target_augmentations and n_q_augmentations must be >= 1")
        self.actor_update_interval = settings.actor_update_interval
        self.n_target_augmentations = settings.n_target_augmentations
        self.n_q_augmentations = settings.n_q_augmentations
        self.augmentation = settings.augmentation
        self.crop_size = settings.crop_size
        self.pad = settings.pad
        self.ent_coef_lr = settings.ent_coef_lr
        self.ent_coef_betas = tuple(settings.ent_coef_betas)
        extractor_kwargs = dict(policy_kwargs.get("features_extractor_kwargs") or {})
        if encoder_precision is None:
            encoder_precision = extractor_kwargs.get("precision", "auto")
        elif extractor_kwargs.get("precision", encoder_precision) != encoder_precision:
            raise InvalidArgumentError(
                f"encoder_precision={encoder_precision!r} but features_extractor_kwargs has precision="
                f"{extractor_kwargs['precision']!r}; give one of them.")
        self.encoder_precision = encoder_precision
        self.head_precision = head_precision
        self.cache_features = cache_features
        self.debug = debug
        buffer_kwargs = dict(replay_buffer_kwargs or {})
        if replay_buffer_class is None:
            replay_buffer_class = FeatureCacheReplayBuffer if cache_features else PixelReplayBuffer
        if cache_features:
            if not issubclass(replay_buffer_class, FeatureCacheReplayBuffer):
                raise InvalidArgumentError("cache_features=True needs replay_buffer_class=FeatureCacheReplayBuffer "
                                 f"(or None), got {replay_buffer_class.__name__}.")
        buffer_kwargs.setdefault("augmentation", None)
        buffer_kwargs.setdefault("share_encoded_batches", False)  # this update encodes each batch once by itself
        super().__init__(
            policy,
            env,
            learning_rate=settings.learning_rate,
            buffer_size=settings.buffer_size,
            learning_starts=settings.learning_starts,
            batch_size=settings.batch_size,
            tau=settings.tau,
            gamma=settings.gamma,
            train_freq=train_freq,
            gradient_steps=gradient_steps,
            replay_buffer_class=replay_buffer_class,
            replay_buffer_kwargs=buffer_kwargs,
            ent_coef=settings.ent_coef,
            target_update_interval=settings.target_update_interval,
            target_entropy=target_entropy,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            **kwargs,
        )

    def _setup_model(self) -> None:
        # Here, not in __init__: SB3's load restores the settings and policy kwargs just before this, and the
        # observation space is channels-first by now (VecTransposeImage).
        if self.augmentation == Augmentation.CROP:
            self._check_crop()
        super()._setup_model()
        if not isinstance(self.policy, RADSACPolicy):
            raise TypeError(
                f"{type(self).__name__} needs a RADSACPolicy (one encoder shared by actor and critic), got "
                f"{type(self.policy).__name__}; pass policy='RADSACPolicy'."
            )
        if self.ent_coef_optimizer is not None and self.log_ent_coef is not None:
            self.ent_coef_optimizer = th.optim.Adam([self.log_ent_coef], lr=self.ent_coef_lr, betas=self.ent_coef_betas)
        self._bf16 = resolve_precision(self.encoder_precision, self.device) == "bf16"
        self._heads_bf16 = resolve_precision(self.head_precision, self.device) == "bf16"
        if self._heads_bf16 and self.device.type == "cpu" and not cpu_has_native_bf16():
            warnings.warn("head_precision='bf16' on a CPU without native bf16 (AVX512-BF16 or AMX): it is emulated, "
                          "about 20x slower than fp32 at batch 512; use head_precision='auto' (fp32 here).",
                          UserWarning, stacklevel=2)
        for extractor in (self.policy.critic.features_extractor, self.policy.critic_target.features_extractor):
            if isinstance(extractor, VPCPMExtractor):
                extractor.precision, extractor._bf16 = self.encoder_precision, {}
            elif self.device.type == "cpu" or self._bf16:
                extractor.to(memory_format=th.channels_last)
        self._check_encoder_fit()
        if self.cache_features:
            extractor = self.critic.features_extractor
            if not isinstance(extractor, VPCPMExtractor) or not extractor.freeze:
                raise InvalidArgumentError("cache_features=True needs a VPCPM encoder with frozen convs: pass "
                                 "policy_kwargs=vpcpm_policy_kwargs(..., freeze=True), or cache_features=False.")
            self._attach_cache()

    def _check_crop(self) -> None:
        """Refuse crops that cannot augment; let a random VPCPM encoder see the crops (its image size)."""
        obs_size = self.observation_space.shape[-1]
        if self.crop_size >= obs_size:
            raise InvalidArgumentError(
                f"crop_size={self.crop_size} is not below the {obs_size}-px observations, so RAD's random crops "
                "would not augment: render larger images than the crops (the paper renders 100 px for 84-px crops: "
                "make_dmc_env(..., image_size=100)), lower crop_size, or use augmentation='shift' (DrQ)."
            )
        extractor_kwargs = dict(self.policy_kwargs.get("features_extractor_kwargs") or {})
        if self.policy_kwargs.get("features_extractor_class", VPCPMExtractor) is VPCPMExtractor and \
                extractor_kwargs.get("encoder") is None and "image_size" not in extractor_kwargs:
            self.policy_kwargs = {**self.policy_kwargs,
                                  "features_extractor_kwargs": {**extractor_kwargs, "image_size": self.crop_size}}

    def _check_encoder_fit(self) -> list[str]:
        """Warn when a pretrained encoder was trained on other pixels than this agent sees: another render
        profile, camera, frame stack, render size or domain (:func:`~sb3_vpcpm.artifacts.check_encoder_compatibility`),
        or another augmentation (a DrQ agent on an encoder pretrained with RAD's crops sees objects at another
        scale: pretrain with ``--augmentation shift`` on 84-px data for DrQ)."""
        config = getattr(self.critic.features_extractor, "artifact_config", None)
        if config is None:
            return []
        messages = check_encoder_compatibility(config, self.observation_space, pixel_spec_of(self.env))
        pretrained = config.augmentation  # an EncoderConfig (sb3_vpcpm.artifact_format)
        expected = parse_augmentation(self.augmentation).record_name
        if pretrained is not None and pretrained != expected:
            messages.append(f"The encoder was pretrained with {pretrained} views, this agent trains on {expected} "
                            "views: its features may be off-distribution (for DrQ, pretrain with --augmentation shift "
                            "on 84-px data).")
            warnings.warn(messages[-1], UserWarning, stacklevel=3)
        return messages

    def _attach_cache(self) -> None:
        assert isinstance(self.replay_buffer, FeatureCacheReplayBuffer)
        extractor = self.critic.features_extractor
        self.replay_buffer.attach_encoder(extractor.conv_map, n_filters=extractor.encoder.n_filters,
                                          n_layers=extractor.encoder.n_layers, augmentation=self.augmentation,
                                          crop_size=self.crop_size, pad=self.pad)

    def load_replay_buffer(self, path: Any, truncate_last_traj: bool = True) -> None:
        super().load_replay_buffer(path, truncate_last_traj=truncate_last_traj)
        if self.cache_features:
            self._attach_cache()

    # ------------------------------------------------------------------ encoder passes
    def _conv(self, extractor: th.nn.Module, observations: th.Tensor) -> th.Tensor:
        """Flattened conv features of uint8 observations: one /255, then the precision policy (channels_last, bf16
        autocast, fp32 out: :func:`~sb3_vpcpm.precision.run_encoder`, inside a ``VPCPMExtractor``). Another
        extractor has no conv/projection split: its whole output counts as its conv features."""
        obs = preprocess_obs(observations, self.observation_space, normalize_images=self.policy.normalize_images)
        if isinstance(extractor, VPCPMExtractor):
            return extractor.conv_features(obs)
        return run_encoder(extractor, obs, self._bf16)

    @staticmethod
    def _project(extractor: th.nn.Module, conv_features: th.Tensor) -> th.Tensor:
        """An extractor's projection (Linear, LayerNorm, [tanh]) of its conv features."""
        if isinstance(extractor, VPCPMExtractor):
            return extractor.project(conv_features)
        return conv_features

    def _actor_features(self, conv_features: th.Tensor) -> th.Tensor:
        """The actor's features of the shared convs' (detached) output: its own projection (RAD/CURL's), or the
        critic's, detached, for an actor without one (:class:`~sb3_vpcpm.policies.DetachedFeatures`)."""
        actor_extractor = self.actor.features_extractor
        if isinstance(actor_extractor, ActorProjection):
            return actor_extractor.project(conv_features)
        with th.no_grad():
            return self._project(self.critic.features_extractor, conv_features)

    def _encode(self, extractor: th.nn.Module, observations: th.Tensor) -> th.Tensor:
        """Features of uint8 observations: the conv layers, then the extractor's projection."""
        return self._project(extractor, self._conv(extractor, observations))

    def _augment(self, observations: th.Tensor) -> th.Tensor:
        """A fresh augmentation of raw uint8 frames, one random offset per sample."""
        if self.augmentation == Augmentation.CROP:
            return random_crop(observations, self.crop_size)
        if self.augmentation == Augmentation.SHIFT:
            return random_shift(observations, self.pad)
        return observations  # "none"

    def _head(self, mlp: th.nn.Sequential, inputs: th.Tensor) -> th.Tensor:
        """An MLP head: its hidden layers under bf16 autocast with ``head_precision="bf16"``, the output layer
        in fp32."""
        if not self._heads_bf16:
            return mlp(inputs)
        with autocast_context(self.device, True):
            hidden = mlp[:-1](inputs)
        return mlp[-1](hidden.float())

    def _q_values(self, critic: th.nn.Module, features: th.Tensor, actions: th.Tensor) -> th.Tensor:
        q_input = th.cat([features, actions], dim=1)
        return th.cat([self._head(q_net, q_input) for q_net in critic.q_networks], dim=1)

    def _action_log_prob(self, features: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """The actor's squashed actions and log probabilities from features (see :meth:`_head`)."""
        if not self._heads_bf16:
            return self.actor.action_log_prob_from_features(features)
        with autocast_context(self.device, True):
            latent = self.actor.latent_pi(features)
        return self.actor.action_log_prob_from_latent(latent.float())

    def _actor_q_values(self, features: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """Q of the actor's actions, differentiable in ``actions`` only: the critic's weights are taken as
        constants, so backward skips their gradients (the actor loss never updates them)."""
        params = [param for q_net in self.critic.q_networks for param in q_net.parameters() if param.requires_grad]
        for param in params:
            param.requires_grad_(False)
        try:
            return self._q_values(self.critic, features, actions)
        finally:
            for param in params:
                param.requires_grad_(True)

    # ------------------------------------------------------------------ numerical faults
    def _checked(self, what: str, loss: th.Tensor, module: th.nn.Module | None = None) -> float:
        """``loss`` as a float; a NaN/inf loss (or, with ``debug``, gradient of ``module``) stops training
        before the optimizer step, so no bad update lands and the last checkpoint stays the last good state."""
        value = loss.item()
        if not np.isfinite(value):
            self.check_finite_weights(f" (the {what} is {value}){AFTER_BAD_GRADIENT}")  # the cause, when it is so
            raise TrainingDivergedError(f"The {what} is {value} at update {self._n_updates} "
                                        f"({self.num_timesteps} agent steps). {DIVERGED_HINT}")
        if self.debug and module is not None:
            for name, param in module.named_parameters():
                if param.grad is not None and not th.isfinite(param.grad).all():
                    raise TrainingDivergedError(
                        f"The {what} gives a NaN/inf gradient for {name} at update {self._n_updates} "
                        f"({self.num_timesteps} agent steps). {DIVERGED_HINT}")
        return value

    #: True for an agent loaded from a folder without critics (``load_agent`` of an ``--actor-only`` export): its
    #: critics are not the trained ones, so it acts but does not learn.
    acting_only: bool = False
    #: Gradient steps that a training checkpoint was written before (at the end of a rollout, ahead of SB3's update
    #: after it): a model loaded from one with its replay buffer (``sb3-vpcpm train --resume``) makes them at the
    #: start of its next ``learn``, so that a resumed run makes the updates of an uninterrupted one.
    pending_gradient_steps: int = 0
    #: The ``learning_starts`` that :meth:`_warm_up` set (None when it set none): replaced by the next warm-up.
    _warm_up_starts: int | None = None

    def _setup_learn(self, *args: Any, **kwargs: Any) -> Any:
        if self.acting_only:
            raise InvalidArgumentError(ACTING_ONLY_MESSAGE)
        with sb3_compat.no_log_folder(self):  # SB3's default logger would leave an empty folder in the temp dir
            setup = super()._setup_learn(*args, **kwargs)  # SB3 resets num_timesteps (reset_num_timesteps=True)
        if self.cache_features and isinstance(self.replay_buffer, FeatureCacheReplayBuffer):
            # the observations this learn() stores, checked against the memory available before it starts
            self.replay_buffer.check_memory(int(setup[0]) - self.num_timesteps)
        self._warm_up()
        self._make_pending_gradient_steps()
        return setup

    def set_env(self, env: GymEnv, force_reset: bool = True) -> None:
        """SB3's ``set_env``; an env whose frames or time steps are not those of the agent's settings (same
        spaces, another ``action_repeat``, say) is refused, naming the env to make
        (:func:`~sb3_vpcpm.envs.check_env_spec`)."""
        check_env_spec(env, self.settings.env_kwargs(), "this agent")
        super().set_env(env, force_reset=force_reset)

    def _warm_up(self) -> None:
        """Updates start once the replay buffer holds the settings' ``learning_starts`` transitions, whatever
        ``num_timesteps`` is: an agent loaded without its buffer (or given a new one) collects that many fresh
        ones first, as a new run does, instead of updating on its first transition over and over, and after SB3's
        default ``reset_num_timesteps=True`` as well as without it. A ``learning_starts`` set by hand is kept
        where it waits longer."""
        if self.replay_buffer is None:
            return
        wanted = self.settings.learning_starts
        current = wanted if self.learning_starts == self._warm_up_starts else self.learning_starts
        missing = wanted - self.replay_buffer.size()
        starts = max(current, self.num_timesteps + missing) if missing > 0 else current
        self.learning_starts, self._warm_up_starts = starts, (starts if starts != current else None)

    def _make_pending_gradient_steps(self) -> None:
        """The gradient steps of :attr:`pending_gradient_steps`, at the progress of the rollout they followed."""
        steps, self.pending_gradient_steps = self.pending_gradient_steps, 0
        if steps > 0:
            self._update_current_progress_remaining(self.num_timesteps, self._total_timesteps)
            self.train(batch_size=self.batch_size, gradient_steps=steps)

    def check_finite_weights(self, consequence: str = "") -> None:
        """Raise :class:`TrainingDivergedError`, naming them, if any of the policy's weights are NaN/inf.

        :param consequence: what it means here, continuing the message (e.g. ", so they were not saved")
        """
        error = self._non_finite_weights(consequence)
        if error is not None:
            raise error

    def _non_finite_weights(self, consequence: str = "") -> TrainingDivergedError | None:
        bad = [name for name, tensor in self.policy.state_dict().items()
               if tensor.is_floating_point() and not th.isfinite(tensor).all()]
        if not bad:
            return None
        return TrainingDivergedError(
            f"The weights {', '.join(bad[:3])}{' ...' if len(bad) > 3 else ''} are NaN/inf at update "
            f"{self._n_updates} ({self.num_timesteps} agent steps){consequence}: the last checkpoint (if one was "
            "written) holds the last good ones; resume from it with a lower learning rate (--lr), or train with "
            "debug=True (--debug) to stop at the first NaN/inf gradient.")

    def _sample_action(self, learning_starts: int, action_noise: Any = None, n_envs: int = 1) -> Any:
        try:
            actions, buffer_actions = super()._sample_action(learning_starts, action_noise, n_envs)
        except ValueError as exc:  # NaN weights make torch's Normal refuse its parameters: name the cause instead
            error = self._non_finite_weights(AFTER_BAD_GRADIENT)
            if error is None:
                raise
            raise error from exc
        if not np.isfinite(buffer_actions).all():
            self.check_finite_weights(AFTER_BAD_GRADIENT)
            raise TrainingDivergedError(f"The policy gave a NaN/inf action at {self.num_timesteps} agent steps. "
                                        f"{DIVERGED_HINT}")
        return actions, buffer_actions

    # ------------------------------------------------------------------ the update
    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        self.policy.set_training_mode(True)
        self._update_learning_rate([self.actor.optimizer, self.critic.optimizer])
        metrics: dict[str, list[float]] = {k: [] for k in ("critic_loss", "actor_loss", "ent_coef", "ent_coef_loss")}
        for _ in range(gradient_steps):
            if self.cache_features:
                data = self.replay_buffer.sample_conv_features(  # type: ignore[union-attr]
                    batch_size, self.n_q_augmentations, self.n_target_augmentations, env=self._vec_normalize_env,
                    dtype=th.bfloat16 if self.critic.features_extractor.uses_bf16(self.device) else th.float32)
            else:
                data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)
            self._train_step(data, metrics)
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        for key, values in metrics.items():
            if values:
                self.logger.record(f"train/{key}", float(np.mean(values)))

    def _next_conv_features(self, data: Any, view: int) -> tuple[th.Tensor, th.Tensor]:
        """Conv features of one augmented view of the next observations: the online convs' (the actor reads them)
        and the target's."""
        if self.cache_features:  # frozen: online and target convs are the same weights
            return data.next_conv_features[view], data.next_conv_features[view]
        next_obs = self._augment(data.next_observations)
        online = self._conv(self.critic.features_extractor, next_obs)
        if getattr(self.critic.features_extractor, "freeze", False):
            return online, online  # frozen target convs hold the same weights: one pass is enough
        return online, self._conv(self.critic_target.features_extractor, next_obs)

    def _conv_features(self, data: Any, view: int) -> th.Tensor:
        """Critic conv features (with gradient unless frozen) of one augmented view of the observations."""
        if self.cache_features:
            return data.conv_features[view]
        return self._conv(self.critic.features_extractor, self._augment(data.observations))

    def target_q_values(self, data: Any, ent_coef: th.Tensor) -> th.Tensor:
        """Soft TD target, averaged over ``n_target_augmentations`` views of the next observations (DrQ's K)."""
        discounts = data.discounts if data.discounts is not None else self.gamma
        targets = []
        with th.no_grad():
            for view in range(self.n_target_augmentations):
                online_next, target_next = self._next_conv_features(data, view)
                next_actions, next_log_prob = self._action_log_prob(self._actor_features(online_next))
                target_features = self._project(self.critic_target.features_extractor, target_next)
                next_q = self._q_values(self.critic_target, target_features, next_actions).min(dim=1, keepdim=True)[0]
                next_q = next_q - ent_coef * next_log_prob.reshape(-1, 1)
                targets.append(data.rewards + (1 - data.dones) * discounts * next_q)
        return th.stack(targets).mean(dim=0)

    def critic_loss(self, data: Any, target_q: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """Q loss averaged over ``n_q_augmentations`` views of the observations (DrQ's M).

        :return: the loss and the conv features of the first view (the actor update reuses them, detached)
        """
        loss, first_conv = th.zeros((), device=self.device), None
        for view in range(self.n_q_augmentations):
            conv_features = self._conv_features(data, view)
            first_conv = conv_features if first_conv is None else first_conv
            features = self._project(self.critic.features_extractor, conv_features)
            current_q = self._q_values(self.critic, features, data.actions)
            loss = loss + 0.5 * sum(F.mse_loss(current_q[:, i : i + 1], target_q) for i in range(current_q.shape[1]))
        return loss / self.n_q_augmentations, first_conv

    def _train_step(self, data: Any, metrics: dict[str, list[float]]) -> None:
        self._n_updates += 1
        ent_coef = th.exp(self.log_ent_coef.detach()) if self.log_ent_coef is not None else self.ent_coef_tensor
        critic_loss, conv_features = self.critic_loss(data, self.target_q_values(data, ent_coef))
        self.critic.optimizer.zero_grad()
        critic_loss.backward()
        metrics["critic_loss"].append(self._checked("critic loss", critic_loss, self.critic))
        self.critic.optimizer.step()

        if self._n_updates % self.actor_update_interval == 0:
            # The critic pass's conv features of this batch, detached: the actor loss never trains the convs. The
            # actor projects them with its own weights; Q sees the critic's projection after its step (RAD/CURL's
            # critic(obs, pi, detach_encoder=True)).
            conv_features = conv_features.detach()
            actions_pi, log_prob = self._action_log_prob(self._actor_features(conv_features))
            log_prob = log_prob.reshape(-1, 1)
            with th.no_grad():
                critic_features = self._project(self.critic.features_extractor, conv_features)
            min_q = self._actor_q_values(critic_features, actions_pi).min(dim=1, keepdim=True)[0]
            actor_loss = (ent_coef * log_prob - min_q).mean()
            self.actor.optimizer.zero_grad()
            actor_loss.backward()
            metrics["actor_loss"].append(self._checked("actor loss", actor_loss, self.actor))
            self.actor.optimizer.step()
            if self.ent_coef_optimizer is not None and self.log_ent_coef is not None:
                # RAD's and DrQ's temperature loss, alpha * (-log_pi - H): its gradient in log_alpha is alpha times
                # SB3's -(log_alpha * (log_pi + H)), a factor that changes over training.
                ent_coef_loss = (self.log_ent_coef.exp() * (-log_prob - self.target_entropy).detach()).mean()
                self.ent_coef_optimizer.zero_grad()
                ent_coef_loss.backward()
                metrics["ent_coef_loss"].append(self._checked("temperature loss", ent_coef_loss))
                self.ent_coef_optimizer.step()
        metrics["ent_coef"].append(float(ent_coef))

        if self._n_updates % self.target_update_interval == 0:
            self.policy.soft_update_targets(self.tau)


class RAD(PixelSAC):
    """RAD (Laskin et al. 2020): SAC + random crop (100 -> 84), K = M = 1, with the paper's settings (Table 1)
    for the env's domain."""

    paper_algo = "rad"


class DrQ(PixelSAC):
    """DrQ (Kostrikov et al. 2020): SAC + random shift (pad 4), target over K = 2 and Q loss over M = 2
    augmentations, with the paper's settings (Table 1) for the env's domain."""

    paper_algo = "drq"
