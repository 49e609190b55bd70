"""The paper's pixel encoder (the conv encoder of SAC-AE, CURL and RAD), in plain PyTorch.

This module depends on torch and the artifact format's vocabulary only: pretraining, the artifacts and the SB3
extractor all build on it.

Pixel convention: :class:`PixelEncoder` takes float ``(B, C, H, W)`` tensors **already scaled to [0, 1]**.
SB3's ``preprocess_obs`` divides ``uint8`` image observations by 255 before a features extractor sees them,
and pretraining code must do the same division exactly once (``obs.float() / 255``) before calling the
encoder. Nothing here divides again.
"""

from __future__ import annotations

from typing import Any

import torch as th
from torch import nn

from sb3_vpcpm.artifact_format import Architecture
from sb3_vpcpm.errors import InvalidArgumentError
from sb3_vpcpm.settings import DEFAULT_OUTPUT_ACTIVATION, check_output_activation


def weight_init(module: nn.Module) -> None:
    """SAC-AE / CURL / RAD / DrQ init (their ``weight_init``): orthogonal linear layers, delta-orthogonal
    convolutions, zero biases. Use it with ``module.apply(weight_init)``."""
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


def _as_shape(observation_space_or_shape: Any) -> tuple[int, int, int]:
    # A gymnasium Box (or anything with a ``shape``) or the shape itself: duck-typed, so this module needs torch only.
    shape = getattr(observation_space_or_shape, "shape", observation_space_or_shape)
    if shape is None or len(shape) != 3:
        raise InvalidArgumentError(
            f"PixelEncoder expects channel-first (C, H, W) images, got shape {shape}; "
            "wrap the env with VecTransposeImage or pass a (C, H, W) shape."
        )
    channels, height, width = (int(s) for s in shape)
    if height != width:
        raise InvalidArgumentError(
            f"PixelEncoder expects square images, got {height}x{width}; crop or resize them first."
        )
    return channels, height, width


def conv_map_size(image_size: int, n_layers: int) -> int:
    """Side of the conv map that :class:`PixelEncoder`'s ``n_layers`` convolutions give an ``image_size``-px image.

    The convolutions are valid (no padding), 3x3, stride 2 then 1: a crop of the image at an even pixel offset
    ``(2i, 2j)`` has the conv map of the whole image cropped at ``(i, j)``, which is what makes a cache of whole-frame
    maps exact for crops (:class:`sb3_vpcpm.buffers.FeatureCacheReplayBuffer`).
    """
    return (int(image_size) - 3) // 2 + 1 - 2 * (int(n_layers) - 1)


def projection(in_features: int, features_dim: int, output_activation: str = DEFAULT_OUTPUT_ACTIVATION
               ) -> nn.Sequential:
    """The encoder's projection: Linear, LayerNorm and, with ``output_activation="tanh"``, tanh (the same state dict
    keys either way: ``0.`` the Linear, ``1.`` the LayerNorm)."""
    layers: list[nn.Module] = [nn.Linear(in_features, features_dim), nn.LayerNorm(features_dim)]
    if check_output_activation(output_activation) == "tanh":
        layers.append(nn.Tanh())
    return nn.Sequential(*layers)


class PixelEncoder(nn.Module):
    """The paper's pixel encoder: ``n_layers`` 3x3 convolutions with ``n_filters`` filters (stride 2 for the
    first, 1 after, ReLU after each), flatten, Linear to ``features_dim``, LayerNorm, then tanh unless
    ``output_activation="none"``.

    Inputs are float ``(B, C, H, W)`` in [0, 1] (see the module docstring). ``forward(x)`` equals
    ``forward_head(forward_conv(x))``; the split lets callers cache conv features of a frozen encoder.

    :param observation_space_or_shape: image observation space or its ``(C, H, W)`` shape
    :param features_dim: size of the output features (50 in the paper)
    :param n_filters: filters per conv layer
    :param n_layers: number of conv layers
    :param observation_shape: keyword alias of ``observation_space_or_shape`` so that
        ``PixelEncoder(**encoder.architecture())`` rebuilds an encoder
    :param output_activation: the projection's last step, ``"tanh"`` or ``"none"`` (see
        :data:`~sb3_vpcpm.settings.OUTPUT_ACTIVATIONS`)
    """

    def __init__(
        self,
        observation_space_or_shape: Any = None,
        features_dim: int = 50,
        n_filters: int = 32,
        n_layers: int = 4,
        *,
        observation_shape: tuple[int, ...] | list[int] | None = None,
        output_activation: str = DEFAULT_OUTPUT_ACTIVATION,
    ) -> None:
        super().__init__()
        self.output_activation = check_output_activation(output_activation)
        if (observation_space_or_shape is None) == (observation_shape is None):
            raise InvalidArgumentError("Pass exactly one of observation_space_or_shape and observation_shape.")
        if n_layers < 1:
            raise InvalidArgumentError(f"n_layers must be >= 1, got {n_layers}")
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
            raise InvalidArgumentError(
                f"Images of {self.image_size}x{self.image_size} are too small for {n_layers} conv layers; "
                "use larger images or fewer layers."
            ) from exc
        self.conv_output_shape: tuple[int, int, int] = tuple(conv_map.shape[1:])  # type: ignore[assignment]
        self.n_flatten = int(conv_map[0].numel())

        self.head = projection(self.n_flatten, features_dim, self.output_activation)
        self.apply(weight_init)

    def conv_map_size(self, image_size: int) -> int:
        """Side of the conv map of ``image_size``-px images (43 for 100 px, 35 for 84 px with the paper's 4 layers):
        valid 3x3 convolutions, stride 2 for the first and 1 after."""
        return conv_map_size(image_size, self.n_layers)

    def forward_conv(self, observations: th.Tensor) -> th.Tensor:
        """Flattened conv features ``(B, n_flatten)`` of images in [0, 1]."""
        return self.convs(observations).flatten(start_dim=1)

    def forward_head(self, conv_features: th.Tensor) -> th.Tensor:
        """Features (in [-1, 1] with tanh) from flattened conv features (the output of :meth:`forward_conv`)."""
        return self.head(conv_features)

    def forward(self, observations: th.Tensor) -> th.Tensor:
        return self.forward_head(self.forward_conv(observations))

    def architecture(self) -> dict[str, Any]:
        """JSON-serialisable kwargs that rebuild this encoder: ``PixelEncoder(**enc.architecture())`` (an artifact's
        ``architecture``, as :class:`~sb3_vpcpm.artifact_format.Architecture` writes it)."""
        return Architecture(observation_shape=self.observation_shape, n_layers=self.n_layers, n_filters=self.n_filters,
                            features_dim=self.features_dim, output_activation=self.output_activation).to_dict()
