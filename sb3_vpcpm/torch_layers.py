"""Pixel encoder of VPCPM (the conv encoder of SAC-AE, CURL and RAD) and its SB3 features extractor.

Pixel convention: :class:`PixelEncoder` takes float ``(B, C, H, W)`` tensors **already scaled to
[0, 1]**. SB3's ``preprocess_obs`` divides ``uint8`` image observations by 255 before a features
extractor sees them, and pretraining code must do the same division exactly once (``obs.float() / 255``)
before calling the encoder. Nothing in this module divides again.
"""

from __future__ import annotations

import os
from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from sb3_vpcpm.augmentations import center_crop


def _weight_init(module: nn.Module) -> None:
    """SAC-AE / CURL init: orthogonal linear layers, delta-orthogonal convolutions, zero biases."""
    if isinstance(module, nn.Linear):
        nn.init.orthogonal_(module.weight.data)
        if module.bias is not None:
            module.bias.data.fill_(0.0)
    elif isinstance(module, nn.Conv2d):
        # Only the kernel centre is non-zero, so each conv starts as an orthogonal 1x1 map (delta-orthogonal).
        module.weight.data.fill_(0.0)
        if module.bias is not None:
            module.bias.data.fill_(0.0)
        mid = module.weight.size(2) // 2
        nn.init.orthogonal_(module.weight.data[:, :, mid, mid], nn.init.calculate_gain("relu"))


def _as_shape(observation_space_or_shape: spaces.Box | tuple[int, ...] | list[int]) -> tuple[int, int, int]:
    shape = (
        observation_space_or_shape.shape
        if isinstance(observation_space_or_shape, spaces.Space)
        else observation_space_or_shape
    )
    if shape is None or len(shape) != 3:
        raise ValueError(
            f"PixelEncoder expects channel-first (C, H, W) images, got shape {shape}; "
            "wrap the env with VecTransposeImage or pass a (C, H, W) shape."
        )
    channels, height, width = (int(s) for s in shape)
    if height != width:
        raise ValueError(
            f"PixelEncoder expects square images, got {height}x{width}; crop or resize them first."
        )
    return channels, height, width


class PixelEncoder(nn.Module):
    """The paper's pixel encoder: ``n_layers`` 3x3 convolutions with ``n_filters`` filters (stride 2 for the
    first, 1 after, ReLU after each), flatten, Linear to ``features_dim``, LayerNorm, tanh.

    Inputs are float ``(B, C, H, W)`` in [0, 1] (see the module docstring). ``forward(x)`` equals
    ``forward_head(forward_conv(x))``; the split lets callers cache conv features of a frozen encoder.

    :param observation_space_or_shape: image observation space or its ``(C, H, W)`` shape
    :param features_dim: size of the output features (50 in the paper)
    :param n_filters: filters per conv layer
    :param n_layers: number of conv layers
    :param observation_shape: keyword alias of ``observation_space_or_shape`` so that
        ``PixelEncoder(**encoder.architecture())`` rebuilds an encoder
    """

    def __init__(
        self,
        observation_space_or_shape: spaces.Box | tuple[int, ...] | list[int] | None = None,
        features_dim: int = 50,
        n_filters: int = 32,
        n_layers: int = 4,
        *,
        observation_shape: tuple[int, ...] | list[int] | None = None,
    ) -> None:
        super().__init__()
        if (observation_space_or_shape is None) == (observation_shape is None):
            raise ValueError("Pass exactly one of observation_space_or_shape and observation_shape.")
        if n_layers < 1:
            raise ValueError(f"n_layers must be >= 1, got {n_layers}")
        self.observation_shape = _as_shape(
            observation_shape if observation_space_or_shape is None else observation_space_or_shape
        )
        self.features_dim = int(features_dim)
        self.n_filters = int(n_filters)
        self.n_layers = int(n_layers)
        self.image_size = self.observation_shape[1]

        layers: list[nn.Module] = [nn.Conv2d(self.observation_shape[0], n_filters, 3, stride=2), nn.ReLU()]
        for _ in range(n_layers - 1):
            layers += [nn.Conv2d(n_filters, n_filters, 3, stride=1), nn.ReLU()]
        self.convs = nn.Sequential(*layers)

        try:
            with th.no_grad():
                conv_map = self.convs(th.zeros(1, *self.observation_shape))
        except RuntimeError as exc:  # a kernel larger than the remaining feature map
            raise ValueError(
                f"Images of {self.image_size}x{self.image_size} are too small for {n_layers} conv layers; "
                "use larger images or fewer layers."
            ) from exc
        self.conv_output_shape: tuple[int, int, int] = tuple(conv_map.shape[1:])  # type: ignore[assignment]
        self.n_flatten = int(conv_map[0].numel())

        self.head = nn.Sequential(
            nn.Linear(self.n_flatten, features_dim), nn.LayerNorm(features_dim), nn.Tanh()
        )
        self.apply(_weight_init)

    def forward_conv(self, observations: th.Tensor) -> th.Tensor:
        """Flattened conv features ``(B, n_flatten)`` of images in [0, 1]."""
        return self.convs(observations).flatten(start_dim=1)

    def forward_head(self, conv_features: th.Tensor) -> th.Tensor:
        """Features in [-1, 1] from flattened conv features (the output of :meth:`forward_conv`)."""
        return self.head(conv_features)

    def forward(self, observations: th.Tensor) -> th.Tensor:
        return self.forward_head(self.forward_conv(observations))

    def architecture(self) -> dict[str, Any]:
        """JSON-serialisable kwargs that rebuild this encoder: ``PixelEncoder(**enc.architecture())``."""
        return {
            "observation_shape": list(self.observation_shape),
            "features_dim": self.features_dim,
            "n_filters": self.n_filters,
            "n_layers": self.n_layers,
        }


def _parameters_to_buffers(module: nn.Module) -> None:
    """Re-register every parameter of ``module`` as a buffer of the same name (a frozen constant)."""
    for submodule in module.modules():
        for name, param in list(submodule.named_parameters(recurse=False)):
            del submodule._parameters[name]
            submodule.register_buffer(name, param.detach().requires_grad_(False), persistent=True)


class VPCPMExtractor(BaseFeaturesExtractor):
    """SB3 features extractor around a (pretrained) :class:`PixelEncoder`.

    Observations larger than the encoder's ``image_size`` are center-cropped (RAD acting and evaluation:
    render 100x100, the encoder sees 84x84); training batches arrive already cropped from the replay
    buffer and pass through unchanged.

    Weights of an artifact are loaded lazily, so that a saved agent loads with ``SAC.load`` after the
    artifact has been deleted and loading never re-reads it:

    - ``__init__`` reads no weights (only the config, and only when ``encoder_config`` is not given:
      :func:`vpcpm_policy_kwargs` embeds it). A persistent bool buffer ``weights_loaded`` (part of the
      ``state_dict``, so of the SB3 zip) starts False.
    - At the first forward, if an artifact was given and weights were never loaded (neither from the
      artifact nor from a state dict), they are read with :func:`~sb3_vpcpm.artifacts.load_encoder` and
      the flag becomes True. SB3's ``SACPolicy`` copies critic -> critic_target with ``load_state_dict``
      at construction: the copied False makes the target load the artifact too. ``SAC.load`` restores
      True, so the file is never touched.
    - A model saved before its first forward still needs the artifact; call :meth:`ensure_weights_loaded`
      before saving to avoid that.

    :param observation_space: image observation space ``(C, H, W)``, uint8 (SB3 scales it to [0, 1])
    :param features_dim: output size; must match the artifact's
    :param encoder: path or spec of an encoder artifact, or None for a randomly initialised encoder
    :param freeze: keep the encoder weights fixed: no gradients, ``th.no_grad()`` forward, always eval
        mode. Frozen weights become buffers (``requires_grad=False``; still in the ``state_dict`` under the
        same names), so no optimizer and no polyak update sees them: SB3's target update
        ``(1 - tau) * x + tau * x`` would otherwise move a frozen target encoder by rounding.
    :param encoder_config: the artifact's config dict (read from ``config.json`` when None)
    :param image_size: size the encoder sees (default: the artifact's, or the observation size)
    :param n_filters: conv filters of a randomly initialised encoder (the artifact's otherwise)
    :param n_layers: conv layers of a randomly initialised encoder (the artifact's otherwise)
    """

    def __init__(
        self,
        observation_space: spaces.Box,
        features_dim: int = 50,
        encoder: str | os.PathLike[str] | None = None,
        freeze: bool = False,
        encoder_config: dict[str, Any] | None = None,
        image_size: int | None = None,
        n_filters: int = 32,
        n_layers: int = 4,
    ) -> None:
        # artifacts imports PixelEncoder from this module
        from sb3_vpcpm import artifacts

        super().__init__(observation_space, features_dim)
        obs_shape = tuple(observation_space.shape or ())
        if len(obs_shape) != 3:
            raise ValueError(
                f"VPCPMExtractor needs (C, H, W) image observations, got shape {obs_shape}; "
                "use a pixel env such as sb3_vpcpm.make_dmc_env."
            )
        self.encoder_path = None if encoder is None else os.fspath(encoder)
        self.freeze = freeze
        if self.encoder_path is not None:
            if encoder_config is None:
                encoder_config = artifacts.read_encoder_config(self.encoder_path)
            artifacts.validate_encoder_config(encoder_config, source=f"config of {self.encoder_path}")
            architecture = dict(encoder_config["architecture"])
            artifact_dim = architecture["features_dim"]
            if artifact_dim != features_dim:
                raise ValueError(
                    f"features_dim={features_dim} but the encoder {self.encoder_path} outputs "
                    f"{artifact_dim} features; pass features_dim={artifact_dim}."
                )
            if image_size is not None and image_size != encoder_config["image_size"]:
                raise ValueError(
                    f"image_size={image_size} but the encoder {self.encoder_path} takes "
                    f"{encoder_config['image_size']}x{encoder_config['image_size']} images."
                )
            artifacts.check_encoder_compatibility(encoder_config, observation_space)
        else:
            size = obs_shape[-1] if image_size is None else image_size
            architecture = dict(
                observation_shape=[obs_shape[0], size, size],
                features_dim=features_dim,
                n_filters=n_filters,
                n_layers=n_layers,
            )
            artifacts.check_encoder_compatibility({"architecture": architecture}, observation_space)
        self.encoder_config = encoder_config
        self.encoder = PixelEncoder(**architecture)
        self.image_size = self.encoder.image_size
        self.register_buffer("weights_loaded", th.tensor(False), persistent=True)
        # A Python mirror of the buffer, so forward never syncs with the device to read it.
        self._weights_loaded = False
        if freeze:
            _parameters_to_buffers(self.encoder)
            self.encoder.eval()

    def _load_from_state_dict(
        self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
    ) -> None:
        super()._load_from_state_dict(
            state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
        )
        flag = state_dict.get(prefix + "weights_loaded")
        if flag is not None:
            self._weights_loaded = bool(flag)

    def ensure_weights_loaded(self) -> None:
        """Load the artifact's weights now if they were never loaded (see the class docstring)."""
        if self._weights_loaded or self.encoder_path is None:
            return
        from sb3_vpcpm.artifacts import load_encoder

        try:
            pretrained, config = load_encoder(self.encoder_path)
        except FileNotFoundError as exc:
            raise FileNotFoundError(
                f"The encoder artifact {self.encoder_path} is needed now: this policy was built with "
                f"encoder={self.encoder_path!r} and its weights are read at the first forward pass, which "
                "has not happened yet (a model saved before it does not contain them). Restore the artifact "
                f"there, or rebuild the policy kwargs with its new path. ({exc})"
            ) from exc
        expected = (self.encoder_config or {}).get("weights_sha256")
        if expected is not None and config["weights_sha256"] != expected:
            raise ValueError(
                f"The encoder artifact {self.encoder_path} changed since this policy was built "
                f"(weights sha256 {config['weights_sha256']}, expected {expected}); "
                "rebuild the policy kwargs with vpcpm_policy_kwargs."
            )
        self.encoder.load_state_dict(pretrained.state_dict(), strict=True)
        self.weights_loaded.fill_(True)
        self._weights_loaded = True

    def train(self, mode: bool = True) -> VPCPMExtractor:
        super().train(mode)
        if self.freeze:
            self.encoder.eval()
        return self

    def crop(self, observations: th.Tensor) -> th.Tensor:
        """Center-crop observations larger than the encoder's image size (acting and evaluation)."""
        if observations.shape[-1] == self.image_size and observations.shape[-2] == self.image_size:
            return observations
        return center_crop(observations, self.image_size)

    def forward(self, observations: th.Tensor) -> th.Tensor:
        if not self._weights_loaded and self.encoder_path is not None:
            self.ensure_weights_loaded()
        observations = self.crop(observations)
        if self.freeze:
            with th.no_grad():
                return self.encoder(observations)
        return self.encoder(observations)


def vpcpm_policy_kwargs(
    encoder: str | os.PathLike[str] | None = None,
    freeze: bool = False,
    features_dim: int | None = None,
    **policy_kwargs: Any,
) -> dict[str, Any]:
    """``policy_kwargs`` for SB3's ``SAC`` (``"CnnPolicy"`` or ``"RADSACPolicy"``) on a VPCPM encoder.

    ``SAC("CnnPolicy", env, policy_kwargs=vpcpm_policy_kwargs("models/cartpole-swingup", freeze=True))``.
    The artifact's ``config.json`` is read once, here, and embedded, so building or loading the agent
    reads no file (the weights are read at the first forward pass, see :class:`VPCPMExtractor`).

    :param encoder: artifact folder or spec (``"hub:ORG/NAME@REV"``), or None for a random encoder
    :param freeze: keep the encoder fixed (see :class:`VPCPMExtractor`)
    :param features_dim: output size of the encoder; default the artifact's, or 50 without one
    :param policy_kwargs: other policy kwargs, passed through (``net_arch`` defaults to the paper's
        ``[1024, 1024]``); ``features_extractor_kwargs`` are merged into the extractor's
    :return: the policy kwargs
    """
    from sb3_vpcpm.artifacts import HUB_PREFIX, read_encoder_config, resolve_encoder_path

    extractor_kwargs: dict[str, Any] = {"encoder": None, "freeze": freeze}
    if encoder is not None:
        path = resolve_encoder_path(encoder)
        config = read_encoder_config(path)
        artifact_dim = config["architecture"]["features_dim"]
        if features_dim is not None and features_dim != artifact_dim:
            raise ValueError(
                f"features_dim={features_dim} but the encoder {encoder} outputs {artifact_dim} "
                "features; leave features_dim out to use the artifact's."
            )
        features_dim = artifact_dim
        # Hub specs stay specs (portable); local folders become absolute paths (robust to chdir).
        spec = os.fspath(encoder)
        extractor_kwargs.update(
            encoder=spec if spec.startswith(HUB_PREFIX) else str(path), encoder_config=config
        )
    extractor_kwargs["features_dim"] = 50 if features_dim is None else features_dim
    extractor_kwargs.update(policy_kwargs.pop("features_extractor_kwargs", None) or {})
    return {
        "net_arch": [1024, 1024],
        "features_extractor_class": VPCPMExtractor,
        **policy_kwargs,
        "features_extractor_kwargs": extractor_kwargs,
    }
